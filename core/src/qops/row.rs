//! Row primitives of the int8 kernels: `acc[j] += w * (src[first + stride * j] - z)` over a
//! tile of i32 accumulators, with the boundary rules of `SPEC.md` section 3 (zeros or
//! wrap-around along the row; clamps are done by the callers on the row index), and the output
//! tiling that keeps those accumulators on the stack.
//!
//! The kernels own no i32 buffer bigger than [`TILE`] accumulators: an output row longer than
//! that is processed in column chunks, and short 3D rows (Z = 1 .. 8) are batched several per
//! tile ([`tiles3`]) so the per-row overhead stays small.

use super::requant::{requantize, Multiplier, Requant};

/// Accumulators per tile (256 bytes of stack).
pub(super) const TILE: usize = 64;

/// `acc[j] += w * (src[first + stride * j] - z)` for every `j < acc.len()`, skipping the
/// columns outside `src` (zero padding: a padded input is real 0, `q = z`).
#[inline]
pub(super) fn mac_zero(acc: &mut [i32], src: &[i8], z: i32, w: i32, stride: usize, first: isize) {
    if stride == 0 {
        return;
    }
    let (lo, hi) = inside_range(acc.len(), src.len(), stride, first);
    if lo >= hi {
        return;
    }
    let start = (first + (stride * lo) as isize) as usize;
    let inside = src.get(start..).unwrap_or_default().iter().step_by(stride);
    for (a, &x) in acc.iter_mut().take(hi).skip(lo).zip(inside) {
        *a += w * (i32::from(x) - z);
    }
}

/// `acc[j] += w * (src[(first + stride * j) mod n] - z)` for every `j < acc.len()`,
/// `n = src.len()` (circular padding).
///
/// Needs `-n <= first` and `first + stride * (acc.len() - 1) < 2n`: at most one wrap on either
/// side, which every caller satisfies (the offset is a tap offset, at most the dilation).
#[inline]
pub(super) fn mac_wrap(acc: &mut [i32], src: &[i8], z: i32, w: i32, stride: usize, first: isize) {
    if stride == 0 {
        return;
    }
    let n = src.len() as isize;
    debug_assert!(first >= -n);
    debug_assert!(acc.is_empty() || first + ((stride * (acc.len() - 1)) as isize) < 2 * n);
    let (lo, hi) = inside_range(acc.len(), src.len(), stride, first);
    let tap = |at: isize| usize::try_from(at).ok().and_then(|i| src.get(i));
    let mac = |a: &mut i32, x: Option<&i8>| *a += x.map_or(0, |&x| w * (i32::from(x) - z));
    // Columns left of the row wrap to its right end.
    for (j, a) in acc.iter_mut().take(lo).enumerate() {
        mac(a, tap(first + (stride * j) as isize + n));
    }
    if lo < hi {
        let start = (first + (stride * lo) as isize) as usize;
        let inside = src.get(start..).unwrap_or_default().iter().step_by(stride);
        for (a, &x) in acc.iter_mut().take(hi).skip(lo).zip(inside) {
            *a += w * (i32::from(x) - z);
        }
    }
    // Columns right of the row wrap to its left end.
    for (j, a) in acc.iter_mut().skip(hi).enumerate() {
        mac(a, tap(first + (stride * (hi + j)) as isize - n));
    }
}

/// The accumulator indices `lo..hi` (`lo <= hi <= len`) whose source column
/// `first + stride * j` lies in `0..n`.
#[inline]
fn inside_range(len: usize, n: usize, stride: usize, first: isize) -> (usize, usize) {
    let lo = if first >= 0 { 0 } else { first.unsigned_abs().div_ceil(stride) };
    let room = n as isize - first; // indices j with stride * j < room are inside
    let hi = if room <= 0 { 0 } else { (room as usize).div_ceil(stride) };
    (lo.min(len), hi.min(len))
}

/// The output stage of one channel: its bias, multiplier, the zero point and the lower clamp.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) struct Stage {
    pub bias: i32,
    pub m: Multiplier,
    pub zero: i32,
    pub lo: i32,
}

impl Stage {
    /// Channel `o`'s stage of a layer.
    #[inline]
    pub fn of(rq: &Requant<'_>, bias: &[i32], o: usize) -> Self {
        let bias = bias.get(o).copied().unwrap_or(0);
        Self { bias, m: rq.multiplier(o), zero: rq.zero, lo: rq.floor() }
    }
}

/// Requantises a tile: `out[j] = requantize(sat(bias + acc[j]), m, zero, lo)`.
#[inline]
pub(super) fn finish(out: &mut [i8], acc: &[i32], st: Stage) {
    for (y, &a) in out.iter_mut().zip(acc) {
        *y = requantize(st.bias.saturating_add(a), st.m, st.zero, st.lo);
    }
}

/// A block of one output channel of an `[X, Y, Z]` volume: rows `(i, j0 .. j0 + jn)`, columns
/// `k0 .. k0 + kn` of each; its accumulators are laid out `[jn][kn]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) struct Tile3 {
    pub i: usize,
    pub j0: usize,
    pub jn: usize,
    pub k0: usize,
    pub kn: usize,
}

impl Tile3 {
    /// Accumulators of the block, `jn * kn <= TILE`.
    pub const fn len(&self) -> usize {
        self.jn * self.kn
    }

    /// Requantises the block's accumulators into the channel volume `out` (`X x Y x Z`).
    #[inline]
    pub fn finish(&self, out: &mut [i8], size: [usize; 3], acc: &[i32], st: Stage) {
        let [_, ny, nz] = size;
        for (jj, acc_row) in acc.chunks_exact(self.kn.max(1)).enumerate() {
            let at = (self.i * ny + self.j0 + jj) * nz + self.k0;
            if let Some(row) = out.get_mut(at..at + self.kn) {
                finish(row, acc_row, st);
            }
        }
    }
}

/// The blocks covering an `[X, Y, Z]` volume, x-major: whole Z rows, `TILE / Z` of them per
/// block, when `Z <= TILE`, else single rows cut into `TILE`-column chunks. Empty for an empty
/// volume.
pub(super) fn tiles3(size: [usize; 3]) -> impl Iterator<Item = Tile3> {
    let [nx, ny, nz] = size;
    // Not `clamp`: its min <= max check is a panic path the compiler keeps.
    let kn_max = if nz == 0 { 1 } else { nz.min(TILE) };
    let jn_max = (TILE / kn_max).min(ny).max(1);
    let empty = nx * ny * nz == 0;
    // `0, step, 2 step, .. < n` (as `step_by`, whose zero-step check the compiler cannot
    // drop: both steps are at least 1).
    let starts = |n: usize, step: usize| {
        core::iter::successors(Some(0usize), move |&k| Some(k + step)).take_while(move |&k| k < n)
    };
    (0..if empty { 0 } else { nx }).flat_map(move |i| {
        starts(ny, jn_max).flat_map(move |j0| {
            starts(nz, kn_max).map(move |k0| Tile3 {
                i,
                j0,
                jn: jn_max.min(ny - j0),
                k0,
                kn: kn_max.min(nz - k0),
            })
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::qops::testutil::*;

    fn oracle(
        acc: &mut [i32],
        src: &[i8],
        z: i32,
        w: i32,
        stride: usize,
        first: isize,
        wrap: bool,
    ) {
        let n = src.len() as isize;
        for (j, a) in acc.iter_mut().enumerate() {
            let c = first + (stride * j) as isize;
            let c = if wrap { c.rem_euclid(n) } else { c };
            if (0..n).contains(&c) {
                *a += w * (i32::from(src[c as usize]) - z);
            }
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn rows_match_oracle_on_random_cases() {
        let mut rng = Rng::new(11);
        for case in 0..5000 {
            let n = rng.range(1, 14);
            let stride = rng.range(1, 3);
            let len = rng.range(0, n.div_ceil(stride) + 3);
            let first = rng.int(-(n as i64), n as i64) as isize;
            let src = rng.i8s(n);
            let base: Vec<i32> = (0..len).map(|_| rng.int(-1000, 1000) as i32).collect();
            let (z, w) = (rng.zero(), rng.int(-128, 127) as i32);
            for wrap in [false, true] {
                if wrap && len > 0 && first + ((stride * (len - 1)) as isize) >= 2 * n as isize {
                    continue;
                }
                let mut got = base.clone();
                let mut want = base.clone();
                if wrap {
                    mac_wrap(&mut got, &src, z, w, stride, first);
                } else {
                    mac_zero(&mut got, &src, z, w, stride, first);
                }
                oracle(&mut want, &src, z, w, stride, first, wrap);
                assert_eq!(
                    got, want,
                    "case {case}: n {n} s {stride} len {len} first {first} {wrap}"
                );
            }
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn tiles_cover_every_voxel_once() {
        let mut rng = Rng::new(12);
        let mut sizes = vec![[0, 3, 3], [3, 0, 3], [3, 3, 0], [1, 1, 1], [2, 3, 200], [16, 16, 2]];
        sizes.extend((0..200).map(|_| [rng.range(1, 6), rng.range(1, 40), rng.range(1, 150)]));
        for size in sizes {
            let mut hits = vec![0u8; size[0] * size[1] * size[2]];
            for t in tiles3(size) {
                assert!(t.len() <= TILE && t.len() > 0, "{size:?} {t:?}");
                for jj in 0..t.jn {
                    for kk in 0..t.kn {
                        hits[(t.i * size[1] + t.j0 + jj) * size[2] + t.k0 + kk] += 1;
                    }
                }
            }
            assert!(hits.iter().all(|&h| h == 1), "{size:?}");
        }
    }
}
