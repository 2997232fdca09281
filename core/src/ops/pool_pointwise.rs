//! The Down block's shortcuts, `1x1(AvgPool(...)(x))` (`SPEC.md` section 3, "Down(c -> 2c)"),
//! computed as the strided tap conv the spec prescribes: an AvgPool with kernel = stride = 2 along
//! one axis (or AvgPool3d(2), all three) followed by a 1x1 conv with bias is a 2-tap (8-tap)
//! stride-2 conv whose taps all carry `W / 2` (`W / 8`). The factor is a power of two, so
//! scaling the 1x1 weight by it is exact and the kernel takes PyTorch's 1x1 weight as is.
//!
//! Pooled axes shrink to `floor(n / 2)` (PyTorch's `ceil_mode=False`: an odd last element is
//! dropped).

use super::activation::Act;

/// The axes an AvgPool with kernel = stride = 2 pools.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PoolAxes {
    /// `AvgPool3d((2, 1, 1))`.
    X,
    /// `AvgPool3d((1, 2, 1))`.
    Y,
    /// `AvgPool3d((1, 1, 2))`.
    Z,
    /// `AvgPool3d(2)`.
    Xyz,
}

impl PoolAxes {
    /// Pool factor per axis `[x, y, z]` (2 on pooled axes, 1 elsewhere).
    pub const fn factors(self) -> [usize; 3] {
        match self {
            PoolAxes::X => [2, 1, 1],
            PoolAxes::Y => [1, 2, 1],
            PoolAxes::Z => [1, 1, 2],
            PoolAxes::Xyz => [2, 2, 2],
        }
    }
}

/// Geometry of a [`pool_pointwise`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PoolPointwise {
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
    /// Input size `[x, y, z]`.
    pub size: [usize; 3],
    /// Pooled axes.
    pub axes: PoolAxes,
}

impl PoolPointwise {
    /// Output size: `floor(n / 2)` on pooled axes, `n` elsewhere.
    pub const fn out_size(&self) -> [usize; 3] {
        let f = self.axes.factors();
        [self.size[0] / f[0], self.size[1] / f[1], self.size[2] / f[2]]
    }
    /// Taps per output, the pool window volume: 2 or 8.
    pub const fn taps(&self) -> usize {
        let f = self.axes.factors();
        f[0] * f[1] * f[2]
    }
    /// Input length, `cin * x * y * z`.
    pub const fn input_len(&self) -> usize {
        self.cin * self.size[0] * self.size[1] * self.size[2]
    }
    /// Output length, `cout` times the output volume.
    pub const fn output_len(&self) -> usize {
        let o = self.out_size();
        self.cout * o[0] * o[1] * o[2]
    }
    /// Weight length, `cout * cin` (the 1x1 conv's).
    pub const fn weight_len(&self) -> usize {
        self.cout * self.cin
    }
}

/// `act(Conv1x1(AvgPool(x)))` as one strided tap conv:
/// `out[o, p] = act(bias[o] + sum_c sum_{t in window(p)} (w[o, c] / taps) * x[c, t])`,
/// accumulated in that order (bias, input channel, window taps row-major; 0 when there is no
/// bias).
///
/// # Shapes
/// - `input`: `cin x X x Y x Z`
/// - `weight`: `[cout, cin]` (the 1x1 conv's, unscaled); `bias`: `cout`, or `None`
/// - `output`: `cout x X' x Y' x Z'` with the sizes of [`PoolPointwise::out_size`]
///
/// # Panics
/// Debug builds assert the slice lengths; the pipeline guarantees them from the fixed preset. A
/// release build with a too-short slice panics on an out-of-bounds index.
pub fn pool_pointwise(
    shape: PoolPointwise,
    input: &[f32],
    weight: &[f32],
    bias: Option<&[f32]>,
    act: Act,
    output: &mut [f32],
) {
    debug_assert_eq!(input.len(), shape.input_len());
    debug_assert_eq!(weight.len(), shape.weight_len());
    debug_assert_eq!(output.len(), shape.output_len());
    debug_assert!(bias.is_none_or(|b| b.len() == shape.cout));
    let [ny, nz] = [shape.size[1], shape.size[2]];
    let [fx, fy, fz] = shape.axes.factors();
    let [ox, oy, oz] = shape.out_size();
    let in_vol = shape.size[0] * ny * nz;
    let out_vol = ox * oy * oz;
    if out_vol == 0 {
        return;
    }
    // 1/2 or 1/8: exact in f32, so w * scale is the exact scaled weight.
    let scale = 1.0 / shape.taps() as f32;
    for (o, out_c) in output.chunks_exact_mut(out_vol).enumerate() {
        out_c.fill(bias.map_or(0.0, |b| b[o]));
        for c in 0..shape.cin {
            let x = &input[c * in_vol..][..in_vol];
            let wt = weight[o * shape.cin + c] * scale;
            for tx in 0..fx {
                for ty in 0..fy {
                    for tz in 0..fz {
                        for i in 0..ox {
                            for j in 0..oy {
                                let in_row = &x[((fx * i + tx) * ny + fy * j + ty) * nz..][..nz];
                                let out_row = &mut out_c[(i * oy + j) * oz..][..oz];
                                let taps = in_row[tz..].iter().step_by(fz);
                                for (y, &v) in out_row.iter_mut().zip(taps) {
                                    *y += wt * v;
                                }
                            }
                        }
                    }
                }
            }
        }
        act.apply_slice(out_c);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testutil::*;

    /// The literal definition: AvgPool (mean of each window), then a 1x1 conv.
    fn oracle(s: PoolPointwise, x: &[f32], w: &[f32], b: Option<&[f32]>, act: Act) -> Vec<f32> {
        let [nx, ny, nz] = s.size;
        let f = s.axes.factors();
        let [ox, oy, oz] = s.out_size();
        let mut pooled = vec![0.0f32; s.cin * ox * oy * oz];
        for c in 0..s.cin {
            for i in 0..ox {
                for j in 0..oy {
                    for k in 0..oz {
                        let mut sum = 0.0;
                        for a in 0..f[0] {
                            for bb in 0..f[1] {
                                for cc in 0..f[2] {
                                    let (xi, yj, zk) = (f[0] * i + a, f[1] * j + bb, f[2] * k + cc);
                                    sum += x[((c * nx + xi) * ny + yj) * nz + zk];
                                }
                            }
                        }
                        pooled[((c * ox + i) * oy + j) * oz + k] = sum / s.taps() as f32;
                    }
                }
            }
        }
        let n = ox * oy * oz;
        let mut out = vec![0.0f32; s.output_len()];
        for o in 0..s.cout {
            for p in 0..n {
                let mut acc = b.map_or(0.0, |b| b[o]);
                for c in 0..s.cin {
                    acc += w[o * s.cin + c] * pooled[c * n + p];
                }
                out[o * n + p] = act.apply(acc);
            }
        }
        out
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn matches_avgpool_then_1x1_on_random_shapes() {
        let mut rng = Rng::new(71);
        let all = [PoolAxes::X, PoolAxes::Y, PoolAxes::Z, PoolAxes::Xyz];
        for case in 0..400 {
            let s = PoolPointwise {
                cin: rng.range(1, 6),
                cout: rng.range(1, 6),
                size: [rng.range(1, 8), rng.range(1, 8), rng.range(1, 8)],
                axes: rng.pick(&all),
            };
            let act = rng.pick(&[Act::Identity, Act::Relu]);
            let x = rng.vec(s.input_len(), -1.0, 1.0);
            let w = rng.vec(s.weight_len(), -1.0, 1.0);
            let b = rng.vec(s.cout, -1.0, 1.0);
            let bias = if rng.range(0, 2) == 0 { None } else { Some(&b[..]) };
            let mut got = vec![f32::NAN; s.output_len()];
            pool_pointwise(s, &x, &w, bias, act, &mut got);
            let want = oracle(s, &x, &w, bias, act);
            // Different summation order than the oracle (taps scaled, not averaged first).
            assert_close(&got, &want, 1e-5, 1e-5, &std::format!("case {case}: {s:?} {act:?}"));
        }
    }

    #[test]
    fn known_values_and_floor_sizes() {
        // z = [1, 3, 5] pooled along z -> [2] (the odd last element dropped), times w = 3.
        let s = PoolPointwise { cin: 1, cout: 1, size: [1, 1, 3], axes: PoolAxes::Z };
        assert_eq!(s.out_size(), [1, 1, 1]);
        let mut out = [0.0];
        pool_pointwise(s, &[1.0, 3.0, 5.0], &[3.0], Some(&[1.0]), Act::Identity, &mut out);
        assert_eq!(out, [7.0]);
        // AvgPool3d(2) on a 2x2x2 cube of 1..8 is the mean 4.5.
        let s = PoolPointwise { cin: 1, cout: 2, size: [2, 2, 2], axes: PoolAxes::Xyz };
        let x: Vec<f32> = (1..=8).map(|v| v as f32).collect();
        let mut out = [0.0; 2];
        pool_pointwise(s, &x, &[1.0, -2.0], None, Act::Relu, &mut out);
        assert_eq!(out, [4.5, 0.0]);
        // The Down shortcut shapes of the preset.
        let l1 = PoolPointwise { cin: 16, cout: 32, size: [32, 32, 4], axes: PoolAxes::Xyz };
        assert_eq!(l1.out_size(), [16, 16, 2]);
        let y = PoolPointwise { cin: 4, cout: 4, size: [32, 32, 2], axes: PoolAxes::Y };
        assert_eq!(y.out_size(), [32, 16, 2]);
    }
}
