//! [`super::Dot::Pairs`], the x86-64 flavour of the column dot products (`super` module docs):
//! the column widened to i16 after its gather, each weight row's products summed in
//! [`PAIR_LANES`] i32 lanes over chunks of as many values. LLVM (baseline SSE2) adds each pair
//! of lanes with one `pmaddwd`: the lanes are only ever summed together at the end, so it may
//! pair them (`../shared/KERNELS.md`). Integer sums are exact, so the result is the other
//! flavours' bit for bit; the values past the last whole chunk are summed one by one.

use super::{by_position, four_rows, rows4, Block};

/// The i32 lanes of one row's sum: the chunk of the reduction each step of the loop takes (two
/// SSE2 registers of `pmaddwd` results).
pub(super) const PAIR_LANES: usize = 16;

/// The shortest reduction this flavour takes (`super::for_k`): below it the plain i8 dots of
/// `Dot::Lanes`, four rows per loop, run fewer instructions than four single-row loops with
/// their setup and final sums.
pub(super) const MIN_K: usize = 64;

/// [`super::Dot::Pairs`]: as `lanes`, the column widened to i16 after its gather and the dots
/// [`dot4_pairs`] and [`dot1_pairs`].
pub(super) fn pairs<P: Fn(usize) -> usize, const N: usize>(
    b: &Block<'_, P>,
    out: &mut [i8],
    tile: &mut super::Tile,
    gather: &mut impl FnMut(usize, &mut [i8]),
) {
    let mut col = [0i8; N];
    let mut wide = [0i16; N];
    let col = col.get_mut(..b.k).unwrap_or_default();
    let wide = wide.get_mut(..b.k).unwrap_or_default();
    by_position(b, out, tile, |p, t, tile| {
        gather(p, col);
        for (w, &c) in wide.iter_mut().zip(col.iter()) {
            *w = i16::from(c);
        }
        let dot4 = |x: &[i16], w4: &[i8]| rows4(w4, b.k).map_or([0; 4], |rows| dot4_pairs(x, rows));
        four_rows(b, wide, (t, tile), dot4, dot1_pairs);
    });
}

/// `acc[i] += x[i] w[i]` over one chunk of [`PAIR_LANES`] (the loop LLVM turns into `pmaddwd`:
/// each lane's sums are only ever added up with the others at the end, so it may pair them).
#[inline(always)]
fn mac_lanes(acc: &mut [i32; PAIR_LANES], x: &[i16], w: &[i8]) {
    for ((a, &x), &w) in acc.iter_mut().zip(x).zip(w) {
        *a += i32::from(x) * i32::from(w);
    }
}

/// `sum x[i] w[i]`, one by one (the values past the last whole chunk of [`PAIR_LANES`]).
#[inline(always)]
fn dot_tail(x: &[i16], w: &[i8]) -> i32 {
    x.iter().zip(w).fold(0i32, |a, (&x, &w)| a + i32::from(x) * i32::from(w))
}

/// The chunks of [`PAIR_LANES`] values of a weight row.
#[inline(always)]
fn lane_chunks(w: &[i8]) -> core::slice::ChunksExact<'_, i8> {
    w.chunks_exact(PAIR_LANES)
}

/// `sum x[i] w[i]` in [`PAIR_LANES`] lanes.
#[inline(never)]
pub(super) fn dot1_pairs(x: &[i16], w: &[i8]) -> i32 {
    dot_lanes(x, w)
}

/// `sum x[i] w[i]` in [`PAIR_LANES`] lanes, inlined into its caller.
#[inline(always)]
fn dot_lanes(x: &[i16], w: &[i8]) -> i32 {
    let mut acc = [0i32; PAIR_LANES];
    for (x, w) in x.chunks_exact(PAIR_LANES).zip(lane_chunks(w)) {
        mac_lanes(&mut acc, x, w);
    }
    let done = x.len() - x.len() % PAIR_LANES;
    let tail = dot_tail(x.get(done..).unwrap_or_default(), w.get(done..).unwrap_or_default());
    acc.iter().sum::<i32>() + tail
}

/// `sum x[i] w_j[i]` for four rows `w_j`, row by row in [`PAIR_LANES`] lanes each. (Four
/// rows in one loop, four lane arrays side by side, vectorise without LTO but not under the
/// workspace's thin LTO, which leaves that loop scalar; one row per loop keeps `pmaddwd`.)
#[inline(never)]
pub(super) fn dot4_pairs(x: &[i16], w: [&[i8]; 4]) -> [i32; 4] {
    w.map(|w| dot_lanes(x, w))
}
