//! int8 2D encoder/decoder kernels, the quantised twins of [`crate::ops::conv2d`].
//!
//! - [`conv2d_erp_q`]: 3x3 conv on an equirectangular map, padding circular along W and zero
//!   along H, stride 1 or 2.
//! - [`upsample_bilinear2x_q`]: the integer bilinear x2 upsample (`align_corners=True`) of
//!   `docs/QUANTIZATION.md`, on `q` in the input's own quantisation.
//! - [`conv2d_erp_up_concat_q`]: the decoder's fused conv on `[up2(deep); skip]`, the two parts
//!   with their own zero points.

pub use crate::ops::conv2d::{Conv2dErp, UpConcatConv2dErp, Upsample2x};

use super::columns::{self, Dot, Layer};
#[cfg(test)]
use super::requant::rdbpot_i64;
use super::requant::Requant;
use super::row::{finish, mac_wrap, Stage, TILE};
use super::{any_zero, check_layer, check_zero};

/// The two inputs of [`conv2d_erp_up_concat_q`], each with its zero point.
#[derive(Clone, Copy, Debug)]
pub struct UpConcatQ<'a> {
    /// `c_deep x h/2 x w/2`, upsampled inside the conv.
    pub deep: &'a [i8],
    /// Its zero point.
    pub z_deep: i32,
    /// `c_skip x h x w`.
    pub skip: &'a [i8],
    /// Its zero point.
    pub z_skip: i32,
}

/// Input row read by padded row index `padded` (`s*i + kh`, one above the real row), or
/// `None` in the zero padding.
#[inline]
fn tap_row(padded: usize, h: usize) -> Option<usize> {
    let r = padded.checked_sub(1)?;
    (r < h).then_some(r)
}

/// The three input columns `(c - 1, c, c + 1) mod w` of a 3x3 ERP window centred on column `c`
/// (`c < w`, `w >= 2`).
#[inline(always)]
fn window_cols(c: usize, w: usize) -> [usize; 3] {
    [if c == 0 { w - 1 } else { c - 1 }, c, if c + 1 >= w { 0 } else { c + 1 }]
}

/// The nine taps of a 3x3 ERP window of every channel of `input` (channel planes `plane` long)
/// into `col`, nine per channel in the weights' order: tap row `kh` reads
/// `x[rows[kh] + cols[kw]]`, `None` a row in the zero padding (gathered as `z`). Away from the
/// seam and the padding (the common case) each tap row is one checked 3-byte copy; otherwise
/// tap by tap ([`taps9`]).
#[inline(always)]
fn gather9(
    col: &mut [i8],
    input: &[i8],
    plane: usize,
    rows: [Option<usize>; 3],
    cols: [usize; 3],
    z: i8,
) {
    let parts = col.chunks_exact_mut(9);
    let planes = input.chunks_exact(plane.max(1));
    let ([Some(r0), Some(r1), Some(r2)], true) = (rows, cols[0] + 2 == cols[2]) else {
        for (part, x) in parts.zip(planes) {
            taps9(part, x, rows, cols, z);
        }
        return;
    };
    let [a, b, c] = [r0 + cols[0], r1 + cols[0], r2 + cols[0]];
    for (part, x) in parts.zip(planes) {
        match (x.get(a..a + 3), x.get(b..b + 3), x.get(c..c + 3)) {
            (Some(ta), Some(tb), Some(tc)) => {
                let (pa, rest) = part.split_at_mut(3);
                let (pb, pc) = rest.split_at_mut(3);
                pa.copy_from_slice(ta);
                pb.copy_from_slice(tb);
                pc.copy_from_slice(tc);
            }
            _ => taps9(part, x, rows, cols, z),
        }
    }
}

/// One channel's nine taps of [`gather9`], one by one (`z` for a row in the padding or a read
/// past `x`).
#[inline(always)]
fn taps9(part: &mut [i8], x: &[i8], rows: [Option<usize>; 3], cols: [usize; 3], z: i8) {
    for (taps, r) in part.chunks_exact_mut(3).zip(rows) {
        for (t, &q) in taps.iter_mut().zip(&cols) {
            *t = r.and_then(|r| x.get(r + q)).copied().unwrap_or(z);
        }
    }
}

fn check(shape: &Conv2dErp, weight: &[i8]) {
    debug_assert!(shape.stride == 1 || shape.stride == 2, "stride {}", shape.stride);
    debug_assert!(shape.stride == 1 || (shape.h % 2 == 0 && shape.w % 2 == 0), "odd map, stride 2");
    debug_assert!(shape.w >= 2, "circular padding needs w >= 2");
    debug_assert_eq!(weight.len(), shape.weight_len());
}

/// int8 3x3 convolution over `cin x h x w` with padding 1, circular along W and zero along H:
/// `acc[o, i, j] = sat(bias[o] + sum_c sum_{kh, kw}
/// (x[c, s*i + kh - 1, (s*j + kw - 1) mod w] - zx) * w[o, c, kh, kw])` over the rows inside
/// `0..h`, then
/// `out = clamp(z_y + M[o] acc, lo, 127)` ([`Requant`]). The geometry is
/// [`crate::ops::conv2d::conv2d_erp`]'s.
///
/// # Shapes
/// - `input`: `cin x h x w`, zero point `zx`
/// - `weight`: `[cout, cin, 3, 3]`; `bias`: `cout`; `rq.mult`: `cout` pairs
/// - `output`: `cout x h/s x w/s`
///
/// # Panics
/// Debug builds assert the slice lengths, `stride` in {1, 2}, even `h` and `w` for stride 2,
/// `w >= 2`, int8 zero points and `9 cin <=` [`super::MAX_TAPS`]; the pipeline guarantees them
/// from the fixed preset. A release build never panics: a too-short slice leaves outputs
/// unwritten.
///
/// Runs on the column fast path (`qops::columns`) when the slice lengths are exact, otherwise
/// on [`conv2d_erp_q_rows`]; both give the same bits.
pub fn conv2d_erp_q(
    shape: Conv2dErp,
    input: &[i8],
    zx: i32,
    weight: &[i8],
    bias: &[i32],
    rq: Requant<'_>,
    output: &mut [i8],
) {
    let layer = Layer { weight, bias, rq, zx };
    if !conv2d_erp_q_fast(columns::DOT, shape, input, layer, output) {
        conv2d_erp_q_rows(shape, input, zx, weight, bias, rq, output);
    }
}

/// [`conv2d_erp_q`] on the column fast path with the dot flavour `dot`; `false` (nothing
/// written) when the layer is outside it.
pub(super) fn conv2d_erp_q_fast(
    dot: Dot,
    shape: Conv2dErp,
    input: &[i8],
    layer: Layer<'_>,
    output: &mut [i8],
) -> bool {
    let (h, w, s) = (shape.h, shape.w, shape.stride);
    let (oh, ow) = (shape.out_h(), shape.out_w());
    let exact = (s == 1 || s == 2)
        && input.len() == shape.input_len()
        && output.len() == shape.output_len()
        && layer.bias.len() == shape.cout;
    if !exact || any_zero([oh, ow, h, w, shape.cin]) {
        return false;
    }
    let (plane, npos, k) = (h * w, oh * ow, 9 * shape.cin);
    let zx8 = layer.zx.clamp(-128, 127) as i8;
    // Position p = (i, j): tap rows s i - 1 ..= s i + 1 (zero padded), columns s j - 1 ..=
    // s j + 1 (wrapped; s j < w).
    let gather = |p: usize, col: &mut [i8]| {
        let (i, j) = columns::div_rem(p, ow);
        let rows: [Option<usize>; 3] =
            core::array::from_fn(|kh| tap_row(s * i + kh, h).map(|r| r * w));
        let cols = window_cols(s * j, w);
        gather9(col, input, plane, rows, cols, zx8);
    };
    let zsum = |w_o: &[i8]| layer.zx.wrapping_mul(w_o.iter().map(|&v| i32::from(v)).sum::<i32>());
    let geometry = columns::Shape { k, npos, stride: npos, span: npos };
    columns::run_gather(dot, layer, geometry, output, zsum, gather, |p| p)
}

/// [`conv2d_erp_q`] by rows of i32 accumulators: the oracle of the fast path, and the kernel of
/// the layers outside it.
pub fn conv2d_erp_q_rows(
    shape: Conv2dErp,
    input: &[i8],
    zx: i32,
    weight: &[i8],
    bias: &[i32],
    rq: Requant<'_>,
    output: &mut [i8],
) {
    check(&shape, weight);
    check_layer(9 * shape.cin, shape.cout, bias, &rq, zx);
    debug_assert_eq!(input.len(), shape.input_len());
    debug_assert_eq!(output.len(), shape.output_len());
    let (h, w, s) = (shape.h, shape.w, shape.stride);
    let (oh, ow) = (shape.out_h(), shape.out_w());
    let w_len = shape.cin * 9;
    if any_zero([oh, ow, oh * ow, h, w, h * w, w_len]) {
        return;
    }
    let mut tile = [0i32; TILE];
    let channels = output.chunks_exact_mut(oh * ow).zip(weight.chunks_exact(w_len));
    for (o, (out_c, w_o)) in channels.enumerate() {
        let st = Stage::of(&rq, bias, o);
        for (i, out_row) in out_c.chunks_exact_mut(ow).enumerate() {
            for (t, out_tile) in out_row.chunks_mut(TILE).enumerate() {
                let acc = &mut tile[..out_tile.len().min(TILE)];
                acc.fill(0);
                let j0 = (s * t * TILE) as isize;
                for (wk, x) in w_o.chunks_exact(9).zip(input.chunks_exact(h * w)) {
                    for (kh, w_row) in wk.chunks_exact(3).enumerate() {
                        let Some(r) = tap_row(s * i + kh, h) else { continue };
                        let row = x.chunks_exact(w).nth(r).unwrap_or_default();
                        for (kw, &wt) in w_row.iter().enumerate() {
                            mac_wrap(acc, row, zx, i32::from(wt), s, j0 + kw as isize - 1);
                        }
                    }
                }
                finish(out_tile, acc, st);
            }
        }
    }
}

/// One of the `2^14` fixed-point bilinear weights.
const LAMBDA_ONE: i32 = 1 << 14;

/// Source taps of output index `i` along one axis of an `n_in -> n_out` align-corners resize,
/// in integers: `i0 = floor(i (n_in - 1) / (n_out - 1))`, `i1 = min(i0 + 1, n_in - 1)`,
/// `lambda = round(frac * 2^14)` with `frac = (i (n_in - 1) mod (n_out - 1)) / (n_out - 1)`,
/// rounded half up (`(2^15 rem + den) / (2 den)`).
#[inline]
fn source_q(i: usize, n_in: usize, n_out: usize) -> (usize, usize, i64) {
    if n_out < 2 || n_in < 2 {
        return (0, 0, 0);
    }
    let (num, den) = (i * (n_in - 1), n_out - 1);
    let i0 = (num / den).min(n_in - 1);
    let rem = (num - i0 * den) as i64;
    let den = den as i64;
    let lambda = ((rem << 15) + den) / (2 * den);
    (i0, (i0 + 1).min(n_in - 1), lambda)
}

/// Most output columns whose source taps [`UpCols`] holds (a wider row computes them per
/// value).
const UP_COLS: usize = 512;

/// The source taps `(c0, c1, lambda)` ([`source_q`]) of every output column of a `w -> 2w`
/// row upsample, computed once per layer rather than per row and channel; empty when `2w` is
/// above [`UP_COLS`].
struct UpCols {
    taps: [(u32, u32, i32); UP_COLS],
    len: usize,
}

impl UpCols {
    fn new(w: usize) -> Self {
        let mut taps = [(0, 0, 0); UP_COLS];
        let len = if 2 * w <= UP_COLS { 2 * w } else { 0 };
        for (j, t) in taps.iter_mut().enumerate().take(len) {
            let (c0, c1, lw) = source_q(j, w, 2 * w);
            // (c0, c1 < w <= 256 and lambda <= 2^14: no truncation.)
            *t = (c0 as u32, c1 as u32, lw as i32);
        }
        Self { taps, len }
    }

    /// The taps of `2w` columns: the table's, or `None` for another width.
    fn get(&self, n: usize) -> Option<&[(u32, u32, i32)]> {
        self.taps.get(..self.len).filter(|t| t.len() == n)
    }
}

/// The bilinear blend of the 2 x 2 neighbours `[top c0, top c1, bottom c0, bottom c1]` with
/// the column and row weights `lw, lh` in `[0, 2^14]`: `rdbpot(sum q * w_h * w_w, 28)`, the
/// weights `(2^14 - lambda) or lambda` per axis (a test checks it against that i64 sum,
/// [`blend_i64`]). In i32: the row blends `t` and `b` are within `2^21`; the sum is
/// `S = 2^14 t + lh (b - t)`, and with `b - t = 2^11 dh + dl` (`0 <= dl < 2^11`) and
/// `lh dl = 2^11 u + rem` (`0 <= rem < 2^11`), `S = 2^11 V + rem` for
/// `V = 8 t + lh dh + u` (`|V| < 2^26`), so `S < 0` exactly when `V < 0`. The rounding divide
/// `(S + 2^27 - (S < 0)) >> 28` is then `(V + 2^16 - (S < 0 && rem = 0)) >> 17`: the low
/// `rem - (S < 0)`, in `[-1, 2^11)`, moves the quotient only when it is -1. The weights are
/// non-negative and sum to 2^28: the blend stays within the inputs' range, the clamp never
/// bites.
#[inline(always)]
fn blend_i32([q00, q01, q10, q11]: [i32; 4], lw: i32, lh: i32) -> i8 {
    let t = (LAMBDA_ONE - lw) * q00 + lw * q01;
    let b = (LAMBDA_ONE - lw) * q10 + lw * q11;
    let d = b - t;
    let p = lh * (d & 2047);
    let v = 8 * t + lh * (d >> 11) + (p >> 11);
    let exact_neg = i32::from(v < 0 && p & 2047 == 0);
    ((v + (1 << 16) - exact_neg) >> 17).clamp(-128, 127) as i8
}

/// [`blend_i32`] as the i64 sum it equals (the test oracle).
#[cfg(test)]
fn blend_i64([q00, q01, q10, q11]: [i32; 4], lw: i32, lh: i32) -> i8 {
    let (one, lw, lh) = (i64::from(LAMBDA_ONE), i64::from(lw), i64::from(lh));
    let [q00, q01, q10, q11] = [q00, q01, q10, q11].map(i64::from);
    let t = (one - lw) * q00 + lw * q01;
    let b = (one - lw) * q10 + lw * q11;
    rdbpot_i64((one - lh) * t + lh * b, 28).clamp(-128, 127) as i8
}

/// Output row `y` (of `2h`) of the integer upsample of one channel map `x` (`h x w`) into
/// `out` (`2w`): `rdbpot(sum q * w_h * w_w, 28)` over the 2 x 2 neighbours, weights
/// `(2^14 - lambda) or lambda` per axis, in i32 ([`blend_i32`]); the column taps from `cols`
/// where it holds this width's.
#[inline]
fn upsample_row_q(x: &[i8], (h, w): (usize, usize), y: usize, cols: &UpCols, out: &mut [i8]) {
    let (r0, r1, lh) = source_q(y, h, 2 * h);
    let row = |r: usize| x.get(r * w..r * w + w).unwrap_or_default();
    let (top, bottom) = (row(r0), row(r1));
    let lh = lh as i32;
    let blend = |(c0, c1, lw): (usize, usize, i64)| {
        let q = |row: &[i8], c: usize| row.get(c).map_or(0, |&v| i32::from(v));
        let q = [q(top, c0), q(top, c1), q(bottom, c0), q(bottom, c1)];
        blend_i32(q, lw as i32, lh)
    };
    match cols.get(out.len()) {
        Some(taps) => {
            for (o, &(c0, c1, lw)) in out.iter_mut().zip(taps) {
                *o = blend((c0 as usize, c1 as usize, i64::from(lw)));
            }
        }
        None => {
            for (j, o) in out.iter_mut().enumerate() {
                *o = blend(source_q(j, w, 2 * w));
            }
        }
    }
}

/// Integer bilinear x2 upsample with `align_corners=True` (`docs/QUANTIZATION.md`, "Bilinear x2
/// upsample"), per channel, on `q` directly: the output has the input's scale and zero point.
/// No wrap-around along W (the corners align to the map edges), as
/// [`crate::ops::conv2d::upsample_bilinear2x`].
///
/// # Shapes
/// - `input`: `c x h x w`
/// - `output`: `c x 2h x 2w`
///
/// # Panics
/// Debug builds assert the slice lengths and `h, w >= 1`; the pipeline guarantees them from the
/// fixed preset. A release build never panics: a too-short slice leaves outputs unwritten.
pub fn upsample_bilinear2x_q(shape: Upsample2x, input: &[i8], output: &mut [i8]) {
    debug_assert!(shape.h >= 1 && shape.w >= 1);
    debug_assert_eq!(input.len(), shape.input_len());
    debug_assert_eq!(output.len(), shape.output_len());
    let (h, w) = (shape.h, shape.w);
    let plane = h * w;
    if any_zero([w, 2 * w, plane, 4 * plane]) {
        return;
    }
    let cols = UpCols::new(w);
    for (out_c, x) in output.chunks_exact_mut(4 * plane).zip(input.chunks_exact(plane)) {
        for (y, out_row) in out_c.chunks_exact_mut(2 * w).enumerate() {
            upsample_row_q(x, (h, w), y, &cols, out_row);
        }
    }
}

// An inherent impl beside the int8 kernel that needs it (same crate, so allowed): the f32
// kernel's scratch is three f32 rows, this one three int8 rows per deep channel.
impl UpConcatConv2dErp {
    /// Scratch of [`conv2d_erp_up_concat_q`], in int8 elements: three upsampled rows of every
    /// deep channel, `3 * c_deep * w`.
    pub const fn scratch_len_q(&self) -> usize {
        3 * self.c_deep * self.w
    }
}

/// int8 stride-1 3x3 ERP conv ([`conv2d_erp_q`]) on the channel concat `[up2(deep); skip]`,
/// `up2` being [`upsample_bilinear2x_q`], without materialising the concat.
///
/// `deep` (zero point `z_deep`) is upsampled in its own quantisation, so the upsampled value
/// enters the conv as `q_up - z_deep`; `skip` enters as `q - z_skip`. The weights of the two
/// channel blocks carry the scale difference (`docs/QUANTIZATION.md`, "Concatenation"): one
/// multiplier per output channel serves both. The result equals [`conv2d_erp_q`] on the
/// materialised concat with per-part zero points, exactly.
///
/// The upsampled rows `i - 1, i, i + 1` of every deep channel are kept in `scratch` (a rolling
/// window, slot `row mod 3`), each computed once.
///
/// # Shapes
/// - `deep`: `c_deep x h/2 x w/2`; `skip`: `c_skip x h x w`
/// - `weight`: `[cout, c_deep + c_skip, 3, 3]`; `bias`: `cout`; `rq.mult`: `cout` pairs
/// - `scratch`: [`UpConcatConv2dErp::scratch_len_q`] (`3 * c_deep * w`; contents on entry
///   ignored, on exit unspecified)
/// - `output`: `cout x h x w`
///
/// # Panics
/// Debug builds assert the slice lengths, even `h`, `w` with `w >= 2`, int8 zero points and
/// `9 (c_deep + c_skip) <=` [`super::MAX_TAPS`]; the pipeline guarantees them from the fixed
/// preset. A release build never panics: a too-short slice leaves outputs unwritten.
///
/// Runs on the column fast path (`qops::columns`, one call per output row, the two parts'
/// zero points folded out separately) when the slice lengths are exact, otherwise on
/// [`conv2d_erp_up_concat_q_rows`]; both give the same bits.
pub fn conv2d_erp_up_concat_q(
    shape: UpConcatConv2dErp,
    inputs: UpConcatQ<'_>,
    weight: &[i8],
    bias: &[i32],
    rq: Requant<'_>,
    scratch: &mut [i8],
    output: &mut [i8],
) {
    let layer = Layer { weight, bias, rq, zx: inputs.z_deep };
    if !up_concat_q_fast(columns::DOT, shape, inputs, layer, scratch, output) {
        conv2d_erp_up_concat_q_rows(shape, inputs, weight, bias, rq, scratch, output);
    }
}

/// [`conv2d_erp_up_concat_q`] on the column fast path with the dot flavour `dot` (`layer.zx` is
/// unused: each part has its own zero point); `false` (nothing written) when the layer is
/// outside it.
pub(super) fn up_concat_q_fast(
    dot: Dot,
    shape: UpConcatConv2dErp,
    UpConcatQ { deep, z_deep, skip, z_skip }: UpConcatQ<'_>,
    layer: Layer<'_>,
    scratch: &mut [i8],
    output: &mut [i8],
) -> bool {
    let (h, w, cd) = (shape.h, shape.w, shape.c_deep);
    let cin = shape.conv().cin;
    let (dh, dw) = (h / 2, w / 2);
    let k = 9 * cin;
    let exact = h % 2 == 0
        && w % 2 == 0
        && deep.len() == shape.deep_len()
        && skip.len() == shape.skip_len()
        && scratch.len() == shape.scratch_len_q()
        && output.len() == shape.conv().output_len()
        && layer.bias.len() == shape.cout
        && layer.weight.len() == shape.cout * k
        && layer.rq.mult.len() == 2 * shape.cout
        && k <= columns::K_MAX;
    if !exact || any_zero([w, h, h * w, dh * dw, cin, shape.cout]) {
        return false;
    }
    let (zd8, zs8) = (z_deep.clamp(-128, 127) as i8, z_skip.clamp(-128, 127) as i8);
    let zsum = |w_o: &[i8]| {
        let (wd, ws) = w_o.split_at(w_o.len().min(9 * cd));
        let sum = |v: &[i8]| v.iter().map(|&x| i32::from(x)).sum::<i32>();
        z_deep.wrapping_mul(sum(wd)).wrapping_add(z_skip.wrapping_mul(sum(ws)))
    };
    let plane = h * w;
    let rows_len = (shape.cout - 1) * plane + w;
    let cols = UpCols::new(dw);
    for i in 0..h {
        // Rows i - 1, i, i + 1 of up2(deep) at slot (row mod 3) of each channel's three.
        let first_new = if i == 0 { 0 } else { i + 1 };
        for y in first_new..(i + 2).min(h) {
            let maps = deep.chunks_exact(dh * dw).zip(scratch.chunks_exact_mut(3 * w));
            for (x, rows) in maps.take(cd) {
                if let Some(slot) = rows.chunks_exact_mut(w).nth(y % 3) {
                    upsample_row_q(x, (dh, dw), y, &cols, slot);
                }
            }
        }
        // Per tap row kh: the input row, or None in the zero padding.
        let rows: [Option<usize>; 3] = core::array::from_fn(|kh| tap_row(i + kh, h));
        // The deep part's rows at their slots of each channel's three, the skip part's in its
        // plane.
        let (up_rows, skip_rows) =
            (rows.map(|r| r.map(|r| (r % 3) * w)), rows.map(|r| r.map(|r| r * w)));
        let ups: &[i8] = scratch;
        let gather = |j: usize, col: &mut [i8]| {
            let cols = window_cols(j, w);
            let (cdeep, cskip) = col.split_at_mut(col.len().min(9 * cd));
            gather9(cdeep, ups, 3 * w, up_rows, cols, zd8);
            gather9(cskip, skip, plane, skip_rows, cols, zs8);
        };
        let Some(out) = output.get_mut(i * w..i * w + rows_len) else { return false };
        let geometry = columns::Shape { k, npos: w, stride: plane, span: w };
        if !columns::run_gather(dot, layer, geometry, out, zsum, gather, |j| j) {
            return false;
        }
    }
    true
}

/// [`conv2d_erp_up_concat_q`] by rows of i32 accumulators: the oracle of the fast path, and the
/// kernel of the layers outside it.
pub fn conv2d_erp_up_concat_q_rows(
    shape: UpConcatConv2dErp,
    UpConcatQ { deep, z_deep, skip, z_skip }: UpConcatQ<'_>,
    weight: &[i8],
    bias: &[i32],
    rq: Requant<'_>,
    scratch: &mut [i8],
    output: &mut [i8],
) {
    let conv = shape.conv();
    check(&conv, weight);
    check_layer(9 * conv.cin, shape.cout, bias, &rq, z_deep);
    check_zero(z_skip);
    debug_assert!(shape.h % 2 == 0 && shape.w % 2 == 0, "up2 output must have even size");
    debug_assert_eq!(deep.len(), shape.deep_len());
    debug_assert_eq!(skip.len(), shape.skip_len());
    debug_assert_eq!(scratch.len(), shape.scratch_len_q());
    debug_assert_eq!(output.len(), conv.output_len());
    let (h, w) = (shape.h, shape.w);
    let (dh, dw) = (h / 2, w / 2);
    let plane = h * w;
    let cin = conv.cin;
    if any_zero([w, 3 * w, plane, dh * dw, cin, cin * 9]) {
        return;
    }
    let mut tile = [0i32; TILE];
    let cols = UpCols::new(dw);
    for i in 0..h {
        // Rows i - 1, i, i + 1 of up2(deep) at slot (row mod 3) of each channel's three.
        let first_new = if i == 0 { 0 } else { i + 1 };
        for y in first_new..(i + 2).min(h) {
            let maps = deep.chunks_exact(dh * dw).zip(scratch.chunks_exact_mut(3 * w));
            for (x, rows) in maps.take(shape.c_deep) {
                if let Some(slot) = rows.chunks_exact_mut(w).nth(y % 3) {
                    upsample_row_q(x, (dh, dw), y, &cols, slot);
                }
            }
        }
        let channels = output.chunks_exact_mut(plane).zip(weight.chunks_exact(cin * 9));
        for (o, (out_c, w_o)) in channels.enumerate().take(shape.cout) {
            let st = Stage::of(&rq, bias, o);
            let out_row = out_c.chunks_exact_mut(w).nth(i).unwrap_or_default();
            for (t, out_tile) in out_row.chunks_mut(TILE).enumerate() {
                let acc = &mut tile[..out_tile.len().min(TILE)];
                acc.fill(0);
                let j0 = (t * TILE) as isize;
                for (c, wk) in w_o.chunks_exact(9).enumerate() {
                    for (kh, w_row) in wk.chunks_exact(3).enumerate() {
                        let Some(r) = tap_row(i + kh, h) else { continue };
                        let (at, z) = if c < shape.c_deep {
                            ((c * 3 + r % 3) * w, z_deep)
                        } else {
                            (((c - shape.c_deep) * h + r) * w, z_skip)
                        };
                        let src = if c < shape.c_deep { &*scratch } else { skip };
                        let row = src.get(at..at + w).unwrap_or_default();
                        for (kw, &wt) in w_row.iter().enumerate() {
                            mac_wrap(acc, row, z, i32::from(wt), 1, j0 + kw as isize - 1);
                        }
                    }
                }
                finish(out_tile, acc, st);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::activation::Act;
    use crate::ops::conv2d::{conv2d_erp, conv2d_erp_up_concat, upsample_bilinear2x, UpConcat};
    use crate::qops::requant::{Multiplier, QParams};
    use crate::qops::testutil::*;

    /// Textbook conv on an explicitly padded input of `q - z` values (circular columns, zero
    /// rows); `zs[c]` is input channel `c`'s zero point.
    fn conv_oracle(s: Conv2dErp, x: &[i8], zs: &[i32], wt: &[i8], case: &QCase) -> Vec<i8> {
        let (h, w) = (s.h, s.w);
        let (ph, pw) = (h + 2, w + 2);
        let mut padded = vec![0i64; s.cin * ph * pw];
        for c in 0..s.cin {
            for r in 0..h {
                for q in 0..pw {
                    let col = (q as isize - 1).rem_euclid(w as isize) as usize;
                    padded[(c * ph + r + 1) * pw + q] =
                        i64::from(x[(c * h + r) * w + col]) - i64::from(zs[c]);
                }
            }
        }
        let (oh, ow) = (s.out_h(), s.out_w());
        let mut out = vec![0i8; s.cout * oh * ow];
        for o in 0..s.cout {
            for i in 0..oh {
                for j in 0..ow {
                    let mut sum = 0i64;
                    for c in 0..s.cin {
                        for kh in 0..3 {
                            for kw in 0..3 {
                                let v =
                                    padded[(c * ph + s.stride * i + kh) * pw + s.stride * j + kw];
                                sum += i64::from(wt[((o * s.cin + c) * 3 + kh) * 3 + kw]) * v;
                            }
                        }
                    }
                    out[(o * oh + i) * ow + j] = case.out(o, sum);
                }
            }
        }
        out
    }

    /// The integer bilinear per output pixel, from the rational definition: lambda by f64
    /// rounding of `rem * 2^14 / den`, the blend rounded by sign and magnitude.
    fn upsample_oracle(s: Upsample2x, x: &[i8]) -> Vec<i8> {
        let (h, w) = (s.h, s.w);
        let (oh, ow) = (2 * h, 2 * w);
        let axis = |i: usize, n_in: usize, n_out: usize| -> (usize, usize, i128) {
            let (num, den) = (i * (n_in - 1), n_out - 1);
            let i0 = num / den;
            let frac = (num % den) as f64 / den as f64;
            (i0, if i0 + 1 < n_in { i0 + 1 } else { i0 }, (frac * 16384.0).round() as i128)
        };
        let mut out = vec![0i8; s.output_len()];
        for c in 0..s.c {
            for y in 0..oh {
                let (y0, y1, lh) = axis(y, h, oh);
                for xo in 0..ow {
                    let (x0, x1, lw) = axis(xo, w, ow);
                    let at = |r: usize, q: usize| i128::from(x[(c * h + r) * w + q]);
                    let mut v = 0i128;
                    for (r, wr) in [(y0, 16384 - lh), (y1, lh)] {
                        for (q, wq) in [(x0, 16384 - lw), (x1, lw)] {
                            v += at(r, q) * wr * wq;
                        }
                    }
                    out[(c * oh + y) * ow + xo] = ref_rdbpot(v, 28) as i8;
                }
            }
        }
        out
    }

    fn random_conv(rng: &mut Rng) -> Conv2dErp {
        let stride = rng.range(1, 3);
        let (h, w) = if stride == 2 {
            (2 * rng.range(1, 6), 2 * rng.range(1, 40))
        } else {
            (rng.range(1, 9), rng.range(2, 80))
        };
        Conv2dErp { cin: rng.range(1, 6), cout: rng.range(1, 5), h, w, stride }
    }

    fn run_conv(s: Conv2dErp, x: &[i8], wt: &[i8], case: &QCase) -> Vec<i8> {
        let mut got = vec![0x55; s.output_len()];
        conv2d_erp_q(s, x, case.zx, wt, &case.bias, case.rq(), &mut got);
        got
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn conv2d_erp_q_matches_padded_oracle_on_random_shapes() {
        let mut rng = Rng::new(101);
        for n in 0..300 {
            let s = random_conv(&mut rng);
            let case = QCase::random(&mut rng, s.cout, 9 * s.cin);
            let x = rng.i8s(s.input_len());
            let wt = rng.i8s(s.weight_len());
            let got = run_conv(s, &x, &wt, &case);
            let want = conv_oracle(s, &x, &vec![case.zx; s.cin], &wt, &case);
            assert_eq!(got, want, "case {n}: {s:?}");
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn conv2d_erp_q_fast_paths_match_rows_bit_for_bit() {
        let mut rng = Rng::new(103);
        let mut shapes: Vec<_> = (0..200).map(|_| random_conv(&mut rng)).collect();
        // Wide layers (quads, triples, channel blocks, packed runs) and the preset's widest.
        shapes.extend((0..60).map(|_| Conv2dErp {
            cin: rng.range(1, 60),
            cout: rng.range(1, 50),
            ..random_conv(&mut rng)
        }));
        shapes.push(Conv2dErp { cin: 48, cout: 48, h: 6, w: 24, stride: 1 });
        shapes.push(Conv2dErp { cin: 3, cout: 16, h: 4, w: 384, stride: 2 });
        for (n, s) in shapes.into_iter().enumerate() {
            let case = QCase::random(&mut rng, s.cout, 9 * s.cin);
            let x = rng.i8s(s.input_len());
            let wt = rng.i8s(s.weight_len());
            let mut want = vec![0x55; s.output_len()];
            conv2d_erp_q_rows(s, &x, case.zx, &wt, &case.bias, case.rq(), &mut want);
            for dot in Dot::ALL {
                let mut got = vec![0x33; s.output_len()];
                let layer = Layer { weight: &wt, bias: &case.bias, rq: case.rq(), zx: case.zx };
                let fast = conv2d_erp_q_fast(dot, s, &x, layer, &mut got);
                assert_eq!(fast, 9 * s.cin <= columns::K_MAX, "case {n}: {s:?}");
                if fast {
                    assert_eq!(got, want, "case {n} {dot:?}: {s:?}");
                }
            }
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn conv2d_erp_q_preset_shapes() {
        // The encoder's stage-1 convs at full width (row tiles, wrap at both ends), channel
        // counts cut down; the 1/16 map.
        let mut rng = Rng::new(102);
        for s in [
            Conv2dErp { cin: 3, cout: 2, h: 96, w: 384, stride: 2 },
            Conv2dErp { cin: 2, cout: 2, h: 48, w: 192, stride: 1 },
            Conv2dErp { cin: 48, cout: 3, h: 6, w: 24, stride: 1 },
        ] {
            let case = QCase::random(&mut rng, s.cout, 9 * s.cin);
            let x = rng.i8s(s.input_len());
            let wt = rng.i8s(s.weight_len());
            assert_eq!(
                run_conv(s, &x, &wt, &case),
                conv_oracle(s, &x, &vec![case.zx; s.cin], &wt, &case),
                "{s:?}"
            );
        }
    }

    #[test]
    fn conv2d_erp_q_known_values() {
        // One tap reading the left neighbour (kh = 1, kw = 0) with M = 1: the map shifted right
        // with wrap, zero point removed and the output one re-added; the tap above reads a zero
        // row at the top (q = zx there, i.e. nothing).
        let s = Conv2dErp { cin: 1, cout: 1, h: 2, w: 4, stride: 1 };
        let x: [i8; 8] = [1, 2, 3, 4, 5, 6, 7, 8];
        let one = Multiplier::from_f64(1.0).unwrap().to_pair();
        let rq = Requant { mult: &one, zero: -3, relu: false };
        let mut left = [0i8; 9];
        left[3] = 1;
        let mut out = [0i8; 8];
        conv2d_erp_q(s, &x, 1, &left, &[0], rq, &mut out);
        assert_eq!(out, [0, -3, -2, -1, 4, 1, 2, 3]);
        let mut up = [0i8; 9];
        up[1] = 2;
        conv2d_erp_q(s, &x, 1, &up, &[10], rq, &mut out);
        assert_eq!(out, [7, 7, 7, 7, 7, 9, 11, 13]);
        // Stride 2: output column 0 reads input columns w - 1, 0, 1.
        let mut out2 = [0i8; 2];
        conv2d_erp_q(Conv2dErp { stride: 2, ..s }, &x, 1, &left, &[0], rq, &mut out2);
        assert_eq!(out2, [0, -2]);
        // ReLU clamps at the output zero point.
        let relu = Requant { relu: true, ..rq };
        let mut centre = [0i8; 9];
        centre[4] = -1;
        conv2d_erp_q(s, &x, 4, &centre, &[0], relu, &mut out);
        assert_eq!(out, [0, -1, -2, -3, -3, -3, -3, -3]);
    }

    /// Random f32 layer, quantised per the doc; the f32 kernel runs on the dequantised values.
    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn conv2d_erp_q_is_close_to_f32() {
        let mut rng = Rng::new(103);
        let mut informative = 0;
        for n in 0..60 {
            let s = random_conv(&mut rng);
            let relu = rng.range(0, 2) == 0;
            let (lo, hi) = (-rng.uniform(0.0, 2.0), rng.uniform(0.1, 3.0));
            let (qx, x, px) = quantised_input(&mut rng, s.input_len(), lo, hi);
            let w = rng.vec(s.weight_len(), -0.5, 0.5);
            let b = rng.vec(s.cout, -0.5, 0.5);
            let layer = QLayer::new(&w, &b, s.cout, |i| i / (9 * s.cin), px.scale, 1.0);
            let act = if relu { Act::Relu } else { Act::Identity };
            let mut want = vec![0.0; s.output_len()];
            conv2d_erp(s, &x, &layer.w, Some(&layer.b), act, &mut want);
            let (ylo, yhi) = range_of(&want);
            let y = QParams::from_range(ylo, yhi);
            let mult = layer.mult(&y);
            let mut got = vec![0; s.output_len()];
            let rq = Requant { mult: &mult, zero: y.zero, relu };
            conv2d_erp_q(s, &qx, px.zero, &layer.qw, &layer.qb, rq, &mut got);
            informative +=
                usize::from(assert_lsb(&got, &want, &y, 1, &std::format!("case {n}: {s:?}")));
        }
        assert!(informative >= 40, "{informative}");
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn upsample_q_matches_oracle_and_keeps_the_range() {
        let mut rng = Rng::new(104);
        let mut shapes: Vec<Upsample2x> = (0..300)
            .map(|_| Upsample2x { c: rng.range(1, 4), h: rng.range(1, 13), w: rng.range(1, 40) })
            .collect();
        shapes.extend([6, 12, 24, 48, 96].map(|h| Upsample2x { c: 1, h, w: 4 * h }));
        for s in shapes {
            let x = rng.i8s(s.input_len());
            let mut got = vec![0; s.output_len()];
            upsample_bilinear2x_q(s, &x, &mut got);
            assert_eq!(got, upsample_oracle(s, &x), "{s:?}");
        }
        // Corners copy, a constant map stays constant, a 1x1 map broadcasts, extremes survive.
        let s = Upsample2x { c: 1, h: 2, w: 2 };
        let mut out = [0i8; 16];
        upsample_bilinear2x_q(s, &[-128, 127, 127, -128], &mut out);
        assert_eq!([out[0], out[3], out[12], out[15]], [-128, 127, 127, -128]);
        upsample_bilinear2x_q(s, &[-128; 4], &mut out);
        assert_eq!(out, [-128; 16]);
        let mut one = [0i8; 4];
        upsample_bilinear2x_q(Upsample2x { c: 1, h: 1, w: 1 }, &[-7], &mut one);
        assert_eq!(one, [-7; 4]);
        // 0, 30 along a row of 2 -> 4: weights 0, 1/3, 2/3, 1: 10 and 20 exactly.
        let mut row = [0i8; 8];
        upsample_bilinear2x_q(Upsample2x { c: 1, h: 1, w: 2 }, &[0, 30], &mut row);
        assert_eq!(row, [0, 10, 20, 30, 0, 10, 20, 30]);
        // lambda for the preset sizes: i = 1 of 12 from 6 is 5/11 -> round(7447.27) = 7447.
        assert_eq!(source_q(1, 6, 12), (0, 1, 7447));
        assert_eq!(source_q(11, 6, 12), (5, 5, 0));
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn upsample_q_is_close_to_f32() {
        let mut rng = Rng::new(105);
        let mut informative = 0;
        for _ in 0..100 {
            let s = Upsample2x { c: rng.range(1, 4), h: rng.range(1, 13), w: rng.range(1, 40) };
            let (q, x, p) = quantised_input(&mut rng, s.input_len(), -1.5, 2.0);
            let mut want = vec![0.0; s.output_len()];
            upsample_bilinear2x(s, &x, &mut want);
            let mut got = vec![0; s.output_len()];
            upsample_bilinear2x_q(s, &q, &mut got);
            informative += usize::from(assert_lsb(&got, &want, &p, 1, &std::format!("{s:?}")));
        }
        assert!(informative >= 50, "{informative}");
    }

    fn random_up_concat(rng: &mut Rng) -> UpConcatConv2dErp {
        UpConcatConv2dErp {
            c_deep: rng.range(1, 5),
            c_skip: rng.range(0, 5),
            cout: rng.range(1, 5),
            h: 2 * rng.range(1, 6),
            w: 2 * rng.range(1, 45),
        }
    }

    /// The upsample's i32 blend against the i64 sum it stands for, bit for bit.
    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn blend_in_i32_is_the_i64_blend() {
        // Every weight pair on a grid through both ends and the ties' neighbourhood, each with
        // the extreme and random corners; then random weights.
        let mut rng = Rng::new(2301);
        let edges = [-128, 127, 0, -1, 1];
        let grid: Vec<i32> =
            (0..=64).map(|k| k * 256).chain([1, 8191, 8192, 8193, 16383]).collect();
        let check = |q: [i32; 4], lw: i32, lh: i32| {
            assert_eq!(blend_i32(q, lw, lh), blend_i64(q, lw, lh), "q {q:?} lw {lw} lh {lh}");
        };
        for &lw in &grid {
            for &lh in &grid {
                for _ in 0..4 {
                    let q = [0; 4].map(|_| rng.pick(&edges));
                    check(q, lw, lh);
                    check([0; 4].map(|_| rng.int(-128, 127) as i32), lw, lh);
                }
            }
        }
        for _ in 0..200_000 {
            let q = [0; 4].map(|_| rng.int(-128, 127) as i32);
            check(q, rng.int(0, 1 << 14) as i32, rng.int(0, 1 << 14) as i32);
        }
    }

    /// The fused kernel against its definition: materialise up2(deep) with the oracle, concat,
    /// padded conv with per-part zero points.
    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn up_concat_q_equals_upsample_concat_conv() {
        let mut rng = Rng::new(106);
        let mut shapes: Vec<_> = (0..200).map(|_| random_up_concat(&mut rng)).collect();
        // The decoder's three at reduced width (channel counts cut down).
        shapes.extend([
            UpConcatConv2dErp { c_deep: 48, c_skip: 32, cout: 2, h: 12, w: 48 },
            UpConcatConv2dErp { c_deep: 3, c_skip: 2, cout: 2, h: 24, w: 96 },
            UpConcatConv2dErp { c_deep: 2, c_skip: 2, cout: 2, h: 48, w: 192 },
        ]);
        for (n, s) in shapes.into_iter().enumerate() {
            let conv = s.conv();
            let case = QCase::random(&mut rng, s.cout, 9 * conv.cin);
            let z_skip = rng.zero();
            let deep = rng.i8s(s.deep_len());
            let skip = rng.i8s(s.skip_len());
            let wt = rng.i8s(conv.weight_len());
            let mut scratch = vec![0x33; s.scratch_len_q()];
            let mut got = vec![0x55; conv.output_len()];
            conv2d_erp_up_concat_q(
                s,
                UpConcatQ { deep: &deep, z_deep: case.zx, skip: &skip, z_skip },
                &wt,
                &case.bias,
                case.rq(),
                &mut scratch,
                &mut got,
            );
            let mut concat =
                upsample_oracle(Upsample2x { c: s.c_deep, h: s.h / 2, w: s.w / 2 }, &deep);
            concat.extend_from_slice(&skip);
            let mut zs = vec![case.zx; s.c_deep];
            zs.resize(conv.cin, z_skip);
            assert_eq!(got, conv_oracle(conv, &concat, &zs, &wt, &case), "case {n}: {s:?}");
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn up_concat_q_fast_paths_match_rows_bit_for_bit() {
        let mut rng = Rng::new(108);
        let mut shapes: Vec<_> = (0..150).map(|_| random_up_concat(&mut rng)).collect();
        shapes.extend((0..40).map(|_| UpConcatConv2dErp {
            c_deep: rng.range(1, 40),
            c_skip: rng.range(1, 40),
            cout: rng.range(1, 40),
            ..random_up_concat(&mut rng)
        }));
        shapes.push(UpConcatConv2dErp { c_deep: 48, c_skip: 32, cout: 32, h: 4, w: 48 });
        shapes.push(UpConcatConv2dErp { c_deep: 24, c_skip: 16, cout: 16, h: 6, w: 192 });
        for (n, s) in shapes.into_iter().enumerate() {
            let conv = s.conv();
            let case = QCase::random(&mut rng, s.cout, 9 * conv.cin);
            let z_skip = rng.zero();
            let deep = rng.i8s(s.deep_len());
            let skip = rng.i8s(s.skip_len());
            let wt = rng.i8s(conv.weight_len());
            let inputs = UpConcatQ { deep: &deep, z_deep: case.zx, skip: &skip, z_skip };
            let mut scratch = vec![0x33; s.scratch_len_q()];
            let mut want = vec![0x55; conv.output_len()];
            let (b, rq) = (&case.bias, case.rq());
            conv2d_erp_up_concat_q_rows(s, inputs, &wt, b, rq, &mut scratch, &mut want);
            for dot in Dot::ALL {
                let mut got = vec![0x11; conv.output_len()];
                let layer = Layer { weight: &wt, bias: b, rq, zx: 0 };
                let fast = up_concat_q_fast(dot, s, inputs, layer, &mut scratch, &mut got);
                assert_eq!(fast, 9 * conv.cin <= columns::K_MAX, "case {n}: {s:?}");
                if fast {
                    assert_eq!(got, want, "case {n} {dot:?}: {s:?}");
                }
            }
        }
    }

    /// Deep and skip with different scales and zero points; the weights of each channel block
    /// quantised so both accumulate in one unit per output channel (`u[o] / s_part`, the doc's
    /// general concat rule; with tied ranges it is the plain per-channel rule). Two checks:
    /// within 1 LSB of the f32 conv on the dequantised *int8-upsampled* concat (everything but
    /// the upsample's rounding), and within the analytic bound of that rounding (half a deep
    /// step through the deep weights) of the f32 fused kernel, with a small mean error.
    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn up_concat_q_is_close_to_f32() {
        let mut rng = Rng::new(107);
        let mut informative = 0;
        let (mut err_sum, mut err_n) = (0i64, 0usize);
        for n in 0..60 {
            let s = random_up_concat(&mut rng);
            let conv = s.conv();
            let relu = rng.range(0, 2) == 0;
            let (dlo, dhi) = (-rng.uniform(0.0, 1.0), rng.uniform(0.1, 4.0));
            let (qd, d, pd) = quantised_input(&mut rng, s.deep_len(), dlo, dhi);
            let (slo, shi) = (-rng.uniform(0.0, 3.0), rng.uniform(0.1, 1.0));
            let (qs, k, ps) = quantised_input(&mut rng, s.skip_len(), slo, shi);
            let w = rng.vec(conv.weight_len(), -0.5, 0.5);
            let b = rng.vec(s.cout, -0.5, 0.5);
            let part_scale =
                |i: usize| f64::from(if i / 9 % conv.cin < s.c_deep { pd.scale } else { ps.scale });
            // u[o] = max over the parts of s_part * max |w[o, part]| / 127.
            let mut unit = vec![0.0f64; s.cout];
            for (i, &v) in w.iter().enumerate() {
                let o = i / (9 * conv.cin);
                unit[o] = unit[o].max(part_scale(i) * f64::from(v.abs()) / 127.0);
            }
            let u = unit.clone();
            let chan_scale = |i: usize| (i / (9 * conv.cin), u[i / (9 * conv.cin)] / part_scale(i));
            let layer = QLayer::from_units_by(&w, &b, chan_scale, unit);
            let act = if relu { Act::Relu } else { Act::Identity };

            // The f32 conv on the int8 upsample, dequantised: fixes the output quantisation.
            let up_shape = Upsample2x { c: s.c_deep, h: s.h / 2, w: s.w / 2 };
            let mut up = vec![0i8; up_shape.output_len()];
            upsample_bilinear2x_q(up_shape, &qd, &mut up);
            let mut concat: Vec<f32> = up.iter().map(|&q| pd.dequantize(q)).collect();
            concat.extend_from_slice(&k);
            let mut near = vec![0.0; conv.output_len()];
            conv2d_erp(conv, &concat, &layer.w, Some(&layer.b), act, &mut near);
            let (ylo, yhi) = range_of(&near);
            let y = QParams::from_range(ylo, yhi);
            let mult = layer.mult(&y);
            let rq = Requant { mult: &mult, zero: y.zero, relu };
            let mut scratch = vec![0; s.scratch_len_q()];
            let mut got = vec![0; conv.output_len()];
            let (zd, zs) = (pd.zero, ps.zero);
            conv2d_erp_up_concat_q(
                s,
                UpConcatQ { deep: &qd, z_deep: zd, skip: &qs, z_skip: zs },
                &layer.qw,
                &layer.qb,
                rq,
                &mut scratch,
                &mut got,
            );
            let what = std::format!("case {n}: {s:?}");
            informative += usize::from(assert_lsb(&got, &near, &y, 1, &what));

            // The f32 fused kernel on the dequantised deep map itself.
            let mut want = vec![0.0; conv.output_len()];
            let mut fscratch = vec![0.0; s.scratch_len()];
            conv2d_erp_up_concat(
                s,
                UpConcat { deep: &d, skip: &k },
                &layer.w,
                Some(&layer.b),
                act,
                &mut fscratch,
                &mut want,
            );
            let plane = s.h * s.w;
            for o in 0..s.cout {
                let deep_w: f32 =
                    (0..s.c_deep * 9).map(|t| layer.w[o * 9 * conv.cin + t].abs()).sum();
                // Half a deep step per tap, plus the 2^-14 lambda error on a 255-step range.
                let bound = (0.5 + 255.0 / 16384.0) * f64::from(deep_w * pd.scale / y.scale);
                let tol = 1 + libm::ceil(bound) as i32;
                let (g, wv) = (&got[o * plane..][..plane], &want[o * plane..][..plane]);
                assert_lsb(g, wv, &y, tol, &std::format!("{what} channel {o}"));
                for (&g, &wv) in g.iter().zip(wv) {
                    err_sum += i64::from((i32::from(g) - i32::from(y.quantize(wv))).abs());
                    err_n += 1;
                }
            }
        }
        assert!(informative >= 40, "{informative}");
        let mean = err_sum as f64 / err_n as f64;
        assert!(mean < 1.0, "mean |error| {mean} LSB");
    }
}
