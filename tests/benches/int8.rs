//! Criterion benchmark of the int8 pass beside the f32 one: `infer_int8` on golden case
//! `a-default` with the int8 model calibrated on `tests/golden/calib-scenes` (conversion takes
//! about 40 s before the measurement starts).
//!
//! ```sh
//! cargo bench -p o3n-tests --bench int8 -- --warm-up-time 3 --measurement-time 10
//! ```

mod common;

use std::hint::black_box;

use common::{Inputs, CASE};
use criterion::{Criterion, SamplingMode};

fn int8_pass(c: &mut Criterion) {
    let inputs = Inputs::load_int8();
    let mut pass = inputs.int8_pass();
    let mut g = c.benchmark_group("infer_int8");
    g.sampling_mode(SamplingMode::Flat).sample_size(10);
    g.bench_function(CASE, |b| b.iter(|| black_box(pass.infer())));
    g.finish();
}

fn main() {
    // What `criterion_group!` / `criterion_main!` expand to, without their undocumented `pub fn`s.
    let mut c = Criterion::default().configure_from_args();
    int8_pass(&mut c);
    c.final_summary();
}
