//! The f32 core against the PyTorch reference, block by block, on every committed case:
//! `o3n convert` + `o3n calib` + `o3n vocab` on the host, `o3n_core::infer_observed` on the
//! core. Tolerance (the manifest's `close` class): per block, max |rust - ref| <= 1e-4 x
//! max |ref|; labels identical except voxels whose reference top-two scores are within 1e-4.

use std::collections::HashMap;
use std::ops::ControlFlow;
use std::path::Path;

use o3n_core::{Calibration, Observer, Vocab, Weights, TINY};
use o3n_host::blob::Aligned;
use o3n_tests::{
    case_calibration, case_dirs, case_vocab, checkpoint_bytes, manifest, read_npy, Array,
};

const RTOL: f64 = 1e-4;
const TIE: f64 = 1e-4;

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

/// Top-two gap of `a` along axis 0 at flat position `i` (a is `k x n`).
fn gap(a: &Array, i: usize, rows: &[usize]) -> f64 {
    let n = a.data.len() / a.shape[0];
    let mut v: Vec<f64> = rows.iter().map(|&r| a.data[r * n + i]).collect();
    v.sort_by(|x, y| y.total_cmp(x));
    if v.len() < 2 {
        f64::INFINITY
    } else {
        v[0] - v[1]
    }
}

#[test]
fn every_block_of_every_case_matches_the_reference() {
    let model = model();
    let mut worst_all = 0.0f64;
    for case in case_dirs() {
        let name = case.file_name().and_then(|n| n.to_str()).unwrap_or("?").to_string();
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
            let scale = want.data.iter().fold(0.0f64, |m, x| m.max(x.abs()));
            let diff = want
                .data
                .iter()
                .zip(got)
                .fold(0.0f64, |m, (w, &g)| m.max((w - f64::from(g)).abs()));
            let rel = if scale > 0.0 { diff / scale } else { diff };
            println!(
                "{name:16} {block:22} max|diff| {diff:.3e}  = {rel:.3e} of max|ref| {scale:.3e}"
            );
            assert!(rel <= RTOL, "{name}/{block}: {rel:.3e} of max |ref| > {RTOL}");
            worst_all = worst_all.max(rel);
            compared += 1;
        }
        assert!(compared >= 6, "{name}: only {compared} blocks compared");
    }
    println!("largest relative block difference: {worst_all:.3e} (tolerance {RTOL})");
}

#[test]
fn labels_match_except_near_ties() {
    let model = model();
    for case in case_dirs() {
        let name = case.file_name().and_then(|n| n.to_str()).unwrap_or("?").to_string();
        let run = run_case(&case, &model);
        let want = read_npy(&case.join("blocks/13_labels.npy"));
        let logits = read_npy(&case.join("blocks/09_occupancy_logits.npy"));
        let cost = read_npy(&case.join("blocks/11_cost.npy"));
        let p = read_npy(&case.join("blocks/12_oca.npy"));
        let roles = manifest(&case)["vocab"]["roles"].as_array().expect("roles").clone();
        let novel: Vec<usize> = roles
            .iter()
            .enumerate()
            .filter(|(_, r)| r.as_u64() == Some(0))
            .map(|(i, _)| i)
            .collect();
        let score = Array {
            shape: cost.shape.clone(),
            dtype: cost.dtype.clone(),
            data: cost.data.iter().zip(&p.data).map(|(a, b)| a + b).collect(),
        };
        let (mut differ, mut ties) = (0, 0);
        for i in 0..want.data.len() {
            if f64::from(run.labels[i]) == want.data[i] {
                continue;
            }
            differ += 1;
            let (ix, iy, iz) = (i / 512, (i / 8) % 64, i % 8);
            let half = ((ix / 2) * 32 + iy / 2) * 4 + iz / 2;
            let near = gap(&logits, i, &[0, 1, 2, 3, 4]) < TIE || gap(&score, half, &novel) < TIE;
            assert!(
                near,
                "{name}: voxel {i} labelled {} by the core, {} by the reference, not a near tie",
                run.labels[i], want.data[i]
            );
            ties += 1;
        }
        println!(
            "{name}: {differ} of {} labels differ, all {ties} at near ties (gap < {TIE})",
            want.data.len()
        );
    }
}
