//! Register tiles of the f32 fast paths: `OC` output channels x `L` output positions of
//! accumulators, updated by one outer product per reduction step (an input channel and a tap).
//!
//! # The same bits as the row kernels
//! Every accumulator sees the additions its output element sees in the row kernel (the
//! oracle), in the same order: the bias (or `0.0`), then input channels, then taps row-major,
//! each step `acc = acc + w * x` with the product rounded first (Rust never contracts it into a
//! fused multiply-add). Blocking only changes which elements are in flight together.
//!
//! A tap in the zero padding is skipped by the row kernels. Here a lane whose tap falls in the
//! padding, in a tile where other lanes' taps do not, reads `0.0` ([`masked`]) and adds
//! `w * 0.0`, a zero: `+0.0` or `-0.0`. Adding `-0.0` leaves every value's bits; adding `+0.0`
//! leaves every value's bits but `-0.0`'s. An accumulator is `-0.0` only while it has been so
//! since its start (in round-to-nearest, `+0.0 + -0.0`, `x + -x` and a nonzero value plus a
//! zero are never `-0.0`), so only if its bias is `-0.0`. The tiled paths therefore give the
//! row kernel's bits when no bias is `-0.0` and every weight is finite (an infinite weight
//! times a padded `0.0` is NaN where the row kernel adds nothing); their callers check both
//! ([`exact`]) and run the row kernel otherwise.
//!
//! At `OC = 4, L = 8` a tile is eight SSE2 registers of accumulators; `../shared/KERNELS.md`
//! measured 16 GMAC/s for such a kernel on the host.

/// Whether a tiled path gives the row kernel's bits for this bias and these weights (module
/// docs): no bias is `-0.0` and every weight is finite.
pub(crate) fn exact(bias: Option<&[f32]>, weight: &[f32]) -> bool {
    let neg_zero = (-0.0f32).to_bits();
    bias.is_none_or(|b| b.iter().all(|v| v.to_bits() != neg_zero))
        && weight.iter().all(|w| w.is_finite())
}

/// `acc[o][l] += w[o] * x[l]`.
#[inline(always)]
pub(crate) fn outer<const OC: usize, const L: usize>(
    acc: &mut [[f32; L]; OC],
    w: &[f32; OC],
    x: &[f32; L],
) {
    for (a, &wo) in acc.iter_mut().zip(w) {
        for (y, &xv) in a.iter_mut().zip(x) {
            *y += wo * xv;
        }
    }
}

/// `x` with the lanes `keep` clears set to `0.0` (`keep`: all ones for a lane inside the input,
/// zero for one in the padding).
#[inline(always)]
pub(crate) fn masked<const L: usize>(x: &[f32; L], keep: &[u32; L]) -> [f32; L] {
    core::array::from_fn(|l| f32::from_bits(x[l].to_bits() & keep[l]))
}

/// `L` values of `x` from `start` on; a lane outside `x` reads zero (a lane the caller masks,
/// or a tail lane it does not store).
#[inline(always)]
pub(crate) fn load<const L: usize>(x: &[f32], start: isize) -> [f32; L] {
    if let Ok(s) = usize::try_from(start) {
        if let Some(Ok(v)) = x.get(s..s.wrapping_add(L)).map(<[f32; L]>::try_from) {
            return v;
        }
    }
    core::array::from_fn(|l| {
        let i = start.checked_add(l as isize).and_then(|i| usize::try_from(i).ok());
        i.and_then(|i| x.get(i)).copied().unwrap_or(0.0)
    })
}

/// One reduction step of a tile: the weight at `k` times the `L` inputs from `start` on,
/// masked by `keep[mask]` (no mask: an index past `keep`).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Step {
    /// Index of the step's weights (`[f32; OC]`) in the packed weights.
    pub k: usize,
    /// Where the lanes' inputs start in the channel.
    pub start: isize,
    /// Index of the lanes' mask, or past the masks for every lane.
    pub mask: usize,
}

impl Step {
    /// A step that every list starts filled with.
    pub(crate) const NONE: Self = Self { k: usize::MAX, start: 0, mask: usize::MAX };
}

/// The tile `acc` after `steps` over one input channel `x`, with packed weights `w`.
#[inline(always)]
pub(crate) fn run<const OC: usize, const L: usize>(
    mut acc: [[f32; L]; OC],
    x: &[f32],
    w: &[[f32; OC]],
    steps: &[Step],
    keep: &[[u32; L]],
) -> [[f32; L]; OC] {
    for st in steps {
        let Some(wv) = w.get(st.k) else { continue };
        let mut xv = load::<L>(x, st.start);
        if let Some(m) = keep.get(st.mask) {
            xv = masked(&xv, m);
        }
        outer(&mut acc, wv, &xv);
    }
    acc
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zeros_leave_every_accumulator_but_negative_zero() {
        // (A NaN stays a NaN; its payload after an addition is unspecified in Rust, and Miri
        // picks one at random, so only the other values are compared bit for bit.)
        let special = [0.0f32, 1.5, -2.25, f32::MIN_POSITIVE, f32::INFINITY];
        for a in special.into_iter().chain([-0.0]) {
            assert_eq!((a + -0.0).to_bits(), a.to_bits(), "{a}");
        }
        for a in special {
            assert_eq!((a + 0.0).to_bits(), a.to_bits(), "{a}");
        }
        assert!((f32::NAN + 0.0).is_nan() && (f32::NAN + -0.0).is_nan());
        // The one exception, and why a bias of -0.0 takes the row kernel.
        assert_eq!((-0.0f32 + 0.0).to_bits(), 0.0f32.to_bits());
        assert!(!exact(Some(&[1.0, -0.0]), &[1.0]) && exact(Some(&[0.0]), &[1.0]));
        assert!(!exact(None, &[1.0, f32::INFINITY]) && !exact(None, &[f32::NAN]));
        let m = masked(&[1.0, f32::NAN, -2.0], &[u32::MAX, 0, 0]);
        assert_eq!(m.map(f32::to_bits), [1.0f32.to_bits(), 0, 0]);
    }

    #[test]
    fn load_zero_fills_outside() {
        let x = [1.0f32, 2.0, 3.0];
        assert_eq!(load::<4>(&x, -1), [0.0, 1.0, 2.0, 3.0]);
        assert_eq!(load::<2>(&x, 1), [2.0, 3.0]);
        assert_eq!(load::<2>(&x, 2), [3.0, 0.0]);
        assert_eq!(load::<2>(&x, isize::MAX - 1), [0.0, 0.0]);
    }
}
