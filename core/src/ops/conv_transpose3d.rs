//! The cube UNet's and the occupancy head's upsampling conv (`SPEC.md` section 3: "Up =
//! ConvTranspose3d(k3, s2, p1, op1) R, every axis doubling", row 9's head).
//!
//! PyTorch's `ConvTranspose3d(cin, cout, 3, stride=2, padding=1, output_padding=1)`: along each
//! axis input `i` and tap `k` land on output `2i - 1 + k`, kept when inside `0..2n`. Computed in
//! scatter form (input-driven), which on a stride-2 transpose conv touches only the taps that
//! land and needs no parity bookkeeping.

use super::activation::Act;
use super::taps::{Cursor, Steps, TapList, MAX_K};
use super::tile::{exact, run};

/// Geometry of a [`conv_transpose3d_x2`]: k 3, stride 2, padding 1, output padding 1 per axis.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvTranspose3dX2 {
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
    /// Input size `[x, y, z]`; the output is `[2x, 2y, 2z]`.
    pub size: [usize; 3],
}

impl ConvTranspose3dX2 {
    /// Output size `[2x, 2y, 2z]`.
    pub const fn out_size(&self) -> [usize; 3] {
        [2 * self.size[0], 2 * self.size[1], 2 * self.size[2]]
    }
    /// Input length, `cin * x * y * z`.
    pub const fn input_len(&self) -> usize {
        self.cin * self.size[0] * self.size[1] * self.size[2]
    }
    /// Output length, `cout * 8 * x * y * z`.
    pub const fn output_len(&self) -> usize {
        8 * self.cout * self.size[0] * self.size[1] * self.size[2]
    }
    /// Weight length, `cin * cout * 27`.
    pub const fn weight_len(&self) -> usize {
        self.cin * self.cout * 27
    }
}

/// Input indices `i` whose tap `k` lands inside `0..2n` (output `2i + k - 1`), and the output
/// index of the first: `k = 0` skips `i = 0` (it lands on -1).
#[inline]
fn landing(k: usize, n: usize) -> (core::ops::Range<usize>, usize) {
    if k == 0 {
        (1..n, 1)
    } else {
        (0..n, k - 1)
    }
}

/// Transposed 3D convolution doubling every axis (kernel 3, stride 2, padding 1, output
/// padding 1):
/// `out[o, t] = act(bias[o] + sum_c sum_{k : t = 2i - 1 + k} x[c, i] * w[c, o, k])` per axis,
/// accumulated in the order bias, input channel, taps `(kx, ky, kz)` row-major.
///
/// # Shapes
/// - `input`: `cin x X x Y x Z`
/// - `weight`: `[cin, cout, 3, 3, 3]` (PyTorch's ConvTranspose layout); `bias`: `cout`, or `None`
/// - `output`: `cout x 2X x 2Y x 2Z`
///
/// Computed in gather form, per output parity class in register tiles (`ops::tile`: the
/// scatter kernel's bits; a bias of `-0.0` or a weight that is not finite takes
/// [`conv_transpose3d_x2_rows`]).
///
/// # Panics
/// Debug builds assert the slice lengths; the pipeline guarantees them from the fixed preset.
/// The tiled path skips what does not fit; the row kernel panics on an out-of-bounds index.
pub fn conv_transpose3d_x2(
    shape: ConvTranspose3dX2,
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
    let k_len = shape.cin * 8;
    if !exact(bias, weight) || k_len > WP_MAX || shape.size.contains(&0) {
        return conv_transpose3d_x2_rows(shape, input, weight, bias, act, output);
    }
    for class in 0..8 {
        let parity = [class >> 2, (class >> 1) & 1, class & 1];
        class_tiles(&shape, parity, (input, weight, bias), act, output);
    }
}

/// Output positions per tile (with [`OC`] channels: eight SSE2 registers).
const L: usize = 8;
/// Output channels per tile.
const OC: usize = 4;
/// Packed weights on the stack: at most this many `[f32; OC]` (16 KiB); more input channels
/// than `WP_MAX / 8` take the row kernel.
const WP_MAX: usize = 1024;

/// One output parity class `parity` (per axis, outputs `t = 2 m + parity`) of
/// [`conv_transpose3d_x2`] as a stride-1 gather over the input grid `m`: along an axis, an even
/// output takes tap 1 of input `m`, an odd one tap 0 of input `m + 1` (inside the input) then
/// tap 2 of input `m`. The taps in that order, row-major over the axes, are the scatter
/// kernel's per output; tiles of [`L`] consecutive `m`, [`OC`] output channels.
fn class_tiles(
    s: &ConvTranspose3dX2,
    parity: [usize; 3],
    (input, weight, bias): (&[f32], &[f32], Option<&[f32]>),
    act: Act,
    output: &mut [f32],
) {
    let [nx, ny, nz] = s.size;
    let vol = nx * ny * nz;
    let [_, my, mz] = s.out_size();
    // Per axis: the kernel taps and their input offsets.
    let axis = |p: usize| if p == 0 { ([1, 0], [0, 0], 1) } else { ([0, 2], [1, 0], 2) };
    let axes = parity.map(axis);
    let d: [[isize; MAX_K]; 3] = axes.map(|(_, d, _)| [d[0], d[1], 0]);
    let mut taps = TapList::new(s.size, d);
    // Packed tap index and kernel tap of each class tap.
    let mut kernel_tap = [0usize; 8];
    let mut nt = 0;
    let [(kx, _, nxk), (ky, _, nyk), (kz, _, nzk)] = axes;
    for (jx, tx) in kx.iter().enumerate().take(nxk) {
        for (jy, ty) in ky.iter().enumerate().take(nyk) {
            for (jz, tz) in kz.iter().enumerate().take(nzk) {
                if let Some(slot) = kernel_tap.get_mut(nt) {
                    *slot = (tx * 3 + ty) * 3 + tz;
                    taps.push(nt, [jx, jy, jz]);
                    nt += 1;
                }
            }
        }
    }
    let k_len = s.cin * nt;
    let group = (WP_MAX / k_len.max(1)).max(1);
    let mut wp = [[0.0f32; OC]; WP_MAX];
    let mut steps = Steps::<L>::new();
    let out_vol = 8 * vol;
    for g0 in (0..s.cout).step_by(group * OC) {
        let g1 = (g0 + group * OC).min(s.cout);
        // Pack [block][c][class tap][oc]; a block's missing channels get zeros, never stored.
        for (b, wb) in wp.chunks_exact_mut(k_len.max(1)).take((g1 - g0).div_ceil(OC)).enumerate() {
            for (k, p) in wb.iter_mut().enumerate() {
                let (c, j) = (k / nt.max(1), k % nt.max(1));
                let kt = kernel_tap.get(j).copied().unwrap_or(0);
                for (i, v) in p.iter_mut().enumerate() {
                    let o = g0 + b * OC + i;
                    let w = (o < g1).then(|| weight.get((c * s.cout + o) * 27 + kt)).flatten();
                    *v = w.copied().unwrap_or(0.0);
                }
            }
        }
        let mut cursor = Cursor::new(s.size);
        for p0 in (0..vol).step_by(L) {
            let coords = cursor.take::<L>();
            steps.set(&taps, p0, &coords);
            // Each lane's output position in a channel (`None`: past the input).
            let at: [Option<usize>; L] = core::array::from_fn(|l| {
                let [x, y, z] = coords[l];
                (x < nx).then(|| {
                    ((2 * x + parity[0]) * my + 2 * y + parity[1]) * mz + 2 * z + parity[2]
                })
            });
            for (b, wb) in wp.chunks_exact(k_len.max(1)).take((g1 - g0).div_ceil(OC)).enumerate() {
                let ob = g0 + b * OC;
                let mut acc: [[f32; L]; OC] = core::array::from_fn(|i| {
                    [bias.and_then(|b| b.get(ob + i)).copied().unwrap_or(0.0); L]
                });
                for (x_c, w_c) in input.chunks_exact(vol).zip(wb.chunks_exact(nt.max(1))) {
                    acc = run(acc, x_c, w_c, steps.steps(), &steps.keep);
                }
                let outs = output.chunks_exact_mut(out_vol).skip(ob).take(g1 - ob);
                for (out_c, a) in outs.zip(&acc) {
                    for (&i, &v) in at.iter().zip(a) {
                        if let Some(y) = i.and_then(|i| out_c.get_mut(i)) {
                            *y = act.apply(v);
                        }
                    }
                }
            }
        }
    }
}

/// [`conv_transpose3d_x2`] in scatter form, a row update per input channel, tap and input row:
/// the oracle of the tiled path, and the kernel of the layers outside it.
///
/// # Panics
/// Debug builds assert the slice lengths; the pipeline guarantees them from the fixed preset. A
/// release build with a too-short slice panics on an out-of-bounds index.
pub fn conv_transpose3d_x2_rows(
    shape: ConvTranspose3dX2,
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
    let [nx, ny, nz] = shape.size;
    let [_, my, mz] = shape.out_size();
    let in_vol = nx * ny * nz;
    let out_vol = 8 * in_vol;
    if out_vol == 0 {
        return;
    }
    for (o, out_c) in output.chunks_exact_mut(out_vol).enumerate() {
        out_c.fill(bias.map_or(0.0, |b| b[o]));
        for c in 0..shape.cin {
            let x = &input[c * in_vol..][..in_vol];
            let wk = &weight[(c * shape.cout + o) * 27..][..27];
            for kx in 0..3 {
                let (xs, tx0) = landing(kx, nx);
                for ky in 0..3 {
                    let (ys, ty0) = landing(ky, ny);
                    for kz in 0..3 {
                        let (zs, tz0) = landing(kz, nz);
                        let wt = wk[(kx * 3 + ky) * 3 + kz];
                        for (a, i) in xs.clone().enumerate() {
                            let tx = tx0 + 2 * a;
                            for (b, j) in ys.clone().enumerate() {
                                let ty = ty0 + 2 * b;
                                let in_row = &x[(i * ny + j) * nz..][zs.clone()];
                                let out_row = &mut out_c[(tx * my + ty) * mz..][..mz];
                                for (y, &v) in out_row[tz0..].iter_mut().step_by(2).zip(in_row) {
                                    *y += v * wt;
                                }
                            }
                        }
                    }
                }
            }
        }
        act.apply_slice(out_c);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testutil::*;

    /// The scatter definition on the full output `(n - 1) * 2 + 3 = 2n + 1` per axis, then
    /// PyTorch's cropping: drop `padding = 1` at the start and keep `2n` (the output padding
    /// restores the one dropped at the end).
    fn oracle(s: ConvTranspose3dX2, x: &[f32], w: &[f32], b: Option<&[f32]>, act: Act) -> Vec<f32> {
        let [nx, ny, nz] = s.size;
        let full = [2 * nx + 1, 2 * ny + 1, 2 * nz + 1];
        let mut acc = vec![0.0f32; s.cout * full[0] * full[1] * full[2]];
        for c in 0..s.cin {
            for o in 0..s.cout {
                for i in 0..nx {
                    for j in 0..ny {
                        for k in 0..nz {
                            let v = x[((c * nx + i) * ny + j) * nz + k];
                            for kx in 0..3 {
                                for ky in 0..3 {
                                    for kz in 0..3 {
                                        let (u, t, q) = (2 * i + kx, 2 * j + ky, 2 * k + kz);
                                        let wt = w[(((c * s.cout + o) * 3 + kx) * 3 + ky) * 3 + kz];
                                        acc[((o * full[0] + u) * full[1] + t) * full[2] + q] +=
                                            v * wt;
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
        let m = s.out_size();
        let mut out = vec![0.0f32; s.output_len()];
        for o in 0..s.cout {
            for i in 0..m[0] {
                for j in 0..m[1] {
                    for k in 0..m[2] {
                        let a = acc[((o * full[0] + i + 1) * full[1] + j + 1) * full[2] + k + 1];
                        let bias = b.map_or(0.0, |b| b[o]);
                        out[((o * m[0] + i) * m[1] + j) * m[2] + k] = act.apply(a + bias);
                    }
                }
            }
        }
        out
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn matches_scatter_oracle_on_random_shapes() {
        let mut rng = Rng::new(61);
        for case in 0..300 {
            let s = ConvTranspose3dX2 {
                cin: rng.range(1, 5),
                cout: rng.range(1, 5),
                size: [rng.range(1, 6), rng.range(1, 6), rng.range(1, 5)],
            };
            let act = rng.pick(&[Act::Identity, Act::Relu]);
            let x = rng.vec(s.input_len(), -1.0, 1.0);
            let w = rng.vec(s.weight_len(), -1.0, 1.0);
            let b = rng.vec(s.cout, -1.0, 1.0);
            let bias = if rng.range(0, 2) == 0 { None } else { Some(&b[..]) };
            let mut got = vec![f32::NAN; s.output_len()];
            conv_transpose3d_x2(s, &x, &w, bias, act, &mut got);
            let want = oracle(s, &x, &w, bias, act);
            // The oracle sums in another order (bias last): compare with a tolerance.
            assert_close(
                &got,
                &want,
                1e-5,
                2e-6 * (s.cin as f32) * 8.0,
                &std::format!("case {case}: {s:?}"),
            );
        }
    }

    /// The tiled gather against the scatter kernel, bit for bit, on random and preset shapes
    /// (some exact zeros and negative zeros among the values).
    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn tiles_equal_rows_bit_for_bit() {
        let mut rng = Rng::new(62);
        let preset = [
            ConvTranspose3dX2 { cin: 16, cout: 8, size: [32, 32, 4] },
            ConvTranspose3dX2 { cin: 64, cout: 32, size: [8, 8, 1] },
            ConvTranspose3dX2 { cin: 32, cout: 16, size: [16, 16, 2] },
            ConvTranspose3dX2 { cin: 130, cout: 3, size: [2, 3, 2] },
        ];
        for case in 0..300 {
            let s = preset.get(case).copied().unwrap_or_else(|| ConvTranspose3dX2 {
                cin: rng.range(1, 12),
                cout: rng.range(1, 11),
                size: [rng.range(1, 6), rng.range(1, 6), rng.range(1, 7)],
            });
            let act = rng.pick(&[Act::Identity, Act::Relu]);
            let x = rng.spiky(s.input_len());
            let w = rng.spiky(s.weight_len());
            let b = rng.vec(s.cout, -1.0, 1.0);
            let bias = if rng.range(0, 2) == 0 { None } else { Some(&b[..]) };
            let mut got = vec![f32::NAN; s.output_len()];
            conv_transpose3d_x2(s, &x, &w, bias, act, &mut got);
            let mut want = vec![f32::NAN; s.output_len()];
            conv_transpose3d_x2_rows(s, &x, &w, bias, act, &mut want);
            assert_eq!(bits(&got), bits(&want), "case {case}: {s:?} {act:?}");
        }
    }

    #[test]
    fn known_values_1d() {
        // A 1 x 2 x 1 x 1 input [1, 10] and a kernel non-zero along x only, [a, b, c] = [1, 2, 4]
        // at (ky, kz) = (1, 1): outputs along x are t = 2i - 1 + k, y and z only at index 0 via
        // the centre tap: x-line = [b*1, c*1 + a*10, b*10, c*10] = [2, 14, 20, 40].
        let s = ConvTranspose3dX2 { cin: 1, cout: 1, size: [2, 1, 1] };
        let mut w = [0.0; 27];
        for (kx, v) in [1.0, 2.0, 4.0].into_iter().enumerate() {
            w[(kx * 3 + 1) * 3 + 1] = v;
        }
        let mut out = [0.0; 16];
        conv_transpose3d_x2(s, &[1.0, 10.0], &w, None, Act::Identity, &mut out);
        // Output is 1 x 4 x 2 x 2; the centre (ky, kz) = (1, 1) tap lands on (y, z) = (0, 0).
        let line: Vec<f32> = (0..4).map(|t| out[t * 4]).collect();
        assert_eq!(line, [2.0, 14.0, 20.0, 40.0]);
        assert!(out.iter().enumerate().all(|(i, &v)| i % 4 == 0 || v == 0.0));
    }
}
