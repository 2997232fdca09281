//! The C API from C: the example `capi/examples/golden/` (C99, through `capi/CMakeLists.txt`)
//! built with the system gcc against the x86-64 staticlib and with Debian's
//! `gcc-arm-none-eabi` and newlib against the `thumbv7em-none-eabihf` and
//! `thumbv8m.main-none-eabihf` staticlibs, run on the host and on QEMU's `mps2-an500`
//! (Cortex-M7) and `mps3-an547` (Cortex-M55). Every line it prints is checked:
//! - each golden case's labels and logits hashes, through the firmware's route (the frame read
//!   into the arena's frame slot, `o3n_run_in_arena`, the logits hashed in the per-block
//!   callback), equal `tests/int8-hashes.json`; on the host also through `o3n_run` with the
//!   logits copied out, and the f32 pass's labels equal the Rust core's f32 pass;
//! - each bad call (null pointers, a short arena, a truncated model, a vocabulary made for
//!   another model, ...) returns its documented status and message;
//! - the boards' flash and RAM (from the ELF, as `tests/tests/firmware.rs` counts them) are
//!   within 10 % of the Rust firmware's for the same blobs (the C API adds no buffers), and
//!   RAM is laid out as the Rust firmware's: the arena (`O3N_ARENA_BYTES_SMALL_VOCAB`) alone in
//!   its section `.o3n_arena` within a 512 KiB region, the stack and every other static within
//!   a 128 KiB one.
//!
//! Ignored by a plain `cargo test` (it needs cmake, the two gcc and QEMU: `tests/run-all.sh`
//! installs them): `cargo test --release -p o3n-tests --test capi_c -- --ignored --nocapture`.
//! The staticlibs build into their own cargo target folder (a nested cargo cannot share the
//! outer one's while it runs the tests), under the target directory's `tmp/capi/`.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

use o3n_capi::O3nStatus;
use o3n_core::qweights::QWeights;
use o3n_host::blob::Aligned;
mod common;

use common::{
    build_firmware, golden_blobs, memory, qemu_timeout, run_ok, wait_timeout, write_blobs,
    write_if_changed, Memory,
};
use o3n_firmware_sim::report::sha256;
use o3n_tests::{case_dirs, case_vocab, checkpoint_bytes, hex, repo_dir, Board, BOARDS};

/// The boards' two RAM regions, as the Rust firmware's (`tests/tests/firmware.rs`): the arena
/// alone in a 512 KiB one, the stack and every other static in a 128 KiB one. The linker
/// enforces both (`capi/examples/golden/boards/*.ld`); the test checks them again from the ELF.
const ARENA_REGION: u64 = 512 << 10;
/// See [`ARENA_REGION`].
const DTCM_REGION: u64 = 128 << 10;

/// One expected line of the example, by its first word and key (`case=` or `call=`).
type Lines = BTreeMap<String, String>;

/// Writes the example's blobs and frames; returns the lines the host build must print and
/// those every board prints (the host's are a superset).
fn prepare(work: &Path) -> (Lines, Lines) {
    let (blobs, runs) = (work.join("blobs"), work.join("runs"));
    fs::create_dir_all(&runs).expect("run folder");
    let (model, golden) = golden_blobs();
    write_blobs(&blobs, &model, &golden);
    // The Rust firmware's folder, as tests/tests/firmware.rs writes it (the same bytes): the
    // memory comparison builds the Rust firmware from it.
    write_blobs(&rust_blobs(work), &model, &golden);

    let pinned: serde_json::Value = serde_json::from_str(
        &fs::read_to_string(repo_dir().join("tests/int8-hashes.json")).expect("int8-hashes.json"),
    )
    .expect("json");

    // The f32 model and vocabularies (the host build's f32 pass), and a vocabulary compiled for
    // another int8 model (the trained demo model).
    let f32_model = o3n_host::convert::convert_f32(&checkpoint_bytes()).expect("f32 conversion");
    write_if_changed(&blobs.join("model-f32.o3n"), &f32_model);
    let demo = fs::read(repo_dir().join("host/demo/o3n-tiny-int8.o3n")).expect("demo model");
    let (names, text) = case_vocab(&case_dirs()[0]);
    let other = o3n_host::vocab::compile(&demo, &names, &text).expect("other vocab").bytes;
    write_if_changed(&blobs.join("other-vocab.o3n"), &other);

    let mut board = Lines::new();
    let mut host = Lines::new();
    let version = env!("CARGO_PKG_VERSION");
    board.insert("o3n-c-version".into(), format!("o3n-c-version {version}"));
    board.insert("o3n-c-selftest".into(), "o3n-c-selftest sha256=ok".into());
    let f32_weights = Aligned::from_bytes(&f32_model);
    let f32_weights = o3n_core::Weights::parse(f32_weights.bytes()).expect("f32 model");
    for (g, dir) in golden.iter().zip(case_dirs()) {
        write_if_changed(&runs.join(format!("{}.rgb", g.name)), &g.image);
        let (names, text) = case_vocab(&dir);
        let vocab_f32 = o3n_host::vocab::compile(&f32_model, &names, &text).expect("f32 vocab");
        write_if_changed(
            &blobs.join("cases").join(&g.name).join("vocab-f32.o3n"),
            &vocab_f32.bytes,
        );

        let want = &pinned[&g.name];
        let (labels, logits) = (&want["labels_sha256"], &want["logits_sha256"]);
        let (labels, logits) = (labels.as_str().expect("hash"), logits.as_str().expect("hash"));
        let arena = o3n_core::plan::qplan(g.entries).peak;
        board.insert(
            format!("o3n-c-result {}", g.name),
            format!(
                "o3n-c-result case={} labels_sha256={labels} logits_sha256={logits} \
                 arena_bytes={arena} blocks=19",
                g.name
            ),
        );
        host.insert(
            format!("o3n-c-run {}", g.name),
            format!("o3n-c-run case={} labels_sha256={labels} logits_sha256={logits}", g.name),
        );
        // The Rust core's f32 pass on the same blobs.
        let cal = Aligned::from_bytes(&g.calibration);
        let cal = o3n_core::Calibration::parse(cal.bytes(), &o3n_core::TINY).expect("cal");
        let vocab = Aligned::from_bytes(&vocab_f32.bytes);
        let vocab = o3n_core::Vocab::parse(vocab.bytes(), &o3n_core::TINY).expect("f32 vocab");
        let mut arena = vec![0u128; o3n_core::plan::ARENA_BYTES / 16];
        let mut out = vec![0u8; o3n_core::TINY.grid_voxels()];
        let arena = bytemuck::cast_slice_mut(&mut arena);
        o3n_core::infer(&f32_weights, &g.image, &cal, &vocab, arena, &mut out).expect("f32 pass");
        host.insert(
            format!("o3n-c-f32 {}", g.name),
            format!("o3n-c-f32 case={} labels_sha256={}", g.name, hex(&sha256(&out))),
        );
    }

    // The bad calls, in the example's order, with their documented statuses.
    let truncated = |len: usize| -> O3nStatus {
        let m = Aligned::from_bytes(&model[..len]);
        QWeights::parse(m.bytes()).map_or_else(O3nStatus::from, |_| O3nStatus::Ok)
    };
    let statuses = [
        ("model_open_null_handle", O3nStatus::NullPointer),
        ("model_open_null_blob", O3nStatus::NullPointer),
        ("calibration_open_null_blob", O3nStatus::NullPointer),
        ("vocab_open_null_blob", O3nStatus::NullPointer),
        ("vocab_entries_null_out", O3nStatus::NullPointer),
        ("frame_slot_null_slot", O3nStatus::NullPointer),
        ("run_in_arena_null_labels", O3nStatus::NullPointer),
        ("run_null_model", O3nStatus::NullPointer),
        ("run_in_arena_short_arena", O3nStatus::ArenaTooSmall),
        ("frame_slot_short_arena", O3nStatus::ArenaTooSmall),
        ("model_open_truncated_100", truncated(100)),
        ("model_open_truncated_half", truncated(model.len() / 2)),
        ("run_unopened_model", O3nStatus::NotOpen),
        ("model_open_misaligned_handle", O3nStatus::MisalignedBuffer),
        ("vocab_open_other_model", O3nStatus::Ok),
        ("run_in_arena_other_model_vocab", O3nStatus::VocabModelMismatch),
        ("run_image_in_arena", O3nStatus::OverlappingBuffers),
        ("run_in_arena_stopped", O3nStatus::Stopped),
    ];
    // What the core's parser says of a truncated model (the C API passes it on).
    assert_eq!(statuses[10].1, O3nStatus::Truncated);
    for (call, s) in statuses {
        let message = s.message().to_str().expect("UTF-8 message");
        board.insert(
            format!("o3n-c-status {call}"),
            format!("o3n-c-status call={call} status={} message={message}", s as i32),
        );
    }
    board.insert(
        "o3n-c-status block_name_past_end".into(),
        "o3n-c-status call=block_name_past_end status=0 message=(null)".into(),
    );
    board.insert("o3n-c-done".into(), format!("o3n-c-done cases={} failures=0", golden.len()));
    // The f32 entry points exist on the host only.
    for call in ["model_f32_open_null_blob", "run_f32_null_model"] {
        let s = O3nStatus::NullPointer;
        let message = s.message().to_str().expect("UTF-8 message");
        host.insert(
            format!("o3n-c-status {call}"),
            format!("o3n-c-status call={call} status={} message={message}", s as i32),
        );
    }
    host.extend(board.clone());
    (host, board)
}

/// The blob folder of the Rust firmware's suite (`tests/tests/firmware.rs`), beside `work`: the
/// same path, so that its firmware builds are not redone for another `O3N_FW_BLOBS`.
fn rust_blobs(work: &Path) -> PathBuf {
    work.parent().expect("work folder").join("firmware").join("blobs")
}

/// The key of a line the example printed (its first word, and its `case=` or `call=` value).
fn key(line: &str) -> String {
    let mut it = line.split(' ');
    let head = it.next().unwrap_or("").to_string();
    match it.next().and_then(|f| f.strip_prefix("case=").or_else(|| f.strip_prefix("call="))) {
        Some(k) => format!("{head} {k}"),
        None => head,
    }
}

/// Every expected line is printed once, and nothing else but, on a board, the stack
/// high-water mark (`o3n-c-stack bytes=N`), which is returned.
fn check(what: &str, out: &str, want: &Lines) -> Option<u64> {
    let mut got = Lines::new();
    for line in out.lines().map(str::trim_end).filter(|l| !l.is_empty()) {
        assert!(
            got.insert(key(line), line.to_string()).is_none(),
            "{what}: printed twice: {line}\n{out}"
        );
    }
    let stack = got.remove("o3n-c-stack").map(|l| {
        let n = l.strip_prefix("o3n-c-stack bytes=").and_then(|n| n.parse().ok());
        n.unwrap_or_else(|| panic!("{what}: malformed {l}"))
    });
    for (k, line) in want {
        assert_eq!(got.get(k), Some(line), "{what}: line {k}\n--- output:\n{out}");
    }
    let extra: Vec<_> = got.keys().filter(|k| !want.contains_key(*k)).collect();
    assert!(extra.is_empty(), "{what}: unexpected lines {extra:?}\n{out}");
    stack
}

/// Configures and builds the example for `board` (`host`, `an500`, `an547`); returns the
/// program's path.
fn build(work: &Path, board: &str) -> PathBuf {
    let repo = repo_dir();
    let dir = work.join(format!("build-{board}"));
    let mut cfg = Command::new("cmake");
    cfg.arg("-S")
        .arg(repo.join("capi/examples/golden"))
        .arg("-B")
        .arg(&dir)
        .arg(format!("-DO3N_BOARD={board}"))
        .arg(format!("-DO3N_BLOBS_DIR={}", work.join("blobs").display()))
        .arg(format!("-DO3N_CARGO_TARGET_DIR={}", work.join("cargo").display()))
        .arg("-DCMAKE_BUILD_TYPE=Release");
    if board != "host" {
        cfg.arg(format!(
            "-DCMAKE_TOOLCHAIN_FILE={}",
            repo.join("capi/cmake/arm-none-eabi.cmake").display()
        ));
    }
    run_ok(&mut cfg, &format!("cmake configure ({board})"));
    run_ok(
        Command::new("cmake").arg("--build").arg(&dir).arg("-j2"),
        &format!("cmake --build ({board})"),
    );
    let exe = dir.join("o3n-golden");
    assert!(exe.is_file(), "{} not built", exe.display());
    exe
}

/// Runs `cmd` in `runs` under a time-out; returns its stdout and exit code.
fn run_timed(mut cmd: Command, runs: &Path, what: &str) -> (String, Option<i32>) {
    let out_path = runs.join(format!("{what}.out"));
    let mut child = cmd
        .current_dir(runs)
        .stdin(Stdio::null())
        .stdout(fs::File::create(&out_path).expect("output file"))
        .spawn()
        .unwrap_or_else(|e| panic!("{what}: cannot start: {e}"));
    let timeout = qemu_timeout(600);
    let status = wait_timeout(&mut child, timeout)
        .unwrap_or_else(|| panic!("{what}: still running after {timeout:?}: killed"));
    (fs::read_to_string(&out_path).expect("output"), status.code())
}

fn qemu(board: &Board, elf: &Path, runs: &Path) -> (String, Option<i32>) {
    let mut cmd = Command::new("qemu-system-arm");
    cmd.args(["-machine", board.machine, "-display", "none", "-monitor", "none"])
        .args(["-serial", "null", "-semihosting-config", "enable=on,target=native"])
        .arg("-kernel")
        .arg(elf);
    run_timed(cmd, runs, &format!("c-{}", board.machine))
}

fn elf_memory(path: &Path) -> Memory {
    let bytes = fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    memory(&object::File::parse(&*bytes).expect("ELF"))
}

#[test]
#[ignore = "needs cmake, gcc, gcc-arm-none-eabi, newlib and qemu-system-arm: bash tests/run-all.sh runs it"]
fn the_c_example_gives_the_committed_bits_and_statuses_on_the_host_and_both_boards() {
    let t0 = Instant::now();
    let work = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("capi");
    let (host_lines, board_lines) = prepare(&work);
    let runs = work.join("runs");

    let mut md = String::from(concat!(
        "| board | C flash bytes | C RAM bytes | C arena region bytes (of 524,288) ",
        "| C stack and statics region bytes (of 131,072) | C stack high-water bytes ",
        "| Rust flash bytes | Rust RAM bytes | flash C/Rust | RAM C/Rust |\n",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n"
    ));
    // The boards' programs and the Rust firmware of the same blobs, then both QEMU runs in the
    // background (one thread each) while the host build builds and runs.
    let elves: Vec<(PathBuf, PathBuf)> = BOARDS
        .iter()
        .zip(["an500", "an547"])
        .map(|(b, name)| (build(&work, name), build_firmware(b, &rust_blobs(&work))))
        .collect();
    let outs: Vec<(String, Option<i32>)> = std::thread::scope(|s| {
        let jobs: Vec<_> = BOARDS
            .iter()
            .zip(&elves)
            .map(|(b, (c, _))| {
                let runs = &runs;
                s.spawn(move || qemu(b, c, runs))
            })
            .collect();
        let exe = build(&work, "host");
        let (out, code) = run_timed(Command::new(&exe), &runs, "c-host");
        assert_eq!(check("host", &out, &host_lines), None, "the host prints no stack line");
        assert_eq!(code, Some(0), "host exit code\n{out}");
        println!("host (x86-64 gcc): every line as expected ({:.0} s)", t0.elapsed().as_secs_f64());
        jobs.into_iter().map(|j| j.join().expect("QEMU thread")).collect()
    });
    for ((b, (c_elf, rust_elf)), (out, code)) in BOARDS.iter().zip(&elves).zip(outs) {
        let stack = check(b.machine, &out, &board_lines)
            .unwrap_or_else(|| panic!("{}: no o3n-c-stack line\n{out}", b.machine));
        assert!(stack < 64 << 10, "{}: stack high-water {stack} bytes", b.machine);
        assert_eq!(code, Some(0), "{}: exit code\n{out}", b.machine);
        let (c, r) = (elf_memory(c_elf), elf_memory(rust_elf));
        for (name, size, place) in &c.sections {
            println!("  {} {name:<16} {size:>9} {place}", b.machine);
        }
        let (fr, rr) = (c.flash as f64 / r.flash as f64, c.ram as f64 / r.ram as f64);
        let n = |v: u64| o3n_host::console::thousands(v as usize);
        writeln!(
            md,
            "| `{}` ({}) | {} | {} | {} | {} | {} | {} | {} | {fr:.3} | {rr:.3} |",
            b.machine,
            b.name,
            n(c.flash),
            n(c.ram),
            n(c.arena),
            n(c.ram - c.arena),
            n(stack),
            n(r.flash),
            n(r.ram)
        )
        .unwrap();
        // The two regions: the arena alone in its 512 KiB (the Rust firmware's holds the same
        // plan's peak, and the 4 bytes of its ConstStaticCell's flag), the stack and
        // everything else in the 128 KiB.
        let (m, dtcm) = (b.machine, c.ram - c.arena);
        let small = o3n_capi::O3N_ARENA_BYTES_SMALL_VOCAB as u64;
        assert_eq!(c.arena, small, "{m}: C arena section (.o3n_arena) {} bytes", c.arena);
        assert!(c.arena <= ARENA_REGION, "{m}: C arena section {}", c.arena);
        assert!(dtcm <= DTCM_REGION, "{m}: C stack and statics {dtcm} > 128 KiB");
        assert_eq!(c.stack_reserved, r.stack_reserved, "{m}: reserved stack C vs Rust");
        assert!(
            (0.9..=1.1).contains(&fr),
            "{}: C flash {} vs Rust {}",
            b.machine,
            c.flash,
            r.flash
        );
        assert!((0.9..=1.1).contains(&rr), "{}: C RAM {} vs Rust {}", b.machine, c.ram, r.ram);
    }
    fs::write(work.join("results.md"), &md).expect("results.md");
    println!(
        "\n{md}\nthe C example: every line as expected on the host and both boards ({:.0} s)",
        t0.elapsed().as_secs_f64()
    );
}
