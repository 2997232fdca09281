//! int8 1x1 convolutions and linear layers, the quantised twins of [`crate::ops::pointwise`].
//!
//! [`pointwise_q`] works on a channel-first `Cin x N` tensor and requantises;
//! [`linear_q`] and [`linear_requant_q`] on one contiguous feature vector, the first returning
//! the raw i32 accumulators for the f32 islands (`docs/QUANTIZATION.md`: the SSM's `x_proj`
//! accumulators are dequantised to f32, `real = acc * s_x s_w[o]`).

pub use crate::ops::pointwise::Pointwise;

use super::columns::{self, Dot, Layer};
use super::requant::{requantize, Requant, Requantizer};
use super::row::{finish, Stage, TILE};
use super::{check_layer, check_zero, MAX_TAPS};

/// int8 1x1 convolution of a channel-first tensor:
/// `acc[o, j] = sat(bias[o] + sum_c (x[c, j] - zx) * w[o, c])`,
/// `out = clamp(z_y + M[o] acc, lo, 127)` ([`Requant`]).
///
/// # Shapes
/// - `input`: `cin x n`, zero point `zx`
/// - `weight`: `[cout, cin]`; `bias`: `cout`; `rq.mult`: `cout` pairs
/// - `output`: `cout x n`
///
/// A layer whose output rows go to tensors of different quantisations (the SSM's `in_proj`,
/// `[a; z]`) is two calls on row ranges of `weight`, `bias` and `rq.mult`.
///
/// # Panics
/// Debug builds assert the slice lengths, int8 zero points and `cin <=` [`MAX_TAPS`]; the
/// pipeline guarantees them from the fixed preset. A release build never panics: a
/// too-short slice leaves outputs unwritten.
///
/// Runs on the column fast path (`qops::columns`) when the slice lengths are exact, otherwise
/// on [`pointwise_q_rows`]; both give the same bits.
pub fn pointwise_q(
    shape: Pointwise,
    input: &[i8],
    zx: i32,
    weight: &[i8],
    bias: &[i32],
    rq: Requant<'_>,
    output: &mut [i8],
) {
    let layer = Layer { weight, bias, rq, zx };
    if !pointwise_q_fast(columns::DOT, shape, input, layer, output) {
        pointwise_q_rows(shape, input, zx, weight, bias, rq, output);
    }
}

/// [`pointwise_q`] on the column fast path with the dot flavour `dot`; `false` (nothing
/// written) when the layer is outside it.
pub(super) fn pointwise_q_fast(
    dot: Dot,
    shape: Pointwise,
    input: &[i8],
    layer: Layer<'_>,
    output: &mut [i8],
) -> bool {
    if input.len() != shape.input_len() || shape.n == 0 {
        return false;
    }
    if dot == Dot::Packed && shape.cout <= BY_ROW_PAIRS_MAX_COUT {
        return pointwise_q_by_row_pairs(shape, input, layer, output);
    }
    if dot != Dot::Packed && shape.cout <= BY_ROWS_MAX_COUT {
        return pointwise_q_by_rows(shape, input, layer, output);
    }
    let (n, zx) = (shape.n, layer.zx);
    // Position p's column: every channel's value at p, a stride-n walk of the input.
    let gather = |p: usize, col: &mut [i8]| {
        for (c, row) in col.iter_mut().zip(input.chunks_exact(n.max(1))) {
            *c = row.get(p).copied().unwrap_or(0);
        }
    };
    let zsum = |w_o: &[i8]| zx.wrapping_mul(w_o.iter().map(|&v| i32::from(v)).sum::<i32>());
    let geometry = columns::Shape { k: shape.cin, npos: n, stride: n, span: n };
    columns::run_gather(dot, layer, geometry, output, zsum, gather, |p| p)
}

/// Output channels up to which [`pointwise_q`]'s fast path runs [`pointwise_q_by_rows`]: with
/// so few rows a column's gather and the per-position epilogue cost more than its dots. (16
/// since the tiles grew to 64 positions and 256 accumulators: against 8, M7 -0.2 %, M55
/// -0.7 %; 32 lost on both.)
const BY_ROWS_MAX_COUT: usize = 16;

/// The same bound for [`pointwise_q_by_row_pairs`] on the packed dot (the Cortex-M7): every
/// 1x1 of the `tiny` model (64 against 16: -0.2 % of the pass).
const BY_ROW_PAIRS_MAX_COUT: usize = 64;

/// The fast path of the layers with few output channels: per output channel and tile of
/// positions, i32 sums `sum_c w[o, c] x[c, j]` over the contiguous input rows, four input
/// channels per pass over the tile (the zero point folded out, `zx sum_c w[o, c]` subtracted
/// in the epilogue, as on the column path), then
/// the channel's lean output stage ([`Requantizer::folded`] where it has one). `false`
/// (nothing written) when the slice lengths do not match or `cin` is above `K_MAX`.
fn pointwise_q_by_rows(
    shape: Pointwise,
    input: &[i8],
    layer: Layer<'_>,
    output: &mut [i8],
) -> bool {
    let Layer { weight, bias, rq, zx } = layer;
    let (cin, cout, n) = (shape.cin, shape.cout, shape.n);
    // (At most K_MAX terms: the folded stage's range, as on the column path.)
    let fits = cin > 0
        && cin <= columns::K_MAX
        && input.len() == cin * n
        && weight.len() == cout * cin
        && bias.len() == cout
        && rq.mult.len() == 2 * cout
        && output.len() == cout * n;
    if !fits {
        return false;
    }
    let (zero, lo) = (rq.zero, rq.floor());
    let mut acc = [0i32; TILE];
    let rows = weight.chunks_exact(cin.max(1)).zip(output.chunks_exact_mut(n.max(1)));
    for (o, ((w_row, out_row), &b)) in rows.zip(bias).enumerate() {
        let zsum = zx.wrapping_mul(w_row.iter().map(|&v| i32::from(v)).sum::<i32>());
        let q = Requantizer::new(rq.multiplier(o), zero, lo);
        let fold = q.folded(b, zsum);
        for (t, out_tile) in out_row.chunks_mut(TILE).enumerate() {
            let j0 = t * TILE;
            let acc = acc.get_mut(..out_tile.len()).unwrap_or_default();
            let len = acc.len();
            // Four input channels per pass over the tile's sums (the first four storing them:
            // no zeroing pass), then the rest one by one.
            let mut w4 = w_row.chunks_exact(4);
            let mut x4 = input.chunks_exact((4 * n).max(1));
            let mut first = true;
            for (w, x) in (&mut w4).zip(&mut x4) {
                let [w0, w1, w2, w3] = [0, 1, 2, 3].map(|i| w.get(i).map_or(0, |&v| i32::from(v)));
                let (r0, rest) = x.split_at(n.min(x.len()));
                let (r1, rest) = rest.split_at(n.min(rest.len()));
                let (r2, r3) = rest.split_at(n.min(rest.len()));
                let x = [r0, r1, r2, r3].map(|r| tile(r, j0, len));
                const CHUNKED: bool = cfg!(o3n_dot_packed);
                if first {
                    four_rows_in::<CHUNKED, true>(acc, x, [w0, w1, w2, w3]);
                } else {
                    four_rows_in::<CHUNKED, false>(acc, x, [w0, w1, w2, w3]);
                }
                first = false;
            }
            if first {
                acc.fill(0);
            }
            let rest = x4.remainder().chunks_exact(n.max(1));
            for (&wt, x_row) in w4.remainder().iter().zip(rest) {
                let x = tile(x_row, j0, len);
                let wt = i32::from(wt);
                for (a, &v) in acc.iter_mut().zip(x) {
                    *a += wt * i32::from(v);
                }
            }
            match fold {
                Some(f) => f.apply_slice(acc, out_tile),
                None => q.apply_row(b, acc.iter().map(|&s| s.wrapping_sub(zsum)), out_tile),
            }
        }
    }
    true
}

/// Positions per tile of [`pointwise_q_by_row_pairs`] (its i64 sums and the two channels' i32
/// sums: 2 KiB of stack).
const PAIR_TILE: usize = 128;

/// [`pointwise_q_by_rows`] for [`Dot::Packed`] (the Cortex-M7): two output channels per pass
/// over the tile, their weights packed in one i32 word per input channel, `w[o, c] + w[o + 1,
/// c] 2^23`, so that one i64 multiply-add (`smlal`) of an input value does both channels'
/// multiply-adds, in runs of at most [`columns::PACK_RUN`] input channels (the low field's
/// partial sum then stays in `[-2^22, 2^22)`, as on the column path), each run's fields taken
/// apart into the two channels' i32 sums. An odd last channel runs [`pointwise_q_by_rows`].
/// The same exact sums and epilogues; `false` (nothing written) as [`pointwise_q_by_rows`].
fn pointwise_q_by_row_pairs(
    shape: Pointwise,
    input: &[i8],
    layer: Layer<'_>,
    output: &mut [i8],
) -> bool {
    let Layer { weight, bias, rq, zx } = layer;
    let (cin, cout, n) = (shape.cin, shape.cout, shape.n);
    let fits = cin > 0
        && cin <= columns::K_MAX
        && input.len() == cin * n
        && weight.len() == cout * cin
        && bias.len() == cout
        && rq.mult.len() == 2 * cout
        && output.len() == cout * n;
    if !fits {
        return false;
    }
    let pairs = cout / 2;
    if cout % 2 == 1 {
        let o = cout - 1;
        let last = Layer {
            weight: weight.get(o * cin..).unwrap_or_default(),
            bias: bias.get(o..).unwrap_or_default(),
            rq: Requant { mult: rq.mult.get(2 * o..).unwrap_or_default(), ..rq },
            zx,
        };
        let one = Pointwise { cout: 1, ..shape };
        if !pointwise_q_by_rows(one, input, last, output.get_mut(o * n..).unwrap_or_default()) {
            return false;
        }
    }
    let (zero, lo) = (rq.zero, rq.floor());
    let mut packed = [0i32; columns::PACK_RUN];
    let mut acc = [0i64; PAIR_TILE];
    let mut sums = [[0i32; PAIR_TILE]; 2];
    let w_pairs =
        weight.chunks_exact((2 * cin).max(1)).zip(output.chunks_exact_mut((2 * n).max(1)));
    for (pair, (w2, out2)) in w_pairs.take(pairs).enumerate() {
        let (w_a, w_b) = w2.split_at(cin.min(w2.len()));
        let (out_a, out_b) = out2.split_at_mut(n.min(out2.len()));
        let stage = |o: usize, w_row: &[i8]| {
            let b = bias.get(o).copied().unwrap_or(0);
            let zsum = zx.wrapping_mul(w_row.iter().map(|&v| i32::from(v)).sum::<i32>());
            let q = Requantizer::new(rq.multiplier(o), zero, lo);
            (q, q.folded(b, zsum), b, zsum)
        };
        let stages = [stage(2 * pair, w_a), stage(2 * pair + 1, w_b)];
        let tiles = out_a.chunks_mut(PAIR_TILE).zip(out_b.chunks_mut(PAIR_TILE));
        for (t, (tile_a, tile_b)) in tiles.enumerate() {
            let (j0, len) = (t * PAIR_TILE, tile_a.len());
            let [sa, sb] = &mut sums;
            let (sa, sb) =
                (sa.get_mut(..len).unwrap_or_default(), sb.get_mut(..len).unwrap_or_default());
            let runs = w_a.chunks(columns::PACK_RUN).zip(w_b.chunks(columns::PACK_RUN));
            for (r, (ra, rb)) in runs.enumerate() {
                let packed = packed.get_mut(..ra.len()).unwrap_or_default();
                for ((p, &a), &b) in packed.iter_mut().zip(ra).zip(rb) {
                    *p = columns::pack(a, b);
                }
                let acc = acc.get_mut(..len).unwrap_or_default();
                let c0 = r * columns::PACK_RUN;
                let x_run = input.get(c0 * n..(c0 + ra.len()) * n).unwrap_or_default();
                let mut p4 = packed.chunks_exact(4);
                let mut x4 = x_run.chunks_exact((4 * n).max(1));
                // The first four rows store the sums (no zeroing pass), the others add.
                let mut first = true;
                for (p, x) in (&mut p4).zip(&mut x4) {
                    let [p0, p1, p2, p3] = [0, 1, 2, 3].map(|i| p.get(i).copied().unwrap_or(0));
                    let (r0, rest) = x.split_at(n.min(x.len()));
                    let (r1, rest) = rest.split_at(n.min(rest.len()));
                    let (r2, r3) = rest.split_at(n.min(rest.len()));
                    let x = [r0, r1, r2, r3].map(|r| tile(r, j0, len));
                    if first {
                        four_rows_packed::<true>(acc, x, [p0, p1, p2, p3]);
                    } else {
                        four_rows_packed::<false>(acc, x, [p0, p1, p2, p3]);
                    }
                    first = false;
                }
                if first {
                    acc.fill(0);
                }
                let rest = x4.remainder().chunks_exact(n.max(1));
                for (&p, x_row) in p4.remainder().iter().zip(rest) {
                    let p = i64::from(p);
                    for (a, &v) in acc.iter_mut().zip(tile(x_row, j0, len)) {
                        *a += i64::from(v) * p;
                    }
                }
                // The first run's fields are the sums; later runs' are added.
                let fields =
                    acc.iter().map(|&a| columns::unpack(a)).zip(sa.iter_mut().zip(&mut *sb));
                if r == 0 {
                    fields.for_each(|((l, h), (s_a, s_b))| (*s_a, *s_b) = (l, h));
                } else {
                    fields.for_each(|((l, h), (s_a, s_b))| (*s_a, *s_b) = (*s_a + l, *s_b + h));
                }
            }
            for ((q, fold, b, zsum), (s, out)) in
                stages.iter().zip([(&*sa, tile_a), (&*sb, tile_b)])
            {
                match fold {
                    Some(f) => f.apply_slice(s, out),
                    None => q.apply_row(*b, s.iter().map(|&v| v.wrapping_sub(*zsum)), out),
                }
            }
        }
    }
    true
}

/// Four input rows of [`pointwise_q_by_row_pairs`] into a tile's packed sums: `acc[j] +=
/// r0[j] p0 + r1[j] p1 + r2[j] p2 + r3[j] p3` in i64 over the shortest of the five slices, in
/// chunks of four values cut to one length first (as [`four_rows_in`] on the Cortex-M7);
/// `acc[j] = ..` (the first rows of a run, over whatever `acc` held) when `STORE`. Adding, each
/// sum is read before its four values (52 instructions per four positions on the Cortex-M7
/// against 60 with the products summed first and added to it: `smull`, three `smlal`, `adds`
/// and `adc` where four `smlal` do).
#[inline(always)]
fn four_rows_packed<const STORE: bool>(acc: &mut [i64], [r0, r1, r2, r3]: [&[i8]; 4], p: [i32; 4]) {
    let [p0, p1, p2, p3] = p.map(i64::from);
    let mac = |a: &mut i64, v0: i8, v1: i8, v2: i8, v3: i8| {
        let s = i64::from(v0) * p0 + i64::from(v1) * p1 + i64::from(v2) * p2 + i64::from(v3) * p3;
        *a = if STORE { s } else { *a + s };
    };
    let n = acc.len().min(r0.len()).min(r1.len()).min(r2.len()).min(r3.len());
    let (Some(acc), Some(r0), Some(r1), Some(r2), Some(r3)) =
        (acc.get_mut(..n), r0.get(..n), r1.get(..n), r2.get(..n), r3.get(..n))
    else {
        return;
    };
    let mut ca = acc.chunks_exact_mut(4);
    let (mut c0, mut c1) = (r0.chunks_exact(4), r1.chunks_exact(4));
    let (mut c2, mut c3) = (r2.chunks_exact(4), r3.chunks_exact(4));
    let chunks = (&mut ca).zip(&mut c0).zip(&mut c1).zip(&mut c2).zip(&mut c3);
    for ((((a, v0), v1), v2), v3) in chunks {
        if STORE {
            for ((((a, &v0), &v1), &v2), &v3) in a.iter_mut().zip(v0).zip(v1).zip(v2).zip(v3) {
                mac(a, v0, v1, v2, v3);
            }
            continue;
        }
        // Each sum read before its values: LLVM then chains the four multiply-adds onto it
        // (four `smlal`) instead of adding a separate product sum to it.
        for ((((a, v0), v1), v2), v3) in a.iter_mut().zip(v0).zip(v1).zip(v2).zip(v3) {
            let s = *a;
            *a = s
                + i64::from(*v0) * p0
                + i64::from(*v1) * p1
                + i64::from(*v2) * p2
                + i64::from(*v3) * p3;
        }
    }
    let tail = ca.into_remainder().iter_mut().zip(c0.remainder()).zip(c1.remainder());
    for ((((a, &v0), &v1), &v2), &v3) in tail.zip(c2.remainder()).zip(c3.remainder()) {
        mac(a, v0, v1, v2, v3);
    }
}

/// Four input rows of [`pointwise_q_by_rows`] into a tile's sums: `acc[j] += w0 r0[j] + w1
/// r1[j] + w2 r2[j] + w3 r3[j]` over the shortest of the five slices. `CHUNKED` (the cores of
/// the packed dot, the Cortex-M7) walks them in chunks of four values, cut to one length
/// first: as one zip of the five slices LLVM re-derived the four row addresses and reloaded
/// the weights from the stack for every value (67 instructions per four values against 47;
/// out of line it costs more than it saves). Otherwise the plain zipped loop, which Helium
/// vectorises. The same sums either way (a test compares the two). `acc[j] = ..` (over whatever
/// `acc` held) when `STORE`.
#[inline(always)]
fn four_rows_in<const CHUNKED: bool, const STORE: bool>(
    acc: &mut [i32],
    [r0, r1, r2, r3]: [&[i8]; 4],
    [w0, w1, w2, w3]: [i32; 4],
) {
    let mac = |a: &mut i32, v0: i8, v1: i8, v2: i8, v3: i8| {
        let s = w0 * i32::from(v0) + w1 * i32::from(v1) + w2 * i32::from(v2) + w3 * i32::from(v3);
        *a = if STORE { s } else { *a + s };
    };
    if !CHUNKED {
        let rows = r0.iter().zip(r1).zip(r2).zip(r3);
        for (a, (((&v0, &v1), &v2), &v3)) in acc.iter_mut().zip(rows) {
            mac(a, v0, v1, v2, v3);
        }
        return;
    }
    let n = acc.len().min(r0.len()).min(r1.len()).min(r2.len()).min(r3.len());
    let (Some(acc), Some(r0), Some(r1), Some(r2), Some(r3)) =
        (acc.get_mut(..n), r0.get(..n), r1.get(..n), r2.get(..n), r3.get(..n))
    else {
        return;
    };
    let mut ca = acc.chunks_exact_mut(4);
    let (mut c0, mut c1) = (r0.chunks_exact(4), r1.chunks_exact(4));
    let (mut c2, mut c3) = (r2.chunks_exact(4), r3.chunks_exact(4));
    let chunks = (&mut ca).zip(&mut c0).zip(&mut c1).zip(&mut c2).zip(&mut c3);
    for ((((a, v0), v1), v2), v3) in chunks {
        for ((((a, &v0), &v1), &v2), &v3) in a.iter_mut().zip(v0).zip(v1).zip(v2).zip(v3) {
            mac(a, v0, v1, v2, v3);
        }
    }
    let tail = ca.into_remainder().iter_mut().zip(c0.remainder()).zip(c1.remainder());
    for ((((a, &v0), &v1), &v2), &v3) in tail.zip(c2.remainder()).zip(c3.remainder()) {
        mac(a, v0, v1, v2, v3);
    }
}

/// Positions `j0 .. j0 + len` of one input channel's row (empty outside it).
#[inline(always)]
fn tile(x_row: &[i8], j0: usize, len: usize) -> &[i8] {
    x_row.get(j0..j0 + len).unwrap_or_default()
}

/// [`pointwise_q`] by rows of i32 accumulators: the oracle of the fast path, and the kernel of
/// the layers outside it.
pub fn pointwise_q_rows(
    shape: Pointwise,
    input: &[i8],
    zx: i32,
    weight: &[i8],
    bias: &[i32],
    rq: Requant<'_>,
    output: &mut [i8],
) {
    check_layer(shape.cin, shape.cout, bias, &rq, zx);
    debug_assert_eq!(input.len(), shape.input_len());
    debug_assert_eq!(weight.len(), shape.weight_len());
    debug_assert_eq!(output.len(), shape.output_len());
    let (n, cin) = (shape.n, shape.cin);
    if n == 0 {
        return;
    }
    let mut tile = [0i32; TILE];
    for (o, (out_row, w_row)) in
        output.chunks_exact_mut(n).zip(weight.chunks_exact(cin.max(1))).enumerate()
    {
        for (t, out_tile) in out_row.chunks_mut(TILE).enumerate() {
            let acc = &mut tile[..out_tile.len().min(TILE)];
            acc.fill(0);
            let j0 = t * TILE;
            for (&wt, x_row) in w_row.iter().zip(input.chunks_exact(n)) {
                let x = x_row.get(j0..).unwrap_or_default();
                let wt = i32::from(wt);
                for (a, &v) in acc.iter_mut().zip(x) {
                    *a += wt * (i32::from(v) - zx);
                }
            }
            finish(out_tile, acc, Stage::of(&rq, bias, o));
        }
    }
}

/// The accumulators of an int8 linear layer on one vector, for an f32 island:
/// `acc[o] = sat(bias[o] + sum_c (x[c] - zx) * w[o, c])` (the real value is
/// `acc[o] * s_x s_w[o]`).
///
/// # Shapes
/// - `input`: `cin`; `acc`: `cout`, with `cin = input.len()`, `cout = acc.len()`
/// - `weight`: `[cout, cin]`; `bias`: `cout` (zeros for a bias-free layer)
///
/// # Panics
/// Debug builds assert the slice lengths, an int8 zero point and `cin <=` [`MAX_TAPS`]; the
/// pipeline guarantees them from the fixed preset. A release build never panics: a
/// too-short weight or bias slice leaves accumulators unwritten.
pub fn linear_q(input: &[i8], zx: i32, weight: &[i8], bias: &[i32], acc: &mut [i32]) {
    let cin = input.len();
    debug_assert!(cin <= MAX_TAPS);
    debug_assert_eq!(weight.len(), cin * acc.len());
    debug_assert_eq!(bias.len(), acc.len());
    check_zero(zx);
    if weight.len() == cin * acc.len() && bias.len() == acc.len() {
        let fast = columns::linear_sums(input, zx, weight, |o, sum| {
            if let (Some(a), Some(&b)) = (acc.get_mut(o), bias.get(o)) {
                *a = b.saturating_add(sum);
            }
        });
        if fast {
            return;
        }
    }
    for ((a, w_row), &b) in acc.iter_mut().zip(weight.chunks_exact(cin.max(1))).zip(bias) {
        let mut sum = 0i32;
        for (&wt, &x) in w_row.iter().zip(input) {
            sum += i32::from(wt) * (i32::from(x) - zx);
        }
        *a = b.saturating_add(sum);
    }
}

/// Most weight words of a [`PreparedLinear`] on the packed dot (`ceil(cout / 2) cin`, 1 KiB).
const PREPARED_WORDS: usize = 256;

/// Most rows of a [`PreparedLinear`] on the packed dot.
const PREPARED_ROWS: usize = 32;

/// A small linear layer applied to many vectors, its weights laid out once for the build's
/// dot: [`PreparedLinear::sums`] gives [`linear_q`]'s accumulators. On the packed dot (the
/// Cortex-M7) the rows are packed in pairs, one i32 word `w[o, c] + w[o + 1, c] 2^23` per
/// input, so that one `smlal` of an input value does both rows' multiply-adds (at most 255
/// inputs: the low field's sum stays in `[-2^22, 2^22)`), the zero point folded out (`sum_c w
/// x - zx sum_c w`, the same integer, `zx sum_c w` worked out once per row for the layer's
/// input zero point `zx`); elsewhere, or for a layer above 256 words (1 KiB) or 32 rows,
/// [`linear_q`] on the rows as they are.
pub struct PreparedLinear<'a> {
    weight: &'a [i8],
    cin: usize,
    zx: i32,
    packed: bool,
    words: [i32; PREPARED_WORDS],
    zsum: [i32; PREPARED_ROWS],
}

impl<'a> PreparedLinear<'a> {
    /// `weight` (`[cout, cin]`) laid out for this build's dot, for inputs of zero point `zx`.
    pub fn new(weight: &'a [i8], cin: usize, zx: i32) -> Self {
        Self::with(columns::DOT, weight, cin, zx)
    }

    /// [`PreparedLinear::new`] for the dot flavour `dot` (both tested on the host).
    fn with(dot: Dot, weight: &'a [i8], cin: usize, zx: i32) -> Self {
        let cout = weight.len().checked_div(cin).unwrap_or(0);
        let packed = dot == Dot::Packed
            && cin > 0
            && cin <= columns::PACK_RUN
            && cout * cin == weight.len()
            && cout <= PREPARED_ROWS
            && cout.div_ceil(2) * cin <= PREPARED_WORDS;
        let (words, zsum) = ([0; PREPARED_WORDS], [0; PREPARED_ROWS]);
        let mut p = Self { weight, cin, zx, packed, words, zsum };
        if packed {
            let rows = weight.chunks(2 * cin).zip(p.words.chunks_exact_mut(cin));
            for (pair, words) in rows {
                let (w0, w1) = pair.split_at(cin.min(pair.len()));
                for (c, word) in words.iter_mut().enumerate() {
                    let (a, b) = (w0.get(c).copied().unwrap_or(0), w1.get(c).copied().unwrap_or(0));
                    *word = columns::pack(a, b);
                }
            }
            for (z, row) in p.zsum.iter_mut().zip(weight.chunks_exact(cin)) {
                *z = zx.wrapping_mul(row.iter().map(|&v| i32::from(v)).sum::<i32>());
            }
        }
        p
    }

    /// [`linear_q`] of `input` with this layer's weights and zero point:
    /// `acc[o] = sat(bias[o] + sum_c (x[c] - zx) * w[o, c])`, the same shapes and bits.
    pub fn sums(&self, input: &[i8], bias: &[i32], acc: &mut [i32]) {
        let cin = self.cin;
        let fits = self.packed
            && input.len() == cin
            && acc.len() * cin == self.weight.len()
            && bias.len() == acc.len();
        if !fits {
            return linear_q(input, self.zx, self.weight, bias, acc);
        }
        let pairs = acc.chunks_mut(2).zip(self.words.chunks_exact(cin.max(1)));
        for (o2, (a2, words)) in pairs.enumerate() {
            let (lo, hi) = columns::dot_packed1(words, input);
            let (b2, z2) = (bias.get(2 * o2..).unwrap_or_default(), self.zsum.get(2 * o2..));
            for (((a, dot), &b), &z) in
                a2.iter_mut().zip([lo, hi]).zip(b2).zip(z2.unwrap_or_default())
            {
                *a = b.saturating_add(dot.wrapping_sub(z));
            }
        }
    }
}

/// int8 linear layer on one vector, requantised: [`linear_q`]'s accumulators through
/// [`Requant`], `out[o] = clamp(z_y + M[o] acc[o], lo, 127)`.
///
/// # Shapes
/// - `input`: `cin`; `output`: `cout`, with `cin = input.len()`, `cout = output.len()`
/// - `weight`: `[cout, cin]`; `bias`: `cout`; `rq.mult`: `cout` pairs
///
/// # Panics
/// Debug builds assert the slice lengths, int8 zero points and `cin <=` [`MAX_TAPS`]; the
/// pipeline guarantees them from the fixed preset. A release build never panics: a
/// too-short slice leaves outputs unwritten.
pub fn linear_requant_q(
    input: &[i8],
    zx: i32,
    weight: &[i8],
    bias: &[i32],
    rq: Requant<'_>,
    output: &mut [i8],
) {
    let cin = input.len();
    check_layer(cin, output.len(), bias, &rq, zx);
    debug_assert_eq!(weight.len(), cin * output.len());
    let exact = weight.len() == cin * output.len()
        && bias.len() == output.len()
        && rq.mult.len() == 2 * output.len();
    if exact {
        let (zero, lo) = (rq.zero, rq.floor());
        let fast = columns::linear_sums(input, zx, weight, |o, sum| {
            if let (Some(y), Some(&b)) = (output.get_mut(o), bias.get(o)) {
                *y = requantize(b.saturating_add(sum), rq.multiplier(o), zero, lo);
            }
        });
        if fast {
            return;
        }
    }
    let rows = output.iter_mut().zip(weight.chunks_exact(cin.max(1))).zip(bias);
    for (o, ((y, w_row), &b)) in rows.enumerate() {
        let mut sum = 0i32;
        for (&wt, &x) in w_row.iter().zip(input) {
            sum += i32::from(wt) * (i32::from(x) - zx);
        }
        *y = rq.output(o, b.saturating_add(sum));
    }
}

/// [`linear_requant_q`] on `shape.n` vectors at once, position-major: vector `j` is
/// `input[j cin..(j + 1) cin]` and its outputs `output[j cout..(j + 1) cout]` (the per-position
/// MLPs of P-SMamba and OCA, batched so that their small layers run on the column fast path:
/// two positions per packed dot on the Cortex-M7, the weight sums and multipliers set up once
/// for the batch instead of once per vector).
///
/// # Shapes
/// - `input`: `n x cin` (position-major), zero point `zx`
/// - `weight`: `[cout, cin]`; `bias`: `cout`; `rq.mult`: `cout` pairs
/// - `output`: `n x cout` (position-major)
///
/// # Panics
/// Debug builds assert as [`linear_requant_q`] does; a release build never panics: a
/// too-short slice leaves outputs unwritten.
pub fn linear_batch_q(
    shape: Pointwise,
    input: &[i8],
    zx: i32,
    weight: &[i8],
    bias: &[i32],
    rq: Requant<'_>,
    output: &mut [i8],
) {
    let layer = Layer { weight, bias, rq, zx };
    if !linear_batch_q_fast(columns::DOT, shape, input, layer, output) {
        let (cin, cout) = (shape.cin.max(1), shape.cout.max(1));
        for (x, y) in input.chunks_exact(cin).zip(output.chunks_exact_mut(cout)) {
            linear_requant_q(x, zx, weight, bias, rq, y);
        }
    }
}

/// [`linear_batch_q`] on the column fast path with the dot flavour `dot`, position `j`'s
/// column the contiguous `input[j cin..]` and its outputs at `j cout + o`; `false` (nothing
/// written) when the layer is outside it.
pub(super) fn linear_batch_q_fast(
    dot: Dot,
    Pointwise { cin, cout, n }: Pointwise,
    input: &[i8],
    layer: Layer<'_>,
    output: &mut [i8],
) -> bool {
    if n == 0 || cout == 0 || input.len() != cin * n || output.len() != cout * n {
        return false;
    }
    let zx = layer.zx;
    let zsum = |w: &[i8]| zx.wrapping_mul(w.iter().map(|&w| i32::from(w)).sum::<i32>());
    // (Four bytes a step: a byte loop took five instructions a value on the Cortex-M55, a
    // `memcpy` call more.)
    let gather = |p: usize, col: &mut [i8]| {
        let x = input.get(p * cin..p * cin + col.len()).unwrap_or_default();
        let (mut c4, mut x4) = (col.chunks_exact_mut(4), x.chunks_exact(4));
        for (c, x) in (&mut c4).zip(&mut x4) {
            c.copy_from_slice(x);
        }
        for (c, &v) in c4.into_remainder().iter_mut().zip(x4.remainder()) {
            *c = v;
        }
    };
    let shape = columns::Shape { k: cin, npos: n, stride: 1, span: (n - 1) * cout + 1 };
    columns::run_gather(dot, layer, shape, output, zsum, gather, |p| p * cout)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::activation::Act;
    use crate::ops::pointwise::{linear, pointwise};
    use crate::qops::requant::QParams;
    use crate::qops::testutil::*;

    fn sums(s: Pointwise, x: &[i8], zx: i32, w: &[i8]) -> Vec<i64> {
        let mut out = vec![0i64; s.output_len()];
        for o in 0..s.cout {
            for j in 0..s.n {
                for c in 0..s.cin {
                    let v = i64::from(x[c * s.n + j]) - i64::from(zx);
                    out[o * s.n + j] += i64::from(w[o * s.cin + c]) * v;
                }
            }
        }
        out
    }

    fn random_shape(rng: &mut Rng) -> Pointwise {
        Pointwise { cin: rng.range(1, 300), cout: rng.range(1, 70), n: rng.range(1, 100) }
    }

    #[test]
    fn four_rows_chunked_matches_plain() {
        // Tiles of every length up to 41 (whole chunks, tails), rows of unequal lengths (the
        // shortest slice bounds the sums), weights at their extremes.
        let mut rng = Rng::new(78);
        for n in 0..42 {
            let lens: Vec<usize> = (0..4).map(|_| n + rng.range(0, 3)).collect();
            let rows: Vec<Vec<i8>> = lens.iter().map(|&len| rng.i8s(len)).collect();
            let w = [rng.int(-128, 127) as i32, -128, 127, rng.int(-128, 127) as i32];
            let acc: Vec<i32> =
                (0..n + rng.range(0, 3)).map(|_| rng.int(-1 << 24, 1 << 24) as i32).collect();
            let x = [&rows[0][..], &rows[1][..], &rows[2][..], &rows[3][..]];
            let (mut want, mut got) = (acc.clone(), acc);
            four_rows_in::<false, false>(&mut want, x, w);
            four_rows_in::<true, false>(&mut got, x, w);
            assert_eq!(got, want, "n = {n}");
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn pointwise_and_linear_match_oracle_on_random_shapes() {
        let mut rng = Rng::new(201);
        let mut shapes: Vec<_> = (0..300).map(|_| random_shape(&mut rng)).collect();
        // The Z collapse (128 -> 16) and a distiller row block (32 -> 512) on the cube.
        shapes.push(Pointwise { cin: 128, cout: 3, n: 32 * 90 });
        shapes.push(Pointwise { cin: 32, cout: 40, n: 4096 });
        for (n, s) in shapes.into_iter().enumerate() {
            let case = QCase::random(&mut rng, s.cout, s.cin);
            let x = rng.i8s(s.input_len());
            let w = rng.i8s(s.weight_len());
            let mut got = vec![0x55; s.output_len()];
            pointwise_q(s, &x, case.zx, &w, &case.bias, case.rq(), &mut got);
            let sum = sums(s, &x, case.zx, &w);
            let want: Vec<i8> = (0..s.output_len()).map(|i| case.out(i / s.n, sum[i])).collect();
            assert_eq!(got, want, "case {n}: {s:?}");
            let mut rows = vec![0x55; s.output_len()];
            pointwise_q_rows(s, &x, case.zx, &w, &case.bias, case.rq(), &mut rows);
            assert_eq!(rows, want, "case {n}: rows {s:?}");
            for dot in Dot::ALL {
                let mut fast = vec![0x33; s.output_len()];
                let layer = Layer { weight: &w, bias: &case.bias, rq: case.rq(), zx: case.zx };
                assert!(pointwise_q_fast(dot, s, &x, layer, &mut fast), "case {n}: {s:?}");
                assert_eq!(fast, want, "case {n} {dot:?}: {s:?}");
            }

            // linear on the features of position j is column j.
            let j = rng.range(0, s.n);
            let col: Vec<i8> = (0..s.cin).map(|c| x[c * s.n + j]).collect();
            let mut y = vec![0x55; s.cout];
            linear_requant_q(&col, case.zx, &w, &case.bias, case.rq(), &mut y);
            let want_col: Vec<i8> = (0..s.cout).map(|o| want[o * s.n + j]).collect();
            assert_eq!(y, want_col, "case {n}: linear");
            // The batch over every position, position-major, in both flavours.
            let xt: Vec<i8> = (0..s.n * s.cin).map(|i| x[(i % s.cin) * s.n + i / s.cin]).collect();
            let want_t: Vec<i8> =
                (0..s.n * s.cout).map(|i| want[(i % s.cout) * s.n + i / s.cout]).collect();
            let mut yt = vec![0x55; s.n * s.cout];
            linear_batch_q(s, &xt, case.zx, &w, &case.bias, case.rq(), &mut yt);
            assert_eq!(yt, want_t, "case {n}: batch");
            for dot in Dot::ALL {
                let mut fast = vec![0x33; s.n * s.cout];
                let layer = Layer { weight: &w, bias: &case.bias, rq: case.rq(), zx: case.zx };
                let on = linear_batch_q_fast(dot, s, &xt, layer, &mut fast);
                assert_eq!(on, s.cin <= 768, "case {n}: {s:?}");
                if on {
                    assert_eq!(fast, want_t, "case {n} {dot:?}: batch {s:?}");
                }
            }
            for dot in Dot::ALL {
                let prepared = PreparedLinear::with(dot, &w, s.cin, case.zx);
                let mut got = vec![0x5555; s.cout];
                prepared.sums(&col, &case.bias, &mut got);
                let mut want = vec![0x5555; s.cout];
                linear_q(&col, case.zx, &w, &case.bias, &mut want);
                assert_eq!(got, want, "case {n} {dot:?}: prepared {s:?}");
            }
            let mut acc = vec![0x5555; s.cout];
            linear_q(&col, case.zx, &w, &case.bias, &mut acc);
            for (o, &a) in acc.iter().enumerate() {
                let exact = i64::from(case.bias[o]) + sum[o * s.n + j];
                assert_eq!(i64::from(a), exact.clamp(i32::MIN.into(), i32::MAX.into()));
            }
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn prepared_packed_rows_match_linear_q() {
        // Layers inside the packed layout (up to 255 inputs, 32 rows, 256 words), random values
        // and every value at an extreme (the packed low field's largest sums), odd row counts.
        let mut rng = Rng::new(202);
        for case in 0..600 {
            let cout = rng.range(1, PREPARED_ROWS + 1);
            let most = (PREPARED_WORDS / cout.div_ceil(2)).min(columns::PACK_RUN);
            let cin = if case % 7 == 0 { most } else { rng.range(1, most + 1) };
            let (x, w) = match case % 3 {
                0 => (vec![-128i8; cin], vec![-128i8; cin * cout]),
                1 => (vec![-128i8; cin], vec![127i8; cin * cout]),
                _ => (rng.i8s(cin), rng.i8s(cin * cout)),
            };
            let zx = rng.zero();
            let bias: Vec<i32> = (0..cout).map(|_| rng.int(-1 << 20, 1 << 20) as i32).collect();
            let prepared = PreparedLinear::with(Dot::Packed, &w, cin, zx);
            assert!(prepared.packed, "case {case}: {cin} x {cout}");
            let mut got = vec![0x5555; cout];
            prepared.sums(&x, &bias, &mut got);
            let mut want = vec![0x5555; cout];
            linear_q(&x, zx, &w, &bias, &mut want);
            assert_eq!(got, want, "case {case}: {cin} x {cout}");
        }
    }

    #[test]
    fn known_values() {
        // [[1, 2], [-3, 4]] @ ([x0; x1] - 1) + [5, 0], M = 1, z_y = 0.
        let s = Pointwise { cin: 2, cout: 2, n: 2 };
        let x = [2, 0, 3, 1]; // x0 - 1 = [1, -1], x1 - 1 = [2, 0]
        let one = [1 << 30, 1, 1 << 30, 1];
        let rq = Requant { mult: &one, zero: 0, relu: false };
        let mut out = [0i8; 4];
        pointwise_q(s, &x, 1, &[1, 2, -3, 4], &[5, 0], rq, &mut out);
        assert_eq!(out, [10, 4, 5, 3]);
        pointwise_q(s, &x, 1, &[1, 2, -3, 4], &[-8, 0], Requant { relu: true, ..rq }, &mut out);
        assert_eq!(out, [0, 0, 5, 3]);
        let mut acc = [0i32; 2];
        linear_q(&[2, 3], 1, &[1, 2, -3, 4], &[i32::MAX, 0], &mut acc);
        assert_eq!(acc, [i32::MAX, 5]);
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn pointwise_and_linear_are_close_to_f32() {
        let mut rng = Rng::new(202);
        let mut informative = 0;
        for n in 0..80 {
            let s = random_shape(&mut rng);
            let relu = rng.range(0, 2) == 0;
            let (lo, hi) = (-rng.uniform(0.0, 2.0), rng.uniform(0.1, 3.0));
            let (qx, x, px) = quantised_input(&mut rng, s.input_len(), lo, hi);
            let w = rng.vec(s.weight_len(), -0.5, 0.5);
            let b = rng.vec(s.cout, -0.5, 0.5);
            let layer = QLayer::new(&w, &b, s.cout, |i| i / s.cin, px.scale, 1.0);
            let act = if relu { Act::Relu } else { Act::Identity };
            let mut want = vec![0.0; s.output_len()];
            pointwise(s, &x, &layer.w, Some(&layer.b), act, &mut want);
            let (ylo, yhi) = range_of(&want);
            let y = QParams::from_range(ylo, yhi);
            let mult = layer.mult(&y);
            let rq = Requant { mult: &mult, zero: y.zero, relu };
            let mut got = vec![0; s.output_len()];
            pointwise_q(s, &qx, px.zero, &layer.qw, &layer.qb, rq, &mut got);
            let what = std::format!("case {n}: {s:?}");
            informative += usize::from(assert_lsb(&got, &want, &y, 1, &what));

            // The island's view: dequantised accumulators against the f32 linear.
            let j = rng.range(0, s.n);
            let col: Vec<i8> = (0..s.cin).map(|c| qx[c * s.n + j]).collect();
            let colf: Vec<f32> = (0..s.cin).map(|c| x[c * s.n + j]).collect();
            let mut acc = vec![0; s.cout];
            linear_q(&col, px.zero, &layer.qw, &layer.qb, &mut acc);
            let mut lin = vec![0.0; s.cout];
            linear(&colf, &layer.w, Some(&layer.b), Act::Identity, &mut lin);
            for o in 0..s.cout {
                let real = (f64::from(acc[o]) * layer.unit[o]) as f32;
                let tol = 1e-5 * (1.0 + lin[o].abs()) + 1e-6 * s.cin as f32;
                assert!((real - lin[o]).abs() <= tol, "{what}: {real} vs {}", lin[o]);
            }
        }
        assert!(informative >= 50, "{informative}");
    }
}
