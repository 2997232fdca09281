//! The f32 core against the PyTorch reference, block by block, on every committed case:
//! `o3n convert` + `o3n calib` + `o3n vocab` on the host, `o3n_core::infer_observed` on the
//! core. Tolerance: each case's manifest's (`o3n_tests::case_tolerance`), today the `close`
//! class of every case: per block, max |rust - ref| <= 1e-4 x max |ref|
//! (`float32.rtol_of_max_abs`); labels identical except voxels whose reference top-two scores
//! are closer than 1e-4 (`uint8.near_tie_gap`).

use std::collections::HashMap;
use std::ops::ControlFlow;
use std::path::Path;

use o3n_core::{Calibration, Observer, Vocab, Weights, TINY};
use o3n_host::blob::Aligned;
use o3n_tests::{
    case_calibration, case_dirs, case_roles, case_tolerance, case_vocab, checkpoint_bytes,
    compare_labels, read_npy, relative_diff, Tolerance,
};

/// Keeps every block output.
#[derive(Default)]
struct Trace(HashMap<&'static str, (Vec<usize>, Vec<f32>)>);

impl Observer for Trace {
    fn block(&mut self, name: &'static str, shape: &[usize], data: &[f32]) -> ControlFlow<()> {
        self.0.insert(name, (shape.to_vec(), data.to_vec()));
        ControlFlow::Continue(())
    }
}

struct Run {
    trace: Trace,
    labels: Vec<u8>,
}

fn run_case(case: &Path, model: &Aligned) -> Run {
    let weights = Weights::parse(model.bytes()).expect("model blob");
    let cal_blob = Aligned::from_bytes(
        &o3n_host::calib::to_blob(&case_calibration(case)).expect("calibration"),
    );
    let cal = Calibration::parse(cal_blob.bytes(), &TINY).expect("calibration blob");
    let (names, text) = case_vocab(case);
    let compiled = o3n_host::vocab::compile(model.bytes(), &names, &text).expect("vocabulary");
    let vocab_blob = Aligned::from_bytes(&compiled.bytes);
    let vocab = Vocab::parse(vocab_blob.bytes(), &TINY).expect("vocabulary blob");
    let image =
        o3n_host::image_io::read_rgb_exact(&case.join("image.png"), TINY.image).expect("image");
    let mut arena = vec![0u32; o3n_core::plan::ARENA_BYTES / 4];
    let mut labels = vec![0u8; TINY.grid_voxels()];
    let mut trace = Trace::default();
    o3n_core::infer_observed(
        &weights,
        &image,
        &cal,
        &vocab,
        bytemuck::cast_slice_mut(&mut arena),
        &mut labels,
        &mut trace,
    )
    .expect("inference");
    Run { trace, labels }
}

fn model() -> Aligned {
    Aligned::from_bytes(&o3n_host::convert::convert_f32(&checkpoint_bytes()).expect("convert"))
}

/// A case's name and its manifest's tolerance (the test fails, naming the key, without one).
fn name_and_tolerance(case: &Path) -> (String, Tolerance) {
    let name = case.file_name().and_then(|n| n.to_str()).unwrap_or("?").to_string();
    let tol = case_tolerance(case).unwrap_or_else(|e| panic!("{name}: {e}"));
    (name, tol)
}

#[test]
fn every_block_of_every_case_matches_the_reference() {
    let model = model();
    // The largest difference over all cases, with its case's tolerance.
    let mut worst_all = (0.0f64, 0.0f64);
    for case in case_dirs() {
        let (name, tol) = name_and_tolerance(&case);
        let run = run_case(&case, &model);
        let mut compared = 0;
        for entry in std::fs::read_dir(case.join("blocks")).expect("blocks") {
            let path = entry.expect("entry").path();
            let block = path.file_stem().and_then(|s| s.to_str()).expect("name").to_string();
            if block == "13_labels" {
                continue;
            }
            let want = read_npy(&path);
            let (shape, got) = run
                .trace
                .0
                .get(block.as_str())
                .unwrap_or_else(|| panic!("{name}: core produced no {block}"));
            assert_eq!(shape, &want.shape, "{name}/{block}: shape");
            let rel = relative_diff(&want.data, got);
            println!("{name:16} {block:22} {rel:.3e} of max|ref|");
            assert!(rel <= tol.rtol, "{name}/{block}: {rel:.3e} of max |ref| > {}", tol.rtol);
            if rel > worst_all.0 {
                worst_all = (rel, tol.rtol);
            }
            compared += 1;
        }
        assert!(compared >= 6, "{name}: only {compared} blocks compared");
    }
    let (worst, rtol) = worst_all;
    println!("largest relative block difference: {worst:.3e} (tolerance {rtol})");
}

#[test]
fn labels_match_except_near_ties() {
    let model = model();
    for case in case_dirs() {
        let (name, tol) = name_and_tolerance(&case);
        let run = run_case(&case, &model);
        match compare_labels(&case, &case_roles(&case), &run.labels, tol.tie) {
            Ok((differ, ties)) => {
                println!(
                    "{name}: {differ} labels differ, all {ties} at near ties (gap < {})",
                    tol.tie
                )
            }
            Err(e) => panic!("{name}: {e}"),
        }
    }
}

/// Records which quantised-tensor ids the f32 pass reports.
struct Seen(Vec<bool>);

impl Observer for Seen {
    fn tensor(&mut self, id: u16, data: &[f32]) {
        assert!(!data.is_empty(), "tensor {id} reported empty");
        assert!(data.iter().all(|x| x.is_finite()), "tensor {id} not finite");
        self.0[usize::from(id)] = true;
    }
}

#[test]
fn every_quantised_tensor_is_reported() {
    let model = model();
    let case = &case_dirs()[0];
    let weights = Weights::parse(model.bytes()).expect("model blob");
    let cal_blob = Aligned::from_bytes(&o3n_host::calib::default_blob().expect("calibration"));
    let cal = Calibration::parse(cal_blob.bytes(), &TINY).expect("calibration blob");
    let (names, text) = case_vocab(case);
    let vocab_blob = Aligned::from_bytes(
        &o3n_host::vocab::compile(model.bytes(), &names, &text).expect("vocab").bytes,
    );
    let vocab = Vocab::parse(vocab_blob.bytes(), &TINY).expect("vocabulary blob");
    let image =
        o3n_host::image_io::read_rgb_exact(&case.join("image.png"), TINY.image).expect("image");
    let mut arena = vec![0u32; o3n_core::plan::ARENA_BYTES / 4];
    let mut labels = vec![0u8; TINY.grid_voxels()];
    let mut seen = Seen(vec![false; usize::from(o3n_core::qtensor::COUNT)]);
    o3n_core::infer_observed(
        &weights,
        &image,
        &cal,
        &vocab,
        bytemuck::cast_slice_mut(&mut arena),
        &mut labels,
        &mut seen,
    )
    .expect("inference");
    let missing: Vec<usize> =
        seen.0.iter().enumerate().filter(|(_, &s)| !s).map(|(i, _)| i).collect();
    assert!(missing.is_empty(), "quantised tensors never reported: {missing:?}");
}
