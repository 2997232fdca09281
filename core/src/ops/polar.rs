//! Depthwise 3x3 convolutions on the polar BEV grid (`SPEC.md` sections 3 "Polar grid" and 4:
//! the P-SMamba `dw3x3`s, the strided polar down of row 6 and the state-fusion stencils).
//!
//! Boundaries are index maps, not padding values: every tap's ring index is clamped,
//! `r -> clamp(r, 0, R - 1)` (the centre ring and the outer ring repeat), and its azimuth index
//! wraps, `p -> p mod P`. With stride `s` and dilation `d`, output `(i, j)` reads
//! `(s*i + d*dr, s*j + d*dp)` for `dr, dp` in {-1, 0, 1}; the output is `ceil(R/s) x ceil(P/s)`
//! (32 x 90 -> 16 x 45 at stride 2).

use super::activation::Act;
use super::row::axpy_wrap;

/// Geometry of a depthwise polar 3x3 conv.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PolarDw3x3 {
    /// Channels (groups = in = out).
    pub c: usize,
    /// Rings of the input (clamped axis).
    pub r: usize,
    /// Azimuth bins of the input (circular axis).
    pub p: usize,
    /// Tap spacing, `1 <= dilation < p` (1, 3 and 5 are used).
    pub dilation: usize,
    /// 1 or 2.
    pub stride: usize,
}

impl PolarDw3x3 {
    /// Output rings, `ceil(r / stride)` (0 for a zero stride).
    pub const fn out_r(&self) -> usize {
        if self.stride == 0 {
            0
        } else {
            self.r.div_ceil(self.stride)
        }
    }
    /// Output azimuth bins, `ceil(p / stride)` (0 for a zero stride).
    pub const fn out_p(&self) -> usize {
        if self.stride == 0 {
            0
        } else {
            self.p.div_ceil(self.stride)
        }
    }
    /// Input length, `c * r * p`.
    pub const fn input_len(&self) -> usize {
        self.c * self.r * self.p
    }
    /// Output length, `c * out_r * out_p`.
    pub const fn output_len(&self) -> usize {
        self.c * self.out_r() * self.out_p()
    }
    /// Weight length, `c * 9` (PyTorch's depthwise `[c, 1, 3, 3]`).
    pub const fn weight_len(&self) -> usize {
        self.c * 9
    }
}

/// Depthwise 3x3 conv on a polar map with clamped rings and wrapped azimuth:
/// `out[c, i, j] = act(bias[c] + sum_{dr, dp} w[c, dr + 1, dp + 1] *
/// x[c, clamp(s*i + d*dr, 0, R-1), (s*j + d*dp) mod P])`, accumulated in that order (0 when
/// there is no bias; taps row-major).
///
/// # Shapes
/// - `input`: `c x r x p`
/// - `weight`: `[c, 1, 3, 3]`; `bias`: `c`, or `None`
/// - `output`: `c x ceil(r/s) x ceil(p/s)`
///
/// # Panics
/// Debug builds assert the slice lengths, `stride` in {1, 2}, `r >= 1` and
/// `1 <= dilation < p`; the pipeline guarantees them from the fixed preset. A release build with
/// a too-short slice panics on an out-of-bounds index.
pub fn polar_dw3x3(
    shape: PolarDw3x3,
    input: &[f32],
    weight: &[f32],
    bias: Option<&[f32]>,
    act: Act,
    output: &mut [f32],
) {
    check(&shape, weight);
    debug_assert_eq!(input.len(), shape.input_len());
    debug_assert_eq!(output.len(), shape.output_len());
    debug_assert!(bias.is_none_or(|b| b.len() == shape.c));
    let plane = shape.out_r() * shape.out_p();
    for (c, out_c) in output.chunks_exact_mut(plane).enumerate() {
        out_c.fill(bias.map_or(0.0, |b| b[c]));
    }
    accumulate(shape, input, weight, output);
    act.apply_slice(output);
}

/// Adds the taps of every output ring into `output` (`c x out_r x out_p`).
fn accumulate(shape: PolarDw3x3, input: &[f32], weight: &[f32], output: &mut [f32]) {
    let (p, d, s) = (shape.p, shape.dilation, shape.stride);
    let out_p = shape.out_p();
    let last = shape.r as isize - 1;
    for c in 0..shape.c {
        let wk = &weight[c * 9..][..9];
        let out_c = &mut output[c * shape.out_r() * out_p..][..shape.out_r() * out_p];
        for (i, out_row) in out_c.chunks_exact_mut(out_p).enumerate() {
            for dr in 0..3 {
                let q = ((s * i + d * dr) as isize - d as isize).clamp(0, last) as usize;
                let in_row = &input[(c * shape.r + q) * p..][..p];
                for dp in 0..3 {
                    let off = (d * dp) as isize - d as isize;
                    axpy_wrap(out_row, in_row, wk[dr * 3 + dp], s, off);
                }
            }
        }
    }
}

fn check(shape: &PolarDw3x3, weight: &[f32]) {
    debug_assert!(shape.stride == 1 || shape.stride == 2, "stride {}", shape.stride);
    debug_assert!(shape.r >= 1);
    debug_assert!(shape.dilation >= 1 && shape.dilation < shape.p, "dilation {}", shape.dilation);
    debug_assert_eq!(weight.len(), shape.weight_len());
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testutil::*;

    /// Definition: explicit index maps per tap, one output at a time.
    fn oracle(s: PolarDw3x3, x: &[f32], w: &[f32], b: Option<&[f32]>, act: Act) -> Vec<f32> {
        let (r, p, d) = (s.r as isize, s.p as isize, s.dilation as isize);
        let (or, op) = (s.out_r(), s.out_p());
        let mut out = vec![0.0; s.output_len()];
        for c in 0..s.c {
            for i in 0..or {
                for j in 0..op {
                    let mut acc = b.map_or(0.0, |b| b[c]);
                    for dr in -1..=1isize {
                        for dp in -1..=1isize {
                            let q = ((s.stride * i) as isize + d * dr).clamp(0, r - 1);
                            let a = ((s.stride * j) as isize + d * dp).rem_euclid(p);
                            let wt = w[c * 9 + ((dr + 1) * 3 + dp + 1) as usize];
                            acc += wt * x[(c * s.r + q as usize) * s.p + a as usize];
                        }
                    }
                    out[(c * or + i) * op + j] = act.apply(acc);
                }
            }
        }
        out
    }

    fn random_shape(rng: &mut Rng) -> PolarDw3x3 {
        let p = rng.range(2, 20);
        PolarDw3x3 {
            c: rng.range(1, 5),
            r: rng.range(1, 12),
            p,
            dilation: rng.range(1, p.min(7)),
            stride: rng.range(1, 3),
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn matches_oracle_on_random_shapes() {
        let mut rng = Rng::new(41);
        for case in 0..500 {
            let s = random_shape(&mut rng);
            let act = rng.pick(&[Act::Identity, Act::Relu]);
            let x = rng.vec(s.input_len(), -1.0, 1.0);
            let w = rng.vec(s.weight_len(), -1.0, 1.0);
            let b = rng.vec(s.c, -1.0, 1.0);
            let bias = if rng.range(0, 2) == 0 { None } else { Some(&b[..]) };
            let mut got = vec![f32::NAN; s.output_len()];
            polar_dw3x3(s, &x, &w, bias, act, &mut got);
            let want = oracle(s, &x, &w, bias, act);
            assert_close(&got, &want, RTOL, ATOL, &std::format!("case {case}: {s:?} {act:?}"));
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn preset_shapes() {
        // Stage-1 and stage-2 grids with the dilations of the state fusion, and the strided down.
        let mut rng = Rng::new(42);
        let shapes = [
            PolarDw3x3 { c: 2, r: 32, p: 90, dilation: 1, stride: 1 },
            PolarDw3x3 { c: 2, r: 32, p: 90, dilation: 5, stride: 1 },
            PolarDw3x3 { c: 2, r: 32, p: 90, dilation: 1, stride: 2 },
            PolarDw3x3 { c: 2, r: 16, p: 45, dilation: 3, stride: 1 },
            PolarDw3x3 { c: 2, r: 16, p: 45, dilation: 5, stride: 1 },
        ];
        for s in shapes {
            let x = rng.vec(s.input_len(), -1.0, 1.0);
            let w = rng.vec(s.weight_len(), -1.0, 1.0);
            let mut got = vec![0.0; s.output_len()];
            polar_dw3x3(s, &x, &w, None, Act::Identity, &mut got);
            assert_close(&got, &oracle(s, &x, &w, None, Act::Identity), RTOL, ATOL, "preset");
        }
        let down = shapes[2];
        assert_eq!((down.out_r(), down.out_p()), (16, 45));
    }

    #[test]
    fn rings_clamp_and_azimuth_wraps() {
        // One channel, R = 2, P = 3, x = ring * 10 + bin. The tap (dr, dp) = (-1, -1) at ring 0,
        // bin 0 reads ring clamp(-1) = 0 and bin -1 mod 3 = 2: 2, where zero padding gives 0.
        let s = PolarDw3x3 { c: 1, r: 2, p: 3, dilation: 1, stride: 1 };
        let x = [0.0, 1.0, 2.0, 10.0, 11.0, 12.0];
        let mut w = [0.0; 9];
        w[0] = 1.0;
        let mut out = [0.0; 6];
        polar_dw3x3(s, &x, &w, None, Act::Identity, &mut out);
        assert_eq!(out, [2.0, 0.0, 1.0, 2.0, 0.0, 1.0]);
        // (dr, dp) = (+1, +1): ring 1 + 1 clamps to 1, bin 2 + 1 wraps to 0.
        let mut w = [0.0; 9];
        w[8] = 1.0;
        polar_dw3x3(s, &x, &w, Some(&[0.5]), Act::Identity, &mut out);
        assert_eq!(out, [11.5, 12.5, 10.5, 11.5, 12.5, 10.5]);
    }
}
