//! Elementwise nonlinearities and the small strided softmax (`SPEC.md` sections 3, 4 and 6).
//!
//! Each function follows the PyTorch operator named in its doc, in f32, including PyTorch's
//! branch points (softplus threshold, ELU via `expm1`), so the f32 reference and the core agree
//! to rounding. `libm` supplies the float math that `no_std` lacks.

/// The activation fused at the end of a kernel (`R` or `-` in `SPEC.md` section 3).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Act {
    /// No activation (`-`).
    Identity,
    /// ReLU (`R`).
    Relu,
}

impl Act {
    /// Applies the activation to one value.
    #[inline]
    pub fn apply(self, x: f32) -> f32 {
        match self {
            Act::Identity => x,
            Act::Relu => relu(x),
        }
    }

    /// Applies the activation to every element of `data`.
    #[inline]
    pub fn apply_slice(self, data: &mut [f32]) {
        if self == Act::Relu {
            relu_inplace(data);
        }
    }
}

/// `sqrt(2 / pi)`, the GELU tanh-form constant (PyTorch's `M_SQRT2 * M_2_SQRTPI * 0.5`).
const SQRT_2_OVER_PI: f32 = 0.797_884_6;
/// The cubic coefficient of the GELU tanh form.
const GELU_KAPPA: f32 = 0.044_715;
/// PyTorch's default softplus threshold (beta = 1).
const SOFTPLUS_THRESHOLD: f32 = 20.0;

/// ReLU, `max(x, 0)`; NaN stays NaN (as `torch.relu`).
#[inline]
pub fn relu(x: f32) -> f32 {
    if x < 0.0 {
        0.0
    } else {
        x
    }
}

/// Logistic sigmoid, `1 / (1 + exp(-x))`.
#[inline]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + libm::expf(-x))
}

/// SiLU, `x * sigmoid(x)`, computed as `x / (1 + exp(-x))` (`torch.nn.functional.silu`).
#[inline]
pub fn silu(x: f32) -> f32 {
    x / (1.0 + libm::expf(-x))
}

/// GELU, tanh form: `0.5 x (1 + tanh(sqrt(2/pi) (x + 0.044715 x^3)))`
/// (`torch.nn.functional.gelu(x, approximate="tanh")`).
#[inline]
pub fn gelu_tanh(x: f32) -> f32 {
    let inner = SQRT_2_OVER_PI * (x + GELU_KAPPA * x * x * x);
    0.5 * x * (1.0 + libm::tanhf(inner))
}

/// Softplus with PyTorch's defaults (beta 1, threshold 20): `x` if `x > 20`, else
/// `log1p(exp(x))`.
#[inline]
pub fn softplus(x: f32) -> f32 {
    if x > SOFTPLUS_THRESHOLD {
        x
    } else {
        libm::log1pf(libm::expf(x))
    }
}

/// `elu(x) + 1` with alpha 1, the positive feature map of OCA's linear attention
/// (`SPEC.md` section 6): `x + 1` for `x > 0`, else `expm1(x) + 1`.
///
/// Computed in two steps as PyTorch does (`F.elu(x) + 1`), so it reaches exactly 0 for very
/// negative `x` where `exp(x)` alone would not.
#[inline]
pub fn elu_plus_one(x: f32) -> f32 {
    let elu = if x > 0.0 { x } else { libm::expm1f(x) };
    elu + 1.0
}

/// Applies [`relu`] to every element.
pub fn relu_inplace(data: &mut [f32]) {
    data.iter_mut().for_each(|x| *x = relu(*x));
}

/// Applies [`silu`] to every element.
pub fn silu_inplace(data: &mut [f32]) {
    data.iter_mut().for_each(|x| *x = silu(*x));
}

/// Applies [`gelu_tanh`] to every element.
pub fn gelu_tanh_inplace(data: &mut [f32]) {
    data.iter_mut().for_each(|x| *x = gelu_tanh(*x));
}

/// Applies [`softplus`] to every element.
pub fn softplus_inplace(data: &mut [f32]) {
    data.iter_mut().for_each(|x| *x = softplus(*x));
}

/// Applies [`elu_plus_one`] to every element.
pub fn elu_plus_one_inplace(data: &mut [f32]) {
    data.iter_mut().for_each(|x| *x = elu_plus_one(*x));
}

/// `dst[i] += src[i]`, the residual add of the blocks.
///
/// # Shapes
/// `dst` and `src` have the same length.
///
/// # Panics
/// Debug builds assert the lengths match (guaranteed by the pipeline from the preset); a release
/// build adds over the shorter of the two.
pub fn add_inplace(dst: &mut [f32], src: &[f32]) {
    debug_assert_eq!(dst.len(), src.len());
    dst.iter_mut().zip(src).for_each(|(d, &s)| *d += s);
}

/// A strided set of values inside a buffer: element `k` is `data[offset + k * stride]`,
/// `k < len`. The class axis of a `Nc x N` tensor at position `j` is `{ offset: j, stride: N,
/// len: Nc }`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Strided {
    /// Index of element 0.
    pub offset: usize,
    /// Distance between consecutive elements.
    pub stride: usize,
    /// Number of elements.
    pub len: usize,
}

/// In-place softmax over a strided set (`torch.softmax` along one axis): subtract the maximum,
/// exponentiate, divide by the sum (accumulated in element order).
///
/// # Shapes
/// `data.len() > offset + (len - 1) * stride`; `len >= 1` (`len == 0` is a no-op).
///
/// # Panics
/// Debug builds assert the set lies inside `data`; release builds panic on the out-of-bounds
/// index. The pipeline derives the set from the preset, so neither happens.
pub fn softmax_strided(data: &mut [f32], set: Strided) {
    if set.len == 0 {
        return;
    }
    debug_assert!(set.stride > 0 || set.len == 1);
    debug_assert!(set.offset + (set.len - 1) * set.stride < data.len());
    let idx = |k: usize| set.offset + k * set.stride;
    let mut max = f32::NEG_INFINITY;
    for k in 0..set.len {
        max = max.max(data[idx(k)]);
    }
    let mut sum = 0.0f32;
    for k in 0..set.len {
        let e = libm::expf(data[idx(k)] - max);
        data[idx(k)] = e;
        sum += e;
    }
    for k in 0..set.len {
        data[idx(k)] /= sum;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testutil::*;

    /// Reference values from the textbook definitions in f64 (as PyTorch's formulas), rounded
    /// to f32 at the end.
    fn gelu_f64(x: f64) -> f64 {
        0.5 * x * (1.0 + ((2.0 / core::f64::consts::PI).sqrt() * (x + 0.044715 * x * x * x)).tanh())
    }

    fn softplus_f64(x: f64) -> f64 {
        if x > 20.0 {
            x
        } else {
            x.exp().ln_1p()
        }
    }

    #[test]
    fn known_values() {
        // torch.nn.functional.gelu(torch.tensor([1., -1.]), approximate="tanh")
        assert_close(
            &[gelu_tanh(1.0), gelu_tanh(-1.0)],
            &[0.841_192, -0.158_808],
            1e-6,
            1e-6,
            "gelu",
        );
        assert_eq!(gelu_tanh(0.0), 0.0);
        // torch.nn.functional.silu(torch.tensor([1., -2.]))
        assert_close(&[silu(1.0), silu(-2.0)], &[0.731_058_6, -0.238_405_84], 1e-6, 1e-7, "silu");
        assert_close(&[sigmoid(0.0)], &[0.5], 0.0, 0.0, "sigmoid");
        assert_close(&[softplus(0.0)], &[core::f32::consts::LN_2], 1e-7, 0.0, "softplus");
        // The threshold branch: exactly x above 20, log1p(exp(x)) at and below it.
        assert_eq!(softplus(20.5), 20.5);
        assert_eq!(softplus(100.0), 100.0);
        assert_eq!(softplus(20.0), libm::log1pf(libm::expf(20.0)));
        assert!(softplus(-100.0) >= 0.0 && softplus(-100.0) < 1e-40);
        assert_eq!(elu_plus_one(2.0), 3.0);
        assert_eq!(elu_plus_one(0.0), 1.0);
        assert_close(&[elu_plus_one(-1.0)], &[0.367_879_44], 1e-6, 0.0, "elu+1");
        assert_eq!(elu_plus_one(-30.0), 0.0, "expm1(-30) + 1 rounds to 0 in f32, as in PyTorch");
        assert_eq!(relu(-0.5), 0.0);
        assert_eq!(relu(0.5), 0.5);
        assert!(relu(f32::NAN).is_nan());
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn scalar_fns_match_f64_definitions_on_random_inputs() {
        let mut rng = Rng::new(11);
        for _ in 0..5000 {
            let x = rng.uniform(-30.0, 30.0);
            let xd = x as f64;
            let sig = 1.0 / (1.0 + (-xd).exp());
            let e = if xd > 0.0 { xd } else { xd.exp_m1() } + 1.0;
            let cases = [
                (gelu_tanh(x), gelu_f64(xd), "gelu"),
                (silu(x), xd * sig, "silu"),
                (sigmoid(x), sig, "sigmoid"),
                (softplus(x), softplus_f64(xd), "softplus"),
                (elu_plus_one(x), e, "elu+1"),
                (relu(x), xd.max(0.0), "relu"),
            ];
            for (got, want, what) in cases {
                let want = want as f32;
                assert!(
                    (got - want).abs() <= 1e-6 + 1e-5 * want.abs(),
                    "{what}({x}) = {got}, want {want}"
                );
            }
        }
    }

    #[test]
    fn slice_helpers_apply_the_scalar_fn() {
        let mut rng = Rng::new(12);
        let xs = rng.vec(257, -8.0, 8.0);
        type Pair = (fn(&mut [f32]), fn(f32) -> f32);
        let pairs: [Pair; 5] = [
            (relu_inplace, relu),
            (silu_inplace, silu),
            (gelu_tanh_inplace, gelu_tanh),
            (softplus_inplace, softplus),
            (elu_plus_one_inplace, elu_plus_one),
        ];
        for (slice_fn, scalar) in pairs {
            let mut got = xs.clone();
            slice_fn(&mut got);
            let want: Vec<f32> = xs.iter().map(|&x| scalar(x)).collect();
            assert_eq!(got, want);
        }
        let mut got = xs.clone();
        Act::Relu.apply_slice(&mut got);
        assert_eq!(got, xs.iter().map(|&x| Act::Relu.apply(x)).collect::<Vec<_>>());
        let mut got = xs.clone();
        Act::Identity.apply_slice(&mut got);
        assert_eq!(got, xs);
        let mut sum = xs.clone();
        add_inplace(&mut sum, &xs);
        assert_eq!(sum, xs.iter().map(|x| x + x).collect::<Vec<_>>());
    }

    /// The oracle: softmax of the gathered values, in f64.
    fn softmax_oracle(xs: &[f32]) -> Vec<f32> {
        let max = xs.iter().fold(f64::NEG_INFINITY, |m, &x| m.max(x as f64));
        let es: Vec<f64> = xs.iter().map(|&x| (x as f64 - max).exp()).collect();
        let s: f64 = es.iter().sum();
        es.iter().map(|e| (e / s) as f32).collect()
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn softmax_strided_matches_oracle_and_leaves_the_rest() {
        let mut rng = Rng::new(13);
        for case in 0..300 {
            let len = rng.range(1, 17);
            let stride = rng.range(1, 9);
            let offset = rng.range(0, stride);
            let n = offset + (len - 1) * stride + 1 + rng.range(0, 4);
            let data = rng.vec(n, -20.0, 20.0);
            let mut got = data.clone();
            let set = Strided { offset, stride, len };
            softmax_strided(&mut got, set);
            let gathered: Vec<f32> = (0..len).map(|k| data[offset + k * stride]).collect();
            let want = softmax_oracle(&gathered);
            let got_set: Vec<f32> = (0..len).map(|k| got[offset + k * stride]).collect();
            assert_close(&got_set, &want, 1e-5, 1e-7, &std::format!("case {case}"));
            for i in 0..n {
                if i < offset || (i - offset) % stride != 0 || (i - offset) / stride >= len {
                    assert_eq!(got[i], data[i], "case {case}: element {i} outside the set changed");
                }
            }
        }
        // Large logits do not overflow (the max is subtracted).
        let mut big = [1000.0, 1000.0];
        softmax_strided(&mut big, Strided { offset: 0, stride: 1, len: 2 });
        assert_eq!(big, [0.5, 0.5]);
    }
}
