//! LayerNorm over the channel axis (`SPEC.md` sections 4 and 6: the P-SMamba `LN`s and OCA's
//! class-aggregation `LN`s), i.e. PyTorch's `LayerNorm(C)` applied at every position of a
//! channel-first `C x N` tensor: biased variance, eps 1e-5, affine weight and bias.
//!
//! Mean and variance are two-pass sums in channel order (`var = mean((x - mean)^2)`, never
//! negative); `y = (x - mean) * rstd * gamma + beta` with `rstd = 1 / sqrt(var + eps)`. PyTorch's
//! CPU kernel uses a Welford-style reduction, so the two agree to rounding, not bit for bit.

/// PyTorch's default LayerNorm epsilon.
pub const LAYER_NORM_EPS: f32 = 1e-5;

/// Geometry of a channel-first [`layer_norm`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LayerNorm {
    /// Channels, the normalised axis.
    pub c: usize,
    /// Positions.
    pub n: usize,
}

impl LayerNorm {
    /// Tensor length, `c * n`.
    pub const fn len(&self) -> usize {
        self.c * self.n
    }
    /// Whether the tensor is empty.
    pub const fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// `(mean, rstd)` of the `c` values `at(0) .. at(c - 1)`.
#[inline]
fn moments(c: usize, at: impl Fn(usize) -> f32) -> (f32, f32) {
    let inv_c = 1.0 / c as f32;
    let mut sum = 0.0f32;
    for k in 0..c {
        sum += at(k);
    }
    let mean = sum * inv_c;
    let mut sq = 0.0f32;
    for k in 0..c {
        let d = at(k) - mean;
        sq += d * d;
    }
    let var = sq * inv_c;
    (mean, 1.0 / libm::sqrtf(var + LAYER_NORM_EPS))
}

/// One position of [`layer_norm`]: `put(k, (at(k) - mean) * rstd * gamma[k] + beta[k])` for
/// every channel `k` of `gamma` and `beta`, the moments over `c` values.
#[inline(always)]
fn normalise(
    c: usize,
    (gamma, beta): (&[f32], &[f32]),
    at: impl Fn(usize) -> f32,
    mut put: impl FnMut(usize, f32),
) {
    let (mean, rstd) = moments(c, &at);
    for (k, (&g, &b)) in gamma.iter().zip(beta).enumerate() {
        put(k, (at(k) - mean) * rstd * g + b);
    }
}

/// LayerNorm over channels at every position, out of place:
/// `out[k, j] = (x[k, j] - mean_j) * rstd_j * gamma[k] + beta[k]`.
///
/// # Shapes
/// - `input`, `output`: `c x n`
/// - `gamma`, `beta`: `c`
///
/// # Panics
/// Debug builds assert the slice lengths and `c >= 1`; the pipeline guarantees them from the
/// fixed preset. A release build never panics: a too-short slice leaves outputs unwritten.
pub fn layer_norm(
    shape: LayerNorm,
    input: &[f32],
    gamma: &[f32],
    beta: &[f32],
    output: &mut [f32],
) {
    check(shape, gamma, beta);
    debug_assert_eq!(input.len(), shape.len());
    debug_assert_eq!(output.len(), shape.len());
    let (c, n) = (shape.c, shape.n);
    let at = |k: usize, j: usize| input.get(k * n + j).copied().unwrap_or(0.0);
    for j in 0..n {
        normalise(
            c,
            (gamma, beta),
            |k| at(k, j),
            |k, v| {
                if let Some(y) = output.get_mut(k * n + j) {
                    *y = v;
                }
            },
        );
    }
}

/// [`layer_norm`] in place.
///
/// # Shapes
/// - `data`: `c x n`
/// - `gamma`, `beta`: `c`
///
/// # Panics
/// Debug builds assert the slice lengths and `c >= 1`; the pipeline guarantees them from the
/// fixed preset. A release build never panics: a too-short slice leaves outputs unwritten.
pub fn layer_norm_inplace(shape: LayerNorm, data: &mut [f32], gamma: &[f32], beta: &[f32]) {
    check(shape, gamma, beta);
    debug_assert_eq!(data.len(), shape.len());
    let (c, n) = (shape.c, shape.n);
    for j in 0..n {
        let (mean, rstd) = moments(c, |k| data.get(k * n + j).copied().unwrap_or(0.0));
        for (k, (&g, &b)) in gamma.iter().zip(beta).enumerate() {
            if let Some(v) = data.get_mut(k * n + j) {
                *v = (*v - mean) * rstd * g + b;
            }
        }
    }
}

/// [`layer_norm`] of one contiguous feature vector (one position), for LayerNorm fused in front
/// of a per-position [`linear`](super::pointwise::linear).
///
/// # Shapes
/// - `input`, `output`: `c`
/// - `gamma`, `beta`: `c`
///
/// # Panics
/// Debug builds assert the slice lengths and `c >= 1`; the pipeline guarantees them from the
/// fixed preset. A release build never panics: a too-short slice leaves outputs unwritten.
///
/// The same operations in the same order as [`layer_norm`] with `n = 1`, on the slices
/// directly (no strided index per value: the per-position LayerNorms of P-SMamba and OCA run
/// this once per position).
pub fn layer_norm_vec(input: &[f32], gamma: &[f32], beta: &[f32], output: &mut [f32]) {
    let shape = LayerNorm { c: input.len(), n: 1 };
    check(shape, gamma, beta);
    debug_assert_eq!(output.len(), shape.len());
    let at = |k: usize| input.get(k).copied().unwrap_or(0.0);
    normalise(shape.c, (gamma, beta), at, |k, v| {
        if let Some(y) = output.get_mut(k) {
            *y = v;
        }
    });
}

fn check(shape: LayerNorm, gamma: &[f32], beta: &[f32]) {
    debug_assert!(shape.c >= 1);
    debug_assert_eq!(gamma.len(), shape.c);
    debug_assert_eq!(beta.len(), shape.c);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testutil::*;

    /// The definition per position, in f64.
    fn oracle(s: LayerNorm, x: &[f32], g: &[f32], b: &[f32]) -> Vec<f32> {
        let mut out = vec![0.0f32; s.len()];
        for j in 0..s.n {
            let col: Vec<f64> = (0..s.c).map(|k| x[k * s.n + j] as f64).collect();
            let mean = col.iter().sum::<f64>() / s.c as f64;
            let var = col.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / s.c as f64;
            for k in 0..s.c {
                let y = (col[k] - mean) / (var + 1e-5).sqrt() * g[k] as f64 + b[k] as f64;
                out[k * s.n + j] = y as f32;
            }
        }
        out
    }

    #[test]
    fn known_values() {
        // torch.nn.LayerNorm(4)(torch.tensor([1., 2., 3., 4.]))
        let mut out = [0.0; 4];
        layer_norm_vec(&[1.0, 2.0, 3.0, 4.0], &[1.0; 4], &[0.0; 4], &mut out);
        assert_close(
            &out,
            &[-1.341_635_5, -0.447_211_8, 0.447_211_8, 1.341_635_5],
            1e-6,
            1e-6,
            "ln",
        );
        // A constant vector normalises to beta (variance 0, eps keeps it finite).
        layer_norm_vec(&[3.0; 4], &[2.0; 4], &[0.25, 0.5, 0.75, 1.0], &mut out);
        assert_eq!(out, [0.25, 0.5, 0.75, 1.0]);
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn matches_f64_oracle_on_random_shapes() {
        let mut rng = Rng::new(81);
        for case in 0..300 {
            let s = LayerNorm { c: rng.range(1, 70), n: rng.range(1, 30) };
            // An offset so that the mean matters.
            let shift = rng.uniform(-5.0, 5.0);
            let x: Vec<f32> = rng.vec(s.len(), -1.0, 1.0).iter().map(|v| v + shift).collect();
            let g = rng.vec(s.c, 0.5, 1.5);
            let b = rng.vec(s.c, -1.0, 1.0);
            let want = oracle(s, &x, &g, &b);
            let mut got = vec![f32::NAN; s.len()];
            layer_norm(s, &x, &g, &b, &mut got);
            let what = std::format!("case {case}: {s:?}");
            assert_close(&got, &want, 1e-4, 1e-5, &what);
            let mut inplace = x.clone();
            layer_norm_inplace(s, &mut inplace, &g, &b);
            assert_eq!(inplace, got, "{what}: in place differs");
            let j = rng.range(0, s.n);
            let col: Vec<f32> = (0..s.c).map(|k| x[k * s.n + j]).collect();
            let mut v = vec![0.0; s.c];
            layer_norm_vec(&col, &g, &b, &mut v);
            let want_col: Vec<f32> = (0..s.c).map(|k| got[k * s.n + j]).collect();
            assert_eq!(v, want_col, "{what}: vector form differs");
        }
    }
}
