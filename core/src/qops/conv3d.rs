//! int8 3D convolution with zero padding, the quantised twin of [`crate::ops::conv3d`] (the
//! Bottleneck3D axis convs and 1x1s, ASPP-dw's depthwise 3x3x3, the occupancy head's dense
//! 3x3x3, OCA's convs).
//!
//! Kernel sizes 1 or 3 per axis (any odd size), per-axis stride and dilation, "same" padding
//! `dilation * (k - 1) / 2`, grouped (dense and depthwise). Padded taps are real 0 and skipped;
//! a dilation at least the axis length leaves only the centre tap.

pub use crate::ops::conv3d::Conv3d;

use super::columns::{self, Columns, Dot, Layer, PAD, T_MAX};
use super::requant::{Multiplier, Requant, Requantizer};
use super::row::{mac_zero, three_taps, tiles3, Stage, TILE};
use super::{any_zero, check_layer};

/// Input index read by output `o` and tap `k` along one axis, or `None` in the padding.
#[inline]
fn tap_index(
    o: usize,
    k: usize,
    stride: usize,
    dilation: usize,
    pad: usize,
    n: usize,
) -> Option<usize> {
    let i = (o * stride + k * dilation).checked_sub(pad)?;
    (i < n).then_some(i)
}

/// int8 3D convolution with zero padding (PyTorch's `Conv3d(cin, cout, kernel, stride,
/// padding = dilation * (kernel - 1) / 2, dilation, groups)`):
/// `acc[o, p] = sat(bias[o] + sum_{c in group(o)} sum_{kx, ky, kz}
/// (x[c, s*p + d*k - pad] - zx) * w[o, c, kx, ky, kz])` over the taps inside the input, then
/// `out = clamp(z_y + M[o] acc, lo, 127)` ([`Requant`]).
///
/// # Shapes
/// - `input`: `cin x X x Y x Z`, zero point `zx`
/// - `weight`: `[cout, cin / groups, kx, ky, kz]`; `bias`: `cout`; `rq.mult`: `cout` pairs
/// - `output`: `cout x X' x Y' x Z'` with the sizes of [`Conv3d::out_size`]
///
/// # Panics
/// Debug builds assert the slice lengths, odd kernels, nonzero strides and dilations, that
/// `groups` divides both channel counts, int8 zero points and `(cin / groups) kx ky kz <=`
/// [`super::MAX_TAPS`]; the pipeline guarantees them from the fixed preset. A release build
/// never panics: a too-short slice leaves outputs unwritten.
///
/// Runs on the column fast path (`qops::columns`) when the slice lengths are exact and the
/// kernel has at most 27 taps per input channel; otherwise on [`conv3d_q_rows`]. Both give the
/// same bits.
pub fn conv3d_q(
    shape: Conv3d,
    input: &[i8],
    zx: i32,
    weight: &[i8],
    bias: &[i32],
    rq: Requant<'_>,
    output: &mut [i8],
) {
    let layer = Layer { weight, bias, rq, zx };
    if !conv3d_q_fast(columns::DOT, shape, input, layer, output) {
        conv3d_q_rows(shape, input, zx, weight, bias, rq, output);
    }
}

/// [`conv3d_q`] on the column fast path with the dot flavour `dot`; `false` (nothing written)
/// when the layer is outside it.
pub(super) fn conv3d_q_fast(
    dot: Dot,
    shape: Conv3d,
    input: &[i8],
    Layer { weight, bias, rq, zx }: Layer<'_>,
    output: &mut [i8],
) -> bool {
    let groups = shape.groups;
    let taps = shape.taps();
    // (The tap offsets below hold at most 3 taps per axis: a longer kernel runs the rows.)
    let exact = groups >= 1
        && shape.cin % groups == 0
        && shape.cout % groups == 0
        && shape.kernel.iter().all(|&k| k <= 3)
        && taps <= T_MAX
        && shape.stride.iter().chain(&shape.dilation).all(|&v| v >= 1)
        && input.len() == shape.input_len()
        && weight.len() == shape.weight_len()
        && output.len() == shape.output_len()
        && bias.len() == shape.cout
        && rq.mult.len() == 2 * shape.cout;
    let (cin_g, cout_g) = (shape.cin / groups.max(1), shape.cout / groups.max(1));
    let [nx, ny, nz] = shape.size;
    let in_vol = nx * ny * nz;
    let [ox, oy, oz] = shape.out_size();
    let npos = ox * oy * oz;
    let k = cin_g * taps;
    if !exact || any_zero([cin_g, cout_g, in_vol, npos, k, oy, oz, oy * oz]) {
        return false;
    }
    let [kx, ky, kz] = shape.kernel;
    let [sx, sy, sz] = shape.stride;
    let [dx, dy, dz] = shape.dilation;
    let pad = [shape.pad(0), shape.pad(1), shape.pad(2)];
    // A position whose taps are all inside: each tap's offset from its first tap's, in the
    // column's (x, y, z) tap order.
    let mut delta = [0usize; T_MAX];
    let steps =
        (0..kx).flat_map(|tx| (0..ky).flat_map(move |ty| (0..kz).map(move |tz| (tx, ty, tz))));
    for (dl, (tx, ty, tz)) in delta.iter_mut().zip(steps) {
        *dl = (tx * dx * ny + ty * dy) * nz + tz * dz;
    }
    // An inside position's taps come in runs of three consecutive values (the z taps).
    let runs3 = kz == 3 && dz == 1;
    // Output index o's taps on an axis all inside: o s >= pad, o s - pad + (k - 1) d < n.
    let inside = |o: usize, k: usize, s: usize, d: usize, pd: usize, n: usize| {
        o * s >= pd && o * s - pd + k.saturating_sub(1) * d < n
    };
    // Tap offsets of output position p: per axis the input index of each tap or PAD.
    let offsets = |p: usize, offs: &mut [usize]| {
        let (i, rest) = columns::div_rem(p, oy * oz);
        let (j, kk) = columns::div_rem(rest, oz);
        if inside(i, kx, sx, dx, pad[0], nx)
            && inside(j, ky, sy, dy, pad[1], ny)
            && inside(kk, kz, sz, dz, pad[2], nz)
        {
            let first = ((i * sx - pad[0]) * ny + (j * sy - pad[1])) * nz + (kk * sz - pad[2]);
            for (o, &dl) in offs.iter_mut().zip(&delta) {
                *o = first + dl;
            }
            return runs3;
        }
        let axis = |o: usize, n_taps: usize, s: usize, d: usize, pd: usize, n: usize| {
            let mut at = [PAD; 3];
            for (t, a) in at.iter_mut().enumerate().take(n_taps) {
                *a = tap_index(o, t, s, d, pd, n).unwrap_or(PAD);
            }
            at
        };
        let xs = axis(i, kx, sx, dx, pad[0], nx);
        let ys = axis(j, ky, sy, dy, pad[1], ny);
        let zs = axis(kk, kz, sz, dz, pad[2], nz);
        let mut t = offs.iter_mut();
        for &xi in xs.iter().take(kx) {
            for &yj in ys.iter().take(ky) {
                for &zk in zs.iter().take(kz) {
                    if let Some(o) = t.next() {
                        *o = if xi == PAD || yj == PAD || zk == PAD {
                            PAD
                        } else {
                            (xi * ny + yj) * nz + zk
                        };
                    }
                }
            }
        }
        false
    };
    if cout_g == 1 {
        let layer = Layer { weight, bias, rq, zx };
        if planes(layer, shape, input, output, dot == Dot::Packed) {
            return true;
        }
        if cin_g == 1 && groups > 1 {
            return depthwise(layer, input, [in_vol, taps], [ox, oy, oz], output, offsets);
        }
    }
    let per_group = input
        .chunks_exact((cin_g * in_vol).max(1))
        .zip(weight.chunks_exact((cout_g * k).max(1)))
        .zip(output.chunks_exact_mut((cout_g * npos).max(1)))
        .zip(bias.chunks_exact(cout_g.max(1)).zip(rq.mult.chunks_exact((2 * cout_g).max(1))));
    for (((x, w), out), (b, mult)) in per_group {
        let layer = Layer { weight: w, bias: b, rq: Requant { mult, ..rq }, zx };
        let cols = Columns { input: x, in_vol, taps, npos };
        if !columns::run(dot, layer, cols, out, offsets) {
            return false;
        }
    }
    true
}

/// The depthwise fast path: per output position the taps inside the input once (offsets and
/// tap indices), then for every channel `sum over those taps w[t] (x[off] - zx)`: the taps in
/// the padding are skipped (they add 0), so at the borders of a small volume with a large
/// dilation most of the 27 are. The channels' epilogues are built once, [`DW_BLOCK`] at a time.
fn depthwise(
    Layer { weight, bias, rq, zx }: Layer<'_>,
    input: &[i8],
    [in_vol, taps]: [usize; 2],
    [ox, oy, oz]: [usize; 3],
    output: &mut [i8],
    offsets: impl Fn(usize, &mut [usize]) -> bool,
) -> bool {
    let npos = ox * oy * oz;
    let c = bias.len();
    let fits = taps <= T_MAX && weight.len() == taps * c && input.len() == c * in_vol;
    if npos == 0 || c == 0 || taps == 0 || in_vol == 0 || !fits {
        return false;
    }
    let (zero, lo) = (rq.zero, rq.floor());
    let mut qs = [Requantizer::new(Multiplier::ZERO, 0, -128); DW_BLOCK];
    let blocks = input
        .chunks((DW_BLOCK * in_vol).max(1))
        .zip(weight.chunks((DW_BLOCK * taps).max(1)))
        .zip(output.chunks_mut((DW_BLOCK * npos).max(1)));
    for (blk, ((input, weight), output)) in blocks.enumerate() {
        let c0 = blk * DW_BLOCK;
        for (j, q) in qs.iter_mut().enumerate() {
            *q = Requantizer::new(rq.multiplier(c0 + j), zero, lo);
        }
        let bias = bias.get(c0..).unwrap_or_default();
        for p in 0..npos {
            let mut offs = [PAD; T_MAX];
            let offs_t = offs.get_mut(..taps).unwrap_or_default();
            offsets(p, offs_t);
            // The taps inside: (offset, tap) pairs, compacted.
            let mut inside = [(0usize, 0usize); T_MAX];
            let mut n = 0;
            for (t, &off) in offs_t.iter().enumerate() {
                if off < in_vol {
                    if let Some(slot) = inside.get_mut(n) {
                        *slot = (off, t);
                        n += 1;
                    }
                }
            }
            let inside = inside.get(..n).unwrap_or_default();
            let per_channel =
                input.chunks_exact(in_vol.max(1)).zip(weight.chunks_exact(taps.max(1)));
            for (ch, ((x, w), (q, &b))) in per_channel.zip(qs.iter().zip(bias)).enumerate() {
                let mut acc = 0i32;
                for &(off, t) in inside {
                    let xv = x.get(off).map_or(0, |&v| i32::from(v) - zx);
                    acc += w.get(t).map_or(0, |&v| i32::from(v)) * xv;
                }
                if let Some(y) = output.get_mut(ch * npos + p) {
                    *y = q.apply(b.saturating_add(acc));
                }
            }
        }
    }
    true
}

/// Accumulators of one output x plane (`Y x Z`) of [`planes`].
const DW_PLANE: usize = 512;

/// Centred input values of one input x plane, transposed and y padded (`Z x (Y + 2 pad_y)`), of
/// [`planes`].
const DW_PADDED: usize = 1024;

/// Most input channels per group of [`planes`]: `27 * 32 * 255 * 128 < 2^25`, the folded
/// stage's range.
const PLANES_MAX_CIN: usize = 32;

/// How [`planes`] holds its lines: the transposed input lines (`Z` of them per input plane, y
/// padded), the accumulator lines (`Z` per output plane) and the three y taps between them.
trait Lines {
    /// A value of an input line.
    type V: Copy;
    /// An accumulator.
    type A: Copy;
    /// The zero of each.
    const ZERO: (Self::V, Self::A);
    /// Input channels summed into the accumulators before they are added to the plane's sums.
    const CHANNELS: usize;
    /// Accumulators per line for `ny` outputs (a line of input values is this plus the y
    /// padding, `2 dy`).
    fn acc_line(ny: usize) -> usize;
    /// One input plane (`Y x Z`, z fastest) into its `Z` lines of `acc_line(ny) + 2 dy`, with
    /// `scratch` (of `planes`, zeros at the first call, the same buffer every call).
    fn transpose(
        src: &[i8],
        zx: i32,
        ny_nz_dy: [usize; 3],
        lines: &mut [Self::V],
        scratch: &mut [i16],
    );
    /// One x tap's nine taps: for each z tap `tz` (weights `w[tz]`, one per y tap), every
    /// accumulator line `k` whose input line `k + tz dz - dz` is inside gets `a[j] += w0 l[j] +
    /// w1 l[j + dy] + w2 l[j + 2 dy]` from that line `l`.
    fn taps(acc: &mut [Self::A], padded: &[Self::V], g: Geometry, w: [[i32; 3]; 3]);
    /// The accumulators (`Z` lines) into the plane's sums (`Y x Z`): stored when `first`,
    /// else added.
    fn fold(acc: &[Self::A], ny_nz: [usize; 2], sums: &mut [i32], first: bool);
}

/// The lines as centred i16 values and i32 sums, one output a value.
struct Plain;

impl Lines for Plain {
    type V = i16;
    type A = i32;
    const ZERO: (i16, i32) = (0, 0);
    const CHANNELS: usize = PLANES_MAX_CIN;

    fn acc_line(ny: usize) -> usize {
        ny
    }

    #[inline(always)]
    fn transpose(src: &[i8], zx: i32, ny_nz_dy: [usize; 3], lines: &mut [i16], _: &mut [i16]) {
        transpose(src, zx, ny_nz_dy, lines);
    }

    #[inline(always)]
    fn taps(acc: &mut [i32], padded: &[i16], g: Geometry, w: [[i32; 3]; 3]) {
        let n = g.line;
        g.lines(acc, padded, w, |a_line, l, w| {
            let rows = (l.get(..n), l.get(g.dy..g.dy + n), l.get(2 * g.dy..2 * g.dy + n));
            if let (Some(r0), Some(r1), Some(r2)) = rows {
                three_taps(a_line, [r0, r1, r2], w);
            }
        });
    }

    #[inline(always)]
    fn fold(acc: &[i32], ny_nz: [usize; 2], sums: &mut [i32], first: bool) {
        if first {
            untranspose(acc, ny_nz, sums);
        } else {
            let [ny, nz] = ny_nz;
            for (z, line) in acc.chunks_exact(ny.max(1)).enumerate() {
                for (j, &a) in line.iter().enumerate() {
                    if let Some(s) = sums.get_mut(j * nz + z) {
                        *s += a;
                    }
                }
            }
        }
    }
}

/// The lines packed for `smlal` (the Cortex-M7): line value `m` is `c(m) + c(m + H) 2^23` for
/// the centred padded line `c` and `H = ceil(Y / 2)`, so that one i64 accumulator `q` sums
/// the outputs `q` (its low 23 bits) and `q + H` (the rest) and each y tap is one
/// multiply-accumulate for both. Exact while each field's sum stays inside `+-2^22`:
/// [`PACKED_CHANNELS`] channels of 27 taps of `|c w| <= 255 * 128` reach 3,525,120.
struct Packed;

/// Input channels summed in [`Packed`]'s accumulators between two folds.
const PACKED_CHANNELS: usize = 4;
const _: () = assert!(PACKED_CHANNELS * 27 * 255 * 128 < 1 << 22);

impl Lines for Packed {
    type V = i32;
    type A = i64;
    const ZERO: (i32, i64) = (0, 0);
    const CHANNELS: usize = PACKED_CHANNELS;

    fn acc_line(ny: usize) -> usize {
        ny.div_ceil(2)
    }

    #[inline(always)]
    fn transpose(
        src: &[i8],
        zx: i32,
        [ny, nz, dy]: [usize; 3],
        lines: &mut [i32],
        scratch: &mut [i16],
    ) {
        let h = Self::acc_line(ny);
        let row = (h + 2 * dy).max(1);
        // The centred lines first ([`Plain`]'s, `2 h + 2 dy` long: one zero more for an odd
        // Y; only their middles written, the rest zeros from the start), then each packed
        // value from two of their values `h` apart.
        let crow = (2 * h + 2 * dy).max(1);
        let centred = scratch.get_mut(..nz * crow).unwrap_or_default();
        transpose_in(src, zx, [ny, nz, dy, crow], centred);
        for (line, c) in lines.chunks_exact_mut(row).zip(centred.chunks_exact(crow)) {
            let (lo, hi) = (c.get(..row).unwrap_or_default(), c.get(h..).unwrap_or_default());
            for ((p, &l), &u) in line.iter_mut().zip(lo).zip(hi) {
                *p = i32::from(l) + (i32::from(u) << 23);
            }
        }
    }

    #[inline(always)]
    fn taps(acc: &mut [i64], padded: &[i32], g: Geometry, w: [[i32; 3]; 3]) {
        let (dy, lines) = (g.dy, [g.line, g.yrow]);
        for (tz, wz) in w.into_iter().enumerate() {
            let (k0, kk0) = g.skip(tz);
            let a = acc.get_mut(k0 * g.line..).unwrap_or_default();
            let p = padded.get(kk0 * g.yrow..).unwrap_or_default();
            match dy {
                1 => packed_taps::<1>(a, p, lines, wz),
                2 => packed_taps::<2>(a, p, lines, wz),
                3 => packed_taps::<3>(a, p, lines, wz),
                _ => packed_taps_any(a, p, [g.line, g.yrow, dy], wz),
            }
        }
    }

    #[inline(always)]
    fn fold(acc: &[i64], [ny, nz]: [usize; 2], sums: &mut [i32], first: bool) {
        let h = Self::acc_line(ny);
        let nz1 = nz.max(1);
        for (z, line) in acc.chunks_exact(h.max(1)).enumerate() {
            // Outputs (y, z) at `y nz + z`: y = q from the low fields, y = q + h the high ones.
            let (first_h, rest) = sums.split_at_mut(sums.len().min(h * nz));
            let lo = first_h.get_mut(z..).unwrap_or_default().iter_mut().step_by(nz1);
            let hi = rest.get_mut(z..).unwrap_or_default().iter_mut().step_by(nz1);
            // The two fields as the packed dot's ([`columns::unpack`]).
            let low = |a: i64| columns::unpack(a).0;
            let high = |a: i64| columns::unpack(a).1;
            if first {
                line.iter().zip(lo).for_each(|(&a, s)| *s = low(a));
                line.iter().zip(hi).for_each(|(&a, s)| *s = high(a));
            } else {
                line.iter().zip(lo).for_each(|(&a, s)| *s += low(a));
                line.iter().zip(hi).for_each(|(&a, s)| *s += high(a));
            }
        }
    }
}

/// The lines of one output plane's accumulators and one input plane's values in [`planes`].
#[derive(Clone, Copy, Debug)]
struct Geometry {
    /// Accumulators per line ([`Lines::acc_line`]).
    line: usize,
    /// Values per input line (`line + 2 dy`).
    yrow: usize,
    /// The y and z dilations.
    dy: usize,
    dz: usize,
}

impl Geometry {
    /// The first accumulator line and the first input line of z tap `tz`: output z `k` reads
    /// input z `k + tz dz - dz` when inside.
    #[inline(always)]
    fn skip(&self, tz: usize) -> (usize, usize) {
        let dz = self.dz;
        if tz * dz >= dz {
            (0, tz * dz - dz)
        } else {
            (dz - tz * dz, 0)
        }
    }

    /// `tap(acc_line, input_line, w[tz])` for each z tap and each accumulator line whose input
    /// line is inside (output z `k` reads input z `k + tz dz - dz`).
    #[inline(always)]
    fn lines<A, V>(
        &self,
        acc: &mut [A],
        padded: &[V],
        w: [[i32; 3]; 3],
        mut tap: impl FnMut(&mut [A], &[V], [i32; 3]),
    ) {
        for (tz, wz) in w.into_iter().enumerate() {
            let (k0, kk0) = self.skip(tz);
            let lines = acc
                .chunks_exact_mut(self.line.max(1))
                .skip(k0)
                .zip(padded.chunks_exact(self.yrow.max(1)).skip(kk0));
            for (a_line, p_line) in lines {
                tap(a_line, p_line, wz);
            }
        }
    }
}

/// [`Packed`]'s three y taps of one z tap at the y dilation `D`, on every accumulator line
/// (`n` accumulators, from `acc`) and its input line (`yrow` values, from `padded`): `a[q] +=
/// w0 l[q] + w1 l[q + D] + w2 l[q + 2 D]`, in blocks of [`PACKED_RUN`] accumulators against a
/// window of known length (each value read at a fixed offset from one pointer, the block
/// unrolled whole), then the rest one by one. Out of line, a call per z tap: inlined into
/// [`planes`]' loop nest, as a plain loop over three row slices (which LLVM unrolled at run
/// time), or with the three z taps inside, the weights and pointers spilled (47 to 117
/// instructions per eight accumulators against 73 to 101 here); a call per line cost 40
/// instructions of call and setup a line.
#[inline(never)]
fn packed_taps<const D: usize>(
    acc: &mut [i64],
    padded: &[i32],
    [n, yrow]: [usize; 2],
    [w0, w1, w2]: [i32; 3],
) {
    let lines = acc.chunks_exact_mut(n.max(1)).zip(padded.chunks_exact(yrow.max(1)));
    for (a_line, line) in lines {
        packed_line::<D>(a_line, line, [w0, w1, w2]);
    }
}

/// One line of [`packed_taps`].
#[inline(always)]
fn packed_line<const D: usize>(a_line: &mut [i64], line: &[i32], [w0, w1, w2]: [i32; 3]) {
    let (w0, w1, w2) = (i64::from(w0), i64::from(w1), i64::from(w2));
    let tap = |a: &mut i64, l: &[i32], j: usize| {
        if let (Some(&v0), Some(&v1), Some(&v2)) = (l.get(j), l.get(j + D), l.get(j + 2 * D)) {
            *a = *a + i64::from(v0) * w0 + i64::from(v1) * w1 + i64::from(v2) * w2;
        }
    };
    let mut chunks = a_line.chunks_exact_mut(PACKED_RUN);
    let mut q0 = 0;
    for a_run in &mut chunks {
        let Some(l) = line.get(q0..q0 + PACKED_RUN + 2 * D) else { return };
        for (j, a) in a_run.iter_mut().enumerate() {
            tap(a, l, j);
        }
        q0 += PACKED_RUN;
    }
    let l = line.get(q0..).unwrap_or_default();
    for (j, a) in chunks.into_remainder().iter_mut().enumerate() {
        tap(a, l, j);
    }
}

/// [`packed_taps`] at any y dilation `dy` (none of the `tiny` model's planes: one value at a
/// time, each range-checked).
#[inline(never)]
fn packed_taps_any(acc: &mut [i64], padded: &[i32], [n, yrow, dy]: [usize; 3], w: [i32; 3]) {
    let w = w.map(i64::from);
    for (a_line, l) in acc.chunks_exact_mut(n.max(1)).zip(padded.chunks_exact(yrow.max(1))) {
        for (j, a) in a_line.iter_mut().enumerate() {
            let (v0, v1, v2) = (l.get(j), l.get(j + dy), l.get(j + 2 * dy));
            if let (Some(&v0), Some(&v1), Some(&v2)) = (v0, v1, v2) {
                *a = *a + i64::from(v0) * w[0] + i64::from(v1) * w[1] + i64::from(v2) * w[2];
            }
        }
    }
}

/// Accumulators per unrolled block of [`packed_taps`].
const PACKED_RUN: usize = 8;

/// The 3 x 3 x 3 convs of stride 1 (any dilation) with one output channel per group, by x
/// planes, along y: the depthwise ones (ASPP's) and the dense ones to a single channel (OCA's
/// head, 8 -> 1), whose column path gathers a whole column for every output value. Per output
/// channel and output plane accumulator lines kept transposed (`Z x Y`, so a run is the 32
/// values of a y line rather than the 4 of a z row); per input channel of its group and x tap
/// the input plane it reads, centred (`x - zx`) and transposed into lines padded along y with
/// zeros (a padded tap adds 0, as in the row kernel), held in one of three slots until another
/// plane needs the slot (the output planes taken by residue mod the x dilation, so that a
/// depthwise conv transposes each input plane about once); per z tap every output line inside
/// gets its three y taps in one pass; the plane's sums moved back to the output's order before
/// one epilogue for the plane. The same exact sums as the row kernel over the taps inside the
/// input, in another order. With `packed` (the packed dot's cores) the lines are [`Packed`]'s,
/// two outputs a multiply-accumulate, else [`Plain`]'s. `false` (nothing written) for any
/// other layer, more than [`PLANES_MAX_CIN`] input channels per group, or a plane above
/// [`DW_PLANE`] / [`DW_PADDED`].
fn planes(layer: Layer<'_>, shape: Conv3d, input: &[i8], output: &mut [i8], packed: bool) -> bool {
    if packed {
        planes_with::<Packed, { DW_PADDED / 2 }, { DW_PLANE / 2 }, DW_PADDED>(
            layer, shape, input, output,
        )
    } else {
        planes_with::<Plain, DW_PADDED, DW_PLANE, 0>(layer, shape, input, output)
    }
}

/// [`planes`] with the lines `L`: `SLOT` input values per slot, `ACC` accumulators, `SCRATCH`
/// values of [`Lines::transpose`]'s scratch.
fn planes_with<L: Lines, const SLOT: usize, const ACC: usize, const SCRATCH: usize>(
    Layer { weight, bias, rq, zx }: Layer<'_>,
    shape: Conv3d,
    input: &[i8],
    output: &mut [i8],
) -> bool {
    let c = shape.cout;
    let cin_g = shape.cin.checked_div(shape.groups).unwrap_or(0);
    let [nx, ny, nz] = shape.size;
    let [dx, dy, dz] = shape.dilation;
    let plane = ny * nz;
    let line = L::acc_line(ny);
    let yrow = line + 2 * dy;
    let fits = shape.kernel == [3; 3]
        && shape.stride == [1; 3]
        && shape.groups == c
        && cin_g * c == shape.cin
        && cin_g <= PLANES_MAX_CIN
        && plane <= DW_PLANE
        && nz * line <= ACC
        && nz * yrow <= SLOT
        && (SCRATCH == 0 || nz * (2 * line + 2 * dy) <= SCRATCH)
        && weight.len() == 27 * shape.cin
        && bias.len() == c
        && input.len() == shape.cin * nx * plane
        && output.len() == c * nx * plane;
    if !fits || any_zero([c, cin_g, nx, ny, nz]) {
        return false;
    }
    let (zero, lo) = (rq.zero, rq.floor());
    let (v0, a0) = L::ZERO;
    let mut acc = [a0; ACC];
    let mut sums = [0i32; DW_PLANE];
    let acc = acc.get_mut(..nz * line).unwrap_or_default();
    let sums = sums.get_mut(..plane).unwrap_or_default();
    // Three transposed input planes, each line rewritten when the slot takes another plane.
    // (Chunk sizes below floored at 1: nonzero after the check above, but not visibly so to
    // the compiler.)
    let mut slots = [[v0; SLOT]; 3];
    let mut scratch = [0i16; SCRATCH];
    let vol = nx * plane;
    let gvol = cin_g * vol;
    for (ch, w_o) in weight.chunks_exact(27 * cin_g).enumerate() {
        // (Slices by index, not a zip of chunks: LLVM outlined that zip with its division.)
        let (Some(xg), Some(out)) =
            (input.get(ch * gvol..(ch + 1) * gvol), output.get_mut(ch * vol..(ch + 1) * vol))
        else {
            break;
        };
        let q = Requantizer::new(rq.multiplier(ch), zero, lo);
        let b = bias.get(ch).copied().unwrap_or(0);
        // 27 cin_g taps: |acc| <= 27 * 32 * 255 * 128 < 2^25, the folded stage's range.
        let fold = q.folded(b, 0);
        // The input plane (`c nx + xi`, of this group) each slot holds.
        let mut held = [usize::MAX; 3];
        // Output planes by residue mod dx: plane i reads input planes i - dx, i, i + dx, which
        // then sit in three different slots ((xi / dx) mod 3), two of them still there for
        // plane i + dx (with one input channel per group: the depthwise convs).
        let order = (0..dx).flat_map(|r| (r..nx).step_by(dx.max(1)));
        for i in order {
            let Some(out_plane) = out.get_mut(i * plane..(i + 1) * plane) else { continue };
            let per_channel = xg.chunks_exact(vol.max(1)).zip(w_o.chunks_exact(27));
            for (c, (x, w)) in per_channel.enumerate() {
                if c % L::CHANNELS == 0 {
                    acc.fill(a0);
                }
                for tx in 0..3 {
                    let Some(xi) = tap_index(i, tx, 1, dx, dx, nx) else { continue };
                    let s = xi.checked_div(dx).unwrap_or(0) % 3;
                    let (Some(slot), Some(tag)) = (slots.get_mut(s), held.get_mut(s)) else {
                        continue;
                    };
                    let padded = slot.get_mut(..nz * yrow).unwrap_or_default();
                    if *tag != c * nx + xi {
                        *tag = c * nx + xi;
                        let src = x.get(xi * plane..(xi + 1) * plane).unwrap_or_default();
                        L::transpose(src, zx, [ny, nz, dy], padded, &mut scratch);
                    }
                    let wt = |ty: usize, tz: usize| {
                        w.get((tx * 3 + ty) * 3 + tz).map_or(0, |&v| i32::from(v))
                    };
                    let w3 = core::array::from_fn(|tz| [wt(0, tz), wt(1, tz), wt(2, tz)]);
                    let g = Geometry { line, yrow, dy, dz };
                    L::taps(acc, padded, g, w3);
                }
                if (c + 1) % L::CHANNELS == 0 || c + 1 == cin_g {
                    L::fold(acc, [ny, nz], sums, c < L::CHANNELS);
                }
            }
            match fold {
                Some(f) => f.apply_slice(sums, out_plane),
                None => q.apply_row(b, sums.iter().copied(), out_plane),
            }
        }
    }
    true
}

/// One input plane (`Y x Z`, z fastest) of [`planes`], centred (`x - zx`) into the middles of
/// its `Z` lines of `ny + 2 dy` (the y borders untouched): line z is every nz-th value from z
/// on. The four lines of the `tiny` model's planes (`nz = 4`) are written side by side.
#[inline(always)]
fn transpose(src: &[i8], zx: i32, [ny, nz, dy]: [usize; 3], padded: &mut [i16]) {
    transpose_in(src, zx, [ny, nz, dy, ny + 2 * dy], padded);
}

/// [`transpose`] into lines of `yrow >= ny + 2 dy` (the values after the y padding untouched
/// too).
#[inline(always)]
fn transpose_in(src: &[i8], zx: i32, [ny, nz, dy, yrow]: [usize; 4], padded: &mut [i16]) {
    let yrow = yrow.max(1);
    let centred = |v: i8| (i32::from(v) - zx) as i16;
    if let (4, Some((l0, rest))) = (nz, padded.split_at_mut_checked(yrow)) {
        let (l1, rest) = rest.split_at_mut(yrow.min(rest.len()));
        let (l2, l3) = rest.split_at_mut(yrow.min(rest.len()));
        let r = dy..dy + ny;
        let mids =
            (l0.get_mut(r.clone()), l1.get_mut(r.clone()), l2.get_mut(r.clone()), l3.get_mut(r));
        if let (Some(m0), Some(m1), Some(m2), Some(m3)) = mids {
            for ((((row, d0), d1), d2), d3) in src.chunks_exact(4).zip(m0).zip(m1).zip(m2).zip(m3) {
                if let &[v0, v1, v2, v3] = row {
                    (*d0, *d1, *d2, *d3) = (centred(v0), centred(v1), centred(v2), centred(v3));
                }
            }
            return;
        }
    }
    for (z, line) in padded.chunks_exact_mut(yrow).enumerate() {
        let mid = line.get_mut(dy..dy + ny).unwrap_or_default();
        for (j, d) in mid.iter_mut().enumerate() {
            *d = src.get(j * nz + z).map_or(0, |&v| centred(v));
        }
    }
}

/// [`planes`]' accumulators (`Z x Y`) back in the output's order (`Y x Z`) into `sums`; four
/// lines side by side for `nz = 4`, as in [`transpose`].
#[inline(always)]
fn untranspose(acc: &[i32], [ny, nz]: [usize; 2], sums: &mut [i32]) {
    if nz == 4 {
        let mut lines = acc.chunks_exact(ny.max(1));
        if let (Some(a0), Some(a1), Some(a2), Some(a3)) =
            (lines.next(), lines.next(), lines.next(), lines.next())
        {
            let lines = a0.iter().zip(a1).zip(a2).zip(a3);
            for (row, (((&v0, &v1), &v2), &v3)) in sums.chunks_exact_mut(4).zip(lines) {
                row.copy_from_slice(&[v0, v1, v2, v3]);
            }
            return;
        }
    }
    for (j, row) in sums.chunks_exact_mut(nz.max(1)).enumerate() {
        for (z, s) in row.iter_mut().enumerate() {
            *s = acc.get(z * ny + j).copied().unwrap_or(0);
        }
    }
}

/// Channels per block of the depthwise fast path.
const DW_BLOCK: usize = 32;

/// [`conv3d_q`] by rows of i32 accumulators: the oracle of the fast path, and the kernel of the
/// layers outside it.
pub fn conv3d_q_rows(
    shape: Conv3d,
    input: &[i8],
    zx: i32,
    weight: &[i8],
    bias: &[i32],
    rq: Requant<'_>,
    output: &mut [i8],
) {
    debug_assert!(
        shape.groups >= 1 && shape.cin % shape.groups == 0 && shape.cout % shape.groups == 0
    );
    debug_assert!(shape.kernel.iter().all(|&k| k % 2 == 1));
    debug_assert!(shape.stride.iter().chain(&shape.dilation).all(|&v| v >= 1));
    debug_assert_eq!(input.len(), shape.input_len());
    debug_assert_eq!(weight.len(), shape.weight_len());
    debug_assert_eq!(output.len(), shape.output_len());
    let cin_g = shape.cin / shape.groups.max(1);
    let cout_g = shape.cout / shape.groups.max(1);
    let taps = shape.taps();
    check_layer(cin_g * taps, shape.cout, bias, &rq, zx);

    let [nx, ny, nz] = shape.size;
    let out_size = shape.out_size();
    let [kx, ky, kz] = shape.kernel;
    let [sx, sy, sz] = shape.stride;
    let [dx, dy, dz] = shape.dilation;
    let (px, py, pz) = (shape.pad(0), shape.pad(1), shape.pad(2));
    let out_vol = out_size[0] * out_size[1] * out_size[2];
    let in_vol = nx * ny * nz;
    let w_len = cin_g * taps;
    if out_vol == 0 || in_vol == 0 || taps == 0 || w_len == 0 || cout_g == 0 {
        return;
    }
    let mut tile = [0i32; TILE];
    let channels = output.chunks_exact_mut(out_vol).zip(weight.chunks_exact(w_len));
    for (o, (out_c, w_o)) in channels.enumerate() {
        let g = o.checked_div(cout_g).unwrap_or(0);
        let group = input.chunks_exact(in_vol).skip(g * cin_g).take(cin_g);
        for t in tiles3(out_size) {
            let acc = &mut tile[..t.len().min(TILE)];
            acc.fill(0);
            for (ci, x) in group.clone().enumerate() {
                let Some(wk) = w_o.get(ci * taps..ci * taps + taps) else { continue };
                for tx in 0..kx {
                    let Some(xi) = tap_index(t.i, tx, sx, dx, px, nx) else { continue };
                    for ty in 0..ky {
                        for (jj, acc_row) in acc.chunks_exact_mut(t.kn.max(1)).enumerate() {
                            let Some(yj) = tap_index(t.j0 + jj, ty, sy, dy, py, ny) else {
                                continue;
                            };
                            let at = (xi * ny + yj) * nz;
                            let in_row = x.get(at..at + nz).unwrap_or_default();
                            for tz in 0..kz {
                                let wt =
                                    wk.get((tx * ky + ty) * kz + tz).map_or(0, |&w| i32::from(w));
                                let first = (sz * t.k0 + tz * dz) as isize - pz as isize;
                                mac_zero(acc_row, in_row, zx, wt, sz, first);
                            }
                        }
                    }
                }
            }
            t.finish(out_c, out_size, acc, Stage::of(&rq, bias, o));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::activation::Act;
    use crate::ops::conv3d::conv3d;
    use crate::qops::requant::{Multiplier, QParams};
    use crate::qops::testutil::*;

    /// Textbook grouped conv on an explicitly zero-padded volume of `q - zx` values.
    fn oracle(s: Conv3d, x: &[i8], w: &[i8], case: &QCase) -> Vec<i8> {
        let pad = [s.pad(0), s.pad(1), s.pad(2)];
        let pn: [usize; 3] = core::array::from_fn(|a| s.size[a] + 2 * pad[a]);
        let mut padded = vec![0i64; s.cin * pn[0] * pn[1] * pn[2]];
        let [nx, ny, nz] = s.size;
        for c in 0..s.cin {
            for i in 0..nx {
                for j in 0..ny {
                    for k in 0..nz {
                        let dst =
                            ((c * pn[0] + i + pad[0]) * pn[1] + j + pad[1]) * pn[2] + k + pad[2];
                        padded[dst] =
                            i64::from(x[((c * nx + i) * ny + j) * nz + k]) - i64::from(case.zx);
                    }
                }
            }
        }
        let o_size = s.out_size();
        let (cin_g, cout_g) = (s.cin / s.groups, s.cout / s.groups);
        let mut out = vec![0i8; s.output_len()];
        for o in 0..s.cout {
            for i in 0..o_size[0] {
                for j in 0..o_size[1] {
                    for k in 0..o_size[2] {
                        let mut sum = 0i64;
                        for ci in 0..cin_g {
                            let c = (o / cout_g) * cin_g + ci;
                            for tx in 0..s.kernel[0] {
                                for ty in 0..s.kernel[1] {
                                    for tz in 0..s.kernel[2] {
                                        let qx = i * s.stride[0] + tx * s.dilation[0];
                                        let qy = j * s.stride[1] + ty * s.dilation[1];
                                        let qz = k * s.stride[2] + tz * s.dilation[2];
                                        let v =
                                            padded[((c * pn[0] + qx) * pn[1] + qy) * pn[2] + qz];
                                        let widx = (((o * cin_g + ci) * s.kernel[0] + tx)
                                            * s.kernel[1]
                                            + ty)
                                            * s.kernel[2]
                                            + tz;
                                        sum += i64::from(w[widx]) * v;
                                    }
                                }
                            }
                        }
                        out[((o * o_size[0] + i) * o_size[1] + j) * o_size[2] + k] =
                            case.out(o, sum);
                    }
                }
            }
        }
        out
    }

    fn random_shape(rng: &mut Rng) -> Conv3d {
        let depthwise = rng.range(0, 3) == 0;
        let cin = rng.range(1, 5);
        let (cout, groups) = if depthwise { (cin, cin) } else { (rng.range(1, 5), 1) };
        Conv3d {
            cin,
            cout,
            groups,
            size: [rng.range(1, 7), rng.range(1, 7), rng.range(1, 9)],
            kernel: core::array::from_fn(|_| rng.pick(&[1, 3])),
            stride: core::array::from_fn(|_| rng.range(1, 3)),
            dilation: core::array::from_fn(|_| rng.range(1, 5)),
        }
    }

    fn preset_shapes() -> [Conv3d; 8] {
        let l1 = [32, 32, 4];
        [
            Conv3d { dilation: [1, 1, 2], ..Conv3d::dense(4, 4, l1, [1, 1, 3]) },
            Conv3d { stride: [1, 1, 2], ..Conv3d::dense(4, 4, l1, [1, 1, 3]) },
            Conv3d { stride: [1, 2, 1], ..Conv3d::dense(4, 4, [32, 32, 2], [1, 3, 1]) },
            Conv3d { stride: [2, 1, 1], ..Conv3d::dense(4, 4, [32, 16, 2], [3, 1, 1]) },
            Conv3d { groups: 3, dilation: [3; 3], ..Conv3d::dense(3, 3, l1, [3, 3, 3]) },
            Conv3d { dilation: [5, 5, 5], ..Conv3d::dense(2, 2, [8, 8, 1], [3, 3, 3]) },
            Conv3d::dense(16, 2, [8, 8, 4], [3, 3, 3]),
            // A row longer than a tile: Z cut into chunks.
            Conv3d { groups: 2, ..Conv3d::dense(2, 2, [2, 3, 150], [3, 3, 3]) },
        ]
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn matches_padded_oracle_on_random_and_preset_shapes() {
        let mut rng = Rng::new(401);
        let mut shapes: Vec<_> = (0..400).map(|_| random_shape(&mut rng)).collect();
        shapes.extend(preset_shapes());
        for (n, s) in shapes.into_iter().enumerate() {
            let case = QCase::random(&mut rng, s.cout, s.taps() * s.cin / s.groups);
            let x = rng.i8s(s.input_len());
            let w = rng.i8s(s.weight_len());
            let mut got = vec![0x55; s.output_len()];
            conv3d_q(s, &x, case.zx, &w, &case.bias, case.rq(), &mut got);
            assert_eq!(got, oracle(s, &x, &w, &case), "case {n}: {s:?}");
        }
        assert_eq!(preset_shapes()[1].out_size(), [32, 32, 2]);
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn fast_paths_match_rows_bit_for_bit() {
        let mut rng = Rng::new(403);
        let mut shapes: Vec<_> = (0..300).map(|_| random_shape(&mut rng)).collect();
        // Wide layers: channel blocks, quads and triples with remainders, packed runs of 255.
        shapes.extend((0..120).map(|_| {
            let depthwise = rng.range(0, 4) == 0;
            let cin = rng.range(1, 36);
            let (cout, groups) = if depthwise { (cin, cin) } else { (rng.range(1, 70), 1) };
            Conv3d {
                cin,
                cout,
                groups,
                size: [rng.range(1, 5), rng.range(1, 5), rng.range(1, 6)],
                kernel: core::array::from_fn(|_| rng.pick(&[1, 3])),
                stride: core::array::from_fn(|_| rng.range(1, 3)),
                dilation: core::array::from_fn(|_| rng.range(1, 4)),
            }
        }));
        shapes.extend(preset_shapes());
        shapes.push(Conv3d::dense(16, 16, [6, 6, 4], [3, 3, 3]));
        for (n, s) in shapes.into_iter().enumerate() {
            let k = s.taps() * s.cin / s.groups;
            let case = QCase::random(&mut rng, s.cout, k);
            let x = rng.i8s(s.input_len());
            let w = rng.i8s(s.weight_len());
            let mut want = vec![0x55; s.output_len()];
            conv3d_q_rows(s, &x, case.zx, &w, &case.bias, case.rq(), &mut want);
            for dot in Dot::ALL {
                let mut got = vec![0x33; s.output_len()];
                let layer = Layer { weight: &w, bias: &case.bias, rq: case.rq(), zx: case.zx };
                let fast = conv3d_q_fast(dot, s, &x, layer, &mut got);
                assert_eq!(fast, k <= columns::K_MAX, "case {n}: {s:?}");
                if fast {
                    assert_eq!(got, want, "case {n} {dot:?}: {s:?}");
                }
            }
        }
    }

    /// A kernel longer than 3 on an axis (the preset has none) is left to the rows, which
    /// take any odd size: the fast path refuses it rather than dropping its outer taps.
    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn kernels_longer_than_three_run_the_rows() {
        let mut rng = Rng::new(405);
        for n in 0..60 {
            let mut s = random_shape(&mut rng);
            s.kernel[n % 3] = 5;
            let case = QCase::random(&mut rng, s.cout, s.taps() * s.cin / s.groups);
            let (x, w) = (rng.i8s(s.input_len()), rng.i8s(s.weight_len()));
            let layer = Layer { weight: &w, bias: &case.bias, rq: case.rq(), zx: case.zx };
            let mut got = vec![0x55; s.output_len()];
            assert!(!conv3d_q_fast(columns::DOT, s, &x, layer, &mut got), "case {n}: {s:?}");
            conv3d_q(s, &x, case.zx, &w, &case.bias, case.rq(), &mut got);
            assert_eq!(got, oracle(s, &x, &w, &case), "case {n}: {s:?}");
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn planes_match_rows_bit_for_bit() {
        let mut rng = Rng::new(404);
        let mut shapes: Vec<_> = (0..300)
            .map(|i| {
                let c = rng.range(1, 6);
                let size = [rng.range(1, 7), rng.range(1, 12), rng.range(1, 10)];
                let d = [rng.range(1, 5), rng.range(1, 5), rng.range(1, 5)];
                // Depthwise, dense to one channel, grouped with one output channel per group.
                let cin_g = [1, rng.range(1, 33), rng.range(1, 5)][i % 3];
                let groups = if i % 3 == 1 { 1 } else { c };
                let dense = Conv3d::dense(groups * cin_g, groups, size, [3, 3, 3]);
                Conv3d { dilation: d, groups, ..dense }
            })
            .collect();
        // ASPP's on the OCA level, the largest plane; OCA's head.
        shapes.extend((1..4).map(|d| Conv3d::depthwise(8, [32, 32, 4], d)));
        shapes.push(Conv3d::depthwise(2, [3, 16, 32], 2));
        shapes.push(Conv3d::dense(8, 1, [32, 32, 4], [3, 3, 3]));
        shapes.push(Conv3d::dense(32, 1, [2, 3, 4], [3, 3, 3]));
        for (n, s) in shapes.into_iter().enumerate() {
            let case = QCase::random(&mut rng, s.cout, 27 * s.cin / s.groups);
            let x = rng.i8s(s.input_len());
            let w = rng.i8s(s.weight_len());
            let mut want = vec![0x55; s.output_len()];
            conv3d_q_rows(s, &x, case.zx, &w, &case.bias, case.rq(), &mut want);
            for packed in [false, true] {
                let mut got = vec![0x33; s.output_len()];
                let layer = Layer { weight: &w, bias: &case.bias, rq: case.rq(), zx: case.zx };
                assert!(planes(layer, s, &x, &mut got, packed), "case {n} {packed}: {s:?}");
                assert_eq!(got, want, "case {n} {packed}: {s:?}");
            }
        }
        // The packed lines at their fields' extremes: every centred value -255 or 255 against
        // weights of -128 (eight channels to one: two folds of four).
        for (xv, zx) in [(-128i8, 127), (127, -128)] {
            let s = Conv3d::dense(8, 1, [3, 5, 4], [3, 3, 3]);
            let (x, w) = (vec![xv; s.input_len()], vec![-128i8; s.weight_len()]);
            let case = QCase::random(&mut rng, 1, 27 * 8);
            let layer = Layer { weight: &w, bias: &case.bias, rq: case.rq(), zx };
            let mut want = vec![0x55; s.output_len()];
            conv3d_q_rows(s, &x, zx, &w, &case.bias, case.rq(), &mut want);
            let mut got = vec![0x33; s.output_len()];
            assert!(planes(layer, s, &x, &mut got, true));
            assert_eq!(got, want, "extremes {xv} {zx}");
        }
        // Outside it: a plane above DW_PLANE; 33 input channels to one; two output channels.
        let case = QCase::random(&mut rng, 1, 27);
        let layer = Layer { weight: &[0; 27], bias: &case.bias, rq: case.rq(), zx: 0 };
        let big = Conv3d::depthwise(1, [1, 16, 33], 1);
        let mut out = vec![0; big.output_len()];
        assert!(!planes(layer, big, &vec![0; big.input_len()], &mut out, false));
        for s in [Conv3d::dense(33, 1, [2, 2, 2], [3; 3]), Conv3d::dense(2, 2, [2, 2, 2], [3; 3])] {
            let case = QCase::random(&mut rng, s.cout, 27 * s.cin);
            let w = vec![0; s.weight_len()];
            let layer = Layer { weight: &w, bias: &case.bias, rq: case.rq(), zx: 0 };
            let mut out = vec![0; s.output_len()];
            assert!(!planes(layer, s, &vec![0; s.input_len()], &mut out, true), "{s:?}");
        }
    }

    #[test]
    fn known_values() {
        // 1 x 3 x 1 x 1 input [1, 2, 3] - zx (zx = 1: [0, 1, 2]), kernel (3, 1, 1) = [1, 10, 100],
        // M = 1/2: zero padding on x, a padded tap adds nothing (not -zx).
        let s = Conv3d::dense(1, 1, [3, 1, 1], [3, 1, 1]);
        let half = Multiplier::from_f64(0.5).unwrap().to_pair();
        let rq = Requant { mult: &half, zero: 0, relu: false };
        let mut out = [0i8; 3];
        conv3d_q(s, &[1, 2, 3], 1, &[1, 10, 100], &[1], rq, &mut out);
        // acc = 1 + [0*10 + 1*100, 0*1 + 1*10 + 2*100, 1*1 + 2*10] = [101, 211, 22] -> / 2
        assert_eq!(out, [51, 106, 11]);
        // Depthwise: channel 1 must not see channel 0.
        let s = Conv3d { groups: 2, ..Conv3d::dense(2, 2, [1, 1, 1], [1, 1, 1]) };
        let one = [Multiplier::from_f64(1.0).unwrap().to_pair(); 2].concat();
        let rq = Requant { mult: &one, zero: 0, relu: false };
        conv3d_q(s, &[1, 2], 0, &[3, 4], &[0, 0], rq, &mut out[..2]);
        assert_eq!(out[..2], [3, 8]);
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn is_close_to_f32() {
        let mut rng = Rng::new(402);
        let mut informative = 0;
        let mut shapes: Vec<_> = (0..100).map(|_| random_shape(&mut rng)).collect();
        shapes.extend(preset_shapes());
        let count = shapes.len();
        for (n, s) in shapes.into_iter().enumerate() {
            let relu = rng.range(0, 2) == 0;
            let (qx, x, px) = quantised_input(&mut rng, s.input_len(), -1.0, 1.5);
            let w = rng.vec(s.weight_len(), -0.5, 0.5);
            let b = rng.vec(s.cout, -0.5, 0.5);
            let per_out = s.weight_len() / s.cout;
            let layer = QLayer::new(&w, &b, s.cout, |i| i / per_out, px.scale, 1.0);
            let act = if relu { Act::Relu } else { Act::Identity };
            let mut want = vec![0.0; s.output_len()];
            conv3d(s, &x, &layer.w, Some(&layer.b), act, &mut want);
            let (ylo, yhi) = range_of(&want);
            let y = QParams::from_range(ylo, yhi);
            let mult = layer.mult(&y);
            let rq = Requant { mult: &mult, zero: y.zero, relu };
            let mut got = vec![0; s.output_len()];
            conv3d_q(s, &qx, px.zero, &layer.qw, &layer.qb, rq, &mut got);
            informative +=
                usize::from(assert_lsb(&got, &want, &y, 1, &std::format!("case {n}: {s:?}")));
        }
        assert!(2 * informative >= count, "{informative}");
    }
}
