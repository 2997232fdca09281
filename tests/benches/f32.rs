//! Criterion benchmarks of the f32 core: the whole `o3n_core::infer` pass on golden case
//! `a-default`, and a few hot kernels of `o3n_core::ops` at the sizes the pass runs them.
//! Throughput is in multiply-accumulates: criterion's "elem/s" reads as MAC/s.
//!
//! ```sh
//! cargo bench -p o3n-tests --bench f32 -- --warm-up-time 3 --measurement-time 10
//! ```
//!
//! Per-block times of the pass are the `f32_blocks` bench (an `Observer` timestamps them).

mod common;

use std::hint::black_box;
use std::time::Duration;

use common::{Inputs, CASE, PASS_MACS};
use criterion::{BenchmarkId, Criterion, SamplingMode, Throughput};
use o3n_core::ops::conv2d::{conv2d_erp, Conv2dErp};
use o3n_core::ops::conv3d::{conv3d, Conv3d};
use o3n_core::ops::pointwise::{pointwise, Pointwise};
use o3n_core::ops::polar::{polar_dw3x3, PolarDw3x3};
use o3n_core::ops::Act;

fn whole_pass(c: &mut Criterion) {
    let inputs = Inputs::load();
    let mut pass = inputs.pass();
    let mut g = c.benchmark_group("infer");
    // A pass takes a large fraction of a second: equal-sized samples, the fewest criterion allows.
    g.sampling_mode(SamplingMode::Flat).sample_size(10).throughput(Throughput::Elements(PASS_MACS));
    g.bench_function(CASE, |b| b.iter(|| black_box(pass.infer())));
    g.finish();
}

/// Deterministic values in [-1, 1) (a 64-bit LCG; the kernels' time does not depend on them).
fn values(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            s = s.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

fn kernels(c: &mut Criterion) {
    let mut g = c.benchmark_group("kernels");

    // Encoder stage 1: `enc.0.0` (3 -> 16, stride 2 on 96 x 384) and `enc.0.1` (16 -> 16 on
    // 48 x 192), circular along W.
    for (name, shape) in [
        (
            "conv2d_erp/enc.0.0 3->16 s2 96x384",
            Conv2dErp { cin: 3, cout: 16, h: 96, w: 384, stride: 2 },
        ),
        (
            "conv2d_erp/enc.0.1 16->16 s1 48x192",
            Conv2dErp { cin: 16, cout: 16, h: 48, w: 192, stride: 1 },
        ),
    ] {
        let (x, w, b) =
            (values(shape.input_len(), 1), values(shape.weight_len(), 2), values(shape.cout, 3));
        let mut y = vec![0.0f32; shape.output_len()];
        let macs = shape.output_len() * shape.cin * 9;
        g.throughput(Throughput::Elements(macs as u64));
        g.bench_function(BenchmarkId::from_parameter(name), |bch| {
            bch.iter(|| conv2d_erp(shape, black_box(&x), &w, Some(&b), Act::Relu, &mut y))
        });
    }

    // The occupancy head's `head.conv`: dense 3x3x3, 16 -> 16 on the 32 x 32 x 4 cube.
    {
        let shape = Conv3d::dense(16, 16, [32, 32, 4], [3, 3, 3]);
        let (x, w, b) =
            (values(shape.input_len(), 4), values(shape.weight_len(), 5), values(16, 6));
        let mut y = vec![0.0f32; shape.output_len()];
        g.throughput(Throughput::Elements((shape.output_len() * 16 * 27) as u64));
        g.bench_function(BenchmarkId::from_parameter("conv3d/3x3x3 16->16 32x32x4"), |bch| {
            bch.iter(|| conv3d(shape, black_box(&x), &w, Some(&b), Act::Relu, &mut y))
        });
    }

    // P-SMamba stage 1 `ssm.conv`: depthwise polar 3x3 on D = 32 channels of the 32 x 90 grid.
    {
        let shape = PolarDw3x3 { c: 32, r: 32, p: 90, dilation: 1, stride: 1 };
        let (x, w, b) =
            (values(shape.input_len(), 7), values(shape.weight_len(), 8), values(32, 9));
        let mut y = vec![0.0f32; shape.output_len()];
        g.throughput(Throughput::Elements((shape.output_len() * 9) as u64));
        g.bench_function(BenchmarkId::from_parameter("polar_dw3x3/32ch d1 s1 32x90"), |bch| {
            bch.iter(|| polar_dw3x3(shape, black_box(&x), &w, Some(&b), Act::Identity, &mut y))
        });
    }

    // The distiller's `dist.1`: 1x1, 32 -> 32 on the 4,096 voxels of the cube.
    {
        let shape = Pointwise { cin: 32, cout: 32, n: 4_096 };
        let (x, w, b) =
            (values(shape.input_len(), 10), values(shape.weight_len(), 11), values(32, 12));
        let mut y = vec![0.0f32; shape.output_len()];
        g.throughput(Throughput::Elements((shape.output_len() * shape.cin) as u64));
        g.bench_function(BenchmarkId::from_parameter("pointwise/32->32 n4096"), |bch| {
            bch.iter(|| pointwise(shape, black_box(&x), &w, Some(&b), Act::Relu, &mut y))
        });
    }
    g.finish();
}

fn config() -> Criterion {
    // Moderate defaults for a shared two-core machine; `--warm-up-time` / `--measurement-time`
    // on the command line override them.
    Criterion::default()
        .warm_up_time(Duration::from_secs(2))
        .measurement_time(Duration::from_secs(5))
}

fn main() {
    // What `criterion_group!` / `criterion_main!` expand to, without their undocumented `pub fn`s.
    let mut c = config().configure_from_args();
    whole_pass(&mut c);
    kernels(&mut c);
    c.final_summary();
}
