//! Row primitives shared by the convolution kernels: `out[j] += w * src[stride * j + off]` with
//! the three boundary rules of `SPEC.md` section 3 (zeros, wrap-around, clamp is done by the
//! callers on the row index).
//!
//! Every kernel builds on these so that the inner loops are contiguous slices (the boundary
//! columns are peeled off once per row instead of being tested per element).

/// `out[j] += wt * src[stride * j + off]` for every `j < out.len()`, skipping the columns that
/// fall outside `src` (zero padding).
#[inline]
pub(crate) fn axpy_zero(out: &mut [f32], src: &[f32], wt: f32, stride: usize, off: isize) {
    let (lo, hi) = inside_range(out.len(), src.len(), stride, off);
    if lo >= hi {
        return;
    }
    let first = (stride * lo) as isize + off;
    let src = &src[first as usize..];
    for (o, &x) in out[lo..hi].iter_mut().zip(src.iter().step_by(stride)) {
        *o += wt * x;
    }
}

/// `out[j] += wt * src[(stride * j + off) mod n]` for every `j < out.len()`, `n = src.len()`
/// (circular padding).
///
/// Needs `|off| < n` and `stride * (out.len() - 1) + off < 2n`, i.e. at most one wrap on either
/// side, which every kernel here satisfies (`off` is a tap offset, at most the dilation).
#[inline]
pub(crate) fn axpy_wrap(out: &mut [f32], src: &[f32], wt: f32, stride: usize, off: isize) {
    let n = src.len() as isize;
    debug_assert!(off.abs() < n);
    debug_assert!(out.is_empty() || (stride * (out.len() - 1)) as isize + off < 2 * n);
    let (lo, hi) = inside_range(out.len(), src.len(), stride, off);
    // Columns left of the image: they wrap to the right end.
    for (j, o) in out[..lo].iter_mut().enumerate() {
        *o += wt * src[((stride * j) as isize + off + n) as usize];
    }
    if lo < hi {
        let first = (stride * lo) as isize + off;
        for (o, &x) in out[lo..hi].iter_mut().zip(src[first as usize..].iter().step_by(stride)) {
            *o += wt * x;
        }
    }
    // Columns right of the image: they wrap to the left end.
    for (j, o) in out[hi..].iter_mut().enumerate() {
        *o += wt * src[((stride * (hi + j)) as isize + off - n) as usize];
    }
}

/// The output columns `lo..hi` (`lo <= hi <= len`) whose source column `stride * j + off` lies
/// in `0..n`.
#[inline]
fn inside_range(len: usize, n: usize, stride: usize, off: isize) -> (usize, usize) {
    let lo = if off >= 0 { 0 } else { off.unsigned_abs().div_ceil(stride) };
    let room = n as isize - off; // columns j with stride * j < room are inside
    let hi = if room <= 0 { 0 } else { (room as usize).div_ceil(stride) };
    (lo.min(len), hi.min(len))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testutil::Rng;

    fn oracle(out: &mut [f32], src: &[f32], wt: f32, stride: usize, off: isize, wrap: bool) {
        let n = src.len() as isize;
        for (j, o) in out.iter_mut().enumerate() {
            let c = (stride * j) as isize + off;
            let c = if wrap { c.rem_euclid(n) } else { c };
            if (0..n).contains(&c) {
                *o += wt * src[c as usize];
            }
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn rows_match_oracle_on_random_cases() {
        let mut rng = Rng::new(7);
        for case in 0..2000 {
            let n = rng.range(1, 12);
            let stride = rng.range(1, 3);
            let len = rng.range(0, n.div_ceil(stride) + 1);
            let d = rng.range(0, n) as isize;
            let off = if rng.range(0, 2) == 0 { -d } else { d };
            let src = rng.vec(n, -1.0, 1.0);
            let base = rng.vec(len, -1.0, 1.0);
            let wt = rng.uniform(-1.0, 1.0);
            for wrap in [false, true] {
                if wrap && len > 0 && (stride * (len - 1)) as isize + off >= 2 * n as isize {
                    continue;
                }
                let mut got = base.clone();
                let mut want = base.clone();
                if wrap {
                    axpy_wrap(&mut got, &src, wt, stride, off);
                } else {
                    axpy_zero(&mut got, &src, wt, stride, off);
                }
                oracle(&mut want, &src, wt, stride, off, wrap);
                assert_eq!(got, want, "case {case}: n {n} s {stride} len {len} off {off} {wrap}");
            }
        }
    }
}
