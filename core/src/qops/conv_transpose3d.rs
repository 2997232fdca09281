//! int8 transposed 3D convolution doubling every axis (k 3, s 2, p 1, op 1), the quantised twin
//! of [`crate::ops::conv_transpose3d`] (the cube UNet's Up and the occupancy head's upsample).
//!
//! Along each axis input `i` and tap `k` land on output `2i - 1 + k`. Computed in gather form
//! over x and y (output `t` reads input `(t + 1 - k) / 2` when that is a whole index inside the
//! input: one tap for even `t`, two for odd) and scattered along z within a row, so the i32
//! accumulators stay in one stack tile.

use core::ops::Range;

pub use crate::ops::conv_transpose3d::ConvTranspose3dX2;

use super::columns::{self, Dot, Layer, PAD};
use super::requant::Requant;
use super::row::{tiles3, Stage, Tile3, TILE};
use super::{any_zero, check_layer};

/// Input index `i` whose tap `k` lands on output `t = 2i - 1 + k`, or `None`.
#[inline]
fn source(t: usize, k: usize, n: usize) -> Option<usize> {
    let twice = (t + 1).checked_sub(k)?;
    let i = twice / 2;
    (twice % 2 == 0 && i < n).then_some(i)
}

/// int8 transposed 3D convolution doubling every axis (kernel 3, stride 2, padding 1, output
/// padding 1): `acc[o, t] = sat(bias[o] + sum_c sum_{k : t = 2i - 1 + k} (x[c, i] - zx) *
/// w[c, o, k])` per axis, then `out = clamp(z_y + M[o] acc, lo, 127)` ([`Requant`]; the weight
/// scales are per output channel, dim 1 of the weight).
///
/// # Shapes
/// - `input`: `cin x X x Y x Z`, zero point `zx`
/// - `weight`: `[cin, cout, 3, 3, 3]` (PyTorch's ConvTranspose layout); `bias`: `cout`;
///   `rq.mult`: `cout` pairs
/// - `output`: `cout x 2X x 2Y x 2Z`
///
/// # Panics
/// Debug builds assert the slice lengths, int8 zero points and `27 cin <=`
/// [`super::MAX_TAPS`] (at most `8 cin` taps land on one output); the pipeline guarantees them
/// from the fixed preset. A release build never panics: a too-short slice leaves outputs
/// unwritten.
///
/// Runs on the column fast path (`qops::columns`) when the slice lengths are exact, otherwise
/// on [`conv_transpose3d_x2_q_rows`]; both give the same bits.
pub fn conv_transpose3d_x2_q(
    shape: ConvTranspose3dX2,
    input: &[i8],
    zx: i32,
    weight: &[i8],
    bias: &[i32],
    rq: Requant<'_>,
    output: &mut [i8],
) {
    let planes = 0..shape.out_size()[0];
    conv_transpose3d_x2_planes_q(shape, input, zx, weight, bias, rq, (planes, output));
}

/// [`conv_transpose3d_x2_q`]'s output x planes `planes` only, each element computed as there
/// (the occupancy head streams its upsample a slab of planes at a time).
///
/// # Shapes
/// As [`conv_transpose3d_x2_q`], but `output` (with its `planes`): `cout x planes.len() x 2Y
/// x 2Z`, plane `x` of the whole output at `x - planes.start`; `planes` within `0 .. 2X`.
///
/// # Panics
/// As [`conv_transpose3d_x2_q`]; debug builds also assert the planes.
pub fn conv_transpose3d_x2_planes_q(
    shape: ConvTranspose3dX2,
    input: &[i8],
    zx: i32,
    weight: &[i8],
    bias: &[i32],
    rq: Requant<'_>,
    (planes, output): (Range<usize>, &mut [i8]),
) {
    let layer = Layer { weight, bias, rq, zx };
    if !conv_transpose3d_x2_q_fast(columns::DOT, shape, input, layer, (planes.clone(), output)) {
        conv_transpose3d_x2_q_rows(shape, input, zx, weight, bias, rq, (planes, output));
    }
}

/// Bytes of the stack buffer the fast path repacks one parity class's weights into.
const REPACK: usize = 4096;

/// [`conv_transpose3d_x2_planes_q`] on the column fast path with the dot flavour `dot`: per
/// parity class of the output (even or odd along each axis), a gather conv over the 1 or 2 taps
/// per axis that land there, for the input x planes whose outputs of that class fall in
/// `planes`, its weights repacked to `[o][tap][c]` on the stack for a block of output channels
/// at a time (the column gathered in the same order); `false` (nothing written) when the layer
/// is outside it.
pub(super) fn conv_transpose3d_x2_q_fast(
    dot: Dot,
    shape: ConvTranspose3dX2,
    input: &[i8],
    Layer { weight, bias, rq, zx }: Layer<'_>,
    (planes, output): (Range<usize>, &mut [i8]),
) -> bool {
    let [nx, ny, nz] = shape.size;
    let (cin, cout) = (shape.cin, shape.cout);
    let in_vol = nx * ny * nz;
    let (oy, oz) = (2 * ny, 2 * nz);
    let slab_vol = planes.len() * oy * oz;
    let exact = input.len() == shape.input_len()
        && weight.len() == shape.weight_len()
        && planes.end <= 2 * nx
        && output.len() == cout * slab_vol
        && bias.len() == cout
        && rq.mult.len() == 2 * cout
        && 8 * cin <= REPACK;
    if !exact || any_zero([in_vol, cin, cout, ny * nz, nz, slab_vol]) {
        return false;
    }
    let zx8 = zx.clamp(-128, 127) as i8;
    let first = planes.start * oy * oz;
    for class in 0..8 {
        let par = [class >> 2, (class >> 1) & 1, class & 1];
        // The input x planes m whose outputs 2m + par[0] of this class lie in `planes`.
        let m_lo = planes.start.saturating_sub(par[0]).div_ceil(2);
        let m_hi = planes.end.checked_sub(1 + par[0]).map_or(0, |t| t / 2 + 1).min(nx);
        if m_lo >= m_hi {
            continue;
        }
        let (p0, npos) = (m_lo * ny * nz, (m_hi - m_lo) * ny * nz);
        // The kernel taps along each axis that land on outputs of this parity: k = 1 on even
        // outputs (input m), k = 0 (input m + 1) and k = 2 (input m) on odd ones.
        let ks = |a: usize| -> &'static [usize] {
            if par[a] == 0 {
                &[1]
            } else {
                &[0, 2]
            }
        };
        let (kxs, kys, kzs) = (ks(0), ks(1), ks(2));
        let taps = kxs.len() * kys.len() * kzs.len();
        let k = cin * taps;
        let chunk = REPACK.checked_div(k).unwrap_or(1).min(cout).max(1);
        let mut o_start = 0;
        while o_start < cout {
            let o_end = (o_start + chunk).min(cout);
            let mut wk = [0i8; REPACK];
            let mut dst = wk.iter_mut();
            // Tap-major rows (`[tap][c]`), as the gather below writes the columns.
            for o in o_start..o_end {
                for &kx in kxs {
                    for &ky in kys {
                        for &kz in kzs {
                            for c in 0..cin {
                                if let Some(d) = dst.next() {
                                    let at = (c * cout + o) * 27 + (kx * 3 + ky) * 3 + kz;
                                    *d = weight.get(at).copied().unwrap_or(0);
                                }
                            }
                        }
                    }
                }
            }
            let n_o = o_end - o_start;
            let w_blk = wk.get(..n_o * k).unwrap_or_default();
            let (Some(b), Some(mult)) =
                (bias.get(o_start..o_end), rq.mult.get(2 * o_start..2 * o_end))
            else {
                return false;
            };
            let layer = Layer { weight: w_blk, bias: b, rq: Requant { mult, ..rq }, zx };
            let Some(out) = output.get_mut(o_start * slab_vol..o_end * slab_vol) else {
                return false;
            };
            let src = |m: usize, kk: usize, n: usize| match kk {
                0 if m + 1 < n => m + 1,
                0 => PAD,
                _ => m,
            };
            let gather = |p: usize, col: &mut [i8]| {
                let (mx, rest) = columns::div_rem(p + p0, ny * nz);
                let (my, mz) = columns::div_rem(rest, nz);
                let mut offs = [PAD; 8];
                let mut t = offs.iter_mut();
                for &kx in kxs {
                    let ix = src(mx, kx, nx);
                    for &ky in kys {
                        let iy = src(my, ky, ny);
                        for &kz in kzs {
                            let iz = src(mz, kz, nz);
                            if let Some(o) = t.next() {
                                *o = if ix == PAD || iy == PAD || iz == PAD {
                                    PAD
                                } else {
                                    (ix * ny + iy) * nz + iz
                                };
                            }
                        }
                    }
                }
                let offs = offs.get(..taps).unwrap_or_default();
                // Per tap every channel's value at its offset (a stride-in_vol walk), or the
                // zero point for a tap in the padding.
                for (part, &off) in col.chunks_exact_mut(cin.max(1)).zip(offs) {
                    match input.get(off..) {
                        Some(x) if off != PAD => {
                            for (c, &v) in part.iter_mut().zip(x.iter().step_by(in_vol.max(1))) {
                                *c = v;
                            }
                        }
                        _ => part.fill(zx8),
                    }
                }
            };
            let place = |p: usize| {
                let (mx, rest) = columns::div_rem(p + p0, ny * nz);
                let (my, mz) = columns::div_rem(rest, nz);
                (((2 * mx + par[0]) * oy + 2 * my + par[1]) * oz + 2 * mz + par[2])
                    .wrapping_sub(first)
            };
            let zsum = |w: &[i8]| zx.wrapping_mul(w.iter().map(|&w| i32::from(w)).sum::<i32>());
            let geometry = columns::Shape { k, npos, stride: slab_vol, span: slab_vol };
            if !columns::run_gather(dot, layer, geometry, out, zsum, gather, place) {
                return false;
            }
            o_start = o_end;
        }
    }
    true
}

/// [`conv_transpose3d_x2_planes_q`] by tiles of i32 accumulators: the oracle of the fast path,
/// and the kernel of the layers outside it.
pub fn conv_transpose3d_x2_q_rows(
    shape: ConvTranspose3dX2,
    input: &[i8],
    zx: i32,
    weight: &[i8],
    bias: &[i32],
    rq: Requant<'_>,
    (planes, output): (Range<usize>, &mut [i8]),
) {
    let out_size = shape.out_size();
    let [_, oy, oz] = out_size;
    debug_assert!(planes.start <= planes.end && planes.end <= out_size[0]);
    let slab = [planes.len(), oy, oz];
    debug_assert_eq!(input.len(), shape.input_len());
    debug_assert_eq!(weight.len(), shape.weight_len());
    debug_assert_eq!(output.len(), shape.cout * slab[0] * oy * oz);
    check_layer(27 * shape.cin, shape.cout, bias, &rq, zx);
    let [nx, ny, nz] = shape.size;
    let in_vol = nx * ny * nz;
    let out_vol = slab[0] * oy * oz;
    let cout = shape.cout;
    if any_zero([in_vol, out_vol, cout]) {
        return;
    }
    let mut tile = [0i32; TILE];
    for (o, out_c) in output.chunks_exact_mut(out_vol).enumerate() {
        for t in tiles3(out_size).filter(|t| planes.contains(&t.i)) {
            let acc = &mut tile[..t.len().min(TILE)];
            acc.fill(0);
            let k_end = t.k0 + t.kn;
            // Input channel c's kernel for output o: weight[c][o], 27 taps.
            let kernels = weight.chunks_exact(27).skip(o).step_by(cout);
            for (x, wk) in input.chunks_exact(in_vol).zip(kernels).take(shape.cin) {
                for kx in 0..3 {
                    let Some(i) = source(t.i, kx, nx) else { continue };
                    for ky in 0..3 {
                        for (jj, acc_row) in acc.chunks_exact_mut(t.kn.max(1)).enumerate() {
                            let Some(j) = source(t.j0 + jj, ky, ny) else { continue };
                            let at = (i * ny + j) * nz;
                            let in_row = x.get(at..at + nz).unwrap_or_default();
                            for kz in 0..3 {
                                // First output of the chunk with the parity tap kz lands on.
                                let k_first = t.k0 + (t.k0 + kz + 1) % 2;
                                if k_first >= k_end {
                                    continue;
                                }
                                let iz = (k_first + 1 - kz) / 2;
                                if iz >= nz {
                                    continue;
                                }
                                let wt =
                                    wk.get((kx * 3 + ky) * 3 + kz).map_or(0, |&w| i32::from(w));
                                let outs = acc_row.iter_mut().skip(k_first - t.k0).step_by(2);
                                for (a, &v) in outs.zip(in_row.iter().skip(iz)) {
                                    *a += wt * (i32::from(v) - zx);
                                }
                            }
                        }
                    }
                }
            }
            let in_slab = Tile3 { i: t.i - planes.start, ..t };
            in_slab.finish(out_c, slab, acc, Stage::of(&rq, bias, o));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::activation::Act;
    use crate::ops::conv_transpose3d::conv_transpose3d_x2;
    use crate::qops::requant::{Multiplier, QParams};
    use crate::qops::testutil::*;

    /// The scatter definition on the full output `2n + 1` per axis, then PyTorch's crop (drop
    /// the first, keep `2n`).
    fn oracle(s: ConvTranspose3dX2, x: &[i8], w: &[i8], case: &QCase) -> Vec<i8> {
        let [nx, ny, nz] = s.size;
        let full = [2 * nx + 1, 2 * ny + 1, 2 * nz + 1];
        let mut acc = vec![0i64; s.cout * full[0] * full[1] * full[2]];
        for c in 0..s.cin {
            for o in 0..s.cout {
                for i in 0..nx {
                    for j in 0..ny {
                        for k in 0..nz {
                            let v =
                                i64::from(x[((c * nx + i) * ny + j) * nz + k]) - i64::from(case.zx);
                            for kx in 0..3 {
                                for ky in 0..3 {
                                    for kz in 0..3 {
                                        let (u, t, q) = (2 * i + kx, 2 * j + ky, 2 * k + kz);
                                        let wt = w[(((c * s.cout + o) * 3 + kx) * 3 + ky) * 3 + kz];
                                        acc[((o * full[0] + u) * full[1] + t) * full[2] + q] +=
                                            v * i64::from(wt);
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
        let m = s.out_size();
        let mut out = vec![0i8; s.output_len()];
        for o in 0..s.cout {
            for i in 0..m[0] {
                for j in 0..m[1] {
                    for k in 0..m[2] {
                        let a = acc[((o * full[0] + i + 1) * full[1] + j + 1) * full[2] + k + 1];
                        out[((o * m[0] + i) * m[1] + j) * m[2] + k] = case.out(o, a);
                    }
                }
            }
        }
        out
    }

    fn random_shape(rng: &mut Rng) -> ConvTranspose3dX2 {
        ConvTranspose3dX2 {
            cin: rng.range(1, 5),
            cout: rng.range(1, 5),
            size: [rng.range(1, 6), rng.range(1, 6), rng.range(1, 40)],
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn matches_scatter_oracle_on_random_and_preset_shapes() {
        let mut rng = Rng::new(501);
        let mut shapes: Vec<_> = (0..300).map(|_| random_shape(&mut rng)).collect();
        // The UNet's Ups (l3 -> l2, l2 -> l1) and the head's 32x32x4 -> 64x64x8, narrowed.
        shapes.extend([
            ConvTranspose3dX2 { cin: 4, cout: 2, size: [8, 8, 1] },
            ConvTranspose3dX2 { cin: 2, cout: 2, size: [16, 16, 2] },
            ConvTranspose3dX2 { cin: 16, cout: 1, size: [32, 32, 4] },
        ]);
        for (n, s) in shapes.into_iter().enumerate() {
            let case = QCase::random(&mut rng, s.cout, 8 * s.cin);
            let x = rng.i8s(s.input_len());
            let w = rng.i8s(s.weight_len());
            let mut got = vec![0x55; s.output_len()];
            conv_transpose3d_x2_q(s, &x, case.zx, &w, &case.bias, case.rq(), &mut got);
            assert_eq!(got, oracle(s, &x, &w, &case), "case {n}: {s:?}");
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn slabs_of_planes_are_the_whole_outputs_planes() {
        let mut rng = Rng::new(44);
        for _ in 0..40 {
            let s = random_shape(&mut rng);
            let case = QCase::random(&mut rng, s.cout, 27 * s.cin);
            let (x, w) = (rng.i8s(s.input_len()), rng.i8s(s.weight_len()));
            let mut whole = vec![0i8; s.output_len()];
            conv_transpose3d_x2_q(s, &x, case.zx, &w, &case.bias, case.rq(), &mut whole);
            let [ox, oy, oz] = s.out_size();
            let plane = oy * oz;
            let step = rng.range(1, ox + 1);
            for x0 in (0..ox).step_by(step) {
                let x1 = (x0 + step).min(ox);
                let layer = Layer { weight: &w, bias: &case.bias, rq: case.rq(), zx: case.zx };
                let kernels = [None, None].into_iter().chain(Dot::ALL.map(Some));
                for (i, kernel) in kernels.enumerate() {
                    let mut slab = vec![0x55i8; s.cout * (x1 - x0) * plane];
                    let out = (x0..x1, &mut slab[..]);
                    let (b, rq) = (&case.bias, case.rq());
                    match (i, kernel) {
                        (0, _) => conv_transpose3d_x2_planes_q(s, &x, case.zx, &w, b, rq, out),
                        (_, None) => conv_transpose3d_x2_q_rows(s, &x, case.zx, &w, b, rq, out),
                        (_, Some(dot)) => {
                            assert!(conv_transpose3d_x2_q_fast(dot, s, &x, layer, out))
                        }
                    }
                    for o in 0..s.cout {
                        let want = &whole[(o * ox + x0) * plane..(o * ox + x1) * plane];
                        let got = &slab[o * (x1 - x0) * plane..(o + 1) * (x1 - x0) * plane];
                        assert_eq!(got, want, "{s:?} {i} {kernel:?} planes {x0}..{x1} channel {o}");
                    }
                }
            }
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn fast_paths_match_rows_bit_for_bit() {
        let mut rng = Rng::new(503);
        let mut shapes: Vec<_> = (0..200).map(|_| random_shape(&mut rng)).collect();
        shapes.extend((0..40).map(|_| ConvTranspose3dX2 {
            cin: rng.range(1, 70),
            cout: rng.range(1, 40),
            size: [rng.range(1, 4), rng.range(1, 4), rng.range(1, 5)],
        }));
        shapes.extend([
            ConvTranspose3dX2 { cin: 64, cout: 32, size: [2, 2, 1] },
            ConvTranspose3dX2 { cin: 32, cout: 16, size: [4, 4, 2] },
            ConvTranspose3dX2 { cin: 16, cout: 8, size: [6, 6, 4] },
        ]);
        for (n, s) in shapes.into_iter().enumerate() {
            let case = QCase::random(&mut rng, s.cout, 8 * s.cin);
            let x = rng.i8s(s.input_len());
            let w = rng.i8s(s.weight_len());
            let mut want = vec![0x55; s.output_len()];
            let whole = (0..s.out_size()[0], &mut want[..]);
            conv_transpose3d_x2_q_rows(s, &x, case.zx, &w, &case.bias, case.rq(), whole);
            for dot in Dot::ALL {
                let mut got = vec![0x33; s.output_len()];
                let layer = Layer { weight: &w, bias: &case.bias, rq: case.rq(), zx: case.zx };
                let whole = (0..s.out_size()[0], &mut got[..]);
                assert!(conv_transpose3d_x2_q_fast(dot, s, &x, layer, whole), "case {n}");
                assert_eq!(got, want, "case {n} {dot:?}: {s:?}");
            }
        }
    }

    #[test]
    fn known_values_1d() {
        // Input [1, 10] - zx (zx = 0) along x, kernel [1, 2, 4] at (ky, kz) = (1, 1), M = 1:
        // x-line [2, 14, 20, 40] at (y, z) = (0, 0), everything else the zero point.
        let s = ConvTranspose3dX2 { cin: 1, cout: 1, size: [2, 1, 1] };
        let mut w = [0i8; 27];
        for (kx, v) in [1, 2, 4].into_iter().enumerate() {
            w[(kx * 3 + 1) * 3 + 1] = v;
        }
        let one = Multiplier::from_f64(1.0).unwrap().to_pair();
        let rq = Requant { mult: &one, zero: -5, relu: false };
        let mut out = [0i8; 16];
        conv_transpose3d_x2_q(s, &[1, 10], 0, &w, &[0], rq, &mut out);
        let line: Vec<i8> = (0..4).map(|t| out[t * 4]).collect();
        assert_eq!(line, [-3, 9, 15, 35]);
        assert!(out.iter().enumerate().all(|(i, &v)| i % 4 == 0 || v == -5));
        assert_eq!(
            [source(0, 0, 2), source(0, 1, 2), source(1, 0, 2), source(3, 2, 2)],
            [None, Some(0), Some(1), Some(1)]
        );
        assert_eq!(source(3, 0, 2), None); // would be input 2
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn is_close_to_f32() {
        let mut rng = Rng::new(502);
        let mut informative = 0;
        for n in 0..100 {
            let s = random_shape(&mut rng);
            let relu = rng.range(0, 2) == 0;
            let (qx, x, px) = quantised_input(&mut rng, s.input_len(), -1.0, 1.5);
            let w = rng.vec(s.weight_len(), -0.5, 0.5);
            let b = rng.vec(s.cout, -0.5, 0.5);
            // Output channels on dim 1 of [cin, cout, 27].
            let layer = QLayer::new(&w, &b, s.cout, |i| i / 27 % s.cout, px.scale, 1.0);
            let act = if relu { Act::Relu } else { Act::Identity };
            let mut want = vec![0.0; s.output_len()];
            conv_transpose3d_x2(s, &x, &layer.w, Some(&layer.b), act, &mut want);
            let (ylo, yhi) = range_of(&want);
            let y = QParams::from_range(ylo, yhi);
            let mult = layer.mult(&y);
            let rq = Requant { mult: &mult, zero: y.zero, relu };
            let mut got = vec![0; s.output_len()];
            conv_transpose3d_x2_q(s, &qx, px.zero, &layer.qw, &layer.qb, rq, &mut got);
            informative +=
                usize::from(assert_lsb(&got, &want, &y, 1, &std::format!("case {n}: {s:?}")));
        }
        assert!(informative >= 50, "{informative}");
    }
}
