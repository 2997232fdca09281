//! Test support: a seeded PRNG for property tests over random shapes, and a tolerance check.
//!
//! A tiny SplitMix64 instead of `proptest`: no dependency to build, every case is reproducible
//! from the seed and case number printed on failure.

pub use std::vec;
pub use std::vec::Vec;

/// SplitMix64 (Steele, Lea, Flood 2014).
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed ^ 0x9E37_79B9_7F4A_7C15)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform integer in `lo..hi` (`hi > lo`).
    pub fn range(&mut self, lo: usize, hi: usize) -> usize {
        assert!(hi > lo, "empty range {lo}..{hi}");
        lo + (self.next_u64() % (hi - lo) as u64) as usize
    }

    /// Uniform element of `items`.
    pub fn pick<T: Copy>(&mut self, items: &[T]) -> T {
        items[self.range(0, items.len())]
    }

    /// Uniform float in `[lo, hi)`.
    pub fn uniform(&mut self, lo: f32, hi: f32) -> f32 {
        let unit = (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32;
        lo + (hi - lo) * unit
    }

    pub fn vec(&mut self, n: usize, lo: f32, hi: f32) -> Vec<f32> {
        (0..n).map(|_| self.uniform(lo, hi)).collect()
    }

    /// [`Rng::vec`] in `[-1, 1)` with about one value in 16 an exact `0.0` and one in 16 a
    /// `-0.0` (the values a bit-exactness test must not lose the sign of).
    pub fn spiky(&mut self, n: usize) -> Vec<f32> {
        let mut v = self.vec(n, -1.0, 1.0);
        for x in v.iter_mut() {
            match self.range(0, 16) {
                0 => *x = 0.0,
                1 => *x = -0.0,
                _ => {}
            }
        }
        v
    }
}

/// Bits of a slice, for exact comparisons that tell `-0.0` from `0.0` and match NaNs.
pub fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// Asserts `|got - want| <= atol + rtol * |want|` elementwise, naming the first bad index.
#[track_caller]
pub fn assert_close(got: &[f32], want: &[f32], rtol: f32, atol: f32, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let ok = (g - w).abs() <= atol + rtol * w.abs();
        assert!(ok, "{what}: index {i}: got {g}, want {w} (|diff| {})", (g - w).abs());
    }
}

/// Largest absolute difference, for tests that check two computations really differ.
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

/// Kernel-vs-oracle tolerance. Most kernels accumulate in the oracle's order and agree bit for
/// bit, but the tests do not rely on it.
pub const RTOL: f32 = 1e-5;
/// Absolute floor of the tolerance, for outputs near zero (inputs are in [-1, 1]).
pub const ATOL: f32 = 1e-5;

#[test]
fn assert_close_rejects_a_wrong_value() {
    let r = std::panic::catch_unwind(|| assert_close(&[1.0, 2.0], &[1.0, 2.001], RTOL, ATOL, "x"));
    assert!(r.is_err());
    assert_close(&[1.0, 2.0], &[1.0, 2.0 + 1e-6], RTOL, ATOL, "x");
}
