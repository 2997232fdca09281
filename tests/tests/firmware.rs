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
//!    asserts the labels' and logits' SHA-256 equal the host's, the arena alone in its 512 KiB
//!    region and the stack and statics within their 128 KiB one (an STM32H743's AXI SRAM and
//!    DTCM), the stack high-water mark at most 64 KiB; a corrupt frame and a forced
//!    HardFault must end with their own exit codes;
//! 4. prints per board flash and RAM bytes (ELF sections, read with `object`), stack, the
//!    instructions of the pass and per MAC (`o3n footprint`'s count for the case's vocabulary),
//!    and on `a-default` per block (the plugin's counter at the firmware's marker calls around
//!    each block output, `profile`), and writes them to `firmware/results.md` there;
//! 5. the gate: fails when a board's instructions of the pass on `a-default` exceed the figure
//!    committed in `docs/FIRMWARE.md`'s figures section by more than 3 %. With `O3N_BLESS` set
//!    it rewrites that section with this run's figures instead.
//!
//! `cargo test --release -p o3n-tests --test firmware -- --ignored --nocapture` runs it (with
//! `O3N_BLESS=1` in front, it blesses). `O3N_QEMU_TIMEOUT_S` sets the time-out of one QEMU run
//! (default 300 s).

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
mod profile;

use common::{
    build_firmware, decode_defmt, golden_blobs, memory, qemu_timeout, run_ok, symbol, wait_timeout,
    write_blobs, Memory,
};
use o3n_host::console::thousands;
use o3n_tests::{hex, repo_dir, Board, BOARDS};
use profile::{Counts, Profile, Schedule, GATE_CASE};

/// The part's two RAM regions (an STM32H743's): the arena alone in a 512 KiB one (its AXI
/// SRAM), the stack and every other static in a 128 KiB one (its DTCM). The linker enforces
/// both (`firmware-sim/memory/*.x`); the test checks them again from the ELF.
const ARENA_REGION: u64 = 512 << 10;
/// See [`ARENA_REGION`].
const DTCM_REGION: u64 = 128 << 10;
/// The stack budget.
const STACK_BUDGET: u64 = 64 << 10;

/// A golden case as the host sees it.
struct Case {
    name: String,
    entries: usize,
    labels_sha256: String,
    logits_sha256: String,
}

/// The block outputs of the host's int8 pass in order, and the one in whose stretch OCA's
/// guidance is computed (the same for every case).
struct HostSchedule {
    names: Vec<String>,
    guidance_in: String,
}

/// Writes the blobs and frames; runs the host's int8 pass on each case (the expected hashes,
/// and its schedule).
fn prepare(work: &Path) -> (Vec<Case>, HostSchedule) {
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
    let mut schedule: Option<HostSchedule> = None;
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
        let mut obs = Schedule::<LogitHash>::default();
        o3n_core::qpipeline::infer_int8_observed(
            &weights,
            &g.image,
            &cal,
            &vocab,
            arena,
            &mut labels,
            &mut obs,
        )
        .expect("host int8 pass");
        let guidance_in = obs.guidance_in.and_then(|i| obs.names.get(i)).expect("OCA's guidance");
        let this = HostSchedule {
            names: obs.names.iter().map(|n| n.to_string()).collect(),
            guidance_in: guidance_in.to_string(),
        };
        if let Some(s) = &schedule {
            assert!(s.names == this.names && s.guidance_in == this.guidance_in, "{}", g.name);
        }
        schedule = Some(this);
        let logits = obs.inner;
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
    (cases, schedule.expect("no golden case"))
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
    arena: u64,
    stack_reserved: u64,
    sections: Vec<(String, u64, &'static str)>,
    /// The profile's markers: the plugin's name for each and its address.
    marks: Vec<(&'static str, u64)>,
}

fn read_elf(bytes: &[u8]) -> Elf {
    let f = object::File::parse(bytes).expect("firmware ELF");
    let Memory { flash, ram, stack_reserved, arena, sections } = memory(&f);
    // Thumb function symbols carry the Thumb bit; QEMU sees even addresses.
    let marks: Vec<(&str, u64)> = profile::MARKERS
        .iter()
        .map(|&(mark, func)| (mark, symbol(&f, &|n| n.contains(func), func) & !1))
        .collect();
    let mut addrs: Vec<u64> = marks.iter().map(|m| m.1).collect();
    addrs.sort_unstable();
    addrs.dedup();
    assert_eq!(addrs.len(), marks.len(), "markers were merged: {marks:x?}");
    Elf { flash, ram, arena, stack_reserved, sections, marks }
}

/// One QEMU run's outcome.
struct Run {
    status: ExitStatus,
    log: Vec<String>,
    counts: Result<Counts, String>,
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
    let mut plugin_args = format!("{},outfile={}", plugin.display(), count_path.display());
    for (mark, addr) in &elf.marks {
        write!(plugin_args, ",{mark}={addr:#x}").unwrap();
    }
    let timeout = qemu_timeout(300);
    let mut child = Command::new("qemu-system-arm")
        .current_dir(runs)
        .args(["-machine", board.machine, "-display", "none", "-monitor", "none"])
        .args(["-serial", "null", "-semihosting-config", &sh])
        .args(["-plugin", &plugin_args])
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
        .map_err(|e| format!("{}: {e}", count_path.display()))
        .and_then(|t| Counts::parse(&t));
    Run { status, log, counts }
}

/// One case's figures on one board.
struct CaseRun {
    case: String,
    entries: usize,
    /// Instructions of the pass, marker to marker.
    pass: u64,
    /// Instructions from reset to the exit call.
    total: u64,
    /// `o3n footprint`'s MACs for the case's vocabulary.
    macs: u64,
    profile: Profile,
}

/// Per board figures.
struct Figures {
    board: &'static Board,
    flash: u64,
    ram: u64,
    /// The arena region's bytes (of [`ARENA_REGION`]); `ram - arena` is the other region's.
    arena: u64,
    stack: u64,
    runs: Vec<CaseRun>,
}

impl Figures {
    /// The run of [`GATE_CASE`], which stands for the board.
    fn gate_run(&self) -> &CaseRun {
        self.runs.iter().find(|r| r.case == GATE_CASE).expect("no a-default run")
    }
}

/// The figures section of `docs/FIRMWARE.md`: the board table, every case, and per block of
/// [`GATE_CASE`] (MACs from `macs`).
fn figures_section(figures: &[Figures], macs: &[(&'static str, u64)]) -> String {
    let n = |v: u64| thousands(v as usize);
    let mut md = String::from(concat!(
        "| board | flash bytes | arena region bytes (of 524,288) ",
        "| stack and statics region bytes (of 131,072) | stack high-water mark ",
        "| instructions per inference | instructions per MAC |\n",
        "|---|---:|---:|---:|---:|---:|---:|\n"
    ));
    for f in figures {
        let r = f.gate_run();
        writeln!(
            md,
            "| `{}` ({}) | {} | {} | {} | {} bytes | {} | {:.2} |",
            f.board.machine,
            f.board.name,
            n(f.flash),
            n(f.arena),
            n(f.ram - f.arena),
            n(f.stack),
            n(r.pass),
            r.pass as f64 / r.macs as f64
        )
        .unwrap();
    }
    md += concat!(
        "\nAll cases (instructions of the pass alone, and from reset to the exit call):\n\n",
        "| board | case | vocabulary entries | MACs | instructions (pass) ",
        "| instructions (reset to exit) | instructions per MAC |\n",
        "|---|---|---:|---:|---:|---:|---:|\n"
    );
    for f in figures {
        for r in &f.runs {
            writeln!(
                md,
                "| {} | {} | {} | {} | {} | {} | {:.2} |",
                f.board.name,
                r.case,
                r.entries,
                n(r.macs),
                n(r.pass),
                n(r.total),
                r.pass as f64 / r.macs as f64
            )
            .unwrap();
        }
    }
    writeln!(md, "\nPer block, on `{GATE_CASE}`:\n").unwrap();
    let boards: Vec<(&str, &Profile)> =
        figures.iter().map(|f| (f.board.name, &f.gate_run().profile)).collect();
    md += &profile::block_table(macs, &boards);
    md
}

/// Every block output's own instructions on [`GATE_CASE`], per board (results.md only).
fn segments_table(figures: &[Figures]) -> String {
    let mut md = String::from("| block output |");
    for f in figures {
        write!(md, " {} instructions |", f.board.name).unwrap();
    }
    md += "\n|---|";
    md += &"---:|".repeat(figures.len());
    md += "\n";
    let first = &figures[0].gate_run().profile;
    for (k, (name, _)) in first.segments.iter().enumerate() {
        write!(md, "| `{name}` |").unwrap();
        for f in figures {
            write!(md, " {} |", thousands(f.gate_run().profile.segments[k].1 as usize)).unwrap();
        }
        md += "\n";
    }
    md
}

/// With `O3N_BLESS` set, writes `section` into `docs/FIRMWARE.md`; else the gate: each board's
/// pass on [`GATE_CASE`] against the committed figure.
fn bless_or_gate(figures: &[Figures], section: &str) {
    let path = repo_dir().join("docs/FIRMWARE.md");
    let doc = fs::read_to_string(&path).expect("docs/FIRMWARE.md");
    let committed = profile::section(&doc).and_then(|s| profile::committed_pass(s, GATE_CASE));
    if std::env::var_os("O3N_BLESS").is_some() {
        for f in figures {
            let was = committed.as_ref().ok().and_then(|c| c.get(f.board.name));
            let was = was.map_or("none".into(), |&w| thousands(w as usize));
            let now = thousands(f.gate_run().pass as usize);
            println!("O3N_BLESS: {} on {GATE_CASE}: {was} -> {now} instructions", f.board.name);
        }
        let new = profile::replace_section(&doc, section)
            .unwrap_or_else(|e| panic!("docs/FIRMWARE.md: {e}"));
        fs::write(&path, new).expect("write docs/FIRMWARE.md");
        println!("O3N_BLESS: wrote this run's figures into {}", path.display());
        return;
    }
    let committed = committed
        .unwrap_or_else(|e| panic!("docs/FIRMWARE.md: {e}; `{}` writes it", profile::BLESS));
    let mut failures = Vec::new();
    for f in figures {
        let (name, now) = (f.board.name, f.gate_run().pass);
        let Some(&was) = committed.get(name) else {
            failures.push(format!(
                "{name}: docs/FIRMWARE.md commits no pass count on {GATE_CASE}; `{}` writes it",
                profile::BLESS
            ));
            continue;
        };
        println!(
            "gate: {name} on {GATE_CASE}: {} instructions, {:+.2} % against the {} committed",
            thousands(now as usize),
            100.0 * (now as f64 / was as f64 - 1.0),
            thousands(was as usize)
        );
        if let Err(e) = profile::gate(name, now, was) {
            failures.push(e);
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
#[ignore = "needs qemu-system-arm, gcc and the thumb targets: bash tests/run-all.sh runs it"]
fn firmware_matches_the_host_bit_for_bit_on_both_boards() {
    let t0 = Instant::now();
    let work = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("firmware");
    let (cases, schedule) = prepare(&work);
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
        let (m, dtcm) = (board.machine, elf.ram - elf.arena);
        assert!(elf.arena > 0 && elf.arena <= ARENA_REGION, "{m}: arena section {}", elf.arena);
        assert!(dtcm <= DTCM_REGION, "{m}: stack and statics {dtcm} > 128 KiB");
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
        .map(|(board, (_, e))| Figures {
            board,
            flash: e.flash,
            ram: e.ram,
            arena: e.arena,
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
        let counts = r.counts.unwrap_or_else(|e| panic!("{m} {tag}: {e}"));
        let (Some(begin), Some(end)) = (counts.once("begin"), counts.once("end")) else {
            panic!("{m} {tag}: the pass's markers were not entered once each: {:?}", counts.hits);
        };
        // The block outputs: the firmware's names, the host's, and the markers' entries agree.
        let names = profile::block_names(&r.log).unwrap_or_else(|e| panic!("{m} {tag}: {e}"));
        assert_eq!(names, schedule.names, "{m} {tag}: the firmware's blocks are not the host's");
        let profile = Profile::new(&counts, &names).unwrap_or_else(|e| panic!("{m} {tag}: {e}"));
        assert_eq!(profile.pass, end - begin);
        let macs = o3n_host::footprint::report(&TINY, case.entries)["int8"]["macs"]
            .as_u64()
            .expect("footprint MACs");
        let f = &mut figures[b];
        f.stack = f.stack.max(stack);
        f.runs.push(CaseRun {
            case: tag.clone(),
            entries: case.entries,
            pass: end - begin,
            total: counts.total,
            macs,
            profile,
        });
    }
    for f in &mut figures {
        assert_eq!(f.runs.len(), cases.len(), "{}: a case did not run", f.board.name);
        f.runs.sort_by(|a, b| a.case.cmp(&b.case));
    }

    let entries = cases.iter().find(|c| c.name == GATE_CASE).expect("case a-default").entries;
    let macs = profile::block_macs(&TINY, entries, &schedule.guidance_in);
    let section = figures_section(&figures, &macs);
    let md = format!(
        "{section}\nPer block output (the stretch before each output; `{}` after the last):\n\n{}",
        profile::TAIL,
        segments_table(&figures)
    );
    fs::write(work.join("results.md"), &md).expect("write results.md");
    println!(
        "\n{md}\nall {} cases bit-exact on both boards ({:.0} s)",
        cases.len(),
        t0.elapsed().as_secs_f64()
    );
    bless_or_gate(&figures, &section);
}
