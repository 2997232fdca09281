//! int8 operator kernels of the quantised mode (`SPEC.md` section 10), computing exactly the
//! arithmetic of `docs/QUANTIZATION.md`.
//!
//! Each kernel mirrors an f32 kernel of [`crate::ops`]: the same geometry struct (re-exported
//! here), the same layouts, padding rules and output sizes; activations are int8 with a
//! per-tensor zero point, weights int8 per output channel, biases i32, and the result is
//! requantised by a per-output-channel [`Multiplier`] ([`Requant`]). Biases and multipliers are
//! taken in the weight blob's layout (`bias: [cout]` i32, zeros for a bias-free layer; `rq:
//! [cout, 2]` i32 pairs), so the pipeline passes its weight views as they are.
//!
//! # Arithmetic
//! - A conv-like kernel accumulates `sum (q_x - z_x) * q_w` in i32 over the taps inside the
//!   input (padded taps are real 0 and skipped), adds the bias with saturation, and stores
//!   `clamp(z_y + M[o] acc, lo, 127)` ([`requantize`]). Integer sums are exact, so the result
//!   does not depend on the order of the taps; the kernels still use a fixed one.
//! - The tap sum cannot overflow: `|q_x - z_x| <= 255` and `|q_w| <= 128`, so a kernel with at
//!   most [`MAX_TAPS`] taps per output (`65_793 * 255 * 128 < 2^31`) is exact, and the
//!   kernels debug-assert that bound. The `tiny` preset's largest is the decoder's first conv,
//!   `9 * (48 + 32) = 720` taps, `|sum| <= 720 * 255 * 128 < 2^25`; the 3x3x3 head conv has
//!   `27 * 16 = 432`, the widest 1x1 128. The bias is the only term that can push an
//!   accumulator out of i32 (a saturated `q_b`), hence the saturating add.
//! - Tensor sums and the bilinear blend accumulate in i64 ([`rdbpot_i64`]).
//!
//! # Buffers
//! As in [`crate::ops`]: the caller owns every buffer, slice lengths are preconditions checked
//! with `debug_assert!` (in a release build a too-short slice panics on an out-of-bounds index,
//! never undefined behaviour: no `unsafe`), and nothing allocates. The i32 accumulators live in
//! a 256-byte tile on the stack; [`conv2d::conv2d_erp_up_concat_q`] takes an int8 scratch for its
//! upsampled rows. Zero points are in `[-128, 127]` (debug-asserted); requantisation is total
//! for any [`Multiplier`].

pub mod conv2d;
pub mod conv3d;
pub mod conv_transpose3d;
pub mod elementwise;
pub mod pointwise;
pub mod polar;
pub mod pool_pointwise;
pub mod requant;

mod columns;
mod row;

#[cfg(test)]
pub(crate) mod testutil;

pub use requant::{
    add_ratio, rdbpot, rdbpot_i64, requantize, srdhm, Folded, Multiplier, QParams, Requant,
    Requantizer,
};

/// Most multiply-adds per output of any int8 kernel: with `|q_x - z_x| <= 255` and
/// `|q_w| <= 128` their i32 sum cannot overflow (`MAX_TAPS * 255 * 128 <= i32::MAX`).
pub const MAX_TAPS: usize = i32::MAX as usize / (255 * 128);

/// True when any of `dims` is 0. Kernels return early then, before they cut slices into
/// chunks of those sizes, so the compiler sees every chunk size is nonzero and links no panic
/// (`tests/panic-sites.sh`). A product is listed beside its factors: with wrapping
/// arithmetic neither being zero implies the other is not.
#[inline(always)]
pub(crate) fn any_zero<const N: usize>(dims: [usize; N]) -> bool {
    dims.contains(&0)
}

/// Debug-asserts an int8 zero point.
#[inline]
pub(crate) fn check_zero(z: i32) {
    debug_assert!((-128..=127).contains(&z), "zero point {z} outside int8");
}

/// Debug-asserts the common preconditions of a conv-like kernel: taps per output within
/// [`MAX_TAPS`], the bias and multiplier lengths, the zero points.
#[inline]
pub(crate) fn check_layer(taps: usize, cout: usize, bias: &[i32], rq: &Requant<'_>, zx: i32) {
    debug_assert!(taps <= MAX_TAPS, "{taps} taps per output could overflow the i32 sum");
    debug_assert_eq!(bias.len(), cout, "bias length");
    debug_assert_eq!(rq.mult.len(), 2 * cout, "one (m, shift) pair per output channel");
    check_zero(zx);
    check_zero(rq.zero);
}

#[test]
fn max_taps_bound() {
    assert!(MAX_TAPS as i64 * 255 * 128 <= i64::from(i32::MAX));
    assert!((MAX_TAPS as i64 + 1) * 255 * 128 > i64::from(i32::MAX));
    assert_eq!(MAX_TAPS, 65_793);
}
