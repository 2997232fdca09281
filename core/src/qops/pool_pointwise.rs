//! int8 Down-block shortcuts `1x1(AvgPool(...)(x))`, the quantised twin of
//! [`crate::ops::pool_pointwise`]: a 2-tap (8-tap) stride-2 conv with the 1x1's int8 weight on
//! every tap and no averaging rule (`docs/QUANTIZATION.md`, "Conv / linear"): the 1/2 (1/8)
//! lives in the multiplier, `M[o] = s_x s_w[o] / (taps s_y)`, and the accumulator's unit is
//! `s_x s_w[o] / taps`, which the bias is quantised in: `q_b = round(taps b / (s_x s_w[o]))`.
//!
//! Pooled axes shrink to `floor(n / 2)` (an odd last element is dropped).

pub use crate::ops::pool_pointwise::{PoolAxes, PoolPointwise};

use super::columns::div_rem;
use super::requant::{Multiplier, Requant, Requantizer};
use super::row::{mac_zero, tiles3, Stage, TILE};
use super::{any_zero, check_layer};

/// `Conv1x1(AvgPool(x))` in int8 as one strided tap conv:
/// `acc[o, p] = sat(bias[o] + sum_c sum_{t in window(p)} (x[c, t] - zx) * w[o, c])`, then
/// `out = clamp(z_y + M[o] acc, lo, 127)` with `M[o]` carrying the `1 / taps`
/// ([`Requant`]).
///
/// # Shapes
/// - `input`: `cin x X x Y x Z`, zero point `zx`
/// - `weight`: `[cout, cin]` (the 1x1 conv's); `bias`: `cout`, in units of
///   `s_x s_w[o] / taps`; `rq.mult`: `cout` pairs
/// - `output`: `cout x X' x Y' x Z'` with the sizes of [`PoolPointwise::out_size`]
///
/// # Panics
/// Debug builds assert the slice lengths, int8 zero points and `cin taps <=`
/// [`super::MAX_TAPS`]; the pipeline guarantees them from the fixed preset. A release build
/// never panics: a too-short slice leaves outputs unwritten.
///
/// Runs `pool_fast` (the window sums first, then the 1x1 on them) when the layer fits it,
/// otherwise [`pool_pointwise_q_rows`]; both give the same bits.
pub fn pool_pointwise_q(
    shape: PoolPointwise,
    input: &[i8],
    zx: i32,
    weight: &[i8],
    bias: &[i32],
    rq: Requant<'_>,
    output: &mut [i8],
) {
    if !pool_fast(shape, input, zx, (weight, bias, rq), output) {
        pool_pointwise_q_rows(shape, input, zx, weight, bias, rq, output);
    }
}

/// Most input channels and output channels of `pool_fast`.
const POOL_MAX_C: usize = 64;

/// [`pool_pointwise_q`] per output position: each channel's window sum of `x - zx` (at most 8
/// taps: within i16), then every output channel's dot product with those sums. The same exact
/// integer sum as the row kernel (`sum_c w sum_t (x - zx)`), regrouped; `false` (nothing
/// written) when the lengths are not exact or a channel count is above [`POOL_MAX_C`].
fn pool_fast(
    shape: PoolPointwise,
    input: &[i8],
    zx: i32,
    (weight, bias, rq): (&[i8], &[i32], Requant<'_>),
    output: &mut [i8],
) -> bool {
    let (cin, cout) = (shape.cin, shape.cout);
    let [nx, ny, nz] = shape.size;
    let [fx, fy, fz] = shape.axes.factors();
    let [ox, oy, oz] = shape.out_size();
    let (in_vol, out_vol) = (nx * ny * nz, ox * oy * oz);
    let exact = input.len() == shape.input_len()
        && weight.len() == cin * cout
        && output.len() == cout * out_vol
        && bias.len() == cout
        && rq.mult.len() == 2 * cout
        && cin <= POOL_MAX_C
        && cout <= POOL_MAX_C
        && fx * fy * fz <= 8;
    if !exact || any_zero([cin, cout, in_vol, out_vol, oy * oz, oz]) {
        return false;
    }
    let (zero, lo) = (rq.zero, rq.floor());
    let mut qs = [Requantizer::new(Multiplier::ZERO, 0, -128); POOL_MAX_C];
    for (o, q) in qs.iter_mut().enumerate().take(cout) {
        *q = Requantizer::new(rq.multiplier(o), zero, lo);
    }
    let taps_zx = (fx * fy * fz) as i32 * zx;
    let mut col = [0i16; POOL_MAX_C];
    let col = col.get_mut(..cin).unwrap_or_default();
    for p in 0..out_vol {
        let (i, rest) = div_rem(p, oy * oz);
        let (j, k) = div_rem(rest, oz);
        for (cv, x) in col.iter_mut().zip(input.chunks_exact(in_vol)) {
            let mut sum = 0i32;
            for tx in 0..fx {
                for ty in 0..fy {
                    let at = ((fx * i + tx) * ny + fy * j + ty) * nz + fz * k;
                    let run = x.get(at..at + fz).unwrap_or_default();
                    sum += run.iter().map(|&v| i32::from(v)).sum::<i32>();
                }
            }
            *cv = (sum - taps_zx) as i16;
        }
        let outs = weight.chunks_exact(cin).zip(bias).zip(&qs).enumerate();
        for (o, ((w_o, &b), q)) in outs {
            let acc = col.iter().zip(w_o).fold(0i32, |a, (&c, &w)| a + i32::from(c) * i32::from(w));
            if let Some(y) = output.get_mut(o * out_vol + p) {
                *y = q.apply(b.saturating_add(acc));
            }
        }
    }
    true
}

/// [`pool_pointwise_q`] by rows of i32 accumulators: the oracle of `pool_fast`, and the
/// kernel of the layers outside it.
pub fn pool_pointwise_q_rows(
    shape: PoolPointwise,
    input: &[i8],
    zx: i32,
    weight: &[i8],
    bias: &[i32],
    rq: Requant<'_>,
    output: &mut [i8],
) {
    debug_assert_eq!(input.len(), shape.input_len());
    debug_assert_eq!(weight.len(), shape.weight_len());
    debug_assert_eq!(output.len(), shape.output_len());
    check_layer(shape.cin * shape.taps(), shape.cout, bias, &rq, zx);
    let [nx, ny, nz] = shape.size;
    let [fx, fy, fz] = shape.axes.factors();
    let out_size = shape.out_size();
    let in_vol = nx * ny * nz;
    let out_vol = out_size[0] * out_size[1] * out_size[2];
    if out_vol == 0 || in_vol == 0 {
        return;
    }
    let mut tile = [0i32; TILE];
    let rows = output.chunks_exact_mut(out_vol).zip(weight.chunks_exact(shape.cin.max(1)));
    for (o, (out_c, w_row)) in rows.enumerate() {
        for t in tiles3(out_size) {
            let acc = &mut tile[..t.len().min(TILE)];
            acc.fill(0);
            for (&wt, x) in w_row.iter().zip(input.chunks_exact(in_vol)) {
                let wt = i32::from(wt);
                for tx in 0..fx {
                    let xi = fx * t.i + tx;
                    for ty in 0..fy {
                        for (jj, acc_row) in acc.chunks_exact_mut(t.kn.max(1)).enumerate() {
                            let at = (xi * ny + fy * (t.j0 + jj) + ty) * nz;
                            let in_row = x.get(at..at + nz).unwrap_or_default();
                            for tz in 0..fz {
                                mac_zero(acc_row, in_row, zx, wt, fz, (fz * t.k0 + tz) as isize);
                            }
                        }
                    }
                }
            }
            t.finish(out_c, out_size, acc, Stage::of(&rq, bias, o));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::activation::Act;
    use crate::ops::pool_pointwise::pool_pointwise;
    use crate::qops::requant::{Multiplier, QParams};
    use crate::qops::testutil::*;

    /// The literal definition: the integer window sums of `q - zx` (AvgPool without the
    /// division), then the 1x1.
    fn oracle(s: PoolPointwise, x: &[i8], w: &[i8], case: &QCase) -> Vec<i8> {
        let [nx, ny, nz] = s.size;
        let f = s.axes.factors();
        let [ox, oy, oz] = s.out_size();
        let n = ox * oy * oz;
        let mut pooled = vec![0i64; s.cin * n];
        for c in 0..s.cin {
            for i in 0..ox {
                for j in 0..oy {
                    for k in 0..oz {
                        for a in 0..f[0] {
                            for b in 0..f[1] {
                                for d in 0..f[2] {
                                    let (xi, yj, zk) = (f[0] * i + a, f[1] * j + b, f[2] * k + d);
                                    let v = x[((c * nx + xi) * ny + yj) * nz + zk];
                                    pooled[c * n + (i * oy + j) * oz + k] +=
                                        i64::from(v) - i64::from(case.zx);
                                }
                            }
                        }
                    }
                }
            }
        }
        let mut out = vec![0i8; s.output_len()];
        for o in 0..s.cout {
            for p in 0..n {
                let sum = (0..s.cin).map(|c| i64::from(w[o * s.cin + c]) * pooled[c * n + p]).sum();
                out[o * n + p] = case.out(o, sum);
            }
        }
        out
    }

    const ALL: [PoolAxes; 4] = [PoolAxes::X, PoolAxes::Y, PoolAxes::Z, PoolAxes::Xyz];

    fn random_shape(rng: &mut Rng) -> PoolPointwise {
        PoolPointwise {
            cin: rng.range(1, 6),
            cout: rng.range(1, 6),
            size: [rng.range(1, 8), rng.range(1, 8), rng.range(1, 150)],
            axes: rng.pick(&ALL),
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn matches_oracle_on_random_and_preset_shapes() {
        let mut rng = Rng::new(601);
        let mut shapes: Vec<_> = (0..400).map(|_| random_shape(&mut rng)).collect();
        shapes.extend([
            PoolPointwise { cin: 16, cout: 4, size: [32, 32, 4], axes: PoolAxes::Xyz },
            PoolPointwise { cin: 4, cout: 4, size: [32, 32, 2], axes: PoolAxes::Y },
            PoolPointwise { cin: 4, cout: 4, size: [32, 16, 2], axes: PoolAxes::X },
        ]);
        for (n, s) in shapes.into_iter().enumerate() {
            let case = QCase::random(&mut rng, s.cout, s.cin * s.taps());
            let x = rng.i8s(s.input_len());
            let w = rng.i8s(s.weight_len());
            let mut got = vec![0x55; s.output_len()];
            pool_pointwise_q(s, &x, case.zx, &w, &case.bias, case.rq(), &mut got);
            assert_eq!(got, oracle(s, &x, &w, &case), "case {n}: {s:?}");
            let mut rows = vec![0x33; s.output_len()];
            pool_pointwise_q_rows(s, &x, case.zx, &w, &case.bias, case.rq(), &mut rows);
            assert_eq!(rows, got, "case {n}: {s:?}");
            let fits = pool_fast(s, &x, case.zx, (&w, &case.bias, case.rq()), &mut rows);
            assert_eq!(fits, s.out_size().iter().all(|&v| v > 0), "case {n}: {s:?}");
        }
    }

    #[test]
    fn known_values() {
        // z = [1, 3, 5] (zx = 1: [0, 2, 4]) pooled along z -> window [0, 2] (5 dropped), w = 3,
        // M = 1/2 (1 / taps): 3 * (0 + 2) / 2 = 3, plus a bias of 2 in units of s_x s_w / 2: 4.
        let s = PoolPointwise { cin: 1, cout: 1, size: [1, 1, 3], axes: PoolAxes::Z };
        let half = Multiplier::from_f64(0.5).unwrap().to_pair();
        let rq = Requant { mult: &half, zero: 0, relu: false };
        let mut out = [0i8];
        pool_pointwise_q(s, &[1, 3, 5], 1, &[3], &[2], rq, &mut out);
        assert_eq!(out, [4]);
    }

    /// The float layer `1x1(AvgPool(x))` quantised with the multiplier carrying `1 / taps` and
    /// the bias in the accumulator's unit `s_x s_w / taps`: within 1 LSB of the f32 kernel.
    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn is_close_to_f32() {
        let mut rng = Rng::new(602);
        let mut informative = 0;
        for n in 0..120 {
            let s = random_shape(&mut rng);
            let relu = rng.range(0, 2) == 0;
            let (qx, x, px) = quantised_input(&mut rng, s.input_len(), -1.0, 1.5);
            let w = rng.vec(s.weight_len(), -0.5, 0.5);
            let b = rng.vec(s.cout, -0.5, 0.5);
            let taps = s.taps() as f64;
            let layer = QLayer::new(&w, &b, s.cout, |i| i / s.cin, px.scale, taps);
            let act = if relu { Act::Relu } else { Act::Identity };
            let mut want = vec![0.0; s.output_len()];
            pool_pointwise(s, &x, &layer.w, Some(&layer.b), act, &mut want);
            let (ylo, yhi) = range_of(&want);
            let y = QParams::from_range(ylo, yhi);
            let mult = layer.mult(&y);
            let rq = Requant { mult: &mult, zero: y.zero, relu };
            let mut got = vec![0; s.output_len()];
            pool_pointwise_q(s, &qx, px.zero, &layer.qw, &layer.qb, rq, &mut got);
            informative +=
                usize::from(assert_lsb(&got, &want, &y, 1, &std::format!("case {n}: {s:?}")));
        }
        assert!(informative >= 50, "{informative}");
    }
}
