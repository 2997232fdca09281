//! The fast path of the conv-like int8 kernels: per output position an im2col column, then a
//! dot product of that column with every output channel's weight row.
//!
//! The activations stay channel-first and the weights stay as the blob stores them
//! (`[cout, cin_g, taps]`): a weight row is already contiguous along the reduction
//! `K = cin_g x taps`, so the column is gathered in the same `(channel, tap)` order and both
//! operands of the dot are contiguous. Nothing is reordered or packed in flash.
//!
//! # Arithmetic (the same bits as the row kernels)
//! A tap in the padding is gathered as the input zero point `zx`, and the zero point is folded
//! out of the reduction: `sum_k w_k (x_k - zx) = sum_k w_k x_k - zx sum_k w_k`, with
//! `sum_k w_k` computed once per output channel and call. Both sides are exact integers
//! (`K <= K_MAX`, `|x w| <= 2^14`: no i32 overflow), so the sum equals the row kernels' tap
//! sum over the taps inside the input, whatever the order. The bias is then added with
//! saturation and the result requantised exactly as [`super::requantize`] does.
//!
//! # Three dot products
//! - [`Dot::Lanes`] (Cortex-M55 with Helium, the other targets): a plain `i8 x i8 -> i32` sum
//!   over the contiguous column, four output channels at a time. LLVM makes it one
//!   `vmlava.s8` per 16 multiply-adds and channel on the M55 (`../shared/KERNELS.md`).
//! - `Dot::Pairs` (x86-64, baseline SSE2; `columns/pairs.rs`): the column widened to i16 once
//!   per position, each weight row's products summed in 16 i32 lanes over chunks of as many
//!   values (four rows at a time). LLVM reduces each pair of lanes with one `pmaddwd` (eight
//!   multiply-adds per instruction, the int8 weights sign-extended on the way); the plain i8
//!   loop of [`Dot::Lanes`] widens to `pmullw` and `punpck` instead. The values past the last
//!   whole chunk are summed one by one. Only x86-64 builds (and the tests) compile it.
//! - [`Dot::Packed`] (Cortex-M7 and the other cores without Helium): two output positions'
//!   columns packed in one i32 word, `a + b * 2^23`, multiplied by each int8 weight into an i64
//!   accumulator: one `smlal` does two multiply-adds. The low field is exact while its partial
//!   sum stays within `[-2^22, 2^22)`: at most [`PACK_RUN`] = 255 terms of magnitude at most
//!   `2^14` (`255 * 2^14 < 2^22` for any int8 weight and input), so the reduction is split in
//!   runs of 255, each run's two fields taken apart (sign-extend the low 23 bits, the rest
//!   shifted down) before the next.
//!
//! Which one the firmware uses is chosen at build time (`core/build.rs`: the packed one on an
//! Arm target without Helium); both are portable Rust and tested against the row kernels on
//! the host.

use super::requant::{Folded, Multiplier, Requant, Requantizer};

/// Longest reduction (`cin_g x taps`) of the fast path; a longer layer runs the row kernel.
pub(super) const K_MAX: usize = 768;

/// Most taps per input channel of the fast path (3 x 3 x 3, or a pool window of 8).
pub(super) const T_MAX: usize = 27;

/// Output channels per pass over the positions (their epilogue table lives on the stack). A
/// wider layer gathers its columns once per block of this many channels.
const C_BLOCK: usize = 32;

/// The column buffers' length for the layers of `K` up to this (most of the pass's).
const SMALL_K: usize = 256;

/// Terms of one packed run: `255 * 2^14 < 2^22`, the low field cannot reach its neighbour.
pub(super) const PACK_RUN: usize = 255;

/// The dot-product flavour (module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Dot {
    /// Plain contiguous i8 dot products, four channels at a time.
    Lanes,
    /// Two positions packed per i32 word, `smlal` into i64.
    Packed,
    /// The column in i16, 16 lanes per row (`pmaddwd`), four channels at a time.
    /// Built on x86-64 and in the tests only: the other targets compile exactly the two
    /// flavours above.
    #[cfg(any(o3n_dot_pairs, test))]
    Pairs,
}

impl Dot {
    /// Every flavour (the tests run each on the host).
    #[cfg(test)]
    pub(super) const ALL: [Dot; 3] = [Dot::Lanes, Dot::Packed, Dot::Pairs];
}

/// The flavour of this build (`core/build.rs`).
pub(super) const DOT: Dot = if cfg!(o3n_dot_packed) {
    Dot::Packed
} else if cfg!(o3n_dot_pairs) {
    PAIRS
} else {
    Dot::Lanes
};

/// [`Dot::Pairs`] where it is built (`cfg(o3n_dot_pairs)`, the only builds that pick it).
#[cfg(o3n_dot_pairs)]
const PAIRS: Dot = Dot::Pairs;
/// Elsewhere [`DOT`] never reads this stand-in: `Dot::Pairs` is not compiled there.
#[cfg(not(o3n_dot_pairs))]
const PAIRS: Dot = Dot::Lanes;

#[cfg(any(o3n_dot_pairs, test))]
mod pairs;
#[cfg(any(o3n_dot_pairs, test))]
use pairs::{dot4_pairs, pairs};

/// A layer as the fast path sees it: `cout` weight rows of `k` values, the bias, the output
/// stage, the input's zero point.
#[derive(Clone, Copy, Debug)]
pub(super) struct Layer<'a> {
    /// `[cout, k]`.
    pub weight: &'a [i8],
    /// `cout`.
    pub bias: &'a [i32],
    /// `cout` multipliers, the output zero point and ReLU.
    pub rq: Requant<'a>,
    /// The input's zero point (also the value of a padded tap).
    pub zx: i32,
}

/// Where the `taps` values of one input channel's part of a column come from: offsets into
/// that channel's data, one per tap, `usize::MAX` for a tap in the padding (gathered as the
/// zero point).
pub(super) const PAD: usize = usize::MAX;

/// `(a / b, a mod b)`, `(0, 0)` for `b = 0` (no division panic for the compiler to keep).
#[inline(always)]
pub(super) fn div_rem(a: usize, b: usize) -> (usize, usize) {
    (a.checked_div(b).unwrap_or(0), a.checked_rem(b).unwrap_or(0))
}

/// One output channel's epilogue: `zx * sum(w)`, the bias and the multiplier, and the three
/// folded into one [`Folded`] stage where that gives the same bits (every channel of the
/// `tiny` model's layers but a left-shifting one).
#[derive(Clone, Copy, Debug)]
struct Chan {
    zsum: i32,
    bias: i32,
    q: Requantizer,
    fold: Option<Folded>,
}

impl Chan {
    const NONE: Self =
        Self { zsum: 0, bias: 0, q: Requantizer::new(Multiplier::ZERO, 0, -128), fold: None };

    /// The epilogue of one output from its raw dot product `sum w x`.
    #[inline(always)]
    fn output(&self, dot: i32) -> i8 {
        self.q.apply(self.bias.saturating_add(dot.wrapping_sub(self.zsum)))
    }
}

/// The input side of a layer on the fast path.
#[derive(Clone, Copy, Debug)]
pub(super) struct Columns<'a> {
    /// The input channels the layer's (group's) columns read, `cin_g x in_vol`.
    pub input: &'a [i8],
    /// Values per input channel.
    pub in_vol: usize,
    /// Taps per input channel and column.
    pub taps: usize,
    /// Output positions.
    pub npos: usize,
}

/// Runs a conv-like layer on the fast path with the dot flavour `dot` ([`DOT`] in the
/// kernels, both in the tests):
/// `out[o * npos + p] = requant(sat(bias[o] + sum_k w[o, k] (col_p[k] - zx)))`, where column
/// `col_p` is, for each of the `cin_g` channels of `cols.input`, the values at the `taps`
/// offsets `offsets(p, ..)` writes ([`PAD`] for the zero point). `offsets` returns `true` only
/// where every tap is inside and the taps come in runs of three consecutive offsets (`o, o + 1,
/// o + 2`, a 3-tap z kernel of dilation 1): such a column is gathered a run at a time.
///
/// Returns `false`, writing nothing, when the layer is outside the fast path (`k = cin_g taps`
/// of 0 or above [`K_MAX`], `taps` above [`T_MAX`]) or the slice lengths do not match
/// (`weight` `cout k`, `bias` `cout`, `rq` `cout` pairs, `input` `cin_g in_vol`, `output`
/// `cout npos`): the caller then runs its row kernel, whose release-build behaviour on bad
/// lengths is the contract.
pub(super) fn run(
    dot: Dot,
    layer: Layer<'_>,
    Columns { input, in_vol, taps, npos }: Columns<'_>,
    output: &mut [i8],
    mut offsets: impl FnMut(usize, &mut [usize]) -> bool,
) -> bool {
    let cin_g = input.len().checked_div(in_vol).unwrap_or(0);
    let k = cin_g * taps;
    if taps > T_MAX || cin_g * in_vol != input.len() || output.len() != layer.bias.len() * npos {
        return false;
    }
    let zx = layer.zx;
    let zx8 = zx.clamp(-128, 127) as i8;
    // (One offsets buffer for every position: `offsets` writes all `taps` of it each time.)
    let mut offs = [PAD; T_MAX];
    let gather = |p: usize, col: &mut [i8]| {
        let offs = offs.get_mut(..taps).unwrap_or_default();
        let parts = col.chunks_exact_mut(taps.max(1)).zip(input.chunks_exact(in_vol.max(1)));
        if offsets(p, offs) && taps % 3 == 0 {
            // Every tap inside, in runs of three consecutive values: one range check a run.
            for (part, x) in parts {
                for (c3, o3) in part.chunks_exact_mut(3).zip(offs.chunks_exact(3)) {
                    let at = o3.first().copied().unwrap_or(PAD);
                    if let (Some(&[v0, v1, v2]), [c0, c1, c2]) = (x.get(at..at.wrapping_add(3)), c3)
                    {
                        (*c0, *c1, *c2) = (v0, v1, v2);
                    }
                }
            }
            return;
        }
        for (part, x) in parts {
            for (c, &off) in part.iter_mut().zip(offs.iter()) {
                *c = x.get(off).copied().unwrap_or(zx8);
            }
        }
    };
    let zsum = |w: &[i8]| zx.wrapping_mul(w.iter().map(|&w| i32::from(w)).sum::<i32>());
    let shape = Shape { k, npos, stride: npos, span: npos };
    run_gather(dot, layer, shape, output, zsum, gather, |p| p)
}

/// The geometry of [`run_gather`]: the reduction length, the positions and the distance between
/// two output channels' values in the output.
#[derive(Clone, Copy, Debug)]
pub(super) struct Shape {
    /// Reduction length `K`.
    pub k: usize,
    /// Output positions.
    pub npos: usize,
    /// Output channel `o`'s position `p` is at `o * stride + place(p)`.
    pub stride: usize,
    /// `place(p) < span`: channel-first, one output channel's part of the output
    /// (`span <= stride`); position-major (`stride = 1`, `place(p) = p cout`), the extent of
    /// channel 0's values, `(npos - 1) cout + 1`.
    pub span: usize,
}

/// The engine under [`run`], with the column given by `gather(p, col)` (`K` values, padded taps
/// at their part's zero point) and the zero-point fold by `zsum(w_row)` (`sum_k w_k z_k`, the
/// zero point of each tap's part):
/// `out[o * stride + place(p)] = requant(sat(bias[o] + sum_k w[o, k] col_p[k] - zsum(w[o])))`.
///
/// `false`, writing nothing, when `K` is 0 or above [`K_MAX`], `npos` is 0, or the lengths do
/// not match (`weight` `cout K`, `bias` `cout`, `rq` `cout` pairs, `output`
/// `(cout - 1) stride + span`). Keeping the channels' values apart is `place`'s part (a write
/// outside `output` is skipped, never a panic).
pub(super) fn run_gather(
    dot: Dot,
    layer: Layer<'_>,
    Shape { k, npos, stride, span }: Shape,
    output: &mut [i8],
    zsum: impl Fn(&[i8]) -> i32,
    mut gather: impl FnMut(usize, &mut [i8]),
    place: impl Fn(usize) -> usize,
) -> bool {
    let cout = layer.bias.len();
    let fits = k > 0
        && k <= K_MAX
        && npos > 0
        && cout > 0
        && layer.weight.len() == cout * k
        && layer.rq.mult.len() == 2 * cout
        && output.len() == (cout - 1) * stride + span;
    if !fits {
        return false;
    }
    let dot = for_k(dot, k);
    let (zero, lo) = (layer.rq.zero, layer.rq.floor());
    // Positions `step` apart in the output (channel-first: 1; position-major: cout).
    let step = if npos > 1 { place(1) } else { 1 };
    let strided = (0..npos).all(|p| place(p) == p * step);
    let dense = span <= stride && strided && step == 1;
    let step = (strided && step > 0).then_some(step);
    // One tile for every block: a block writes each sum it flushes (zeroing 8 KiB a block
    // cost the wide layers as much as their small batches' dots).
    let mut tile: Tile = [[0; TILE_POS]; C_BLOCK];
    for (b, w_blk) in layer.weight.chunks(C_BLOCK * k).enumerate() {
        let o0 = b * C_BLOCK;
        let mut chans = [Chan::NONE; C_BLOCK];
        // (k > 0 above; floored so that the compiler sees it too.)
        for (j, (ch, w_o)) in chans.iter_mut().zip(w_blk.chunks_exact(k.max(1))).enumerate() {
            ch.zsum = zsum(w_o);
            ch.bias = layer.bias.get(o0 + j).copied().unwrap_or(0);
            ch.q = Requantizer::new(layer.rq.multiplier(o0 + j), zero, lo);
            ch.fold = ch.q.folded(ch.bias, ch.zsum);
        }
        let chans = chans.get(..w_blk.len() / k).unwrap_or_default();
        let ctx = Block { k, npos, stride, o0, w: w_blk, chans, place: &place, dense, step };
        // The column buffers sized to the layer's K (zeroing K_MAX bytes per call would cost
        // more than a small layer's dots).
        match (dot, k) {
            (Dot::Lanes, 0..=SMALL_K) => lanes::<_, SMALL_K>(&ctx, output, &mut tile, &mut gather),
            (Dot::Lanes, _) => lanes::<_, K_MAX>(&ctx, output, &mut tile, &mut gather),
            (Dot::Packed, 0..=PACK_RUN) => packed4(&ctx, output, &mut tile, &mut gather),
            (Dot::Packed, 0..=SMALL_K) => {
                packed::<_, SMALL_K>(&ctx, output, &mut tile, &mut gather)
            }
            (Dot::Packed, _) => packed::<_, K_MAX>(&ctx, output, &mut tile, &mut gather),
            #[cfg(any(o3n_dot_pairs, test))]
            (Dot::Pairs, 0..=SMALL_K) => pairs::<_, SMALL_K>(&ctx, output, &mut tile, &mut gather),
            #[cfg(any(o3n_dot_pairs, test))]
            (Dot::Pairs, _) => pairs::<_, K_MAX>(&ctx, output, &mut tile, &mut gather),
        }
    }
    true
}

/// The flavour a layer of reduction length `k` runs in: `dot`, but `Dot::Pairs` hands the
/// layers shorter than `pairs::MIN_K` to [`Dot::Lanes`] (its per-row setup and final sum of
/// the lanes cost more than its `pmaddwd` saves there).
#[inline(always)]
fn for_k(dot: Dot, k: usize) -> Dot {
    #[cfg(any(o3n_dot_pairs, test))]
    if dot == Dot::Pairs && k < pairs::MIN_K {
        return Dot::Lanes;
    }
    let _ = k;
    dot
}

/// One block of output channels.
struct Block<'a, P> {
    k: usize,
    npos: usize,
    stride: usize,
    /// The block's first output channel.
    o0: usize,
    /// `[chans.len(), k]`.
    w: &'a [i8],
    chans: &'a [Chan],
    place: &'a P,
    /// `place` is the identity on `0..npos`: a channel's tile row is one output slice.
    dense: bool,
    /// `place(p) = p step` on `0..npos`: a channel's tile row is every `step`-th value.
    step: Option<usize>,
}

impl<P: Fn(usize) -> usize> Block<'_, P> {
    /// Requantises the raw dot products of the tile's first `n` positions (from position `p0`)
    /// into the output, channel by channel: one channel's constants stay in registers over
    /// its row of the tile (its [`Folded`] stage where it has one, else the lean epilogue of
    /// [`Requantizer::apply_row`]; the row written as one slice where `place` is the identity).
    #[inline(always)]
    fn flush(&self, out: &mut [i8], p0: usize, n: usize, tile: &Tile) {
        if !self.dense && self.step.is_none() {
            return self.flush_scattered(out, p0, n, tile);
        }
        // (The staging row of the strided flush zeroed once a tile, not once a channel.)
        let mut staging = [0i8; TILE_POS];
        for (o, (ch, row)) in self.chans.iter().zip(tile.iter()).enumerate() {
            let ch = *ch;
            let row = row.get(..n).unwrap_or_default();
            let base = (self.o0 + o) * self.stride;
            if let (false, Some(s)) = (self.dense, self.step) {
                // Every s-th value from the tile's first position on (s >= 1: floored so that
                // the compiler sees it too, as step_by panics on 0).
                let dst = out.get_mut(base + p0 * s..).unwrap_or_default();
                match ch.fold {
                    // (The shift a constant of the strided loop: -0.5 % on the Cortex-M7,
                    // +0.3 % on the Cortex-M55 against staging.)
                    Some(f) if cfg!(o3n_dot_packed) => f.apply_strided(row, dst, s),
                    Some(f) => {
                        // The dense epilogue into a staging row, then the strided copy: inlined
                        // into the strided loop, the stage's constants spilled (18 instructions
                        // an output on the Cortex-M55 against 12 so).
                        let staged = staging.get_mut(..row.len()).unwrap_or_default();
                        f.apply_slice(row, staged);
                        let dst = dst.iter_mut().step_by(s.max(1));
                        dst.zip(staged.iter()).for_each(|(y, &v)| *y = v);
                    }
                    None => {
                        let dst = dst.iter_mut().step_by(s.max(1));
                        dst.zip(row).for_each(|(y, &dot)| *y = ch.output(dot));
                    }
                }
                continue;
            }
            let dense = if self.dense { out.get_mut(base + p0..base + p0 + n) } else { None };
            match (dense, ch.fold) {
                (Some(dst), Some(f)) => f.apply_slice(row, dst),
                (None, Some(f)) => {
                    for (t, &dot) in row.iter().enumerate() {
                        if let Some(y) = out.get_mut(base + (self.place)(p0 + t)) {
                            *y = f.apply(dot);
                        }
                    }
                }
                (Some(dst), None) => {
                    let sums = row.iter().map(|&dot| dot.wrapping_sub(ch.zsum));
                    ch.q.apply_row(ch.bias, sums, dst);
                }
                (None, None) => {
                    for (t, &dot) in row.iter().enumerate() {
                        if let Some(y) = out.get_mut(base + (self.place)(p0 + t)) {
                            *y = ch.output(dot);
                        }
                    }
                }
            }
        }
    }

    /// [`Block::flush`] for a `place` that is neither the identity nor a step (the transposed
    /// conv's parity classes): the tile's places worked out once for all its channels (two
    /// divisions a position there).
    #[inline(never)]
    fn flush_scattered(&self, out: &mut [i8], p0: usize, n: usize, tile: &Tile) {
        let mut at = [0usize; TILE_POS];
        for (t, a) in at.iter_mut().enumerate().take(n) {
            *a = (self.place)(p0 + t);
        }
        let at = at.get(..n).unwrap_or_default();
        let mut staging = [0i8; TILE_POS];
        for (o, (ch, row)) in self.chans.iter().zip(tile.iter()).enumerate() {
            let base = (self.o0 + o) * self.stride;
            let dsts = row.iter().zip(at);
            match ch.fold {
                Some(f) => {
                    // The dense epilogue into a staging row, then the scattered copy (as the
                    // strided flush on the Cortex-M55; here on both boards: -0.1 %).
                    let staged = staging.get_mut(..n).unwrap_or_default();
                    f.apply_slice(row.get(..n).unwrap_or_default(), staged);
                    for (&v, &a) in staged.iter().zip(at) {
                        if let Some(y) = out.get_mut(base + a) {
                            *y = v;
                        }
                    }
                }
                None => dsts.for_each(|(&dot, &a)| {
                    if let Some(y) = out.get_mut(base + a) {
                        *y = ch.output(dot);
                    }
                }),
            }
        }
    }
}

/// Positions per tile of raw dot products (even: the packed dot fills two at a time). Each
/// channel's epilogue runs once a tile: 64 rather than 16 positions took 1.1 % (M7) and 1.7 %
/// (M55) off the pass for 6 KiB more stack (the high-water mark 52 KiB of 64 on the M7).
const TILE_POS: usize = 64;

/// One block's raw dot products over a tile of positions, `[channel][position]` (8 KiB).
type Tile = [[i32; TILE_POS]; C_BLOCK];

/// Stores `v` at `tile[o][t]` (nothing outside the tile).
#[inline(always)]
fn put(tile: &mut Tile, o: usize, t: usize, v: i32) {
    if let Some(a) = tile.get_mut(o).and_then(|row| row.get_mut(t)) {
        *a = v;
    }
}

/// Four weight rows of `k` from a `4 k` chunk.
#[inline(always)]
fn rows4(w4: &[i8], k: usize) -> Option<[&[i8]; 4]> {
    let (w0, r) = w4.split_at_checked(k)?;
    let (w1, r) = r.split_at_checked(k)?;
    let (w2, w3) = r.split_at_checked(k)?;
    Some([w0, w1, w2, w3])
}

/// [`Dot::Lanes`]: one column per position, four channels per pass over it; the raw sums of
/// [`TILE_POS`] positions, then their epilogue.
fn lanes<P: Fn(usize) -> usize, const N: usize>(
    b: &Block<'_, P>,
    out: &mut [i8],
    tile: &mut Tile,
    gather: &mut impl FnMut(usize, &mut [i8]),
) {
    let mut col = [0i8; N];
    let col = col.get_mut(..b.k).unwrap_or_default();
    by_position(b, out, tile, |p, t, tile| {
        gather(p, col);
        lanes_column(b.w, col, (t, tile));
    });
}

/// One column `x` against every row of `w` (`k = x.len()` values each) into column `t` of the
/// tile, four rows at a time ([`dot4_block`]). Out of line on Helium with the dots inlined: one
/// call a position instead of one per four rows (about 30 instructions of call and setup each,
/// against 10 a loop iteration of 64 multiply-adds). Inlined into the conv loops, LLVM lost the
/// dot loop's tail predication and built each iteration's lane mask on the stack (45
/// instructions per 64 multiply-adds).
#[cfg_attr(not(o3n_dot_packed), inline(never))]
#[cfg_attr(o3n_dot_packed, inline(always))]
fn lanes_column(w: &[i8], x: &[i8], (t, tile): (usize, &mut Tile)) {
    let k = x.len();
    let mut quads = w.chunks_exact((4 * k).max(1));
    let mut tile_rows = tile.chunks_exact_mut(4);
    for (w4, rows) in (&mut quads).zip(&mut tile_rows) {
        for (row, s) in rows.iter_mut().zip(dot4_block(x, w4)) {
            if let Some(a) = row.get_mut(t) {
                *a = s;
            }
        }
    }
    let o = w.len().checked_div(4 * k).unwrap_or(0) * 4;
    for (j, w_o) in quads.remainder().chunks_exact(k.max(1)).enumerate() {
        put(tile, o + j, t, dot1(x, w_o));
    }
}

/// The tile loop of the flavours with one column per position ([`Dot::Lanes`], `Dot::Pairs`):
/// `position(p, t, tile)` fills column `t` of the tile with position `p`'s raw sums, then the
/// tile's epilogue.
#[inline(always)]
fn by_position<P: Fn(usize) -> usize>(
    b: &Block<'_, P>,
    out: &mut [i8],
    tile: &mut Tile,
    mut position: impl FnMut(usize, usize, &mut Tile),
) {
    let mut p0 = 0;
    while p0 < b.npos {
        let n = TILE_POS.min(b.npos - p0);
        for t in 0..n {
            position(p0 + t, t, tile);
        }
        b.flush(out, p0, n, tile);
        p0 += n;
    }
}

/// One column `x` against every weight row of the block, four rows at a time by `dot4` and the
/// rest one by one by `dot1`, into column `t` of the tile.
#[cfg(any(o3n_dot_pairs, test))]
#[inline(always)]
fn four_rows<P, X: ?Sized>(
    b: &Block<'_, P>,
    x: &X,
    (t, tile): (usize, &mut Tile),
    dot4: impl Fn(&X, &[i8]) -> [i32; 4],
    dot1: impl Fn(&X, &[i8]) -> i32,
) {
    let mut quads = b.w.chunks_exact((4 * b.k).max(1));
    let mut o = 0;
    for w4 in &mut quads {
        for (j, s) in dot4(x, w4).into_iter().enumerate() {
            put(tile, o + j, t, s);
        }
        o += 4;
    }
    for w_o in quads.remainder().chunks_exact(b.k.max(1)) {
        put(tile, o, t, dot1(x, w_o));
        o += 1;
    }
}

/// `sum x[i] w[i]`.
#[inline(always)]
pub(super) fn dot1(x: &[i8], w: &[i8]) -> i32 {
    x.iter().zip(w).fold(0i32, |a, (&x, &w)| a + i32::from(x) * i32::from(w))
}

/// [`dot4`] of the four rows of `w4` (`4 k` values, `k = x.len()`; zeros when shorter): the
/// rows' common length is `k`, which the loop's trip count then is.
#[inline(always)]
pub(super) fn dot4_block(x: &[i8], w4: &[i8]) -> [i32; 4] {
    let k = x.len();
    let rows = (w4.get(..k), w4.get(k..2 * k), w4.get(2 * k..3 * k), w4.get(3 * k..4 * k));
    let (Some(w0), Some(w1), Some(w2), Some(w3)) = rows else {
        return [0; 4];
    };
    dot4(x, [w0, w1, w2, w3])
}

/// `sum x[i] w_j[i]` for four rows `w_j`.
#[inline(always)]
pub(super) fn dot4(x: &[i8], [w0, w1, w2, w3]: [&[i8]; 4]) -> [i32; 4] {
    let (mut a0, mut a1, mut a2, mut a3) = (0i32, 0i32, 0i32, 0i32);
    for ((((&x, &v0), &v1), &v2), &v3) in x.iter().zip(w0).zip(w1).zip(w2).zip(w3) {
        let x = i32::from(x);
        a0 += x * i32::from(v0);
        a1 += x * i32::from(v1);
        a2 += x * i32::from(v2);
        a3 += x * i32::from(v3);
    }
    [a0, a1, a2, a3]
}

/// [`Dot::Packed`] for a reduction of at most [`PACK_RUN`] terms (one run): four positions per
/// pass, `p, p + 1` packed in one word and `p + 2, p + 3` in the next, the two words of a term
/// side by side, against one weight row at a time (two i64 accumulators, three pointers); the
/// raw sums of [`TILE_POS`] positions, then their epilogue. Against [`packed`] (two positions
/// against two rows, the same 22 instructions per 16 multiply-adds in the loop) it makes half
/// the packed words a position and as many calls a multiply-add, 0.9 % of the pass on the
/// Cortex-M7; for longer reductions (runs, the columns packed in place to save the stack of four
/// column buffers) it lost 1.7 %.
fn packed4<P: Fn(usize) -> usize>(
    b: &Block<'_, P>,
    out: &mut [i8],
    tile: &mut Tile,
    gather: &mut impl FnMut(usize, &mut [i8]),
) {
    const N: usize = PACK_RUN;
    let mut cols = [[0i8; N]; 4];
    let mut pk = [[0i32; 2]; N];
    let pk = pk.get_mut(..b.k).unwrap_or_default();
    let mut p0 = 0;
    while p0 < b.npos {
        let n = TILE_POS.min(b.npos - p0);
        // Quads of positions of the tile; the missing ones of a last short quad are zeros.
        for t in (0..n).step_by(4) {
            for (j, col) in cols.iter_mut().enumerate() {
                let col = col.get_mut(..b.k).unwrap_or_default();
                if t + j < n {
                    gather(p0 + t + j, col);
                } else {
                    col.fill(0);
                }
            }
            let [c0, c1, c2, c3] = &cols;
            let quads = c0.iter().zip(c1).zip(c2.iter().zip(c3));
            for (d, ((&x0, &x1), (&x2, &x3))) in pk.iter_mut().zip(quads) {
                *d = [pack(x0, x1), pack(x2, x3)];
            }
            // (t + 4 <= TILE_POS: t steps by 4 below n <= TILE_POS, a multiple of 4.)
            for (w_o, row) in b.w.chunks_exact(b.k.max(1)).zip(tile.iter_mut()) {
                if let Some(dst) = row.get_mut(t..t + 4) {
                    dst.copy_from_slice(&run_packed4(pk, w_o));
                }
            }
        }
        b.flush(out, p0, n, tile);
        p0 += n;
    }
}

/// `sum pk[i] w[i]` over one run (at most [`PACK_RUN`] terms) of [`packed4`]'s double words:
/// the four positions' sums. Out of line, in chunks of four terms, the slices cut to one
/// length first (as [`run_packed2`]).
#[inline(never)]
fn run_packed4(p: &[[i32; 2]], w: &[i8]) -> [i32; 4] {
    let n = p.len().min(w.len());
    let (p, w) = (p.get(..n).unwrap_or_default(), w.get(..n).unwrap_or_default());
    let (mut a0, mut a1) = (0i64, 0i64);
    let mut mac = |[p0, p1]: [i32; 2], x: i8| {
        let x = i64::from(x);
        a0 += x * i64::from(p0);
        a1 += x * i64::from(p1);
    };
    let (mut pc, mut wc) = (p.chunks_exact(4), w.chunks_exact(4));
    for (p, w) in (&mut pc).zip(&mut wc) {
        for (&p, &x) in p.iter().zip(w) {
            mac(p, x);
        }
    }
    for (&p, &x) in pc.remainder().iter().zip(wc.remainder()) {
        mac(p, x);
    }
    let ((l0, h0), (l1, h1)) = (unpack(a0), unpack(a1));
    [l0, h0, l1, h1]
}

/// [`Dot::Packed`]: the columns of positions `p` and `p + 1` packed, two channels per pass
/// (two i64 accumulators and three pointers leave the loop without spills on the Cortex-M7;
/// three channels spill); the raw sums of [`TILE_POS`] positions, then their epilogue.
fn packed<P: Fn(usize) -> usize, const N: usize>(
    b: &Block<'_, P>,
    out: &mut [i8],
    tile: &mut Tile,
    gather: &mut impl FnMut(usize, &mut [i8]),
) {
    let mut ca = [0i8; N];
    let mut cb = [0i8; N];
    let mut pk = [0i32; N];
    let ca = ca.get_mut(..b.k).unwrap_or_default();
    let cb = cb.get_mut(..b.k).unwrap_or_default();
    let pk = pk.get_mut(..b.k).unwrap_or_default();
    let mut p0 = 0;
    while p0 < b.npos {
        let n = TILE_POS.min(b.npos - p0);
        // Pairs of positions (t, t + 1) of the tile; an odd last one pairs with zeros.
        for t in (0..n).step_by(2) {
            gather(p0 + t, ca);
            if t + 1 < n {
                gather(p0 + t + 1, cb);
            } else {
                cb.fill(0);
            }
            pack_pair(pk, ca, cb);
            let mut pairs = b.w.chunks_exact((2 * b.k).max(1));
            let mut tile_rows = tile.chunks_exact_mut(2);
            for (w2, rows) in (&mut pairs).zip(&mut tile_rows) {
                if let (Some((w0, w1)), [r0, r1]) = (w2.split_at_checked(b.k), rows) {
                    let (lo, hi) = dot_packed2(pk, [w0, w1]);
                    // (t + 2 <= TILE_POS: t steps by 2 below n <= TILE_POS, an even number.)
                    if let (Some(d0), Some(d1)) = (r0.get_mut(t..t + 2), r1.get_mut(t..t + 2)) {
                        d0.copy_from_slice(&[lo[0], hi[0]]);
                        d1.copy_from_slice(&[lo[1], hi[1]]);
                    }
                }
            }
            let o = b.w.len().checked_div(2 * b.k).unwrap_or(0) * 2;
            for (j, w_o) in pairs.remainder().chunks_exact(b.k.max(1)).enumerate() {
                let (lo, hi) = dot_packed1(pk, w_o);
                put(tile, o + j, t, lo);
                put(tile, o + j, t + 1, hi);
            }
        }
        b.flush(out, p0, n, tile);
        p0 += n;
    }
}

/// `pk[i] = x[i] + y[i] 2^23` over the shortest of the three, four values a step (as one zip
/// LLVM re-derived the pointers every four values: 25 instructions per four against 17).
#[inline(always)]
fn pack_pair(pk: &mut [i32], x: &[i8], y: &[i8]) {
    let n = pk.len().min(x.len()).min(y.len());
    let (Some(pk), Some(x), Some(y)) = (pk.get_mut(..n), x.get(..n), y.get(..n)) else {
        return;
    };
    let (mut d4, mut x4, mut y4) = (pk.chunks_exact_mut(4), x.chunks_exact(4), y.chunks_exact(4));
    for ((d, x), y) in (&mut d4).zip(&mut x4).zip(&mut y4) {
        for ((d, &x), &y) in d.iter_mut().zip(x).zip(y) {
            *d = pack(x, y);
        }
    }
    let tail = d4.into_remainder().iter_mut().zip(x4.remainder()).zip(y4.remainder());
    for ((d, &x), &y) in tail {
        *d = pack(x, y);
    }
}

/// The packed word `lo + hi 2^23` of two values ([`unpack`] takes a run's sum of them apart).
#[inline(always)]
pub(super) fn pack(lo: i8, hi: i8) -> i32 {
    i32::from(lo) + (i32::from(hi) << 23)
}

/// The two fields of a packed run's sum `lo + hi 2^23`, `lo` in `[-2^22, 2^22)`: `lo` the
/// sign-extended low 23 bits, `hi = (acc + 2^22) >> 23` (`lo + 2^22` is in `[0, 2^23)`, so
/// the floor is `hi`; one instruction less than `(acc - lo) >> 23` on the Cortex-M7).
#[inline(always)]
pub(super) fn unpack(acc: i64) -> (i32, i32) {
    let lo = (acc << 41) >> 41;
    (lo as i32, (acc.wrapping_add(1 << 22) >> 23) as i32)
}

/// `sum pk[i] w[i]` for two rows, as the two positions' sums.
#[inline(always)]
pub(super) fn dot_packed2(pk: &[i32], [w0, w1]: [&[i8]; 2]) -> ([i32; 2], [i32; 2]) {
    // One run (every layer of the `tiny` model but the 2D ones of K above 255) without the
    // three chunk iterators, whose setup costs as much as a short run.
    if pk.len() <= PACK_RUN {
        let (l0, h0, l1, h1) = run_packed2(pk, w0, w1);
        return ([l0, l1], [h0, h1]);
    }
    let (mut lo, mut hi) = ([0i32; 2], [0i32; 2]);
    let runs = pk.chunks(PACK_RUN).zip(w0.chunks(PACK_RUN).zip(w1.chunks(PACK_RUN)));
    for (p, (v0, v1)) in runs {
        let (l0, h0, l1, h1) = run_packed2(p, v0, v1);
        lo = [lo[0] + l0, lo[1] + l1];
        hi = [hi[0] + h0, hi[1] + h1];
    }
    (lo, hi)
}

/// One run of [`dot_packed2`] (at most [`PACK_RUN`] terms): `(lo0, hi0, lo1, hi1)`.
///
/// Out of line, in chunks of four terms, the three slices cut to one length first: LLVM then
/// walks each operand with its own pointer and one counter, 22 instructions per 16
/// multiply-adds on the Cortex-M7 with the loop test. Inlined into a kernel's loop nest, or
/// as one zip of the three slices, it re-derived two row addresses, shuffled registers and
/// reloaded the end from the stack: 26 to 28 (about 40 setup instructions a call against
/// that, for reductions of 16 to 432).
#[inline(never)]
fn run_packed2(p: &[i32], v0: &[i8], v1: &[i8]) -> (i32, i32, i32, i32) {
    let n = p.len().min(v0.len()).min(v1.len());
    let (p, v0, v1) = (p.get(..n), v0.get(..n), v1.get(..n));
    let (p, v0, v1) = (p.unwrap_or_default(), v0.unwrap_or_default(), v1.unwrap_or_default());
    let (mut a0, mut a1) = (0i64, 0i64);
    let mut mac = |p: i32, x0: i8, x1: i8| {
        let p = i64::from(p);
        a0 += i64::from(x0) * p;
        a1 += i64::from(x1) * p;
    };
    let (mut pc, mut c0, mut c1) = (p.chunks_exact(4), v0.chunks_exact(4), v1.chunks_exact(4));
    for ((p, x0), x1) in (&mut pc).zip(&mut c0).zip(&mut c1) {
        for ((&p, &x0), &x1) in p.iter().zip(x0).zip(x1) {
            mac(p, x0, x1);
        }
    }
    let tail = pc.remainder().iter().zip(c0.remainder()).zip(c1.remainder());
    for ((&p, &x0), &x1) in tail {
        mac(p, x0, x1);
    }
    let ((l0, h0), (l1, h1)) = (unpack(a0), unpack(a1));
    (l0, h0, l1, h1)
}

/// `sum pk[i] w[i]` for one row, as the two positions' sums.
#[inline(always)]
pub(super) fn dot_packed1(pk: &[i32], w: &[i8]) -> (i32, i32) {
    let run = |p: &[i32], v: &[i8]| {
        unpack(p.iter().zip(v).fold(0i64, |a, (&p, &x)| a + i64::from(x) * i64::from(p)))
    };
    if pk.len() <= PACK_RUN {
        return run(pk, w);
    }
    let (mut lo, mut hi) = (0i32, 0i32);
    for (p, v) in pk.chunks(PACK_RUN).zip(w.chunks(PACK_RUN)) {
        let (l, h) = run(p, v);
        lo += l;
        hi += h;
    }
    (lo, hi)
}

/// The raw sums `sum_c w[o, c] (x[c] - zx)` of a linear layer on one vector over the centred
/// input (`x - zx` as i16: the zero point leaves the inner loop, which LLVM makes
/// `vmlava.s16` on Helium), handed to `each(o, sum)` in row order: four rows at a time in the
/// [`DOT`] flavours [`Dot::Lanes`] and `Dot::Pairs` (the latter's lanes), two in
/// [`Dot::Packed`] (on the Cortex-M7 four rows spill registers in the unrolled loop; two do
/// not). `false`, calling nothing, when `x` is longer than [`K_MAX`] or `weight` is not whole
/// rows.
pub(super) fn linear_sums(x: &[i8], zx: i32, weight: &[i8], each: impl FnMut(usize, i32)) -> bool {
    linear_sums_with(DOT, x, zx, weight, each)
}

/// [`linear_sums`] in the flavour `dot` (both tested on the host).
fn linear_sums_with(
    dot: Dot,
    x: &[i8],
    zx: i32,
    weight: &[i8],
    each: impl FnMut(usize, i32),
) -> bool {
    let k = x.len();
    if k == 0 || k > K_MAX || weight.len() % k != 0 {
        return false;
    }
    // The centred copy sized to the layer (the per-position MLPs' K is 8 to 64).
    if k <= LINEAR_SMALL_K {
        linear_sums_in::<LINEAR_SMALL_K>(dot, x, zx, weight, each);
    } else {
        linear_sums_in::<K_MAX>(dot, x, zx, weight, each);
    }
    true
}

/// The centred copy's length in [`linear_sums`] for `K` up to this.
const LINEAR_SMALL_K: usize = 64;

/// [`linear_sums`] with a centred copy of `N >= K` values.
fn linear_sums_in<const N: usize>(
    dot: Dot,
    x: &[i8],
    zx: i32,
    weight: &[i8],
    mut each: impl FnMut(usize, i32),
) {
    let k = x.len();
    let dot = for_k(dot, k);
    let mut xc = [0i16; N];
    let xc = xc.get_mut(..k).unwrap_or_default();
    for (c, &v) in xc.iter_mut().zip(x) {
        *c = (i32::from(v) - zx) as i16;
    }
    let rest = match dot {
        Dot::Lanes => {
            let mut quads = weight.chunks_exact(4 * k);
            for (q, w4) in (&mut quads).enumerate() {
                if let Some(rows) = rows4(w4, k) {
                    for (j, s) in dot4_i16(xc, rows).into_iter().enumerate() {
                        each(4 * q + j, s);
                    }
                }
            }
            quads.remainder()
        }
        #[cfg(any(o3n_dot_pairs, test))]
        Dot::Pairs => {
            let mut quads = weight.chunks_exact(4 * k);
            for (q, w4) in (&mut quads).enumerate() {
                if let Some(rows) = rows4(w4, k) {
                    for (j, s) in dot4_pairs(xc, rows).into_iter().enumerate() {
                        each(4 * q + j, s);
                    }
                }
            }
            quads.remainder()
        }
        Dot::Packed => {
            let mut pairs = weight.chunks_exact(2 * k);
            for (q, w2) in (&mut pairs).enumerate() {
                if let Some((w0, w1)) = w2.split_at_checked(k) {
                    let [s0, s1] = dot2_i16(xc, [w0, w1]);
                    each(2 * q, s0);
                    each(2 * q + 1, s1);
                }
            }
            pairs.remainder()
        }
    };
    let done = (weight.len() - rest.len()) / k;
    for (i, w_o) in rest.chunks_exact(k).enumerate() {
        each(
            done + i,
            xc.iter().zip(w_o).fold(0i32, |a, (&x, &w)| a + i32::from(x) * i32::from(w)),
        );
    }
}

/// `sum x[i] w_j[i]` for four rows `w_j`, `x` i16.
#[inline(always)]
fn dot4_i16(x: &[i16], [w0, w1, w2, w3]: [&[i8]; 4]) -> [i32; 4] {
    let (mut a0, mut a1, mut a2, mut a3) = (0i32, 0i32, 0i32, 0i32);
    for ((((&x, &v0), &v1), &v2), &v3) in x.iter().zip(w0).zip(w1).zip(w2).zip(w3) {
        let x = i32::from(x);
        a0 += x * i32::from(v0);
        a1 += x * i32::from(v1);
        a2 += x * i32::from(v2);
        a3 += x * i32::from(v3);
    }
    [a0, a1, a2, a3]
}

/// `sum x[i] w_j[i]` for two rows `w_j`, `x` i16.
#[inline(always)]
fn dot2_i16(x: &[i16], [w0, w1]: [&[i8]; 2]) -> [i32; 2] {
    let (mut a0, mut a1) = (0i32, 0i32);
    for ((&x, &v0), &v1) in x.iter().zip(w0).zip(w1) {
        let x = i32::from(x);
        a0 += x * i32::from(v0);
        a1 += x * i32::from(v1);
    }
    [a0, a1]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::qops::testutil::*;

    #[test]
    fn packed_runs_are_exact_at_the_extremes() {
        // Every term at its largest (-128 * -128) or smallest (-128 * 127), in both fields.
        for (x, w) in [(-128i8, -128i8), (-128, 127), (127, -128), (127, 127)] {
            for len in [1, 254, 255, 256, 700, K_MAX] {
                let pk = vec![i32::from(x) + (i32::from(x) << 23); len];
                let ws = vec![w; len];
                let want = len as i32 * i32::from(x) * i32::from(w);
                assert_eq!(dot_packed1(&pk, &ws), (want, want), "{x} {w} {len}");
                let (lo, hi) = dot_packed2(&pk, [&ws, &ws]);
                assert_eq!((lo, hi), ([want; 2], [want; 2]), "{x} {w} {len}");
            }
        }
    }

    #[test]
    fn unpack_takes_the_fields_apart() {
        let mut rng = Rng::new(23);
        let edges = [-(1 << 22), (1 << 22) - 1, -1, 0, 1];
        for i in 0..20_000 {
            let lo = if i < 400 { edges[i % 5] } else { rng.int(-(1 << 22), (1 << 22) - 1) };
            let hi = if i < 400 {
                [-(1 << 30), (1 << 30) - 1, -1, 0][i / 5 % 4]
            } else {
                rng.i32() >> 1
            };
            let acc = lo + (i64::from(hi) << 23);
            assert_eq!(unpack(acc), (lo as i32, hi), "{lo} {hi}");
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn linear_sums_agree_in_both_flavours() {
        let mut rng = Rng::new(78);
        for _ in 0..500 {
            let (k, rows) = (rng.range(1, K_MAX + 1), rng.range(1, 12));
            let (x, w) = (rng.i8s(k), rng.i8s(k * rows));
            let zx = rng.range(0, 256) as i32 - 128;
            let want: Vec<(usize, i32)> = w
                .chunks_exact(k)
                .enumerate()
                .map(|(o, w)| (o, x.iter().zip(w).map(|(&x, &v)| (x as i32 - zx) * v as i32).sum()))
                .collect();
            for dot in Dot::ALL {
                let mut got = Vec::new();
                assert!(linear_sums_with(dot, &x, zx, &w, |o, s| got.push((o, s))));
                assert_eq!(got, want, "{dot:?} k {k} rows {rows}");
            }
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn dots_match_on_random_vectors() {
        let mut rng = Rng::new(77);
        for _ in 0..2000 {
            let k = rng.range(1, K_MAX + 1);
            let (a, b) = (rng.i8s(k), rng.i8s(k));
            let w: Vec<Vec<i8>> = (0..4).map(|_| rng.i8s(k)).collect();
            let want: Vec<i32> = w
                .iter()
                .map(|w| a.iter().zip(w).map(|(&x, &v)| x as i32 * v as i32).sum())
                .collect();
            let want_b: Vec<i32> = w
                .iter()
                .map(|w| b.iter().zip(w).map(|(&x, &v)| x as i32 * v as i32).sum())
                .collect();
            assert_eq!(dot4(&a, [&w[0], &w[1], &w[2], &w[3]]).to_vec(), want);
            let block = w.concat();
            assert_eq!(dot4_block(&a, &block).to_vec(), want);
            assert_eq!(dot4_block(&a, &block[1..]), [0; 4], "a block short of 4 k");
            assert_eq!(dot1(&a, &w[3]), want[3]);
            let wide: Vec<i16> = a.iter().map(|&v| i16::from(v)).collect();
            assert_eq!(dot4_pairs(&wide, [&w[0], &w[1], &w[2], &w[3]]).to_vec(), want);
            assert_eq!(pairs::dot1_pairs(&wide, &w[3]), want[3]);
            let pk: Vec<i32> =
                a.iter().zip(&b).map(|(&x, &y)| i32::from(x) + (i32::from(y) << 23)).collect();
            let (lo, hi) = dot_packed2(&pk, [&w[0], &w[1]]);
            assert_eq!((lo.to_vec(), hi.to_vec()), (want[..2].to_vec(), want_b[..2].to_vec()));
            assert_eq!(dot_packed1(&pk, &w[3]), (want[3], want_b[3]));
        }
    }
}
