//! 2D encoder/decoder kernels (`SPEC.md` section 3, rows 1 and 2, and "2D padding").
//!
//! - [`conv2d_erp`]: 3x3 conv on an equirectangular feature map, padding 1, circular along W
//!   (the panorama wraps) and zero along H, stride 1 or 2, bias, fused activation.
//! - [`upsample_bilinear2x`]: `F.interpolate(scale_factor=2, mode="bilinear",
//!   align_corners=True)`, which ignores the wrap.
//! - [`conv2d_erp_up_concat`]: the decoder's first conv, whose input is `[up2(deep); skip]`,
//!   with the upsample computed on the fly (no concat buffer, `SPEC.md` section 12).

use super::activation::Act;
use super::row::axpy_wrap;
use super::tile::outer;

/// Geometry of a 3x3 [`conv2d_erp`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Conv2dErp {
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
    /// Input height (rows, zero-padded).
    pub h: usize,
    /// Input width (columns, circular).
    pub w: usize,
    /// 1 or 2 (with stride 2, `h` and `w` are even).
    pub stride: usize,
}

impl Conv2dErp {
    /// Output height, `h / stride` (0 for a zero stride).
    pub const fn out_h(&self) -> usize {
        match self.stride {
            0 => 0,
            s => self.h / s,
        }
    }
    /// Output width, `w / stride` (0 for a zero stride).
    pub const fn out_w(&self) -> usize {
        match self.stride {
            0 => 0,
            s => self.w / s,
        }
    }
    /// Input length, `cin * h * w`.
    pub const fn input_len(&self) -> usize {
        self.cin * self.h * self.w
    }
    /// Output length, `cout * out_h * out_w`.
    pub const fn output_len(&self) -> usize {
        self.cout * self.out_h() * self.out_w()
    }
    /// Weight length, `cout * cin * 9`.
    pub const fn weight_len(&self) -> usize {
        self.cout * self.cin * 9
    }
}

/// 3x3 convolution over `cin x h x w` with padding 1: circular along W, zeros along H.
///
/// `out[o, i, j] = act(bias[o] + sum_c sum_{kh, kw} w[o, c, kh, kw] * x[c, s*i + kh - 1,
/// (s*j + kw - 1) mod w])`, rows outside `0..h` reading zero. Accumulated in that order (bias or 0,
/// then input channel, then taps row-major). Equals PyTorch's `Conv2d(3, padding=0)` applied to
/// `F.pad(F.pad(x, (1, 1, 0, 0), mode="circular"), (0, 0, 1, 1))`.
///
/// # Shapes
/// - `input`: `cin x h x w`
/// - `weight`: `[cout, cin, 3, 3]` (PyTorch layout); `bias`: `cout`, or `None`
/// - `output`: `cout x h/s x w/s`
///
/// Computed in register tiles over panels of padded input rows (`erp_tiles`): the bits of
/// [`conv2d_erp_rows`], for any input. A stride other than 1 or 2, an odd width at stride 2 or
/// a layer whose panel of one channel does not fit the stack buffers runs the row kernel.
///
/// # Panics
/// Debug builds assert the slice lengths, `stride` in {1, 2}, even `h` and `w` for stride 2 and
/// `w >= 2`; the pipeline guarantees them from the fixed preset. With a too-short slice a
/// release build skips what does not fit in the tiled path and panics on an out-of-bounds index
/// in the row kernel.
pub fn conv2d_erp(
    shape: Conv2dErp,
    input: &[f32],
    weight: &[f32],
    bias: Option<&[f32]>,
    act: Act,
    output: &mut [f32],
) {
    check(&shape, weight, bias);
    debug_assert_eq!(input.len(), shape.input_len());
    debug_assert_eq!(output.len(), shape.output_len());
    if !tiled(&shape) {
        return conv2d_erp_rows(shape, input, weight, bias, act, output);
    }
    let src = Concat { deep: &[], c_deep: 0, skip: input, h: shape.h, w: shape.w };
    erp_tiles(shape, &src, (weight, bias), act, output);
}

/// [`conv2d_erp`] by rows: per output and input channel, output row and kernel row, a row
/// update. The oracle of the tiled path, and the kernel of the layers outside it.
///
/// # Panics
/// As [`conv2d_erp`]; a release build with a too-short slice panics on an out-of-bounds index.
pub fn conv2d_erp_rows(
    shape: Conv2dErp,
    input: &[f32],
    weight: &[f32],
    bias: Option<&[f32]>,
    act: Act,
    output: &mut [f32],
) {
    check(&shape, weight, bias);
    debug_assert_eq!(input.len(), shape.input_len());
    debug_assert_eq!(output.len(), shape.output_len());
    let (h, w) = (shape.h, shape.w);
    let (oh, ow) = (shape.out_h(), shape.out_w());
    for (o, out_c) in output.chunks_exact_mut(oh * ow).enumerate() {
        out_c.fill(bias.map_or(0.0, |b| b[o]));
        for c in 0..shape.cin {
            let x = &input[c * h * w..][..h * w];
            let wk = &weight[(o * shape.cin + c) * 9..][..9];
            for (i, out_row) in out_c.chunks_exact_mut(ow).enumerate() {
                for kh in 0..3 {
                    let Some(r) = tap_row(shape.stride * i + kh, h) else { continue };
                    accumulate_row3(out_row, &x[r * w..][..w], &wk[kh * 3..][..3], shape.stride);
                }
            }
        }
        act.apply_slice(out_c);
    }
}

/// Input row read by padded row index `padded` (= `s*i + kh`, one above the real row), or
/// `None` in the zero padding.
#[inline]
fn tap_row(padded: usize, h: usize) -> Option<usize> {
    let r = padded.checked_sub(1)?;
    (r < h).then_some(r)
}

/// The three taps of one kernel row on one output row, wrapping along W.
#[inline]
fn accumulate_row3(out_row: &mut [f32], in_row: &[f32], wk: &[f32], stride: usize) {
    for (kw, &wt) in wk.iter().enumerate() {
        axpy_wrap(out_row, in_row, wt, stride, kw as isize - 1);
    }
}

fn check(shape: &Conv2dErp, weight: &[f32], bias: Option<&[f32]>) {
    debug_assert!(shape.stride == 1 || shape.stride == 2, "stride {}", shape.stride);
    debug_assert!(shape.stride == 1 || (shape.h % 2 == 0 && shape.w % 2 == 0), "odd map, stride 2");
    debug_assert!(shape.w >= 2, "circular padding needs w >= 2");
    debug_assert_eq!(weight.len(), shape.weight_len());
    debug_assert!(bias.is_none_or(|b| b.len() == shape.cout));
}

/// Geometry of a bilinear x2 upsample with `align_corners=True`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Upsample2x {
    /// Channels.
    pub c: usize,
    /// Input height; the output has `2 * h` rows.
    pub h: usize,
    /// Input width; the output has `2 * w` columns.
    pub w: usize,
}

impl Upsample2x {
    /// Input length, `c * h * w`.
    pub const fn input_len(&self) -> usize {
        self.c * self.h * self.w
    }
    /// Output length, `c * 2h * 2w`.
    pub const fn output_len(&self) -> usize {
        4 * self.input_len()
    }
}

/// Source sample of one output index along one axis: `(i0, i1, lambda)` as PyTorch's CPU
/// kernel computes it in f32: `scale = (in - 1) / (out - 1)`, `src = scale * i`,
/// `i0 = min(floor(src), in - 1)`, `i1 = min(i0 + 1, in - 1)`, `lambda = clamp(src - i0, 0, 1)`.
#[inline]
fn source(i: usize, n_in: usize, n_out: usize) -> (usize, usize, f32) {
    let scale = if n_out > 1 { (n_in - 1) as f32 / (n_out - 1) as f32 } else { 0.0 };
    let src = scale * i as f32;
    let i0 = (libm::floorf(src) as usize).min(n_in - 1);
    let i1 = (i0 + 1).min(n_in - 1);
    let lambda = (src - i0 as f32).clamp(0.0, 1.0);
    (i0, i1, lambda)
}

/// Output row `y` (of `2h`) of the upsample of one channel map `x` (`h x w`) into `out` (`2w`).
///
/// `value = (1 - lh) * ((1 - lw) * a + lw * b) + lh * ((1 - lw) * c + lw * d)`, PyTorch's
/// order (W innermost, then H).
#[inline]
fn upsample_row(x: &[f32], h: usize, w: usize, y: usize, out: &mut [f32]) {
    let (r0, r1, lh) = source(y, h, 2 * h);
    let (top, bottom) = (&x[r0 * w..][..w], &x[r1 * w..][..w]);
    for (j, o) in out.iter_mut().enumerate() {
        let (c0, c1, lw) = source(j, w, 2 * w);
        let t = (1.0 - lw) * top[c0] + lw * top[c1];
        let b = (1.0 - lw) * bottom[c0] + lw * bottom[c1];
        *o = (1.0 - lh) * t + lh * b;
    }
}

/// Bilinear x2 upsample, `F.interpolate(x, scale_factor=2, mode="bilinear",
/// align_corners=True)`, per channel; no wrap-around (the corners align to the map edges).
///
/// # Shapes
/// - `input`: `c x h x w`
/// - `output`: `c x 2h x 2w`
///
/// # Panics
/// Debug builds assert the slice lengths and `h, w >= 1`; the pipeline guarantees them from the
/// fixed preset. A release build with a too-short slice panics on an out-of-bounds index.
pub fn upsample_bilinear2x(shape: Upsample2x, input: &[f32], output: &mut [f32]) {
    debug_assert!(shape.h >= 1 && shape.w >= 1);
    debug_assert_eq!(input.len(), shape.input_len());
    debug_assert_eq!(output.len(), shape.output_len());
    let (h, w) = (shape.h, shape.w);
    let in_plane = h * w;
    for (c, out_c) in output.chunks_exact_mut(4 * in_plane).enumerate() {
        let x = &input[c * in_plane..][..in_plane];
        for (y, out_row) in out_c.chunks_exact_mut(2 * w).enumerate() {
            upsample_row(x, h, w, y, out_row);
        }
    }
}

/// The two inputs of [`conv2d_erp_up_concat`] (and of its int8 twin): the deeper map, upsampled
/// inside the conv, and the skip map it is concatenated with.
#[derive(Clone, Copy, Debug)]
pub struct UpConcat<'a, T> {
    /// `c_deep x h/2 x w/2`.
    pub deep: &'a [T],
    /// `c_skip x h x w`.
    pub skip: &'a [T],
}

/// Geometry of [`conv2d_erp_up_concat`]: a stride-1 3x3 ERP conv on `[up2(deep); skip]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct UpConcatConv2dErp {
    /// Channels of the deeper map (first in the concat).
    pub c_deep: usize,
    /// Channels of the skip map (second in the concat).
    pub c_skip: usize,
    /// Output channels.
    pub cout: usize,
    /// Height of the skip map and of the output; the deep map has `h / 2` rows.
    pub h: usize,
    /// Width of the skip map and of the output; the deep map has `w / 2` columns.
    pub w: usize,
}

impl UpConcatConv2dErp {
    /// The equivalent plain conv on the concatenated input.
    pub const fn conv(&self) -> Conv2dErp {
        Conv2dErp {
            cin: self.c_deep + self.c_skip,
            cout: self.cout,
            h: self.h,
            w: self.w,
            stride: 1,
        }
    }
    /// Deep map length, `c_deep * h/2 * w/2`.
    pub const fn deep_len(&self) -> usize {
        self.c_deep * (self.h / 2) * (self.w / 2)
    }
    /// Skip map length, `c_skip * h * w`.
    pub const fn skip_len(&self) -> usize {
        self.c_skip * self.h * self.w
    }
    /// Scratch length, three upsampled rows: `3 * w`.
    pub const fn scratch_len(&self) -> usize {
        3 * self.w
    }
}

/// Stride-1 3x3 ERP conv ([`conv2d_erp`]) whose input is the channel concat
/// `[up2(deep); skip]`, `up2` being [`upsample_bilinear2x`], without materialising the concat.
///
/// The upsampled rows of one deep channel are produced three at a time into `scratch` (a
/// rolling window of rows `i - 1, i, i + 1`), each exactly once. Per output element the
/// accumulation order is that of [`conv2d_erp`] on the concat: bias, deep channels, skip
/// channels, taps row-major; the result equals `conv2d_erp(concat(upsample(deep), skip))` bit
/// for bit.
///
/// # Shapes
/// - `deep`: `c_deep x h/2 x w/2`; `skip`: `c_skip x h x w`
/// - `weight`: `[cout, c_deep + c_skip, 3, 3]`; `bias`: `cout`, or `None`
/// - `scratch`: `3 * w` (contents on entry ignored, on exit unspecified)
/// - `output`: `cout x h x w`
///
/// Computed as [`conv2d_erp`] is, in register tiles, each upsampled row computed once per
/// panel of input channels (with `upsample_row`, the same bits): the bits of
/// [`conv2d_erp_up_concat_rows`], for any input. `scratch` is used only by the row kernel (odd
/// `h` or `w`, or a layer too wide for the stack buffers).
///
/// # Panics
/// Debug builds assert the slice lengths and even `h`, `w` with `w >= 2`; the pipeline
/// guarantees them from the fixed preset. With a too-short slice a release build skips what
/// does not fit in the tiled path and panics on an out-of-bounds index in the row kernel.
pub fn conv2d_erp_up_concat(
    shape: UpConcatConv2dErp,
    UpConcat { deep, skip }: UpConcat<'_, f32>,
    weight: &[f32],
    bias: Option<&[f32]>,
    act: Act,
    scratch: &mut [f32],
    output: &mut [f32],
) {
    let conv = shape.conv();
    check(&conv, weight, bias);
    debug_assert!(shape.h % 2 == 0 && shape.w % 2 == 0, "up2 output must have even size");
    debug_assert_eq!(deep.len(), shape.deep_len());
    debug_assert_eq!(skip.len(), shape.skip_len());
    debug_assert_eq!(scratch.len(), shape.scratch_len());
    debug_assert_eq!(output.len(), conv.output_len());
    if !tiled(&conv) || shape.h % 2 != 0 || shape.w % 2 != 0 {
        return conv2d_erp_up_concat_rows(
            shape,
            UpConcat { deep, skip },
            weight,
            bias,
            act,
            scratch,
            output,
        );
    }
    let src = Concat { deep, c_deep: shape.c_deep, skip, h: shape.h, w: shape.w };
    erp_tiles(conv, &src, (weight, bias), act, output);
}

/// [`conv2d_erp_up_concat`] by rows, the upsampled rows of a deep channel three at a time in
/// `scratch`: the oracle of the tiled path, and the kernel of the layers outside it.
///
/// # Panics
/// As [`conv2d_erp_up_concat`]; a release build with a too-short slice panics on an
/// out-of-bounds index.
pub fn conv2d_erp_up_concat_rows(
    shape: UpConcatConv2dErp,
    UpConcat { deep, skip }: UpConcat<'_, f32>,
    weight: &[f32],
    bias: Option<&[f32]>,
    act: Act,
    scratch: &mut [f32],
    output: &mut [f32],
) {
    let conv = shape.conv();
    check(&conv, weight, bias);
    debug_assert!(shape.h % 2 == 0 && shape.w % 2 == 0, "up2 output must have even size");
    debug_assert_eq!(deep.len(), shape.deep_len());
    debug_assert_eq!(skip.len(), shape.skip_len());
    debug_assert_eq!(scratch.len(), shape.scratch_len());
    debug_assert_eq!(output.len(), conv.output_len());
    let (h, w) = (shape.h, shape.w);
    let (dh, dw) = (h / 2, w / 2);
    let plane = h * w;
    let cin = conv.cin;
    let tap = |o: usize, c: usize| &weight[(o * cin + c) * 9..][..9];

    for (o, out_c) in output.chunks_exact_mut(plane).enumerate() {
        out_c.fill(bias.map_or(0.0, |b| b[o]));
    }
    // Deep channels first: channel-outer so each upsampled row is computed once and serves
    // every output channel. For a fixed output element this still adds channel by channel.
    for c in 0..shape.c_deep {
        let x = &deep[c * dh * dw..][..dh * dw];
        for i in 0..h {
            // Keep rows i - 1, i, i + 1 of up2(x) in scratch slot (row mod 3).
            let first_new = if i == 0 { 0 } else { i + 1 };
            for y in first_new..(i + 2).min(h) {
                upsample_row(x, dh, dw, y, &mut scratch[(y % 3) * w..][..w]);
            }
            for o in 0..shape.cout {
                let out_row = &mut output[o * plane + i * w..][..w];
                let wk = tap(o, c);
                for kh in 0..3 {
                    let Some(r) = tap_row(i + kh, h) else { continue };
                    accumulate_row3(out_row, &scratch[(r % 3) * w..][..w], &wk[kh * 3..][..3], 1);
                }
            }
        }
    }
    for (o, out_c) in output.chunks_exact_mut(plane).enumerate() {
        for c in 0..shape.c_skip {
            let x = &skip[c * plane..][..plane];
            let wk = tap(o, shape.c_deep + c);
            for (i, out_row) in out_c.chunks_exact_mut(w).enumerate() {
                for kh in 0..3 {
                    let Some(r) = tap_row(i + kh, h) else { continue };
                    accumulate_row3(out_row, &x[r * w..][..w], &wk[kh * 3..][..3], 1);
                }
            }
        }
        act.apply_slice(out_c);
    }
}

/// Output columns per tile (with [`OC`] channels: eight SSE2 registers of accumulators).
const L: usize = 8;
/// Output channels per tile.
const OC: usize = 4;
/// Room for a panel's padded input rows, in `f32`: three rows of [`row_len`] per channel.
const ROWS_MAX: usize = 4096;
/// Room for a panel's packed weights, in `[f32; OC]`: nine per channel and block of [`OC`]
/// output channels.
const WP_MAX: usize = 1024;

/// The input of a 3x3 ERP conv as the tiles read it: the channels of `[up2(deep); skip]`
/// (no deep map: `skip` alone), each `h x w`.
#[derive(Clone, Copy, Debug)]
struct Concat<'a> {
    /// `c_deep x h/2 x w/2`, upsampled x2 as it is read (empty: no deep channels).
    deep: &'a [f32],
    c_deep: usize,
    /// `c_skip x h x w`.
    skip: &'a [f32],
    h: usize,
    w: usize,
}

impl Concat<'_> {
    /// Row `r` of channel `c`, padded by one wrapped column on each side (`w + 2` values,
    /// padded column `p` reading column `(p - 1) mod w`) into `out`; for stride 2
    /// de-interleaved, the even padded columns then the odd ones. A deep channel's row is
    /// [`upsample_row`]'s, the same bits (deep channels come only at stride 1).
    fn padded_row(&self, c: usize, r: usize, stride: usize, out: &mut [f32]) {
        let w = self.w;
        let Some(out) = out.get_mut(..w + 2) else { return };
        if c < self.c_deep {
            let (dh, dw) = (self.h / 2, w / 2);
            let map = self.deep.get(c * dh * dw..(c + 1) * dh * dw).unwrap_or(&[]);
            if let Some(mid) = out.get_mut(1..w + 1) {
                if map.len() == dh * dw && r < 2 * dh && dw > 0 {
                    upsample_row(map, dh, dw, r, mid);
                }
            }
        } else {
            let at = (c - self.c_deep) * self.h * w + r * w;
            let Some(row) = self.skip.get(at..at + w) else { return };
            if stride == 2 {
                // Padded column 2m reads column 2m - 1, 2m + 1 reads 2m (mod w).
                let (even, odd) = out.split_at_mut(w / 2 + 1);
                let wrapped = row.last().into_iter().chain(row.iter().skip(1).step_by(2));
                for (e, &v) in even.iter_mut().zip(wrapped) {
                    *e = v;
                }
                let wrapped = row.iter().step_by(2).chain(row.first());
                for (o, &v) in odd.iter_mut().zip(wrapped) {
                    *o = v;
                }
                return;
            }
            if let Some(mid) = out.get_mut(1..w + 1) {
                mid.copy_from_slice(row);
            }
        }
        let (first, last) = (out.get(1).copied(), out.get(w).copied());
        if let (Some(v), Some(last)) = (out.first_mut(), last) {
            *v = last;
        }
        if let (Some(v), Some(first)) = (out.get_mut(w + 1), first) {
            *v = first;
        }
    }
}

/// Whether [`erp_tiles`] runs this layer: stride 1, or 2 on an even width, and a panel of
/// at least one channel fits.
fn tiled(shape: &Conv2dErp) -> bool {
    let stride = shape.stride == 1 || (shape.stride == 2 && shape.w % 2 == 0);
    stride && panel_channels(shape) > 0
}

/// Input channels per panel of [`erp_tiles`] for this layer (their padded rows and packed
/// weights fit the stack buffers), or 0 if one channel does not fit.
fn panel_channels(shape: &Conv2dErp) -> usize {
    let rows = ROWS_MAX / (3 * row_len(shape.w));
    let weights = WP_MAX / (9 * shape.cout.div_ceil(OC)).max(1);
    rows.min(weights).min(shape.cin)
}

/// Room for one padded row of a `w` wide map in the panel: `w + 2` values and a tile's worth
/// more, so that a tail tile's loads stay inside the panel (its extra lanes are not stored).
const fn row_len(w: usize) -> usize {
    w + 2 + L
}

/// Where one tile's reduction reads the panel: the ring slot of each kernel row inside the
/// map, the first column of each kernel column (the tile's first column added), a channel's
/// stride in the panel.
#[derive(Clone, Debug)]
struct TileAt {
    kh: core::ops::Range<usize>,
    slot: [usize; 3],
    col: [usize; 3],
    rw: usize,
}

/// The reduction of one `OC x L` tile over a panel: per channel (its nine packed weights in
/// `wp`), kernel row inside the map and kernel column, one outer product.
///
/// Every load is a whole `[f32; L]` (the panel's rows have room for a tail tile); with loads
/// that fell back lane by lane (`ops::tile::load`) this loop compiled to scalar code with its
/// accumulators on the stack.
fn reduce_tile(
    mut acc: [[f32; L]; OC],
    rows: &[f32],
    wp: &[[f32; OC]],
    at: &TileAt,
) -> [[f32; L]; OC] {
    for (ring, wc) in rows.chunks(3 * at.rw).zip(wp.chunks_exact(9)) {
        for kh in at.kh.clone() {
            let base = at.slot.get(kh).map_or(0, |s| s * at.rw);
            for (kw, &c) in at.col.iter().enumerate() {
                let x = ring.get(base + c..base + c + L).map(<&[f32; L]>::try_from);
                if let (Some(Ok(x)), Some(wv)) = (x, wc.get(kh * 3 + kw)) {
                    outer(&mut acc, wv, x);
                }
            }
        }
    }
    acc
}

/// The accumulators of one tile: the bias, or what `output` holds (the sums over the earlier
/// panels) at the tile's [`OC`] channels from `at`, `plane` apart, `lanes` wide.
#[inline]
fn tile_start(
    output: &[f32],
    bias: Option<&[f32]>,
    (first, o0): (bool, usize),
    at: usize,
    plane: usize,
    lanes: usize,
) -> [[f32; L]; OC] {
    let mut acc = [[0.0f32; L]; OC];
    for (k, a) in acc.iter_mut().enumerate() {
        if first {
            *a = [bias.and_then(|v| v.get(o0 + k)).copied().unwrap_or(0.0); L];
        } else if let Some(prev) = output.get(at + k * plane..at + k * plane + lanes) {
            for (v, &p) in a.iter_mut().zip(prev) {
                *v = p;
            }
        }
    }
    acc
}

/// A 3x3 ERP conv in `OC x L` register tiles (`ops::tile::outer`). The input channels are
/// taken a panel at a time; per output row, each input row a tile reads is in a ring of three
/// padded rows per panel channel (filled once per row, upsampled if it is a deep channel), and
/// a tile of [`OC`] output channels and [`L`] output columns runs the reduction over the
/// panel's channels, the kernel rows inside the map and the kernel columns: per output
/// element the row kernel's additions in its order, so the same bits. The accumulators rest in
/// `output` between panels; the activation is applied after the last.
///
/// Runs nothing if [`panel_channels`] is 0 (its caller then runs the row kernel).
fn erp_tiles(
    shape: Conv2dErp,
    src: &Concat<'_>,
    (weight, bias): (&[f32], Option<&[f32]>),
    act: Act,
    output: &mut [f32],
) {
    let (h, w, s, cin, cout) = (shape.h, shape.w, shape.stride, shape.cin, shape.cout);
    let (oh, ow) = (shape.out_h(), shape.out_w());
    let (plane, rw) = (oh * ow, row_len(w));
    let ch = panel_channels(&shape);
    if plane == 0 || ch == 0 {
        return;
    }
    // Where kernel column kw of output column j reads a padded row: j + kw, or de-interleaved.
    let off = if s == 2 { [0, w / 2 + 1, 1] } else { [0, 1, 2] };
    let blocks = cout.div_ceil(OC);
    let mut rows = [0.0f32; ROWS_MAX];
    let mut wp = [[0.0f32; OC]; WP_MAX];
    for c0 in (0..cin).step_by(ch) {
        let nch = ch.min(cin - c0);
        let (first, last) = (c0 == 0, c0 + nch == cin);
        // Pack [block][channel][tap][oc]; a block's missing channels get zeros, never stored.
        for (b, wb) in wp.chunks_exact_mut(nch * 9).take(blocks).enumerate() {
            for (t, p) in wb.iter_mut().enumerate() {
                let (c, tap) = (c0 + t / 9, t % 9);
                for (k, v) in p.iter_mut().enumerate() {
                    let o = b * OC + k;
                    let at = (o * cin + c) * 9 + tap;
                    *v = if o < cout { weight.get(at).copied().unwrap_or(0.0) } else { 0.0 };
                }
            }
        }
        let panel = rows.get_mut(..nch * 3 * rw).unwrap_or(&mut []);
        let mut held = [usize::MAX; 3];
        for i in 0..oh {
            // Kernel rows inside the map, and the ring slot holding each one's input row.
            let kh = usize::from(s * i == 0)..(h + 1).saturating_sub(s * i).min(3);
            let mut slot = [0usize; 3];
            for (kh, sl) in slot.iter_mut().enumerate().take(kh.end).skip(kh.start) {
                let r = s * i + kh - 1;
                *sl = r % 3;
                if held[r % 3] != r {
                    for (ci, ring) in panel.chunks_exact_mut(3 * rw).enumerate() {
                        if let Some(buf) = ring.get_mut(r % 3 * rw..(r % 3 + 1) * rw) {
                            src.padded_row(c0 + ci, r, s, buf);
                        }
                    }
                    held[r % 3] = r;
                }
            }
            for (b, wb) in wp.chunks_exact(nch * 9).take(blocks).enumerate() {
                for j0 in (0..ow).step_by(L) {
                    let lanes = L.min(ow - j0);
                    let at = b * OC * plane + i * ow + j0;
                    let acc = tile_start(output, bias, (first, b * OC), at, plane, lanes);
                    let tile = TileAt { kh: kh.clone(), slot, col: off.map(|o| o + j0), rw };
                    let acc = reduce_tile(acc, panel, wb, &tile);
                    for (k, a) in acc.iter().enumerate().take(cout - b * OC) {
                        if let Some(out) = output.get_mut(at + k * plane..at + k * plane + lanes) {
                            for (y, &v) in out.iter_mut().zip(a) {
                                *y = if last { act.apply(v) } else { v };
                            }
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testutil::*;

    /// Textbook conv on an explicitly padded input: circular columns, zero rows.
    fn conv_oracle(
        s: Conv2dErp,
        x: &[f32],
        wt: &[f32],
        b: &[f32],
        act: Act,
        wrap: bool,
    ) -> Vec<f32> {
        let (h, w) = (s.h, s.w);
        let (ph, pw) = (h + 2, w + 2);
        let mut padded = vec![0.0f32; s.cin * ph * pw];
        for c in 0..s.cin {
            for r in 0..h {
                for q in 0..pw {
                    let src = q as isize - 1;
                    let col = if wrap { Some(src.rem_euclid(w as isize)) } else { Some(src) }
                        .filter(|&c| (0..w as isize).contains(&c));
                    if let Some(col) = col {
                        padded[(c * ph + r + 1) * pw + q] = x[(c * h + r) * w + col as usize];
                    }
                }
            }
        }
        let (oh, ow) = (s.out_h(), s.out_w());
        let mut out = vec![0.0f32; s.cout * oh * ow];
        for o in 0..s.cout {
            for i in 0..oh {
                for j in 0..ow {
                    let mut acc = b[o];
                    for c in 0..s.cin {
                        for kh in 0..3 {
                            for kw in 0..3 {
                                let v =
                                    padded[(c * ph + s.stride * i + kh) * pw + s.stride * j + kw];
                                acc += wt[((o * s.cin + c) * 3 + kh) * 3 + kw] * v;
                            }
                        }
                    }
                    out[(o * oh + i) * ow + j] = act.apply(acc);
                }
            }
        }
        out
    }

    /// PyTorch's align_corners=True bilinear, written per output pixel.
    fn upsample_oracle(s: Upsample2x, x: &[f32]) -> Vec<f32> {
        let (h, w) = (s.h, s.w);
        let (oh, ow) = (2 * h, 2 * w);
        let mut out = vec![0.0f32; s.output_len()];
        let axis = |i: usize, n_in: usize, n_out: usize| {
            let scale = if n_out > 1 { (n_in - 1) as f32 / (n_out - 1) as f32 } else { 0.0 };
            let src = scale * i as f32;
            let i0 = (src.floor() as usize).min(n_in - 1);
            let i1 = if i0 < n_in - 1 { i0 + 1 } else { i0 };
            (i0, i1, (src - i0 as f32).clamp(0.0, 1.0))
        };
        for c in 0..s.c {
            for y in 0..oh {
                let (y0, y1, lh) = axis(y, h, oh);
                for xo in 0..ow {
                    let (x0, x1, lw) = axis(xo, w, ow);
                    let at = |r: usize, q: usize| x[(c * h + r) * w + q];
                    let v = (1.0 - lh) * ((1.0 - lw) * at(y0, x0) + lw * at(y0, x1))
                        + lh * ((1.0 - lw) * at(y1, x0) + lw * at(y1, x1));
                    out[(c * oh + y) * ow + xo] = v;
                }
            }
        }
        out
    }

    fn random_conv(rng: &mut Rng) -> Conv2dErp {
        let stride = rng.range(1, 3);
        let (h, w) = if stride == 2 {
            (2 * rng.range(1, 6), 2 * rng.range(1, 8))
        } else {
            (rng.range(1, 9), rng.range(2, 14))
        };
        Conv2dErp { cin: rng.range(1, 6), cout: rng.range(1, 6), h, w, stride }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn conv2d_erp_matches_padded_oracle_on_random_shapes() {
        let mut rng = Rng::new(21);
        for case in 0..300 {
            let s = random_conv(&mut rng);
            let act = rng.pick(&[Act::Identity, Act::Relu]);
            let x = rng.vec(s.input_len(), -1.0, 1.0);
            let wt = rng.vec(s.weight_len(), -1.0, 1.0);
            let b = rng.vec(s.cout, -1.0, 1.0);
            let mut got = vec![f32::NAN; s.output_len()];
            conv2d_erp(s, &x, &wt, Some(&b), act, &mut got);
            let want = conv_oracle(s, &x, &wt, &b, act, true);
            assert_close(&got, &want, RTOL, ATOL, &std::format!("case {case}: {s:?} {act:?}"));
        }
    }

    /// A random layer, sometimes wide enough for several panels of input channels, several
    /// blocks of output channels and a tail tile of columns.
    fn random_wide(rng: &mut Rng) -> Conv2dErp {
        let mut s = random_conv(rng);
        if rng.range(0, 3) == 0 {
            s.cin = rng.range(1, 30);
            s.cout = rng.range(1, 40);
            s.w = s.stride * rng.range(1, 160);
            s.w = s.w.max(2);
        }
        s
    }

    /// The tiled path against the row kernel, bit for bit (negative-zero biases included).
    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn tiles_equal_rows_bit_for_bit() {
        let mut rng = Rng::new(25);
        let mut panels = 0;
        for case in 0..300 {
            let s = random_wide(&mut rng);
            assert!(tiled(&s), "{s:?}");
            panels += usize::from(panel_channels(&s) < s.cin);
            let act = rng.pick(&[Act::Identity, Act::Relu]);
            let x = rng.spiky(s.input_len());
            let wt = rng.spiky(s.weight_len());
            let b = rng.spiky(s.cout);
            let bias = if rng.range(0, 4) == 0 { None } else { Some(&b[..]) };
            let mut got = vec![f32::NAN; s.output_len()];
            conv2d_erp(s, &x, &wt, bias, act, &mut got);
            let mut want = vec![f32::NAN; s.output_len()];
            conv2d_erp_rows(s, &x, &wt, bias, act, &mut want);
            assert_eq!(bits(&got), bits(&want), "case {case}: {s:?} {act:?}");
        }
        assert!(panels > 10, "{panels} cases with several panels");
    }

    /// The same for the up-concat conv, against its row kernel.
    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn up_concat_tiles_equal_rows_bit_for_bit() {
        let mut rng = Rng::new(26);
        for case in 0..200 {
            let wide = rng.range(0, 3) == 0;
            let s = UpConcatConv2dErp {
                c_deep: rng.range(1, if wide { 20 } else { 5 }),
                c_skip: rng.range(0, if wide { 20 } else { 5 }),
                cout: rng.range(1, if wide { 30 } else { 6 }),
                h: 2 * rng.range(1, 6),
                w: 2 * rng.range(1, if wide { 80 } else { 9 }),
            };
            let act = rng.pick(&[Act::Identity, Act::Relu]);
            let conv = s.conv();
            let deep = rng.spiky(s.deep_len());
            let skip = rng.spiky(s.skip_len());
            let wt = rng.spiky(conv.weight_len());
            let b = rng.spiky(s.cout);
            let input = UpConcat { deep: &deep, skip: &skip };
            let mut scratch = vec![f32::NAN; s.scratch_len()];
            let mut got = vec![f32::NAN; conv.output_len()];
            conv2d_erp_up_concat(s, input, &wt, Some(&b), act, &mut scratch, &mut got);
            let mut want = vec![f32::NAN; conv.output_len()];
            conv2d_erp_up_concat_rows(s, input, &wt, Some(&b), act, &mut scratch, &mut want);
            assert_eq!(bits(&got), bits(&want), "case {case}: {s:?} {act:?}");
        }
    }

    /// The preset's layers (encoder and decoder, `tiny`) against the row kernels, bit for bit.
    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn preset_tiles_equal_rows() {
        let mut rng = Rng::new(27);
        let conv = |cin, cout, h, w, stride| Conv2dErp { cin, cout, h, w, stride };
        for s in [
            conv(3, 16, 96, 384, 2),
            conv(16, 16, 48, 192, 1),
            conv(16, 24, 48, 192, 2),
            conv(32, 48, 12, 48, 2),
            conv(48, 48, 6, 24, 1),
        ] {
            assert!(tiled(&s), "{s:?}");
            let x = rng.vec(s.input_len(), -1.0, 1.0);
            let wt = rng.vec(s.weight_len(), -1.0, 1.0);
            let b = rng.vec(s.cout, -1.0, 1.0);
            let mut got = vec![0.0; s.output_len()];
            conv2d_erp(s, &x, &wt, Some(&b), Act::Relu, &mut got);
            let mut want = vec![0.0; s.output_len()];
            conv2d_erp_rows(s, &x, &wt, Some(&b), Act::Relu, &mut want);
            assert_eq!(bits(&got), bits(&want), "{s:?}");
        }
        let up = |c_deep, c_skip, cout, h, w| UpConcatConv2dErp { c_deep, c_skip, cout, h, w };
        for s in [up(48, 32, 32, 12, 48), up(24, 16, 16, 48, 192)] {
            let conv = s.conv();
            assert!(tiled(&conv), "{s:?}");
            let deep = rng.vec(s.deep_len(), -1.0, 1.0);
            let skip = rng.vec(s.skip_len(), -1.0, 1.0);
            let wt = rng.vec(conv.weight_len(), -1.0, 1.0);
            let b = rng.vec(s.cout, -1.0, 1.0);
            let input = UpConcat { deep: &deep, skip: &skip };
            let mut scratch = vec![0.0; s.scratch_len()];
            let mut got = vec![0.0; conv.output_len()];
            conv2d_erp_up_concat(s, input, &wt, Some(&b), Act::Relu, &mut scratch, &mut got);
            let mut want = vec![0.0; conv.output_len()];
            conv2d_erp_up_concat_rows(s, input, &wt, Some(&b), Act::Relu, &mut scratch, &mut want);
            assert_eq!(bits(&got), bits(&want), "{s:?}");
        }
    }

    #[test]
    fn conv2d_erp_wraps_along_w_only() {
        // One channel, one tap: a kernel that reads only the left neighbour (kh = 1, kw = 0)
        // shifts the map right by one column with wrap; one that reads the row above shifts it
        // down with a zero row on top.
        let s = Conv2dErp { cin: 1, cout: 1, h: 2, w: 4, stride: 1 };
        let x = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0];
        let mut left = [0.0; 9];
        left[3] = 1.0;
        let mut out = [0.0; 8];
        conv2d_erp(s, &x, &left, None, Act::Identity, &mut out);
        assert_eq!(out, [4.0, 1.0, 2.0, 3.0, 8.0, 5.0, 6.0, 7.0]);
        let mut up = [0.0; 9];
        up[1] = 1.0;
        conv2d_erp(s, &x, &up, Some(&[0.5]), Act::Identity, &mut out);
        assert_eq!(out, [0.5, 0.5, 0.5, 0.5, 1.5, 2.5, 3.5, 4.5]);
        // Stride 2: output column 0 reads input columns w-1, 0, 1.
        let s2 = Conv2dErp { stride: 2, ..s };
        let mut out2 = [0.0; 2];
        conv2d_erp(s2, &x, &left, None, Act::Identity, &mut out2);
        assert_eq!(out2, [4.0, 2.0]);
        // And the zero-padded oracle would have given something else.
        let mut rng = Rng::new(22);
        let s = Conv2dErp { cin: 2, cout: 2, h: 4, w: 6, stride: 1 };
        let x = rng.vec(s.input_len(), -1.0, 1.0);
        let wt = rng.vec(s.weight_len(), -1.0, 1.0);
        let mut got = vec![0.0; s.output_len()];
        conv2d_erp(s, &x, &wt, None, Act::Identity, &mut got);
        let zero = conv_oracle(s, &x, &wt, &[0.0, 0.0], Act::Identity, false);
        assert!(max_abs_diff(&got, &zero) > 1e-2);
    }

    #[test]
    fn relu_is_fused() {
        let s = Conv2dErp { cin: 1, cout: 1, h: 1, w: 3, stride: 1 };
        let mut centre = [0.0; 9];
        centre[4] = -1.0;
        let mut out = [0.0; 3];
        conv2d_erp(s, &[1.0, -2.0, 3.0], &centre, None, Act::Relu, &mut out);
        assert_eq!(out, [0.0, 2.0, 0.0]);
    }

    #[test]
    fn upsample_known_values() {
        // F.interpolate(torch.tensor([[[[0., 1.], [2., 3.]]]]), scale_factor=2,
        //               mode="bilinear", align_corners=True)
        let s = Upsample2x { c: 1, h: 2, w: 2 };
        let mut out = [0.0f32; 16];
        upsample_bilinear2x(s, &[0.0, 1.0, 2.0, 3.0], &mut out);
        let third = 1.0 / 3.0;
        let want = [
            [0.0, third, 2.0 * third, 1.0],
            [2.0 * third, 1.0, 4.0 * third, 5.0 * third],
            [4.0 * third, 5.0 * third, 2.0, 7.0 * third],
            [2.0, 7.0 / 3.0, 8.0 / 3.0, 3.0],
        ];
        assert_close(&out, want.as_flattened(), 1e-6, 1e-6, "2x2");
        // Corners are copied exactly (align_corners) and a 1x1 map is broadcast.
        assert_eq!([out[0], out[3], out[12], out[15]], [0.0, 1.0, 2.0, 3.0]);
        let mut one = [0.0f32; 4];
        upsample_bilinear2x(Upsample2x { c: 1, h: 1, w: 1 }, &[7.0], &mut one);
        assert_eq!(one, [7.0; 4]);
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn upsample_matches_oracle_on_random_shapes() {
        let mut rng = Rng::new(23);
        for case in 0..300 {
            let s = Upsample2x { c: rng.range(1, 4), h: rng.range(1, 13), w: rng.range(1, 30) };
            let x = rng.vec(s.input_len(), -1.0, 1.0);
            let mut got = vec![f32::NAN; s.output_len()];
            upsample_bilinear2x(s, &x, &mut got);
            let want = upsample_oracle(s, &x);
            assert_close(&got, &want, RTOL, ATOL, &std::format!("case {case}: {s:?}"));
        }
        // The source coordinates of the preset sizes (6 -> 12, 24 -> 48, ... 96 -> 192) come out
        // as PyTorch's f32 arithmetic gives them, last index clamped.
        for n in [6usize, 12, 24, 48, 96] {
            assert_eq!(source(0, n, 2 * n), (0, 1, 0.0));
            let (i0, i1, _) = source(2 * n - 1, n, 2 * n);
            assert!(i0 >= n - 2 && i1 == n - 1);
        }
    }

    /// The fused kernel against its definition: materialise up2(deep), concat, plain conv.
    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn up_concat_equals_upsample_concat_conv() {
        let mut rng = Rng::new(24);
        for case in 0..200 {
            let s = UpConcatConv2dErp {
                c_deep: rng.range(1, 5),
                c_skip: rng.range(0, 5),
                cout: rng.range(1, 5),
                h: 2 * rng.range(1, 6),
                w: 2 * rng.range(1, 9),
            };
            let act = rng.pick(&[Act::Identity, Act::Relu]);
            let conv = s.conv();
            let deep = rng.vec(s.deep_len(), -1.0, 1.0);
            let skip = rng.vec(s.skip_len(), -1.0, 1.0);
            let wt = rng.vec(conv.weight_len(), -1.0, 1.0);
            let b = rng.vec(s.cout, -1.0, 1.0);
            let mut scratch = vec![f32::NAN; s.scratch_len()];
            let mut got = vec![f32::NAN; conv.output_len()];
            conv2d_erp_up_concat(
                s,
                UpConcat { deep: &deep, skip: &skip },
                &wt,
                Some(&b),
                act,
                &mut scratch,
                &mut got,
            );

            let up_shape = Upsample2x { c: s.c_deep, h: s.h / 2, w: s.w / 2 };
            let mut concat = upsample_oracle(up_shape, &deep);
            concat.extend_from_slice(&skip);
            let want = conv_oracle(conv, &concat, &wt, &b, act, true);
            let what = std::format!("case {case}: {s:?} {act:?}");
            assert_close(&got, &want, RTOL, ATOL, &what);
            // Same accumulation order as the unfused kernel: identical bits.
            let mut unfused = vec![0.0; conv.output_len()];
            conv2d_erp(conv, &concat, &wt, Some(&b), act, &mut unfused);
            assert_eq!(got, unfused, "{what}");
        }
    }
}
