//! General 3D convolution with zero padding (`SPEC.md` section 3 "3D padding: zeros", the
//! Bottleneck3D axis convs and 1x1s, ASPP-dw, the occupancy head's 3x3x3, OCA's embed and head
//! convs).
//!
//! Kernel sizes 1 or 3 per axis, per-axis stride and dilation, "same" padding
//! `dilation * (k - 1) / 2`, grouped (dense and depthwise are the two uses). Taps that fall in the
//! padding are skipped; a dilation at least the axis length leaves only the centre tap.

use super::activation::Act;
use super::row::axpy_zero;
use super::taps::{Cursor, Steps, TapList, MAX_K};
use super::tile::{exact, run};

/// Geometry of a [`conv3d`]. Axes are ordered `[x, y, z]` (z fastest in memory).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Conv3d {
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
    /// Groups, dividing `cin` and `cout` (1 dense, `cin = cout` depthwise).
    pub groups: usize,
    /// Input size `[x, y, z]`.
    pub size: [usize; 3],
    /// Kernel size per axis, each 1 or 3 (any odd size works).
    pub kernel: [usize; 3],
    /// Stride per axis, 1 or 2.
    pub stride: [usize; 3],
    /// Dilation per axis, at least 1.
    pub dilation: [usize; 3],
}

impl Conv3d {
    /// A stride-1, dilation-1, dense conv.
    pub const fn dense(cin: usize, cout: usize, size: [usize; 3], kernel: [usize; 3]) -> Self {
        Self { cin, cout, groups: 1, size, kernel, stride: [1; 3], dilation: [1; 3] }
    }
    /// A depthwise `c -> c` 3x3x3 conv with `dilation` on every axis (the ASPP-dw branches).
    pub const fn depthwise(c: usize, size: [usize; 3], dilation: usize) -> Self {
        let (kernel, stride) = ([3; 3], [1; 3]);
        Self { cin: c, cout: c, groups: c, size, kernel, stride, dilation: [dilation; 3] }
    }
    /// A `c -> c` conv with kernel 3 along `axis` only (the Bottleneck3D axis convs), with
    /// that axis's dilation and stride.
    pub const fn along(
        c: usize,
        size: [usize; 3],
        axis: usize,
        dilation: usize,
        stride: usize,
    ) -> Self {
        let mut kernel = [1; 3];
        let mut st = [1; 3];
        let mut dil = [1; 3];
        kernel[axis] = 3;
        st[axis] = stride;
        dil[axis] = dilation;
        Self { cin: c, cout: c, groups: 1, size, kernel, stride: st, dilation: dil }
    }
    /// Padding on each side of axis `a`, `dilation * (kernel - 1) / 2`.
    pub const fn pad(&self, a: usize) -> usize {
        self.dilation[a] * (self.kernel[a] - 1) / 2
    }
    /// Output size along axis `a`: `(n + 2 pad - dilation (k - 1) - 1) / stride + 1`
    /// (PyTorch's formula; `ceil(n / stride)` for odd kernels).
    pub const fn out_dim(&self, a: usize) -> usize {
        let span = self.dilation[a] * (self.kernel[a] - 1);
        match self.stride[a] {
            0 => 0,
            s => (self.size[a] + 2 * self.pad(a) - span - 1) / s + 1,
        }
    }
    /// Output size `[x, y, z]`.
    pub const fn out_size(&self) -> [usize; 3] {
        [self.out_dim(0), self.out_dim(1), self.out_dim(2)]
    }
    /// Input length, `cin * x * y * z`.
    pub const fn input_len(&self) -> usize {
        self.cin * self.size[0] * self.size[1] * self.size[2]
    }
    /// Output length, `cout * out_x * out_y * out_z`.
    pub const fn output_len(&self) -> usize {
        self.cout * self.out_dim(0) * self.out_dim(1) * self.out_dim(2)
    }
    /// Taps per (output, input) channel pair, `kx * ky * kz`.
    pub const fn taps(&self) -> usize {
        self.kernel[0] * self.kernel[1] * self.kernel[2]
    }
    /// Weight length, `cout * (cin / groups) * kx * ky * kz`.
    pub const fn weight_len(&self) -> usize {
        self.cout * (self.cin / self.groups) * self.taps()
    }
}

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

/// 3D convolution with zero padding, PyTorch's `Conv3d(cin, cout, kernel, stride, padding =
/// dilation * (kernel - 1) / 2, dilation, groups)`:
/// `out[o, p] = act(bias[o] + sum_{c in group(o)} sum_{kx, ky, kz} w[o, c, kx, ky, kz] *
/// x[c, s*p + d*k - pad])`, accumulated in that order (0 when there is no bias; taps
/// row-major, padding taps skipped).
///
/// # Shapes
/// - `input`: `cin x X x Y x Z`
/// - `weight`: `[cout, cin / groups, kx, ky, kz]`; `bias`: `cout`, or `None`
/// - `output`: `cout x X' x Y' x Z'` with the sizes of [`Conv3d::out_size`]
///
/// At stride 1, dense and depthwise layers run in register tiles (`ops::tile`: the row
/// kernel's bits; a bias of `-0.0` or a weight that is not finite takes the row kernel); the
/// others run [`conv3d_rows`].
///
/// # Panics
/// Debug builds assert the slice lengths, odd kernels, nonzero strides and dilations and that
/// `groups` divides both channel counts; the pipeline guarantees them from the fixed preset. A
/// release build with a too-short slice panics on an out-of-bounds index in the row kernel; the
/// tiled path skips what does not fit.
pub fn conv3d(
    shape: Conv3d,
    input: &[f32],
    weight: &[f32],
    bias: Option<&[f32]>,
    act: Act,
    output: &mut [f32],
) {
    debug_assert_eq!(input.len(), shape.input_len());
    debug_assert_eq!(weight.len(), shape.weight_len());
    debug_assert_eq!(output.len(), shape.output_len());
    debug_assert!(bias.is_none_or(|b| b.len() == shape.cout));
    let Some(taps) = tap_list(&shape).filter(|_| exact(bias, weight)) else {
        return conv3d_rows(shape, input, weight, bias, act, output);
    };
    if shape.groups == 1 && shape.cin * shape.taps() <= WP_MAX {
        dense_tiles(&shape, &taps, (input, weight, bias), act, output);
    } else if shape.groups == shape.cin && shape.cin == shape.cout {
        depthwise_tiles(&shape, &taps, (input, weight, bias), act, output);
    } else {
        conv3d_rows(shape, input, weight, bias, act, output);
    }
}

/// [`conv3d`] by rows: per output and input channel and tap, a row update along Z. The oracle
/// of the tiled path, and the kernel of the layers outside it (strided, grouped other than
/// depthwise).
///
/// # Panics
/// As [`conv3d`]; a release build with a too-short slice panics on an out-of-bounds index.
pub fn conv3d_rows(
    shape: Conv3d,
    input: &[f32],
    weight: &[f32],
    bias: Option<&[f32]>,
    act: Act,
    output: &mut [f32],
) {
    debug_assert!(
        shape.groups >= 1 && shape.cin % shape.groups == 0 && shape.cout % shape.groups == 0
    );
    debug_assert!(shape.kernel.iter().all(|&k| k % 2 == 1));
    debug_assert!(shape.stride.iter().chain(&shape.dilation).all(|&v| v >= 1));
    debug_assert_eq!(input.len(), shape.input_len());
    debug_assert_eq!(weight.len(), shape.weight_len());
    debug_assert_eq!(output.len(), shape.output_len());
    debug_assert!(bias.is_none_or(|b| b.len() == shape.cout));

    let [nx, ny, nz] = shape.size;
    let [ox, oy, oz] = shape.out_size();
    let [kx, ky, kz] = shape.kernel;
    let [sx, sy, sz] = shape.stride;
    let [dx, dy, dz] = shape.dilation;
    let (px, py, pz) = (shape.pad(0), shape.pad(1), shape.pad(2));
    let cin_g = shape.cin / shape.groups;
    let cout_g = shape.cout / shape.groups;
    let taps = shape.taps();
    let out_vol = ox * oy * oz;
    let in_vol = nx * ny * nz;
    if out_vol == 0 {
        return;
    }

    for (o, out_c) in output.chunks_exact_mut(out_vol).enumerate() {
        out_c.fill(bias.map_or(0.0, |b| b[o]));
        let g = o / cout_g;
        for ci in 0..cin_g {
            let c = g * cin_g + ci;
            let x = &input[c * in_vol..][..in_vol];
            let wk = &weight[(o * cin_g + ci) * taps..][..taps];
            for tx in 0..kx {
                for ty in 0..ky {
                    for tz in 0..kz {
                        let wt = wk[(tx * ky + ty) * kz + tz];
                        let z_off = (tz * dz) as isize - pz as isize;
                        for i in 0..ox {
                            let Some(xi) = tap_index(i, tx, sx, dx, px, nx) else { continue };
                            for j in 0..oy {
                                let Some(yj) = tap_index(j, ty, sy, dy, py, ny) else { continue };
                                let out_row = &mut out_c[(i * oy + j) * oz..][..oz];
                                let in_row = &x[(xi * ny + yj) * nz..][..nz];
                                axpy_zero(out_row, in_row, wt, sz, z_off);
                            }
                        }
                    }
                }
            }
        }
        act.apply_slice(out_c);
    }
}

/// Output positions per tile of a dense layer (with [`OC`] channels: eight SSE2 registers).
const L: usize = 8;
/// Output channels per tile of a dense layer.
const OC: usize = 4;
/// Output positions per tile of a depthwise layer (one channel: four independent registers).
const LDW: usize = 16;
/// Packed weights of a dense tiled layer on the stack: at most this many `[f32; OC]` (16 KiB).
/// A layer whose `cin x taps` is longer runs the row kernel; one whose blocks of [`OC`] output
/// channels do not all fit is computed a group of blocks at a time.
const WP_MAX: usize = 1024;

/// The taps of a stride-1 layer, row-major (the row kernel's order), or `None` outside the
/// tiled path (a stride other than 1, more than 3 taps along an axis, an empty volume).
fn tap_list(s: &Conv3d) -> Option<TapList> {
    let fits = s.kernel.iter().all(|&k| k <= MAX_K);
    if s.stride != [1; 3] || !fits || s.size.contains(&0) || s.groups == 0 {
        return None;
    }
    let mut d = [[0isize; MAX_K]; 3];
    for (a, da) in d.iter_mut().enumerate() {
        for (t, v) in da.iter_mut().enumerate() {
            *v = (t * s.dilation[a]) as isize - s.pad(a) as isize;
        }
    }
    let mut list = TapList::new(s.size, d);
    let [kx, ky, kz] = s.kernel;
    for tx in 0..kx {
        for ty in 0..ky {
            for tz in 0..kz {
                list.push((tx * ky + ty) * kz + tz, [tx, ty, tz]);
            }
        }
    }
    Some(list)
}

/// The input, weights and bias of a layer.
type Operands<'a> = (&'a [f32], &'a [f32], Option<&'a [f32]>);

/// Dense stride-1 [`conv3d`] in `OC x L` tiles: the weights of a group of blocks of [`OC`]
/// output channels packed `[block][c][tap][oc]`, per tile of [`L`] consecutive output
/// positions the lanes each tap reaches (shared by the group's blocks); per block the
/// reduction over input channels, then taps, in the row kernel's order.
fn dense_tiles(
    s: &Conv3d,
    taps: &TapList,
    (input, weight, bias): Operands<'_>,
    act: Act,
    output: &mut [f32],
) {
    let vol = s.size[0] * s.size[1] * s.size[2];
    let kt = s.taps();
    let k_len = s.cin * kt;
    if vol == 0 || k_len == 0 {
        return;
    }
    let group = (WP_MAX / k_len).max(1);
    let mut wp = [[0.0f32; OC]; WP_MAX];
    let mut steps = Steps::<L>::new();
    let mut o0 = 0;
    for out_group in output.chunks_mut(group * OC * vol) {
        let oc = out_group.len() / vol;
        // Pack; the last block's missing channels get zero weights and are never stored.
        for (b, wb) in wp.chunks_exact_mut(k_len).take(oc.div_ceil(OC)).enumerate() {
            for (i, w_o) in
                (0..OC).map(|i| weight.chunks_exact(k_len).nth(o0 + b * OC + i)).enumerate()
            {
                for (k, p) in wb.iter_mut().enumerate() {
                    if let Some(v) = p.get_mut(i) {
                        *v = w_o.and_then(|w| w.get(k)).copied().unwrap_or(0.0);
                    }
                }
            }
        }
        let mut cursor = Cursor::new(s.size);
        for p0 in (0..vol).step_by(L) {
            let coords = cursor.take::<L>();
            steps.set(taps, p0, &coords);
            let blocks = out_group.chunks_mut(OC * vol).zip(wp.chunks_exact(k_len));
            for (b, (out_block, wb)) in blocks.enumerate() {
                let ob = o0 + b * OC;
                let mut acc: [[f32; L]; OC] = core::array::from_fn(|i| {
                    [bias.and_then(|b| b.get(ob + i)).copied().unwrap_or(0.0); L]
                });
                for (x_c, w_c) in input.chunks_exact(vol).zip(wb.chunks_exact(kt)) {
                    acc = run(acc, x_c, w_c, steps.steps(), &steps.keep);
                }
                for (out_c, a) in out_block.chunks_exact_mut(vol).zip(&acc) {
                    for (y, &v) in out_c.iter_mut().skip(p0).zip(a) {
                        *y = act.apply(v);
                    }
                }
            }
        }
        o0 += oc;
    }
}

/// Depthwise stride-1 [`conv3d`] in tiles of [`LDW`] positions of one channel: the lanes each
/// tap reaches found once per tile and shared by every channel.
fn depthwise_tiles(
    s: &Conv3d,
    taps: &TapList,
    (input, weight, bias): Operands<'_>,
    act: Act,
    output: &mut [f32],
) {
    let vol = s.size[0] * s.size[1] * s.size[2];
    let kt = s.taps();
    if vol == 0 || kt == 0 {
        return;
    }
    let mut steps = Steps::<LDW>::new();
    let mut cursor = Cursor::new(s.size);
    for p0 in (0..vol).step_by(LDW) {
        let coords = cursor.take::<LDW>();
        steps.set(taps, p0, &coords);
        let channels = input.chunks_exact(vol).zip(weight.chunks_exact(kt));
        for (c, ((x_c, w_c), out_c)) in channels.zip(output.chunks_exact_mut(vol)).enumerate() {
            let acc = [[bias.and_then(|b| b.get(c)).copied().unwrap_or(0.0); LDW]];
            let w_c: &[[f32; 1]] = bytemuck::cast_slice(w_c);
            let acc = run(acc, x_c, w_c, steps.steps(), &steps.keep);
            for (y, &v) in out_c.iter_mut().skip(p0).zip(&acc[0]) {
                *y = act.apply(v);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testutil::*;

    /// Textbook grouped conv on an explicitly zero-padded volume.
    fn oracle(s: Conv3d, x: &[f32], w: &[f32], b: Option<&[f32]>, act: Act) -> Vec<f32> {
        let pad = [s.pad(0), s.pad(1), s.pad(2)];
        let pn: [usize; 3] = core::array::from_fn(|a| s.size[a] + 2 * pad[a]);
        let mut padded = vec![0.0f32; s.cin * pn[0] * pn[1] * pn[2]];
        let [nx, ny, nz] = s.size;
        for c in 0..s.cin {
            for i in 0..nx {
                for j in 0..ny {
                    for k in 0..nz {
                        let dst =
                            ((c * pn[0] + i + pad[0]) * pn[1] + j + pad[1]) * pn[2] + k + pad[2];
                        padded[dst] = x[((c * nx + i) * ny + j) * nz + k];
                    }
                }
            }
        }
        let o_size = s.out_size();
        let (cin_g, cout_g) = (s.cin / s.groups, s.cout / s.groups);
        let mut out = vec![0.0f32; s.output_len()];
        for o in 0..s.cout {
            for i in 0..o_size[0] {
                for j in 0..o_size[1] {
                    for k in 0..o_size[2] {
                        let mut acc = b.map_or(0.0, |b| b[o]);
                        for ci in 0..cin_g {
                            let c = (o / cout_g) * cin_g + ci;
                            for tx in 0..s.kernel[0] {
                                for ty in 0..s.kernel[1] {
                                    for tz in 0..s.kernel[2] {
                                        let px = i * s.stride[0] + tx * s.dilation[0];
                                        let py = j * s.stride[1] + ty * s.dilation[1];
                                        let pz = k * s.stride[2] + tz * s.dilation[2];
                                        let v =
                                            padded[((c * pn[0] + px) * pn[1] + py) * pn[2] + pz];
                                        let widx = (((o * cin_g + ci) * s.kernel[0] + tx)
                                            * s.kernel[1]
                                            + ty)
                                            * s.kernel[2]
                                            + tz;
                                        acc += w[widx] * v;
                                    }
                                }
                            }
                        }
                        out[((o * o_size[0] + i) * o_size[1] + j) * o_size[2] + k] = act.apply(acc);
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

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn matches_padded_oracle_on_random_shapes() {
        let mut rng = Rng::new(51);
        for case in 0..400 {
            let s = random_shape(&mut rng);
            let act = rng.pick(&[Act::Identity, Act::Relu]);
            let x = rng.vec(s.input_len(), -1.0, 1.0);
            let w = rng.vec(s.weight_len(), -1.0, 1.0);
            let b = rng.vec(s.cout, -1.0, 1.0);
            let bias = if rng.range(0, 2) == 0 { None } else { Some(&b[..]) };
            let mut got = vec![f32::NAN; s.output_len()];
            conv3d(s, &x, &w, bias, act, &mut got);
            let want = oracle(s, &x, &w, bias, act);
            assert_close(&got, &want, RTOL, ATOL, &std::format!("case {case}: {s:?} {act:?}"));
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn preset_shapes() {
        // Axis convs of Bottleneck3D on l1 (strided in Down), a depthwise dilation-3 ASPP conv
        // on l1 (only the centre tap along z survives), the dense head conv.
        let mut rng = Rng::new(52);
        let l1 = [32, 32, 4];
        let shapes = [
            Conv3d { dilation: [1, 1, 2], ..Conv3d::dense(4, 4, l1, [1, 1, 3]) },
            Conv3d { stride: [1, 1, 2], ..Conv3d::dense(4, 4, l1, [1, 1, 3]) },
            Conv3d { stride: [2, 1, 1], ..Conv3d::dense(4, 4, [32, 16, 2], [3, 1, 1]) },
            Conv3d { groups: 3, dilation: [3; 3], ..Conv3d::dense(3, 3, l1, [3, 3, 3]) },
            Conv3d { dilation: [5, 5, 5], ..Conv3d::dense(2, 2, [8, 8, 1], [3, 3, 3]) },
            Conv3d::dense(3, 2, [8, 8, 4], [3, 3, 3]),
        ];
        for s in shapes {
            let x = rng.vec(s.input_len(), -1.0, 1.0);
            let w = rng.vec(s.weight_len(), -1.0, 1.0);
            let b = rng.vec(s.cout, -1.0, 1.0);
            let mut got = vec![0.0; s.output_len()];
            conv3d(s, &x, &w, Some(&b), Act::Relu, &mut got);
            let want = oracle(s, &x, &w, Some(&b), Act::Relu);
            assert_close(&got, &want, RTOL, ATOL, &std::format!("{s:?}"));
        }
        assert_eq!(shapes[1].out_size(), [32, 32, 2]);
        assert_eq!(shapes[2].out_size(), [16, 16, 2]);
    }

    /// The tiled path against the row kernel, bit for bit: stride-1 dense and depthwise layers
    /// of random sizes, kernels, dilations, with and without bias, and some exact zeros and
    /// negative zeros in the inputs, weights and bias.
    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn tiles_equal_rows_bit_for_bit() {
        let mut rng = Rng::new(53);
        for case in 0..600 {
            let mut s = random_shape(&mut rng);
            s.stride = [1; 3];
            if rng.range(0, 4) == 0 {
                // Wider dense layers: more than one block of output channels, tails.
                s.groups = 1;
                s.cin = rng.range(1, 20);
                s.cout = rng.range(1, 11);
            }
            let act = rng.pick(&[Act::Identity, Act::Relu]);
            let x = rng.spiky(s.input_len());
            let w = rng.spiky(s.weight_len());
            let b = rng.spiky(s.cout);
            let bias = if rng.range(0, 2) == 0 { None } else { Some(&b[..]) };
            let mut got = vec![f32::NAN; s.output_len()];
            conv3d(s, &x, &w, bias, act, &mut got);
            let mut want = vec![f32::NAN; s.output_len()];
            conv3d_rows(s, &x, &w, bias, act, &mut want);
            assert_eq!(bits(&got), bits(&want), "case {case}: {s:?} {act:?}");
        }
    }

    /// The preset's tiled layers against the row kernel, bit for bit, with a bias of `-0.0`
    /// (a padding lane must leave it `-0.0`, as the row kernel's skipped tap does).
    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn preset_tiles_equal_rows() {
        let mut rng = Rng::new(54);
        let l1 = [32, 32, 4];
        for s in [
            Conv3d::dense(16, 16, l1, [3, 3, 3]),
            Conv3d::dense(1, 8, l1, [3, 3, 3]),
            Conv3d::dense(8, 1, l1, [3, 3, 3]),
            Conv3d::depthwise(16, l1, 3),
            Conv3d::along(4, l1, 2, 2, 1),
            Conv3d::along(16, [8, 8, 1], 0, 3, 1),
        ] {
            let x = rng.vec(s.input_len(), -1.0, 1.0);
            let mut w = rng.vec(s.weight_len(), -1.0, 1.0);
            w.iter_mut().step_by(7).for_each(|v| *v = -0.0);
            let b = vec![-0.0f32; s.cout];
            let zeros = vec![0.0f32; s.input_len()];
            for input in [&x, &zeros] {
                let mut got = vec![0.0; s.output_len()];
                conv3d(s, input, &w, Some(&b), Act::Identity, &mut got);
                let mut want = vec![0.0; s.output_len()];
                conv3d_rows(s, input, &w, Some(&b), Act::Identity, &mut want);
                assert_eq!(bits(&got), bits(&want), "{s:?}");
            }
        }
    }

    #[test]
    fn known_values() {
        // 1 x 3 x 1 x 1 input [1, 2, 3], kernel (3, 1, 1) = [1, 10, 100]: zero padding on x.
        let s = Conv3d::dense(1, 1, [3, 1, 1], [3, 1, 1]);
        let mut out = [0.0; 3];
        conv3d(s, &[1.0, 2.0, 3.0], &[1.0, 10.0, 100.0], Some(&[0.5]), Act::Identity, &mut out);
        assert_eq!(out, [210.5, 321.5, 32.5]);
        // Depthwise: channel 1 must not see channel 0.
        let s = Conv3d { groups: 2, ..Conv3d::dense(2, 2, [1, 1, 1], [1, 1, 1]) };
        conv3d(s, &[1.0, 2.0], &[3.0, 4.0], None, Act::Identity, &mut out[..2]);
        assert_eq!(out[..2], [3.0, 8.0]);
    }
}
