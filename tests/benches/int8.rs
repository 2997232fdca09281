//! Criterion benchmark of the int8 pass beside the f32 one: `infer_int8` on golden case
//! `a-default` with the int8 model calibrated on `tests/golden/calib-scenes` (conversion takes
//! about 40 s before the measurement starts).
//!
//! ```sh
//! cargo bench -p o3n-tests --bench int8 -- --warm-up-time 3 --measurement-time 10
//! ```

use std::hint::black_box;

use criterion::{Criterion, SamplingMode};
use o3n_core::plan::QARENA_BYTES;
use o3n_core::qpipeline::infer_int8;
use o3n_core::qweights::QWeights;
use o3n_core::{Calibration, Vocab, TINY};
use o3n_host::blob::Aligned;
use o3n_tests::{case_calibration, case_vocab, checkpoint_bytes, golden_dir};

fn int8_pass(c: &mut Criterion) {
    let case = golden_dir().join("cases").join("a-default");
    let model = Aligned::from_bytes(
        &o3n_host::quantize::convert_int8(&checkpoint_bytes(), &golden_dir().join("calib-scenes"))
            .expect("int8 conversion"),
    );
    let cal = Aligned::from_bytes(
        &o3n_host::calib::to_blob(&case_calibration(&case)).expect("calibration"),
    );
    let (names, rows) = case_vocab(&case);
    let vocab = Aligned::from_bytes(
        &o3n_host::vocab::compile(model.bytes(), &names, &rows).expect("vocabulary").bytes,
    );
    let image =
        o3n_host::image_io::read_rgb_exact(&case.join("image.png"), TINY.image).expect("image");
    let w = QWeights::parse(model.bytes()).expect("int8 model");
    let cal = Calibration::parse(cal.bytes(), &TINY).expect("calibration blob");
    let v = Vocab::parse(vocab.bytes(), &TINY).expect("int8 vocabulary");
    let mut arena = vec![0u32; QARENA_BYTES.div_ceil(4)];
    let mut labels = vec![0u8; TINY.grid_voxels()];
    let mut g = c.benchmark_group("infer_int8");
    g.sampling_mode(SamplingMode::Flat).sample_size(10);
    g.bench_function("a-default", |b| {
        b.iter(|| {
            black_box(
                infer_int8(&w, &image, &cal, &v, bytemuck::cast_slice_mut(&mut arena), &mut labels)
                    .expect("int8 pass"),
            )
        })
    });
    g.finish();
}

fn main() {
    // What `criterion_group!` / `criterion_main!` expand to, without their undocumented `pub fn`s.
    let mut c = Criterion::default().configure_from_args();
    int8_pass(&mut c);
    c.final_summary();
}
