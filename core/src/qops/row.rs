//! Row primitives of the int8 kernels: `acc[j] += w * (src[first + stride * j] - z)` over a
//! tile of i32 accumulators, with the boundary rules of `SPEC.md` section 3 (zeros or
//! wrap-around along the row; clamps are done by the callers on the row index), and the output
//! tiling that keeps those accumulators on the stack.
//!
//! The kernels own no i32 buffer bigger than [`TILE`] accumulators: an output row longer than
//! that is processed in column chunks, and short 3D rows (Z = 1 .. 8) are batched several per
//! tile ([`tiles3`]) so the per-row overhead stays small.

use super::requant::{requantize, Multiplier, Requant};

/// Accumulators per tile (1 KiB of stack). The 1x1 by rows runs its epilogue once a tile row:
/// 256 rather than 64 took 0.3 % (M7) and 0.8 % (M55) off the pass.
pub(super) const TILE: usize = 256;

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

/// Three taps along a line, `a[j] += w0 r0[j] + w1 r1[j] + w2 r2[j]` over the shortest of the
/// four slices (the rows: one centred, padded input line at three offsets), the inner loop of
/// the 3D planes (`conv3d::planes`, the y taps) and of the polar depthwise conv (the azimuth
/// taps). On the cores of the packed dot (the Cortex-M7) out of line and in chunks of four
/// over the slices cut to one length: inlined into the kernels' loops, or as one zip of the
/// four slices, LLVM reloaded the weights from the stack and re-derived the three row
/// addresses for every value (49 instructions per 4 values against 38 in the planes).
/// Elsewhere the plain zipped loop, inlined, which Helium vectorises (the chunked one it does
/// not: +10 % on the Cortex-M55).
#[cfg_attr(o3n_dot_packed, inline(never))]
#[cfg_attr(not(o3n_dot_packed), inline(always))]
pub(super) fn three_taps(a_line: &mut [i32], rows: [&[i16]; 3], w: [i32; 3]) {
    three_taps_in::<{ cfg!(o3n_dot_packed) }>(a_line, rows, w);
}

/// [`three_taps`] out of line on every core: the polar depthwise conv's call. Inlined there,
/// Helium's loop lost its tail predication (a `vpst` before every load and store, 16
/// instructions per 4 values against 10).
#[inline(never)]
pub(super) fn three_taps_outlined(a_line: &mut [i32], rows: [&[i16]; 3], w: [i32; 3]) {
    three_taps_in::<{ cfg!(o3n_dot_packed) }>(a_line, rows, w);
}

/// [`three_taps`], in chunks when `CHUNKED` (the same sums either way; a test compares the two).
#[inline(always)]
fn three_taps_in<const CHUNKED: bool>(
    a_line: &mut [i32],
    [r0, r1, r2]: [&[i16]; 3],
    [w0, w1, w2]: [i32; 3],
) {
    // The accumulator first: three multiply-accumulates (summing the products first took a
    // multiply and an add more per value on the Cortex-M7; integer sums in any order).
    let tap = |a: &mut i32, v0: i16, v1: i16, v2: i16| {
        *a = *a + w0 * i32::from(v0) + w1 * i32::from(v1) + w2 * i32::from(v2);
    };
    if !CHUNKED {
        for (((a, &v0), &v1), &v2) in a_line.iter_mut().zip(r0).zip(r1).zip(r2) {
            tap(a, v0, v1, v2);
        }
        return;
    }
    let n = a_line.len().min(r0.len()).min(r1.len()).min(r2.len());
    let (Some(a_line), Some(r0), Some(r1), Some(r2)) =
        (a_line.get_mut(..n), r0.get(..n), r1.get(..n), r2.get(..n))
    else {
        return;
    };
    let mut ca = a_line.chunks_exact_mut(4);
    let (mut c0, mut c1, mut c2) = (r0.chunks_exact(4), r1.chunks_exact(4), r2.chunks_exact(4));
    for (((a, v0), v1), v2) in (&mut ca).zip(&mut c0).zip(&mut c1).zip(&mut c2) {
        for (((a, &v0), &v1), &v2) in a.iter_mut().zip(v0).zip(v1).zip(v2) {
            tap(a, v0, v1, v2);
        }
    }
    let tail = ca.into_remainder().iter_mut().zip(c0.remainder()).zip(c1.remainder());
    for (((a, &v0), &v1), &v2) in tail.zip(c2.remainder()) {
        tap(a, v0, v1, v2);
    }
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
    fn three_taps_chunked_matches_plain() {
        // Lines of every length up to 41 (whole chunks, tails), rows of unequal lengths (the
        // shortest slice bounds both), centred int8 values and weights at their extremes.
        let mut rng = Rng::new(77);
        for n in 0..42 {
            let (l0, l1) = (n + rng.range(0, 3), n + rng.range(0, 3));
            let mut row =
                |len: usize| -> Vec<i16> { (0..len).map(|_| rng.int(-255, 255) as i16).collect() };
            let rows = [row(l0), row(l1), row(n)];
            let w = [rng.int(-128, 127) as i32, -128, 127];
            let acc: Vec<i32> =
                (0..n + rng.range(0, 3)).map(|_| rng.int(-1 << 24, 1 << 24) as i32).collect();
            let (mut want, mut got) = (acc.clone(), acc);
            three_taps_in::<false>(&mut want, [&rows[0], &rows[1], &rows[2]], w);
            three_taps_in::<true>(&mut got, [&rows[0], &rows[1], &rows[2]], w);
            assert_eq!(got, want, "n = {n}");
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
