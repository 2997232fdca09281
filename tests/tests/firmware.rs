//! The golden cases on the firmware (`firmware-sim/`) in QEMU, against the host's int8 pass bit
//! for bit, on both boards: `mps2-an500` (Cortex-M7) and `mps3-an547` (Cortex-M55).
//!
//! The one test here (ignored by a plain `cargo test`: it needs `qemu-system-arm`, gcc and the
//! thumb targets, which `tests/run-all.sh` installs) does all of it:
//! 1. writes the blobs the firmware carries in flash into `firmware/blobs/` of the target
//!    directory's `tmp/` (the int8 model converted from the committed reference checkpoint,
//!    each case's calibration and vocabulary), and each case's frame file as the camera sends
//!    it (`o3n_firmware_sim::frame`);
//! 2. builds the instruction-counting QEMU plugin (`firmware-sim/plugin/icount.c`) with gcc and
//!    the firmware for each board (`O3N_FW_BLOBS` names the blob folder);
//! 3. runs every case in QEMU under a time-out, decodes the defmt log with `defmt-decoder`, and
//!    asserts the labels' and logits' SHA-256 equal the host's, RAM (arena, statics, stack) at
//!    most 1 MiB and the stack high-water mark at most 64 KiB; a corrupt frame and a forced
//!    HardFault must end with their own exit codes;
//! 4. prints per board flash and RAM bytes (ELF sections, read with `object`), stack, the
//!    instructions of the pass and per MAC (`o3n footprint`'s count for the case's vocabulary),
//!    and writes them to `firmware/results.md` there (`docs/FIRMWARE.md` records them).
//!
//! `cargo test --release -p o3n-tests --test firmware -- --ignored --nocapture` runs it.
//! `O3N_QEMU_TIMEOUT_S` sets the time-out of one QEMU run (default 300 s).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus, Stdio};
use std::sync::Mutex;
use std::time::Instant;

use o3n_core::qweights::QWeights;
use o3n_core::{Calibration, Vocab, TINY};
use o3n_firmware_sim::frame::Header;
use o3n_firmware_sim::report::{exit, sha256, LogitHash, ResultLine};
use o3n_host::blob::Aligned;
mod common;

use common::{
    build_firmware, decode_defmt, golden_blobs, memory, qemu_timeout, run_ok, symbol, wait_timeout,
    write_blobs, Memory,
};
use o3n_tests::{hex, repo_dir, Board, BOARDS};

/// The RAM budget of the part: arena, statics and stack.
const RAM_BUDGET: u64 = 1 << 20;
/// The stack budget.
const STACK_BUDGET: u64 = 64 << 10;

/// A golden case as the host sees it.
struct Case {
    name: String,
    entries: usize,
    labels_sha256: String,
    logits_sha256: String,
}

/// Writes the blobs and frames; runs the host's int8 pass on each case (the expected hashes).
fn prepare(work: &Path) -> Vec<Case> {
    let blobs = work.join("blobs");
    let runs = work.join("runs");
    fs::create_dir_all(&runs).expect("run folder");
    let (model, golden) = golden_blobs();
    write_blobs(&blobs, &model, &golden);
    let model = Aligned::from_bytes(&model);
    let weights = QWeights::parse(model.bytes()).expect("int8 model");

    let pinned: serde_json::Value = serde_json::from_str(
        &fs::read_to_string(repo_dir().join("tests/int8-hashes.json")).expect("int8-hashes.json"),
    )
    .expect("json");
    let mut cases = Vec::new();
    for g in golden {
        fs::write(runs.join(format!("{}.frame", g.name)), frame_bytes(&g.image))
            .expect("write frame");

        // The host's int8 pass on the same blobs.
        let (cal, vocab) = (Aligned::from_bytes(&g.calibration), Aligned::from_bytes(&g.vocab));
        let cal = Calibration::parse(cal.bytes(), &TINY).expect("calibration blob");
        let vocab = Vocab::parse(vocab.bytes(), &TINY).expect("vocab blob");
        let mut arena = vec![0u32; o3n_core::plan::QARENA_BYTES / 4];
        let arena = bytemuck::cast_slice_mut::<u32, u8>(&mut arena);
        let mut labels = vec![0u8; TINY.grid_voxels()];
        let mut logits = LogitHash::default();
        o3n_core::qpipeline::infer_int8_observed(
            &weights,
            &g.image,
            &cal,
            &vocab,
            arena,
            &mut labels,
            &mut logits,
        )
        .expect("host int8 pass");
        let case = Case {
            entries: g.entries,
            labels_sha256: hex(&sha256(&labels)),
            logits_sha256: hex(&logits.digest.expect("logits")),
            name: g.name,
        };
        // The same hashes tests/tests/golden_int8.rs pins.
        assert_eq!(pinned[&case.name]["labels_sha256"], case.labels_sha256.as_str());
        assert_eq!(pinned[&case.name]["logits_sha256"], case.logits_sha256.as_str());
        cases.push(case);
    }

    // Two bad frames for the error paths: one row byte flipped, and a header bit flipped.
    let good = fs::read(runs.join(format!("{}.frame", cases[0].name))).expect("frame");
    let mut bad = good.clone();
    bad[o3n_firmware_sim::frame::HEADER_BYTES + 1000] ^= 0x10;
    fs::write(runs.join("corrupt-row.frame"), bad).expect("write frame");
    let mut bad = good;
    bad[9] ^= 0x01;
    fs::write(runs.join("corrupt-header.frame"), bad).expect("write frame");
    cases
}

/// An image as the camera sends it: header, then rows.
fn frame_bytes(image: &[u8]) -> Vec<u8> {
    let [h, w] = TINY.image;
    let header = Header::for_rows(w as u16, h as u16, image).expect("frame header");
    let mut v = header.encode().to_vec();
    v.extend_from_slice(image);
    v
}

fn build_plugin(work: &Path) -> PathBuf {
    let src = repo_dir().join("firmware-sim/plugin");
    let so = work.join("libo3n-icount.so");
    run_ok(
        Command::new("gcc")
            .args(["-shared", "-fPIC", "-O2", "-Wall", "-Wextra", "-Werror", "-o"])
            .arg(&so)
            .arg(src.join("icount.c")),
        "gcc (the QEMU plugin)",
    );
    so
}

/// What the ELF says: its memory and the markers' addresses.
struct Elf {
    flash: u64,
    ram: u64,
    stack_reserved: u64,
    sections: Vec<(String, u64, &'static str)>,
    begin: u64,
    end: u64,
}

fn read_elf(bytes: &[u8]) -> Elf {
    let f = object::File::parse(bytes).expect("firmware ELF");
    let Memory { flash, ram, stack_reserved, sections } = memory(&f);
    // Thumb function symbols carry the Thumb bit; QEMU sees even addresses.
    let begin = symbol(&f, &|n| n.contains("o3n_mark_inference_begin"), "begin marker") & !1;
    let end = symbol(&f, &|n| n.contains("o3n_mark_inference_end"), "end marker") & !1;
    assert_ne!(begin, end, "the two markers were merged");
    Elf { flash, ram, stack_reserved, sections, begin, end }
}

/// One QEMU run's outcome.
struct Run {
    status: ExitStatus,
    log: Vec<String>,
    counts: BTreeMap<String, u64>,
}

/// Runs the firmware in QEMU with the semihosting arguments `args`, under the time-out.
fn qemu(
    board: &Board,
    elf_path: &Path,
    elf: &Elf,
    plugin: &Path,
    runs: &Path,
    tag: &str,
    args: &[&str],
) -> Run {
    let log_path = runs.join(format!("{}-{tag}.defmt", board.machine));
    let count_path = runs.join(format!("{}-{tag}.icount", board.machine));
    let _ = fs::remove_file(&log_path);
    let _ = fs::remove_file(&count_path);
    let mut sh = String::from("enable=on,target=native,arg=o3n-firmware");
    for a in args {
        assert!(!a.contains(','), "QEMU option values cannot hold commas: {a}");
        write!(sh, ",arg={a}").unwrap();
    }
    let timeout = qemu_timeout(300);
    let mut child = Command::new("qemu-system-arm")
        .current_dir(runs)
        .args(["-machine", board.machine, "-display", "none", "-monitor", "none"])
        .args(["-serial", "null", "-semihosting-config", &sh])
        .arg("-plugin")
        .arg(format!(
            "{},outfile={},begin={:#x},end={:#x}",
            plugin.display(),
            count_path.display(),
            elf.begin,
            elf.end
        ))
        .arg("-kernel")
        .arg(elf_path)
        .stdin(Stdio::null())
        // Semihosting's stdout is QEMU's (the defmt frames; nothing else writes there).
        .stdout(fs::File::create(&log_path).expect("create the log file"))
        .spawn()
        .unwrap_or_else(|e| panic!("cannot start qemu-system-arm: {e}"));
    let status = wait_timeout(&mut child, timeout).unwrap_or_else(|| {
        panic!("{} {tag}: QEMU still running after {timeout:?}: killed", board.machine)
    });
    let elf_bytes = fs::read(elf_path).expect("ELF");
    let log = decode_defmt(&elf_bytes, &fs::read(&log_path).unwrap_or_default());
    let counts = fs::read_to_string(&count_path)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| l.split_once('='))
        .map(|(k, v)| (k.to_string(), v.parse().expect("count")))
        .collect();
    Run { status, log, counts }
}

/// Per board figures.
struct Figures {
    board: String,
    flash: u64,
    ram: u64,
    stack: u64,
    /// (case, instructions of the pass, instructions of the whole run, MACs)
    runs: Vec<(String, u64, u64, u64)>,
}

#[test]
#[ignore = "needs qemu-system-arm, gcc and the thumb targets: bash tests/run-all.sh runs it"]
fn firmware_matches_the_host_bit_for_bit_on_both_boards() {
    let t0 = Instant::now();
    let work = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("firmware");
    let cases = prepare(&work);
    let (blobs, runs) = (work.join("blobs"), work.join("runs"));
    let plugin = build_plugin(&work);
    println!("blobs, frames and host hashes: {:.1} s", t0.elapsed().as_secs_f64());

    let mut elves = Vec::new();
    for board in &BOARDS {
        let t = Instant::now();
        let path = build_firmware(board, &blobs);
        let elf = read_elf(&fs::read(&path).expect("read ELF"));
        println!(
            "built {} firmware in {:.1} s: {}",
            board.machine,
            t.elapsed().as_secs_f64(),
            path.display()
        );
        for (name, size, place) in &elf.sections {
            println!("  {name:<16} {size:>9} {place}");
        }
        println!(
            "  flash {} bytes, RAM {} bytes (stack {} reserved)",
            elf.flash, elf.ram, elf.stack_reserved
        );
        assert!(elf.ram <= RAM_BUDGET, "{}: RAM {} > 1 MiB", board.machine, elf.ram);
        assert!(elf.stack_reserved <= STACK_BUDGET);
        elves.push((path, elf));
    }

    // Every run: (board index, tag, args). Two at a time (QEMU runs one thread each).
    let mut jobs: Vec<(usize, String, Vec<String>)> = Vec::new();
    for b in 0..BOARDS.len() {
        for c in &cases {
            jobs.push((b, c.name.clone(), vec![c.name.clone()]));
        }
        let first = cases[0].name.clone();
        for bad in ["corrupt-row", "corrupt-header"] {
            jobs.push((b, bad.into(), vec![first.clone(), format!("{bad}.frame")]));
        }
        jobs.push((b, "fault".into(), vec!["fault".into()]));
    }
    let queue = Mutex::new(jobs.into_iter().enumerate().collect::<Vec<_>>());
    let done = Mutex::new(BTreeMap::new());
    std::thread::scope(|s| {
        for _ in 0..2 {
            s.spawn(|| loop {
                let Some((i, (b, tag, args))) = queue.lock().unwrap().pop() else { break };
                let t = Instant::now();
                let args: Vec<&str> = args.iter().map(String::as_str).collect();
                let (path, elf) = &elves[b];
                let r = qemu(&BOARDS[b], path, elf, &plugin, &runs, &tag, &args);
                println!(
                    "{} {tag}: {} in {:.1} s",
                    BOARDS[b].machine,
                    r.status,
                    t.elapsed().as_secs_f64()
                );
                done.lock().unwrap().insert(i, (b, tag, r));
            });
        }
    });

    let mut figures: Vec<Figures> = BOARDS
        .iter()
        .zip(&elves)
        .map(|(b, (_, e))| Figures {
            board: format!("{} ({})", b.machine, b.name),
            flash: e.flash,
            ram: e.ram,
            stack: 0,
            runs: Vec::new(),
        })
        .collect();
    for (b, tag, r) in done.into_inner().unwrap().into_values() {
        let m = BOARDS[b].machine;
        let log = r.log.join("\n");
        match tag.as_str() {
            "fault" => {
                assert_eq!(r.status.code(), Some(exit::HARD_FAULT), "{m} fault run:\n{log}");
                continue;
            }
            "corrupt-row" | "corrupt-header" => {
                assert_eq!(r.status.code(), Some(exit::ERROR), "{m} {tag}:\n{log}");
                let want = if tag == "corrupt-row" { "PayloadChecksum" } else { "HeaderChecksum" };
                assert!(log.contains(want), "{m} {tag}: the log does not name {want}:\n{log}");
                continue;
            }
            _ => {}
        }
        assert_eq!(r.status.code(), Some(exit::OK), "{m} {tag}:\n{log}");
        let case = cases.iter().find(|c| c.name == tag).expect("case");
        let line = r
            .log
            .iter()
            .find_map(|l| ResultLine::parse(l))
            .unwrap_or_else(|| panic!("{m} {tag}: no result line in the log:\n{log}"));
        assert_eq!(line.case, case.name);
        assert_eq!(
            line.labels_sha256, case.labels_sha256,
            "{m} {tag}: labels differ from the host"
        );
        assert_eq!(
            line.logits_sha256, case.logits_sha256,
            "{m} {tag}: logits differ from the host"
        );
        assert_eq!(line.arena_bytes, o3n_core::plan::qplan(case.entries).peak);
        let stack = line.stack_bytes as u64;
        assert!(stack < STACK_BUDGET, "{m} {tag}: stack high-water {stack} bytes");
        let (Some(&begin), Some(&end), Some(&total)) =
            (r.counts.get("begin"), r.counts.get("end"), r.counts.get("total"))
        else {
            panic!("{m} {tag}: the plugin counted no markers: {:?}", r.counts);
        };
        let macs = o3n_host::footprint::report(&TINY, case.entries)["int8"]["macs"]
            .as_u64()
            .expect("footprint MACs");
        let f = &mut figures[b];
        f.stack = f.stack.max(stack);
        f.runs.push((tag.clone(), end - begin, total, macs));
    }

    let mut md = String::from(concat!(
        "| board | flash bytes | RAM bytes | stack high-water bytes ",
        "| instructions per inference | instructions per MAC |\n",
        "|---|---:|---:|---:|---:|---:|\n"
    ));
    for f in &figures {
        assert_eq!(f.runs.len(), cases.len(), "{}: a case did not run", f.board);
        // The first case (a-default, the default vocabulary) stands for the board.
        let (case, pass, _, macs) = &f.runs[0];
        writeln!(
            md,
            "| {} | {} | {} | {} | {pass} ({case}) | {:.2} |",
            f.board,
            f.flash,
            f.ram,
            f.stack,
            *pass as f64 / *macs as f64
        )
        .unwrap();
    }
    md += concat!(
        "\n| board | case | vocabulary entries | MACs | instructions (pass) ",
        "| instructions (reset to exit) | instructions per MAC |\n",
        "|---|---|---:|---:|---:|---:|---:|\n"
    );
    for f in &figures {
        for (case, pass, total, macs) in &f.runs {
            let nc = cases.iter().find(|c| &c.name == case).map_or(0, |c| c.entries);
            let per_mac = *pass as f64 / *macs as f64;
            writeln!(
                md,
                "| {} | {case} | {nc} | {macs} | {pass} | {total} | {per_mac:.2} |",
                f.board
            )
            .unwrap();
        }
    }
    fs::write(work.join("results.md"), &md).expect("write results.md");
    println!(
        "\n{md}\nall {} cases bit-exact on both boards ({:.0} s)",
        cases.len(),
        t0.elapsed().as_secs_f64()
    );
}
