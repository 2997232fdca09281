//! Inputs of the benchmarks: golden case `a-default` (image, calibration, vocabulary) with the
//! reference checkpoint, converted by the host tools exactly as `tests/golden_f32.rs` does (and
//! to int8 as `tests/golden_int8.rs` does), the multiply-accumulate count of every block of the
//! f32 core, and the small helpers of the benches that time passes themselves.
//!
//! Each bench target includes this module and uses a part of it.
#![allow(dead_code)]

use std::path::PathBuf;
use std::time::Duration;

use o3n_core::plan::QARENA_BYTES;
use o3n_core::qpipeline::infer_int8;
use o3n_core::qweights::QWeights;
use o3n_core::{Calibration, Observer, Summary, Vocab, Weights, TINY};
use o3n_host::blob::Aligned;
use o3n_tests::{case_calibration, case_vocab, checkpoint_bytes, golden_dir};

/// The case every benchmark runs.
pub const CASE: &str = "a-default";

/// The blobs and image of [`CASE`] with the f32 or the int8 model, each blob 16-byte aligned.
pub struct Inputs {
    model: Aligned,
    cal: Aligned,
    vocab: Aligned,
    /// `96 x 384 x 3` RGB.
    pub image: Vec<u8>,
}

/// The parsed views of [`Inputs`] and the caller-owned buffers of one pass.
pub struct Pass<'a> {
    weights: Weights<'a>,
    cal: Calibration<'a>,
    vocab: Vocab<'a>,
    image: &'a [u8],
    arena: Vec<u32>,
    labels: Vec<u8>,
}

impl Inputs {
    /// Convert the checkpoint, build the case's calibration tables and compile its vocabulary.
    pub fn load() -> Self {
        let model =
            o3n_host::convert::convert_f32(&checkpoint_bytes()).expect("convert the checkpoint");
        Self::with_model(&model)
    }

    /// The same with the int8 model (calibrated on `tests/golden/calib-scenes`: most of the
    /// time it takes), or the blob `O3N_INT8_MODEL` names (the `golden-int8/model.o3n` that
    /// `tests/golden_int8.rs` writes to the target directory's `tmp/`), as that suite reads it.
    pub fn load_int8() -> Self {
        if let Some(path) = std::env::var_os("O3N_INT8_MODEL") {
            let model = std::fs::read(&path).unwrap_or_else(|e| {
                panic!("O3N_INT8_MODEL={}: {e}", PathBuf::from(&path).display())
            });
            return Self::with_model(&model);
        }
        let calib = golden_dir().join("calib-scenes");
        let model =
            o3n_host::quantize::convert_int8(&checkpoint_bytes(), &calib).expect("int8 conversion");
        Self::with_model(&model)
    }

    fn with_model(model: &[u8]) -> Self {
        let case: PathBuf = golden_dir().join("cases").join(CASE);
        let model = Aligned::from_bytes(model);
        let cal = Aligned::from_bytes(
            &o3n_host::calib::to_blob(&case_calibration(&case)).expect("calibration"),
        );
        let (names, rows) = case_vocab(&case);
        let compiled = o3n_host::vocab::compile(model.bytes(), &names, &rows).expect("vocabulary");
        let vocab = Aligned::from_bytes(&compiled.bytes);
        let image =
            o3n_host::image_io::read_rgb_exact(&case.join("image.png"), TINY.image).expect("image");
        Self { model, cal, vocab, image }
    }

    /// Parse the blobs (once: parsing checks every checksum) and allocate the arena and labels.
    pub fn pass(&self) -> Pass<'_> {
        Pass {
            weights: Weights::parse(self.model.bytes()).expect("model blob"),
            cal: Calibration::parse(self.cal.bytes(), &TINY).expect("calibration blob"),
            vocab: Vocab::parse(self.vocab.bytes(), &TINY).expect("vocabulary blob"),
            image: &self.image,
            arena: vec![0u32; o3n_core::plan::ARENA_BYTES / 4],
            labels: vec![0u8; TINY.grid_voxels()],
        }
    }

    /// Parse the blobs of [`Inputs::load_int8`] and allocate the arena and labels.
    pub fn int8_pass(&self) -> Int8Pass<'_> {
        Int8Pass {
            weights: QWeights::parse(self.model.bytes()).expect("int8 model"),
            cal: Calibration::parse(self.cal.bytes(), &TINY).expect("calibration blob"),
            vocab: Vocab::parse(self.vocab.bytes(), &TINY).expect("int8 vocabulary"),
            image: &self.image,
            arena: vec![0u32; QARENA_BYTES.div_ceil(4)],
            labels: vec![0u8; TINY.grid_voxels()],
        }
    }
}

impl Pass<'_> {
    /// One `o3n_core::infer` pass.
    pub fn infer(&mut self) -> Summary {
        o3n_core::infer(
            &self.weights,
            self.image,
            &self.cal,
            &self.vocab,
            bytemuck::cast_slice_mut(&mut self.arena),
            &mut self.labels,
        )
        .expect("inference")
    }

    /// One `o3n_core::infer_observed` pass.
    pub fn infer_observed<O: Observer>(&mut self, obs: &mut O) -> Summary {
        o3n_core::infer_observed(
            &self.weights,
            self.image,
            &self.cal,
            &self.vocab,
            bytemuck::cast_slice_mut(&mut self.arena),
            &mut self.labels,
            obs,
        )
        .expect("inference")
    }

    /// The labels of the last pass.
    pub fn labels(&self) -> &[u8] {
        &self.labels
    }
}

/// The parsed views of int8 [`Inputs`] and the caller-owned buffers of one int8 pass.
pub struct Int8Pass<'a> {
    weights: QWeights<'a>,
    cal: Calibration<'a>,
    vocab: Vocab<'a>,
    image: &'a [u8],
    arena: Vec<u32>,
    labels: Vec<u8>,
}

impl Int8Pass<'_> {
    /// One `o3n_core::qpipeline::infer_int8` pass.
    pub fn infer(&mut self) -> Summary {
        infer_int8(
            &self.weights,
            self.image,
            &self.cal,
            &self.vocab,
            bytemuck::cast_slice_mut(&mut self.arena),
            &mut self.labels,
        )
        .expect("int8 pass")
    }

    /// The labels of the last pass.
    pub fn labels(&self) -> &[u8] {
        &self.labels
    }
}

/// The value after `flag` in `args` as a count, or `default`.
pub fn arg(args: &[String], flag: &str, default: usize) -> usize {
    args.iter()
        .position(|a| a == flag)
        .and_then(|i| args.get(i + 1))
        .map_or(default, |v| v.parse().unwrap_or_else(|_| panic!("{flag} {v}: not a count")))
}

/// The median of `v` (sorted in place; the mean of the middle two for an even count).
pub fn median(v: &mut [Duration]) -> Duration {
    v.sort_unstable();
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2
    }
}

/// Milliseconds.
pub fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// Multiply-accumulates of each block of the f32 core at Nc = 6, by row of the SPEC table:
/// `docs/ARCHITECTURE.md` (every nominal tap, as `tests/reference/regen.sh stats` counts them),
/// except the three rows the core restructures: voxelise evaluates its 1x1 only at the polar
/// cells the cube reads (16 x 16 x 2 voxels x 32 channels x 16 inputs, 8 x 8 x 1 x 64 x 32; an
/// upper bound, cells past 12.8 m are skipped), and the distiller and the cost are folded (SPEC
/// section 6): three hidden 1x1s (16 -> 32 -> 32 -> 32 on 4,096 voxels), then
/// `32 x Nc + 32 x 32` per half-resolution voxel.
pub const BLOCK_MACS: [(&str, u64); 14] = [
    ("00_input", 0),
    ("01_encoder", 59_387_904),
    ("02_decoder", 136_249_344),
    ("03_flosp_cube", 0),
    ("04_flosp_cylinder", 5_898_240),
    ("05_psm_stage1", 30_412_800),
    ("06_psm_stage2", 52_450_560),
    ("07_voxelise", 16 * 16 * 2 * 32 * 16 + 8 * 8 * 64 * 32),
    ("08_unet", 16_822_272),
    ("09_occupancy_head", 60_686_336),
    ("10_distiller", (16 * 32 + 32 * 32 + 32 * 32) * 4_096),
    ("11_cost", (32 * 6 + 32 * 32) * 4_096),
    ("12_oca", 74_670_080),
    ("13_merge", 0),
];

/// Multiply-accumulates of the whole f32 pass at Nc = 6 (452,437,248; the reference's nominal
/// count is 531,203,328).
pub const PASS_MACS: u64 = {
    let mut s = 0;
    let mut i = 0;
    while i < BLOCK_MACS.len() {
        s += BLOCK_MACS[i].1;
        i += 1;
    }
    s
};

const _: () = assert!(PASS_MACS == 452_437_248);
