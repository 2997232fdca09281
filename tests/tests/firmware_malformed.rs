//! The malformed-input corpus (`tests/malformed/MANIFEST.tsv`) on the QEMU firmware: every case
//! must give, through the core's parsers built for Cortex-M, the verdict the manifest documents
//! (the host runs the same manifest in `malformed.rs`).
//!
//! The QEMU test here (ignored by a plain `cargo test`: it needs `qemu-system-arm` and the thumb
//! targets, which `tests/run-all.sh` installs):
//! 1. writes the three bases the recipes edit into `firmware-malformed/bases/` of the target
//!    directory's `tmp/`, built as `malformed.rs` builds them (the f32 model converted from the
//!    committed reference checkpoint, the int8 model calibrated on one scene, the default
//!    calibration);
//! 2. builds the runner (`firmware-sim/malformed/`, a test-only binary) for each board, with
//!    every case in flash (`O3N_FW_MALFORMED` names the bases' folder; the committed files and
//!    the manifest are read from `tests/malformed/`);
//! 3. runs it in QEMU under a time-out, decodes its defmt log with `defmt-decoder`, and compares
//!    each case's verdict with the manifest's. A run that ends early (a panic, a fault, the
//!    time-out) counts against the case after the last one logged, and QEMU is started again
//!    past it, so one bad case does not hide the others; every mismatch is listed.
//!
//! `cargo test --release -p o3n-tests --test firmware_malformed -- --ignored --nocapture` runs
//! it. `O3N_QEMU_TIMEOUT_S` sets the time-out of one QEMU run (default 60 s; the whole corpus
//! takes 2 s).

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

use o3n_core::TINY;
mod common;

use common::{decode_defmt, memory, qemu_timeout, wait_timeout, write_if_changed, Memory};
use o3n_tests::{
    checkpoint_bytes, golden_dir, malformed_manifest, repo_dir, Board, MalformedCase as Case,
    BOARDS,
};

/// The first word of a verdict line of the runner, and of its last line.
const TAG: &str = "o3n-malformed";
const DONE_TAG: &str = "o3n-malformed-done";

/// The bases, built as `malformed.rs` builds them: the f32 model converted from the reference
/// checkpoint, the int8 model calibrated on one scene only (the cases need its layout, not its
/// accuracy), the default calibration.
fn write_bases(dir: &Path) {
    fs::create_dir_all(dir).expect("bases folder");
    let f32 = o3n_host::convert::convert_f32(&checkpoint_bytes()).expect("convert");
    let scene = golden_dir().join("calib-scenes/scene-00.png");
    let image = o3n_host::image_io::read_rgb_exact(&scene, TINY.image).expect("scene");
    let ranges = o3n_host::quantize::calibrate(&f32, &[image]).expect("calibrate");
    let int8 = o3n_host::quantize::quantise(&checkpoint_bytes(), &ranges).expect("int8");
    let calib = o3n_host::calib::default_blob().expect("calibration");
    write_if_changed(&dir.join("model-f32.o3n"), &f32);
    write_if_changed(&dir.join("model-int8.o3n"), &int8);
    write_if_changed(&dir.join("calib-default.o3n"), &calib);
}

/// Builds the runner for `board`; returns the ELF's path. One cargo run per board, not one
/// for both: a run for two targets unifies the features of their target-specific dependencies,
/// and the Cortex-M7 build would get cortex-m-rt's `set-msplim`, which only the Cortex-M55's
/// asks for (and the product's M7 build does not have).
fn build_runner(board: &Board, bases: &Path) -> PathBuf {
    let fw = repo_dir().join("firmware-sim");
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
    let out = Command::new(cargo)
        .current_dir(&fw)
        .args(["build", "--release", "--locked", "-p", "o3n-firmware-malformed"])
        .args(["--bin", "o3n-malformed", "--message-format", "json-render-diagnostics"])
        .args(["--target", board.target])
        .arg("--target-dir")
        .arg(fw.join("target"))
        .env("O3N_FW_MALFORMED", bases)
        .env("DEFMT_LOG", "info")
        .stderr(Stdio::inherit())
        .output()
        .expect("cannot start cargo");
    assert!(out.status.success(), "cargo build of the runner for {} failed", board.target);
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|m| m["reason"] == "compiler-artifact" && m["target"]["name"] == "o3n-malformed")
        .find_map(|m| m["executable"].as_str().map(PathBuf::from))
        .expect("cargo reported no runner executable")
}

/// How one QEMU run ended.
struct Run {
    /// The exit code, or `None` when the time-out killed it.
    code: Option<i32>,
    log: Vec<String>,
    secs: f64,
}

/// Runs the runner from case `first` under the time-out.
fn qemu(board: &Board, elf: &Path, runs: &Path, first: usize) -> Run {
    let log_path = runs.join(format!("{}-from-{first}.defmt", board.machine));
    let timeout = qemu_timeout(60);
    let start = Instant::now();
    let mut child = Command::new("qemu-system-arm")
        .args(["-machine", board.machine, "-display", "none", "-monitor", "none"])
        .args(["-serial", "null", "-semihosting-config"])
        .arg(format!("enable=on,target=native,arg=o3n-malformed,arg={first}"))
        .arg("-kernel")
        .arg(elf)
        .stdin(Stdio::null())
        // Semihosting's stdout is QEMU's (the defmt frames; nothing else writes there).
        .stdout(fs::File::create(&log_path).expect("create the log file"))
        .spawn()
        .unwrap_or_else(|e| panic!("cannot start qemu-system-arm: {e}"));
    let code = wait_timeout(&mut child, timeout).and_then(|s| s.code());
    let log = decode_defmt(&fs::read(elf).expect("ELF"), &fs::read(&log_path).unwrap_or_default());
    Run { code, log, secs: start.elapsed().as_secs_f64() }
}

/// A verdict line: `o3n-malformed i=<index> case=<name> verdict=<rest of the line>`.
fn verdict_line(line: &str) -> Option<(usize, &str, &str)> {
    let rest = line.strip_prefix(TAG)?.strip_prefix(" i=")?;
    let (i, rest) = rest.split_once(" case=")?;
    let (name, verdict) = rest.split_once(" verdict=")?;
    Some((i.parse().ok()?, name, verdict))
}

/// What a board's runs gave: every case's verdict by index (a case a run ended on gets
/// `CRASHED(...)`), the stack high-water mark, the QEMU runs and their seconds.
#[derive(Default)]
struct Outcome {
    verdicts: BTreeMap<usize, (String, String)>,
    stack_bytes: u64,
    runs: Vec<String>,
}

/// Runs every case on `board`, restarting past a case that ended a run.
fn run_board(board: &Board, elf: &Path, runs: &Path, n: usize) -> Outcome {
    let mut out = Outcome::default();
    let mut first = 0;
    while first < n {
        let r = qemu(board, elf, runs, first);
        let mut next = first;
        let mut done = false;
        for line in &r.log {
            if let Some((i, name, verdict)) = verdict_line(line) {
                out.verdicts.insert(i, (name.to_string(), verdict.to_string()));
                next = next.max(i + 1);
            } else if let Some(rest) = line.strip_prefix(DONE_TAG) {
                done = true;
                if let Some(s) = rest.split("stack_bytes=").nth(1).and_then(|s| s.parse().ok()) {
                    out.stack_bytes = out.stack_bytes.max(s);
                }
            }
        }
        let how = match r.code {
            Some(c) => format!("exit code {c}"),
            None => "killed at the time-out".into(),
        };
        out.runs.push(format!("from case {first}: {how} after {:.1} s", r.secs));
        if done && r.code == Some(0) {
            break;
        }
        // The run ended on case `next`: it gets the crash as its verdict, the next run starts past
        // it.
        let last = r.log.last().map_or("(no log)", String::as_str);
        out.verdicts.insert(next, (String::new(), format!("CRASHED({how}; last log: {last})")));
        first = next + 1;
    }
    out
}

/// Every way `verdicts` differs from the manifest: a wrong verdict, a case without one, a
/// verdict for a case at another index or of another name.
fn mismatches(cases: &[Case], verdicts: &BTreeMap<usize, (String, String)>) -> Vec<String> {
    let mut out = Vec::new();
    for (i, case) in cases.iter().enumerate() {
        match verdicts.get(&i) {
            None => out.push(format!("{} (case {i}): no verdict", case.name)),
            Some((name, _)) if !name.is_empty() && *name != case.name => {
                out.push(format!("case {i} is {}, the runner named it {name}", case.name))
            }
            Some((_, got)) if *got != case.expect => out.push(format!(
                "{}: {} gave {got}, the manifest says {} ({})",
                case.name, case.parser, case.expect, case.why
            )),
            Some(_) => {}
        }
    }
    for (i, (name, got)) in verdicts.range(cases.len()..) {
        out.push(format!("case {i} ({name}: {got}) is not in the manifest"));
    }
    out
}

#[test]
#[ignore = "needs qemu-system-arm and the thumb targets: bash tests/run-all.sh runs it"]
fn the_malformed_corpus_gives_its_documented_errors_on_both_boards() {
    let t0 = Instant::now();
    let work = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("firmware-malformed");
    let (bases, runs) = (work.join("bases"), work.join("runs"));
    write_bases(&bases);
    fs::create_dir_all(&runs).expect("runs folder");
    let cases = malformed_manifest();
    println!("{} cases; bases written in {:.1} s", cases.len(), t0.elapsed().as_secs_f64());

    let mut elves = Vec::new();
    for board in &BOARDS {
        let t = Instant::now();
        let elf = build_runner(board, &bases);
        let bytes = fs::read(&elf).expect("read ELF");
        let Memory { flash, ram, .. } = memory(&object::File::parse(&*bytes).expect("runner ELF"));
        println!(
            "built the {} runner in {:.1} s: flash {flash} bytes, RAM {ram} bytes (test-only \
             layout, memory/malformed-*.x)",
            board.machine,
            t.elapsed().as_secs_f64()
        );
        elves.push(elf);
    }

    // One QEMU at a time per board, the two boards side by side.
    let outcomes: Vec<Outcome> = std::thread::scope(|s| {
        let handles: Vec<_> = BOARDS
            .iter()
            .zip(&elves)
            .map(|(b, elf)| s.spawn(|| run_board(b, elf, &runs, cases.len())))
            .collect();
        handles.into_iter().map(|h| h.join().expect("board thread")).collect()
    });

    // One table: the case, its parser, the verdict on each board (marked when it is not the
    // manifest's), why.
    for (board, o) in BOARDS.iter().zip(&outcomes) {
        println!("{} ({}): {}", board.machine, board.name, o.runs.join("; "));
    }
    println!("\n{:<28} {:<13} {:<28} {:<28} why", "case", "parser", "Cortex-M7", "Cortex-M55");
    for (i, case) in cases.iter().enumerate() {
        let got: Vec<String> = outcomes
            .iter()
            .map(|o| {
                let v = o.verdicts.get(&i).map_or("-", |(_, v)| v.as_str());
                if v == case.expect {
                    v.to_string()
                } else {
                    format!("{v} (MISMATCH)")
                }
            })
            .collect();
        println!(
            "{:<28} {:<13} {:<28} {:<28} {}",
            case.name, case.parser, got[0], got[1], case.why
        );
    }
    let mut failures = Vec::new();
    for (board, o) in BOARDS.iter().zip(&outcomes) {
        println!("{}: stack high-water mark over the cases {} bytes", board.machine, o.stack_bytes);
        failures.extend(
            mismatches(&cases, &o.verdicts).into_iter().map(|m| format!("{}: {m}", board.machine)),
        );
    }
    assert!(
        failures.is_empty(),
        "{} mismatches on the firmware:\n{}",
        failures.len(),
        failures.join("\n")
    );
    println!(
        "\nall {} cases gave their documented verdicts on both boards ({:.0} s)",
        cases.len(),
        t0.elapsed().as_secs_f64()
    );
}

/// The comparison itself can fail: a wrong verdict, a missing one, a crash, a case under the
/// wrong index and an extra one are each reported (runs in a plain `cargo test`).
#[test]
fn every_kind_of_mismatch_is_reported() {
    let case = |name: &str, expect: &str| Case {
        name: name.into(),
        base: "file".into(),
        ops: "-".into(),
        parser: "calib".into(),
        expect: expect.into(),
        why: "why".into(),
    };
    let cases = [case("a", "Ok"), case("b", "Truncated"), case("c", "BadMagic")];
    let v = |pairs: &[(usize, &str, &str)]| -> BTreeMap<usize, (String, String)> {
        pairs.iter().map(|&(i, n, g)| (i, (n.to_string(), g.to_string()))).collect()
    };
    let good = v(&[(0, "a", "Ok"), (1, "b", "Truncated"), (2, "c", "BadMagic")]);
    assert!(mismatches(&cases, &good).is_empty());
    let m = mismatches(&cases, &v(&[(0, "a", "Ok"), (1, "b", "BadChecksum")]));
    assert_eq!(m.len(), 2, "{m:?}");
    assert!(m[0].contains("b: calib gave BadChecksum, the manifest says Truncated"), "{m:?}");
    assert!(m[1].contains("c (case 2): no verdict"), "{m:?}");
    let m = mismatches(
        &cases,
        &v(&[
            (0, "a", "Ok"),
            (1, "", "CRASHED(exit code 3)"),
            (2, "x", "BadMagic"),
            (3, "d", "Ok"),
        ]),
    );
    assert_eq!(m.len(), 3, "{m:?}");
    assert!(m[0].contains("gave CRASHED(exit code 3)"), "{m:?}");
    assert!(m[1].contains("case 2 is c, the runner named it x"), "{m:?}");
    assert!(m[2].contains("case 3 (d: Ok) is not in the manifest"), "{m:?}");
    assert_eq!(verdict_line("o3n-malformed i=7 case=w-x verdict=Ok"), Some((7, "w-x", "Ok")));
    assert_eq!(
        verdict_line("o3n-malformed i=8 case=r verdict=recipe-error(bad hex digit)"),
        Some((8, "r", "recipe-error(bad hex digit)"))
    );
    assert_eq!(verdict_line("o3n-malformed-done cases=3 stack_bytes=100"), None);
}
