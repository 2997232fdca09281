//! The malformed-input corpus (`tests/malformed/`, issue #8 deliverable 2): every case of
//! `MANIFEST.tsv` is fed to its parser on the host and must give exactly its documented
//! `o3n_core::Error` variant (or `Ok` for a control), without a panic. File cases are committed
//! bytes; recipe cases are mutations applied to a valid blob built here
//! (`tests/malformed/recipe.rs`). The corpus is written by `tests/malformed/gen.py` from
//! `docs/FORMAT.md`, independently of the code under test.
//!
//! It covers, as committed inputs, what `errors.rs` checks on mutated blobs for the weights and
//! vocabulary parsers, and more; `errors.rs` stays for the inference-time errors.

#[path = "../malformed/recipe.rs"]
mod recipe;

use std::collections::BTreeSet;
use std::fs;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;
use std::sync::OnceLock;

use o3n_core::qweights::QWeights;
use o3n_core::{Calibration, Error, Vocab, Weights, TINY};
use o3n_tests::{checkpoint_bytes, golden_dir, malformed_manifest, MalformedCase as Case};

fn corpus_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("malformed")
}

fn model_f32() -> &'static [u8] {
    static M: OnceLock<Vec<u8>> = OnceLock::new();
    M.get_or_init(|| o3n_host::convert::convert_f32(&checkpoint_bytes()).expect("convert"))
}

/// A valid int8 model, calibrated on one scene only (the parser cases need its layout, not its
/// accuracy; `o3n convert --int8` calibrates on 32).
fn model_int8() -> &'static [u8] {
    static M: OnceLock<Vec<u8>> = OnceLock::new();
    M.get_or_init(|| {
        let scene = golden_dir().join("calib-scenes/scene-00.png");
        let image = o3n_host::image_io::read_rgb_exact(&scene, TINY.image).expect("scene");
        let ranges = o3n_host::quantize::calibrate(model_f32(), &[image]).expect("calibrate");
        o3n_host::quantize::quantise(&checkpoint_bytes(), &ranges).expect("int8 conversion")
    })
}

fn calib_default() -> &'static [u8] {
    static C: OnceLock<Vec<u8>> = OnceLock::new();
    C.get_or_init(|| o3n_host::calib::default_blob().expect("calibration"))
}

/// The case's base bytes.
fn base(case: &Case) -> Vec<u8> {
    match case.base.as_str() {
        "file" => {
            let path = corpus_dir().join("cases").join(format!("{}.bin", case.name));
            fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        }
        "model-f32" => model_f32().to_vec(),
        "model-int8" => model_int8().to_vec(),
        "calib-default" => calib_default().to_vec(),
        other => panic!("case {}: unknown base {other}", case.name),
    }
}

/// The parser's verdict as the manifest spells it: `Ok` or the `Error` variant's name.
fn verdict(parser: &str, bytes: &[u8]) -> String {
    let r: Result<(), Error> = match parser {
        "weights-f32" => Weights::parse(bytes).map(drop),
        "weights-int8" => QWeights::parse(bytes).map(drop),
        "vocab" => Vocab::parse(bytes, &TINY).map(drop),
        "calib" => Calibration::parse(bytes, &TINY).map(drop),
        other => panic!("unknown parser {other}"),
    };
    match r {
        Ok(()) => "Ok".into(),
        Err(e) => format!("{e:?}"),
    }
}

/// Run every case of `bases`, print each verdict, fail listing every wrong one; returns the
/// number of cases run.
fn run(bases: &[&str]) -> usize {
    let cases: Vec<Case> =
        malformed_manifest().into_iter().filter(|c| bases.contains(&c.base.as_str())).collect();
    let mut failures = Vec::new();
    for case in &cases {
        let base = base(case);
        let need = recipe::needed(&case.ops, base.len())
            .unwrap_or_else(|e| panic!("case {}: recipe {:?}: {e}", case.name, case.ops));
        // A 16-byte aligned buffer, as o3n_host::blob::Aligned gives (shift= moves off it).
        let mut words = vec![0u128; need.div_ceil(16)];
        let buf = bytemuck::cast_slice_mut::<u128, u8>(&mut words);
        let range = recipe::apply(&case.ops, &base, buf)
            .unwrap_or_else(|e| panic!("case {}: recipe {:?}: {e}", case.name, case.ops));
        let bytes = &buf[range];
        let got = catch_unwind(AssertUnwindSafe(|| verdict(&case.parser, bytes)))
            .unwrap_or_else(|_| "PANIC".into());
        println!("{:<28} {:<13} {:<28} {}", case.name, case.parser, got, case.why);
        if got != case.expect {
            failures.push(format!(
                "{}: {} gave {got}, the manifest says {} ({})",
                case.name, case.parser, case.expect, case.why
            ));
        }
    }
    let n = cases.len();
    assert!(
        failures.is_empty(),
        "{} of {n} cases failed:\n{}",
        failures.len(),
        failures.join("\n")
    );
    cases.len()
}

#[test]
fn file_cases() {
    assert!(run(&["file"]) >= 30);
}

#[test]
fn f32_model_recipes() {
    run(&["model-f32"]);
}

#[test]
fn int8_model_recipes() {
    run(&["model-int8"]);
}

#[test]
fn calibration_recipes() {
    run(&["calib-default"]);
}

/// The manifest and the files agree, every line is well formed, and every parser and every
/// error the issue names is exercised.
#[test]
fn the_manifest_is_complete() {
    let cases = malformed_manifest();
    let names: BTreeSet<&str> = cases.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(names.len(), cases.len(), "duplicate case names");
    assert!(cases.len() >= 30, "{} cases; the issue asks for at least 30", cases.len());
    let files: BTreeSet<String> = fs::read_dir(corpus_dir().join("cases"))
        .expect("tests/malformed/cases")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .collect();
    let want: BTreeSet<String> =
        cases.iter().filter(|c| c.base == "file").map(|c| format!("{}.bin", c.name)).collect();
    assert_eq!(files, want, "cases/ and the manifest's file cases differ (run gen.py)");
    let total: u64 = fs::read_dir(corpus_dir().join("cases"))
        .expect("cases")
        .map(|e| e.expect("entry").metadata().expect("metadata").len())
        .sum();
    assert!(total < 1 << 20, "corpus files total {total} bytes; keep them small");
    for c in &cases {
        assert!(!c.why.is_empty(), "{}: no reason given", c.name);
        assert!(c.base == "file" || c.ops == "-" || !c.ops.is_empty(), "{}: ops", c.name);
    }
    let parsers: BTreeSet<&str> = cases.iter().map(|c| c.parser.as_str()).collect();
    assert_eq!(parsers, BTreeSet::from(["calib", "vocab", "weights-f32", "weights-int8"]));
    let expects: BTreeSet<&str> = cases.iter().map(|c| c.expect.as_str()).collect();
    for e in [
        "Ok",
        "Truncated",
        "BadMagic",
        "UnsupportedVersion",
        "WrongPreset",
        "ShapeHashMismatch",
        "BadChecksum",
        "WrongPrecision",
        "BadTensorEntry",
        "TensorOutOfBounds",
        "Misaligned",
        "MissingTensor",
        "WrongShape",
        "WrongDtype",
        "NonFiniteWeight",
        "BadQuantParam",
        "VocabTooLarge",
        "VocabDimension",
        "BadVocabEntry",
        "CalibrationIndexOutOfRange",
        "WrongImageSize",
    ] {
        assert!(expects.contains(e), "no case expects {e}");
    }
}
