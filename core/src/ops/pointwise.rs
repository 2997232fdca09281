//! 1x1 convolutions and linear layers (`SPEC.md` sections 3-6: the 2D heads, the Z collapse,
//! the bottleneck 1x1s, the distiller, the SSM and MLP linears, applied per position).
//!
//! [`pointwise`] works on a channel-first `Cin x N` tensor (any 1D, 2D, polar or 3D map,
//! flattened); [`linear`] on one contiguous feature vector, for the per-position fusions.

use super::activation::Act;

/// Geometry of a [`pointwise`] layer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Pointwise {
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
    /// Positions (the product of the spatial sizes).
    pub n: usize,
}

impl Pointwise {
    /// Input length, `cin * n`.
    pub const fn input_len(&self) -> usize {
        self.cin * self.n
    }
    /// Output length, `cout * n`.
    pub const fn output_len(&self) -> usize {
        self.cout * self.n
    }
    /// Weight length, `cout * cin`.
    pub const fn weight_len(&self) -> usize {
        self.cout * self.cin
    }
}

/// 1x1 convolution (a Linear at every position) of a channel-first tensor:
/// `out[o, j] = act(bias[o] + sum_c w[o, c] * x[c, j])`, accumulated in that order (0 when there
/// is no bias).
///
/// # Shapes
/// - `input`: `cin x n`
/// - `weight`: `[cout, cin]` (PyTorch's Linear layout, and Conv's `[cout, cin, 1, ...]`)
/// - `bias`: `cout`, or `None`
/// - `output`: `cout x n`
///
/// # Panics
/// Debug builds assert the slice lengths; the pipeline guarantees them from the fixed preset. A
/// release build with a too-short slice panics on an out-of-bounds index.
pub fn pointwise(
    shape: Pointwise,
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
    let n = shape.n;
    if n == 0 {
        return;
    }
    for (o, out_row) in output.chunks_exact_mut(n).enumerate() {
        out_row.fill(bias.map_or(0.0, |b| b[o]));
        let w_row = &weight[o * shape.cin..][..shape.cin];
        for (&wt, x_row) in w_row.iter().zip(input.chunks_exact(n)) {
            for (y, &x) in out_row.iter_mut().zip(x_row) {
                *y += wt * x;
            }
        }
        act.apply_slice(out_row);
    }
}

/// Linear layer on one contiguous vector: `out[o] = act(bias[o] + sum_c w[o, c] * x[c])`,
/// accumulated in that order (0 when there is no bias).
///
/// # Shapes
/// - `input`: `cin`; `output`: `cout`, with `cin = input.len()`, `cout = output.len()`
/// - `weight`: `[cout, cin]`; `bias`: `cout`, or `None`
///
/// # Panics
/// Debug builds assert the slice lengths; the pipeline guarantees them from the fixed preset. A
/// release build with a too-short weight slice panics on an out-of-bounds index.
pub fn linear(input: &[f32], weight: &[f32], bias: Option<&[f32]>, act: Act, output: &mut [f32]) {
    let cin = input.len();
    debug_assert_eq!(weight.len(), cin * output.len());
    debug_assert!(bias.is_none_or(|b| b.len() == output.len()));
    for (o, y) in output.iter_mut().enumerate() {
        let mut acc = bias.map_or(0.0, |b| b[o]);
        for (&wt, &x) in weight[o * cin..][..cin].iter().zip(input) {
            acc += wt * x;
        }
        *y = act.apply(acc);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testutil::*;

    fn oracle(s: Pointwise, x: &[f32], w: &[f32], b: Option<&[f32]>, act: Act) -> Vec<f32> {
        let mut out = vec![0.0; s.output_len()];
        for o in 0..s.cout {
            for j in 0..s.n {
                let mut acc = match b {
                    Some(b) => b[o],
                    None => 0.0,
                };
                for c in 0..s.cin {
                    acc += w[o * s.cin + c] * x[c * s.n + j];
                }
                out[o * s.n + j] = act.apply(acc);
            }
        }
        out
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn pointwise_and_linear_match_oracle_on_random_shapes() {
        let mut rng = Rng::new(31);
        for case in 0..300 {
            let s =
                Pointwise { cin: rng.range(1, 20), cout: rng.range(1, 20), n: rng.range(1, 40) };
            let act = rng.pick(&[Act::Identity, Act::Relu]);
            let x = rng.vec(s.input_len(), -1.0, 1.0);
            let w = rng.vec(s.weight_len(), -1.0, 1.0);
            let b = rng.vec(s.cout, -1.0, 1.0);
            let bias = if rng.range(0, 2) == 0 { None } else { Some(&b[..]) };
            let mut got = vec![f32::NAN; s.output_len()];
            pointwise(s, &x, &w, bias, act, &mut got);
            let want = oracle(s, &x, &w, bias, act);
            let what = std::format!("case {case}: {s:?} {act:?} bias {}", bias.is_some());
            assert_close(&got, &want, RTOL, ATOL, &what);

            // linear on the features of position j is column j of the pointwise output.
            let j = rng.range(0, s.n);
            let col: Vec<f32> = (0..s.cin).map(|c| x[c * s.n + j]).collect();
            let mut y = vec![f32::NAN; s.cout];
            linear(&col, &w, bias, act, &mut y);
            let want_col: Vec<f32> = (0..s.cout).map(|o| want[o * s.n + j]).collect();
            assert_close(&y, &want_col, RTOL, ATOL, &what);
        }
    }

    #[test]
    fn known_values() {
        // [[1, 2], [-3, 4]] @ [x0; x1] + [0.5, 0] at two positions.
        let s = Pointwise { cin: 2, cout: 2, n: 2 };
        let x = [1.0, -1.0, 2.0, 0.5]; // x0 = [1, -1], x1 = [2, 0.5]
        let w = [1.0, 2.0, -3.0, 4.0];
        let mut out = [0.0; 4];
        pointwise(s, &x, &w, Some(&[0.5, 0.0]), Act::Identity, &mut out);
        assert_eq!(out, [5.5, 0.5, 5.0, 5.0]);
        pointwise(s, &x, &w, None, Act::Relu, &mut out);
        assert_eq!(out, [5.0, 0.0, 5.0, 5.0]);
    }
}
