//! The int8 forward pass of O3N-tiny (SPEC section 10, `docs/QUANTIZATION.md`): the block
//! schedule of the f32 pass over int8 activations, with the f32 islands (LayerNorm, the scan,
//! the cosine cost, OCA's attention, the softmax) on dequantised values. Every step is integer
//! arithmetic or f32 arithmetic in a fixed order with `libm`, so the result is the same bits on
//! any target and at any optimisation level.

use core::ops::ControlFlow;

use crate::arena::Arena;
use crate::blob::Precision;
use crate::calib::Calibration;
use crate::error::Error;
use crate::ops::activation::{elu_plus_one, silu, softplus};
use crate::ops::conv2d::{Conv2dErp, UpConcatConv2dErp};
use crate::ops::conv3d::Conv3d;
use crate::ops::conv_transpose3d::ConvTranspose3dX2;
use crate::ops::layer_norm::layer_norm_vec;
use crate::ops::pointwise::Pointwise;
use crate::ops::polar::PolarDw3x3;
use crate::ops::pool_pointwise::{PoolAxes, PoolPointwise};
use crate::pipeline::{Observer, Summary};
use crate::plan::{id, qplan_of};
use crate::preset::{Preset, TINY};
use crate::qops::conv2d::{conv2d_erp_q, conv2d_erp_up_concat_q};
use crate::qops::conv3d::conv3d_q;
use crate::qops::conv_transpose3d::conv_transpose3d_x2_q;
use crate::qops::elementwise::{add_q, argmax_classes_q, lut_q_inplace, AddInput};
use crate::qops::pointwise::{linear_q, linear_requant_q, pointwise_q};
use crate::qops::polar::polar_dw3x3_q;
use crate::qops::pool_pointwise::pool_pointwise_q;
use crate::qops::{add_ratio, rdbpot_i64, QParams, Requant};
use crate::qtensor as qt;
use crate::qweights::{QTable, QWeights};
use crate::span::Span;
use crate::vocab::Vocab;
use crate::weights::{AsppT, BottleneckT, DownT, Int8, PsmBlockT, QConv};

type Aspp<'a> = AsppT<'a, Int8>;
type Bottleneck<'a> = BottleneckT<'a, Int8>;
type Down<'a> = DownT<'a, Int8>;
type PsmBlock<'a> = PsmBlockT<'a, Int8>;

fn f32s(b: &mut [u8]) -> Result<&mut [f32], Error> {
    bytemuck::try_cast_slice_mut(b).map_err(|_| Error::Internal)
}

fn lut(t: &[i8]) -> Result<&[i8; 256], Error> {
    t.try_into().map_err(|_| Error::Internal)
}

/// The context every block needs: the activation table.
#[derive(Clone, Copy)]
struct Q<'a> {
    t: QTable<'a>,
}

impl Q<'_> {
    fn p(&self, id: u16) -> QParams {
        self.t.get(id)
    }
    fn z(&self, id: u16) -> i32 {
        self.t.get(id).zero
    }
    fn rq<'c>(&self, c: &QConv<'c>, out: u16, relu: bool) -> Requant<'c> {
        Requant { mult: c.rq, zero: self.z(out), relu }
    }
    /// A summand of a sum into `out`.
    fn add_in<'x>(&self, q: &'x [i8], id: u16, out: u16) -> AddInput<'x> {
        AddInput { q, zero: self.z(id), ratio: add_ratio(self.p(id).scale, self.p(out).scale) }
    }
}

fn see<O: Observer>(
    obs: &mut O,
    name: &'static str,
    shape: &[usize],
    data: &[i8],
    q: QParams,
) -> Result<(), Error> {
    match obs.qblock(name, shape, data, q) {
        ControlFlow::Continue(()) => Ok(()),
        ControlFlow::Break(()) => Err(Error::Stopped),
    }
}

/// Run the int8 pass on one image.
///
/// # Shapes
/// As [`crate::infer`]; the arena needs `qplan(vocab.len()).peak` bytes
/// ([`crate::plan::QARENA_BYTES`] fits any vocabulary).
///
/// # Errors
/// [`Error::WrongImageSize`], [`Error::WrongOutputSize`], [`Error::ArenaTooSmall`],
/// [`Error::ArenaMisaligned`], [`Error::VocabModelMismatch`], [`Error::WrongPrecision`] (an
/// f32 vocabulary).
pub fn infer_int8(
    weights: &QWeights<'_>,
    image: &[u8],
    cal: &Calibration<'_>,
    vocab: &Vocab<'_>,
    arena: &mut [u8],
    labels: &mut [u8],
) -> Result<Summary, Error> {
    infer_int8_observed(weights, image, cal, vocab, arena, labels, &mut ())
}

/// [`infer_int8`], handing every block's int8 output to [`Observer::qblock`].
///
/// # Shapes
/// As [`infer_int8`].
///
/// # Errors
/// As [`infer_int8`], and [`Error::Stopped`].
pub fn infer_int8_observed<O: Observer>(
    weights: &QWeights<'_>,
    image: &[u8],
    cal: &Calibration<'_>,
    vocab: &Vocab<'_>,
    arena: &mut [u8],
    labels: &mut [u8],
    obs: &mut O,
) -> Result<Summary, Error> {
    let pl = qplan_of(vocab.len())?;
    let mut a =
        Arena::checked(arena, pl, image, labels, (vocab, weights.checksum, Precision::Int8))?;
    let [frame] = a.bytes([id::FRAME])?;
    copy_exact(frame, image)?;
    run(weights, cal, vocab, &mut a, obs)?;
    let [out] = a.bytes([id::LABELS])?;
    copy_exact(labels, out)?;
    Ok(Summary { arena_bytes: a.used() })
}

/// `dst.copy_from_slice(src)` without its panic: the lengths were checked against the plan
/// (`Arena::checked`), so a mismatch is [`Error::Internal`].
fn copy_exact(dst: &mut [u8], src: &[u8]) -> Result<(), Error> {
    if dst.len() != src.len() {
        return Err(Error::Internal);
    }
    dst.copy_from_slice(src);
    Ok(())
}

/// The arena bytes where [`infer_int8_in_arena`] reads its frame (`96 x 384 x 3` u8 RGB,
/// row-major): a camera driver fills them, then calls the pass, and no frame buffer besides
/// the arena is needed. The slot's place depends on the vocabulary's length only.
///
/// # Errors
/// [`Error::ArenaTooSmall`] (fewer than `qplan(vocab.len()).peak` bytes).
pub fn frame_slot<'r>(vocab: &Vocab<'_>, arena: &'r mut [u8]) -> Result<&'r mut [u8], Error> {
    let pl = qplan_of(vocab.len())?;
    if arena.len() < pl.peak {
        return Err(Error::ArenaTooSmall);
    }
    let at = pl.offset[id::FRAME];
    arena.get_mut(at..at + pl.bytes[id::FRAME]).ok_or(Error::Internal)
}

/// The int8 pass on the frame the caller wrote into [`frame_slot`]; returns the labels as a
/// view into the arena (`64 x 64 x 8`, as [`crate::infer`]'s). The same bits as
/// [`infer_int8`] on the same frame.
///
/// # Errors
/// As [`infer_int8`] (without the size errors: the frame and labels are the plan's).
pub fn infer_int8_in_arena<'r, O: Observer>(
    weights: &QWeights<'_>,
    cal: &Calibration<'_>,
    vocab: &Vocab<'_>,
    arena: &'r mut [u8],
    obs: &mut O,
) -> Result<(Summary, &'r [u8]), Error> {
    let pl = qplan_of(vocab.len())?;
    let mut a = Arena::cut(arena, pl, (vocab, weights.checksum, Precision::Int8))?;
    run(weights, cal, vocab, &mut a, obs)?;
    let used = a.used();
    let bytes = a.into_bytes();
    let at = pl.offset[id::LABELS];
    let labels = bytes.get(at..at + pl.bytes[id::LABELS]).ok_or(Error::Internal)?;
    Ok((Summary { arena_bytes: used }, labels))
}

#[allow(clippy::too_many_lines)]
fn run<O: Observer>(
    weights: &QWeights<'_>,
    cal: &Calibration<'_>,
    vocab: &Vocab<'_>,
    a: &mut Arena<'_>,
    obs: &mut O,
) -> Result<(), Error> {
    let p: &Preset = &TINY;
    let m = &weights.model;
    let q = Q { t: weights.q };
    let [h, w] = p.image;
    let e = p.enc;
    // (`checked_div`: the compiler cannot see that no scale is 0.)
    let hw = |s: usize| [h.checked_div(s).unwrap_or(0), w.checked_div(s).unwrap_or(0)];

    // Block 0: the input tables.
    {
        let [frame, x0] = a.bytes([id::FRAME, id::X0])?;
        let x0: &mut [i8] = bytemuck::cast_slice_mut(x0);
        let n = h * w;
        for (c, plane) in x0.chunks_exact_mut(n).take(3).enumerate() {
            let table = lut(m.input.span(c * 256, 256)?)?;
            for (o, px) in plane.iter_mut().zip(frame.chunks_exact(3)) {
                *o = px.get(c).map_or(0, |&b| table[usize::from(b)]);
            }
        }
        see(obs, "00_input", &[3, h, w], x0, q.p(qt::INPUT))?;
    }

    // Block 1: the encoder.
    let stages = [
        (id::X0, id::E2A, id::E2),
        (id::E2, id::E4A, id::E4),
        (id::E4, id::E8A, id::E8),
        (id::E8, id::E16A, id::E16),
    ];
    let names = ["01_encoder_1_2", "01_encoder_1_4", "01_encoder_1_8", "01_encoder_1_16"];
    let mut cin = 3;
    let mut size = [h, w];
    let mut xin = qt::INPUT;
    let layers = stages.iter().zip(names).zip(&m.enc).zip(e).enumerate();
    for (i, (((&(src, mid, dst), name), [c0, c1]), ei)) in layers {
        let half = [size[0] / 2, size[1] / 2];
        let (q0, q1) = (qt::ENC + 2 * i as u16, qt::ENC + 2 * i as u16 + 1);
        let [x, y] = a.i8s([src, mid])?;
        conv2d_erp_q(
            Conv2dErp { cin, cout: ei, h: size[0], w: size[1], stride: 2 },
            x,
            q.z(xin),
            c0.w,
            c0.bias,
            q.rq(c0, q0, true),
            y,
        );
        let [y, z] = a.i8s([mid, dst])?;
        conv2d_erp_q(
            Conv2dErp { cin: ei, cout: ei, h: half[0], w: half[1], stride: 1 },
            y,
            q.z(q0),
            c1.w,
            c1.bias,
            q.rq(c1, q1, true),
            z,
        );
        see(obs, name, &[ei, half[0], half[1]], z, q.p(q1))?;
        cin = ei;
        size = half;
        xin = q1;
    }

    // Block 2: the decoder and its heads.
    let steps = [
        (id::E16, id::E8, id::D8A, id::D8, id::F8, 8usize, e[3], e[2], 2usize),
        (id::D8, id::E4, id::D4A, id::D4, id::F4, 4, e[2], e[1], 1),
        (id::D4, id::E2, id::D2A, id::D2, id::F2, 2, e[1], e[0], 0),
    ];
    let skips = [qt::ENC + 5, qt::ENC + 3, qt::ENC + 1];
    let mut deep_q = qt::ENC + 7;
    for (k, &(deep, skip, mid, dst, head_out, s, c_deep, c, hi)) in steps.iter().enumerate() {
        let (q0, q1) = (qt::DEC + 2 * k as u16, qt::DEC + 2 * k as u16 + 1);
        let [dp, sk, md, rows, cat] = a.i8s([deep, skip, mid, id::UPROWS, id::CAT])?;
        let shape = UpConcatConv2dErp { c_deep, c_skip: c, cout: c, h: hw(s)[0], w: hw(s)[1] };
        let l0 = &m.dec[k][0];
        let rows = rows.get_mut(..shape.scratch_len_q()).ok_or(Error::Internal)?;
        // One conv reads both maps, so they need one scale: the map of the narrower range is
        // requantised into the other's quantisation (in `cat`); the converter computed the
        // conv's multipliers for the wider one.
        let (qd, qs) = (q.p(deep_q), q.p(skips[k]));
        if qd.scale >= qs.scale {
            let cat = cat.head_mut(sk.len())?;
            add_q(&[q.add_in(sk, skips[k], deep_q)], qd.zero, false, cat);
            conv2d_erp_up_concat_q(
                shape,
                dp,
                qd.zero,
                cat,
                qd.zero,
                l0.w,
                l0.bias,
                q.rq(l0, q0, true),
                rows,
                md,
            );
        } else {
            let cat = cat.head_mut(dp.len())?;
            add_q(&[q.add_in(dp, deep_q, skips[k])], qs.zero, false, cat);
            conv2d_erp_up_concat_q(
                shape,
                cat,
                qs.zero,
                sk,
                qs.zero,
                l0.w,
                l0.bias,
                q.rq(l0, q0, true),
                rows,
                md,
            );
        }
        let [md, ds] = a.i8s([mid, dst])?;
        let l1 = &m.dec[k][1];
        conv2d_erp_q(
            Conv2dErp { cin: c, cout: c, h: hw(s)[0], w: hw(s)[1], stride: 1 },
            md,
            q.z(q0),
            l1.w,
            l1.bias,
            q.rq(l1, q1, true),
            ds,
        );
        let [ds, ho] = a.i8s([dst, head_out])?;
        let hd = m.heads.get(hi).ok_or(Error::Internal)?;
        let n = hw(s)[0] * hw(s)[1];
        pointwise_q(
            Pointwise { cin: c, cout: p.f2d, n },
            ds,
            q.z(q1),
            hd.w,
            hd.bias,
            q.rq(hd, qt::HEAD + hi as u16, false),
            ho,
        );
        deep_q = q1;
    }
    for (name, buf, s, hi) in [
        ("02_decoder_1_2", id::F2, 2, 0u16),
        ("02_decoder_1_4", id::F4, 4, 1),
        ("02_decoder_1_8", id::F8, 8, 2),
    ] {
        let [f] = a.i8s([buf])?;
        see(obs, name, &[p.f2d, hw(s)[0], hw(s)[1]], f, q.p(qt::HEAD + hi))?;
    }

    // Blocks 3 and 4: FLoSP.
    let cube = p.cube(2);
    let v1 = p.cube_voxels();
    let [r1, p1] = p.cyl1;
    let [r2, p2] = p.cyl2;
    let (c1, c2) = (p.psm[0], p.psm[1]);
    {
        let [f2, f4, f8, vc1, xp] = a.i8s([id::F2, id::F4, id::F8, id::VC1, id::XP])?;
        let maps = [(&*f2, hw(2), 2usize), (&*f4, hw(4), 4), (&*f8, hw(8), 8)];
        let gather = |out: u16, c: usize, u: usize, v: usize| -> i8 {
            let mut sum: i64 = 0;
            for (k, &(map, mhw, s)) in maps.iter().enumerate() {
                let id = qt::HEAD + k as u16;
                let (vs, us) = (v.checked_div(s).unwrap_or(0), u.checked_div(s).unwrap_or(0));
                let qv = map.get((c * mhw[0] + vs) * mhw[1] + us).copied().unwrap_or(0);
                sum += i64::from(i32::from(qv) - q.z(id))
                    * i64::from(add_ratio(q.p(id).scale, q.p(out).scale));
            }
            (i64::from(q.z(out)) + rdbpot_i64(sum, 16)).clamp(-128, 127) as i8
        };
        let n = cal.cube_mask.len();
        let zc = q.z(qt::VC1) as i8;
        let voxels = cal.cube_u.iter().zip(cal.cube_v).zip(cal.cube_mask);
        for (i, ((&u, &v), &mask)) in voxels.enumerate() {
            let (u, v) = (usize::from(u), usize::from(v));
            for (c, vc) in vc1.chunks_exact_mut(n).take(p.f2d).enumerate() {
                if let Some(x) = vc.get_mut(i) {
                    *x = if mask == 1 { gather(qt::VC1, c, u, v) } else { zc };
                }
            }
        }
        see(obs, "03_flosp_cube", &[p.f3d, cube[0], cube[1], cube[2]], vc1, q.p(qt::VC1))?;
        let z = p.cyl_z;
        let cells = cal.cyl_mask.len() / z;
        if cells == 0 {
            return Err(Error::Internal);
        }
        let mut g = [0i8; 256];
        let mut o = [0i8; 64];
        let (g, o) = (&mut g[..p.f2d * z], &mut o[..c1]);
        let zg = q.z(qt::CYL_GATHER) as i8;
        let col = &m.collapse;
        for (cell, cm) in cal.cyl_mask.chunks_exact(z).enumerate() {
            let (cu, cv) = (cal.cyl_u.span(cell * z, z)?, cal.cyl_v.span(cell * z, z)?);
            for (iz, ((&u, &v), &mask)) in cu.iter().zip(cv).zip(cm).enumerate() {
                let (u, v) = (usize::from(u), usize::from(v));
                for (c, gc) in g.chunks_exact_mut(z).enumerate() {
                    if let Some(x) = gc.get_mut(iz) {
                        *x = if mask == 1 { gather(qt::CYL_GATHER, c, u, v) } else { zg };
                    }
                }
            }
            linear_requant_q(g, q.z(qt::CYL_GATHER), col.w, col.bias, q.rq(col, qt::CYL, false), o);
            for (&val, xc) in o.iter().zip(xp.chunks_exact_mut(cells)) {
                if let Some(x) = xc.get_mut(cell) {
                    *x = val;
                }
            }
        }
        see(obs, "04_flosp_cylinder", &[c1, r1, p1], xp, q.p(qt::CYL))?;
    }

    // Blocks 5 and 6: P-SMamba.
    {
        let [xp, t, pa, pz, pu, ph, pc, pd1, pd2, xq] = a.bytes([
            id::XP,
            id::PS_T,
            id::PS_A,
            id::PS_Z,
            id::PS_U,
            id::PS_H,
            id::PS_C,
            id::PD1,
            id::PD2,
            id::XQ,
        ])?;
        let [xp, t, pa, pz, pu] = [xp, t, pa, pz, pu].map(bytemuck::cast_slice_mut::<u8, i8>);
        let (ph, pc) = (f32s(ph)?, f32s(pc)?);
        let mut s = PsmScratch { t, a: pa, z: pz, u: pu, h: ph, cc: pc };
        let mut x_id = qt::CYL;
        let mut base = qt::PSM;
        for blk in &m.psm1 {
            psm_block(blk, &q, c1, [r1, p1], xp, x_id, base, &mut s, obs)?;
            x_id = base + qt::psm::X4;
            base += qt::psm::COUNT;
        }
        see(obs, "05_psm_stage1", &[c1, r1, p1], xp, q.p(x_id))?;
        let (pd1, pd2, xq): (&mut [i8], &mut [i8], &mut [i8]) = (
            bytemuck::cast_slice_mut(pd1),
            bytemuck::cast_slice_mut(pd2),
            bytemuck::cast_slice_mut(xq),
        );
        let l1 = r1 * p1;
        let w0 = &m.pdown[0];
        pointwise_q(
            Pointwise { cin: c1, cout: c1, n: l1 },
            xp,
            q.z(x_id),
            w0.w,
            w0.bias,
            q.rq(w0, qt::PDOWN, true),
            pd1,
        );
        let w1 = &m.pdown[1];
        let dws = PolarDw3x3 { c: c1, r: r1, p: p1, dilation: 1, stride: 2 };
        polar_dw3x3_q(dws, pd1, q.z(qt::PDOWN), w1.w, w1.bias, q.rq(w1, qt::PDOWN + 1, true), pd2);
        let w2 = &m.pdown[2];
        pointwise_q(
            Pointwise { cin: c1, cout: c2, n: r2 * p2 },
            pd2,
            q.z(qt::PDOWN + 1),
            w2.w,
            w2.bias,
            q.rq(w2, qt::PDOWN + 2, false),
            xq,
        );
        let mut x_id = qt::PDOWN + 2;
        for blk in &m.psm2 {
            psm_block(blk, &q, c2, [r2, p2], xq, x_id, base, &mut s, obs)?;
            x_id = base + qt::psm::X4;
            base += qt::psm::COUNT;
        }
        see(obs, "06_psm_stage2", &[c2, r2, p2], xq, q.p(x_id))?;
    }
    // The output of the last block of each stage (blocks 0..2 stage 1, 2..6 stage 2).
    let stage1 = qt::PSM + qt::psm::COUNT + qt::psm::X4;
    let stage2 = qt::PSM + 5 * qt::psm::COUNT + qt::psm::X4;

    // Block 7: voxelise.
    let (l2c, l3c) = (p.cube(4), p.cube(8));
    {
        let [xp, xq, phi2, phi3] = a.i8s([id::XP, id::XQ, id::PHI2, id::PHI3])?;
        voxelise(
            &m.vox[0],
            &q,
            c1,
            2 * p.f3d,
            2,
            xp,
            stage1,
            qt::VOX,
            cal.p2c_l2_cell,
            cal.p2c_l2_slot,
            phi2,
        );
        see(obs, "07_voxelise_l2", &[2 * p.f3d, l2c[0], l2c[1], l2c[2]], phi2, q.p(qt::VOX))?;
        voxelise(
            &m.vox[1],
            &q,
            c2,
            4 * p.f3d,
            1,
            xq,
            stage2,
            qt::VOX + 1,
            cal.p2c_l3_cell,
            cal.p2c_l3_slot,
            phi3,
        );
        see(obs, "07_voxelise_l3", &[4 * p.f3d, l3c[0], l3c[1], l3c[2]], phi3, q.p(qt::VOX + 1))?;
    }

    // Block 8: the cube UNet.
    let f3 = p.f3d;
    let bc = qt::BOTTLENECK_COUNT;
    let b = id::BN;
    {
        let [vc1, ua, ub, l2, phi2, b0, b1, b2, b3, b4, b5, b6, b7] = a.i8s([
            id::VC1,
            id::UA,
            id::UB,
            id::L2,
            id::PHI2,
            b[0],
            b[1],
            b[2],
            b[3],
            b[4],
            b[5],
            b[6],
            b[7],
        ])?;
        let mut bn = [b0, b1, b2, b3, b4, b5, b6, b7];
        process(&m.p1, &q, f3, cube, vc1, qt::VC1, ua, ub, &mut bn, qt::BOTTLENECK)?;
        let x = qt::BOTTLENECK + 2 * bc + 7;
        down(&m.d1, &q, f3, cube, ua, x, &mut bn, qt::DOWN)?;
        let n2 = 2 * f3 * (v1 / 8);
        let d1 = bn[7].head(n2)?;
        let ins = [q.add_in(d1, qt::DOWN + 11, qt::SKIP), q.add_in(phi2, qt::VOX, qt::SKIP)];
        add_q(&ins, q.z(qt::SKIP), false, l2.head_mut(n2)?);
    }
    {
        let [l2, va, vb, l3, phi3, b0, b1, b2, b3, b4, b5, b6, b7] = a.i8s([
            id::L2,
            id::VA,
            id::VB,
            id::L3,
            id::PHI3,
            b[0],
            b[1],
            b[2],
            b[3],
            b[4],
            b[5],
            b[6],
            b[7],
        ])?;
        let mut bn = [b0, b1, b2, b3, b4, b5, b6, b7];
        let q0 = qt::BOTTLENECK + 3 * bc;
        process(&m.p2, &q, 2 * f3, l2c, l2, qt::SKIP, va, vb, &mut bn, q0)?;
        let x = q0 + 2 * bc + 7;
        down(&m.d2, &q, 2 * f3, l2c, va, x, &mut bn, qt::DOWN + qt::DOWN_COUNT)?;
        let n3 = 4 * f3 * (v1 / 64);
        let d2 = qt::DOWN + qt::DOWN_COUNT + 11;
        let ins = [
            q.add_in(bn[7].head(n3)?, d2, qt::SKIP + 1),
            q.add_in(phi3, qt::VOX + 1, qt::SKIP + 1),
        ];
        add_q(&ins, q.z(qt::SKIP + 1), false, l3.head_mut(n3)?);
    }
    {
        let [l3, l2, u2] = a.i8s([id::L3, id::L2, id::U2])?;
        up(&m.up2, &q, 4 * f3, 2 * f3, l3c, l3, qt::SKIP + 1, qt::UP, u2)?;
        residual(&q, u2, qt::UP, l2, qt::SKIP, qt::UP + 1);
        let [u2, vc1, v3d] = a.i8s([id::U2, id::VC1, id::V3D])?;
        up(&m.up1, &q, 2 * f3, f3, l2c, u2, qt::UP + 1, qt::UP + 2, v3d)?;
        residual(&q, v3d, qt::UP + 2, vc1, qt::VC1, qt::UP + 3);
        see(obs, "08_unet", &[f3, cube[0], cube[1], cube[2]], v3d, q.p(qt::UP + 3))?;
    }
    let v3d_q = qt::UP + 3;

    // Block 9: the occupancy head, reduced to an argmax byte per voxel.
    let g = p.grid;
    let gv = p.grid_voxels();
    {
        let [v3d, hc, hacc, hta, htb, htc, hu, logits, yarg] = a.i8s([
            id::V3D,
            id::HC,
            id::HACC,
            id::HTA,
            id::HTB,
            id::HTC,
            id::HU,
            id::LOGITS,
            id::YARG,
        ])?;
        let hcv = &m.head_conv;
        conv3d_q(
            Conv3d::dense(f3, f3, cube, [3, 3, 3]),
            v3d,
            q.z(v3d_q),
            hcv.w,
            hcv.bias,
            q.rq(hcv, qt::HEAD_CONV, true),
            hc,
        );
        aspp(&m.head_aspp, &q, f3, cube, hc, qt::HEAD_CONV, hacc, hta, htb, htc, qt::HEAD_ASPP)?;
        up(&m.head_up, &q, f3, f3 / 2, cube, hacc, qt::HEAD_ASPP + 12, qt::HEAD_UP, hu)?;
        let cls = &m.head_cls;
        pointwise_q(
            Pointwise { cin: f3 / 2, cout: p.occ_classes, n: gv },
            hu,
            q.z(qt::HEAD_UP),
            cls.w,
            cls.bias,
            q.rq(cls, qt::HEAD_UP + 1, false),
            logits,
        );
        see(
            obs,
            "09_occupancy_logits",
            &[p.occ_classes, g[0], g[1], g[2]],
            logits,
            q.p(qt::HEAD_UP + 1),
        )?;
        argmax_classes_q(logits, p.occ_classes, bytemuck::cast_slice_mut(yarg));
    }

    // Blocks 10 and 11: the distiller, then the folded cosine cost (f32 island); OCA's gs.
    let hd = p.dist_hidden;
    let nc = vocab.len();
    let d = p.d_o;
    {
        let [v3d, dh1, dh2, hid, eg] = a.i8s([id::V3D, id::DH1, id::DH2, id::HID, id::EG])?;
        let ws = &m.dist;
        pointwise_q(
            Pointwise { cin: f3, cout: hd, n: v1 },
            v3d,
            q.z(v3d_q),
            ws[0].w,
            ws[0].bias,
            q.rq(&ws[0], qt::DIST, true),
            dh1,
        );
        pointwise_q(
            Pointwise { cin: hd, cout: hd, n: v1 },
            dh1,
            q.z(qt::DIST),
            ws[1].w,
            ws[1].bias,
            q.rq(&ws[1], qt::DIST + 1, true),
            dh2,
        );
        pointwise_q(
            Pointwise { cin: hd, cout: hd, n: v1 },
            dh2,
            q.z(qt::DIST + 1),
            ws[2].w,
            ws[2].bias,
            q.rq(&ws[2], qt::DIST + 2, true),
            hid,
        );
        see(obs, "10_distiller_hidden", &[hd, cube[0], cube[1], cube[2]], hid, q.p(qt::DIST + 2))?;
        let gs = &m.oca.gs;
        let o_gs = qt::OCA + qt::oca::GS;
        pointwise_q(
            Pointwise { cin: f3, cout: 8, n: v1 },
            v3d,
            q.z(v3d_q),
            gs.w,
            gs.bias,
            q.rq(gs, o_gs, true),
            eg.get_mut(d * v1..).ok_or(Error::Internal)?,
        );
    }
    {
        let [hid, cst] = a.i8s([id::HID, id::COST])?;
        cost(vocab, &q, hd, hid, cst)?;
        see(obs, "11_cost", &[nc, cube[0], cube[1], cube[2]], cst, q.p(qt::COST))?;
    }

    // Block 12: OCA.
    {
        let [cst, eg, of, ota, otb, otc, x, pp] =
            a.i8s([id::COST, id::EG, id::OF, id::OTA, id::OTB, id::OTC, id::X, id::P])?;
        oca(&m.oca, vocab, &q, d, cube, cst, eg, of, [ota, otb, otc], x, pp)?;
        see(obs, "12_oca", &[nc, cube[0], cube[1], cube[2]], pp, q.p(qt::OCA + qt::oca::P))?;
    }

    // Block 13: merge.
    let [y, cst, pp, labels] = a.bytes([id::YARG, id::COST, id::P, id::LABELS])?;
    merge(vocab, &q, g, y, bytemuck::cast_slice(cst), bytemuck::cast_slice(pp), labels);
    Ok(())
}

struct PsmScratch<'s> {
    t: &'s mut [i8],
    a: &'s mut [i8],
    z: &'s mut [i8],
    u: &'s mut [i8],
    h: &'s mut [f32],
    cc: &'s mut [f32],
}

fn dw(c: usize, rp: [usize; 2], dilation: usize) -> PolarDw3x3 {
    PolarDw3x3 { c, r: rp[0], p: rp[1], dilation, stride: 1 }
}

/// The sum `x <- x + t` into `out` (in place in `x`), each in its own quantisation.
fn residual(q: &Q<'_>, x: &mut [i8], x_id: u16, t: &[i8], t_id: u16, out: u16) {
    let ratio_x = add_ratio(q.p(x_id).scale, q.p(out).scale);
    let others = [q.add_in(t, t_id, out)];
    crate::qops::elementwise::add_q_inplace(x, q.z(x_id), ratio_x, &others, q.z(out), false);
}

/// One P-SMamba block in int8 on `x` (`C x R x P`, quantised as `x_id`), in place; on return
/// `x` is quantised as `base + X4`.
#[allow(clippy::too_many_arguments)]
fn psm_block<O: Observer>(
    w: &PsmBlock<'_>,
    q: &Q<'_>,
    c: usize,
    rp: [usize; 2],
    x: &mut [i8],
    x_id: u16,
    base: u16,
    s: &mut PsmScratch<'_>,
    obs: &mut O,
) -> Result<(), Error> {
    let mut tell = |id: u16, data: &[i8]| obs.qtensor(id, data, q.p(id));
    use qt::psm as k;
    let l = rp[0] * rp[1];
    let d = 2 * c;
    let r = c.div_ceil(16);
    if l == 0 || r == 0 || rp[1] == 0 {
        return Err(Error::Internal);
    }
    let (cl, dl) = (c * l, d * l);
    let t = s.t.head_mut(cl)?;
    // x = x + dw3x3(x)
    polar_dw3x3_q(
        dw(c, rp, 1),
        x,
        q.z(x_id),
        w.dw1.w,
        w.dw1.bias,
        q.rq(&w.dw1, base + k::DW1, false),
        t,
    );
    tell(base + k::DW1, t);
    residual(q, x, x_id, t, base + k::DW1, base + k::X1);
    tell(base + k::X1, x);
    // LN (f32) per position, quantised.
    layer_norm_q(x, q.p(base + k::X1), w.ln1.gamma, w.ln1.beta, c, l, t, q.p(base + k::LN1));
    tell(base + k::LN1, t);
    // in_proj: rows [a; z], each with its own output quantisation.
    let (a, z) = (s.a.head_mut(dl)?, s.z.head_mut(dl)?);
    let ip = &w.ssm.in_proj;
    let (wa, wz) = ip.w.split_at_checked(d * c).ok_or(Error::Internal)?;
    let (ba, bz) = ip.bias.split_at_checked(d).ok_or(Error::Internal)?;
    let (ra, rz) = ip.rq.split_at_checked(2 * d).ok_or(Error::Internal)?;
    let shape = Pointwise { cin: c, cout: d, n: l };
    pointwise_q(
        shape,
        t,
        q.z(base + k::LN1),
        wa,
        ba,
        Requant { mult: ra, zero: q.z(base + k::A), relu: false },
        a,
    );
    pointwise_q(
        shape,
        t,
        q.z(base + k::LN1),
        wz,
        bz,
        Requant { mult: rz, zero: q.z(base + k::Z), relu: false },
        z,
    );
    // u = SiLU(dw3x3(a))
    let u = s.u.head_mut(dl)?;
    let cv = &w.ssm.conv;
    polar_dw3x3_q(
        dw(d, rp, 1),
        a,
        q.z(base + k::A),
        cv.w,
        cv.bias,
        q.rq(cv, base + k::CONV, false),
        u,
    );
    tell(base + k::A, a);
    tell(base + k::Z, z);
    tell(base + k::CONV, u);
    lut_q_inplace(lut(w.ssm.silu)?, u);
    tell(base + k::U, u);
    // The scan (f32 island): x_proj accumulators dequantised, dt_proj, softplus, recurrence.
    let qu = q.p(base + k::U);
    let (h, cc) = (s.h.head_mut(dl)?, s.cc.head_mut(l)?);
    {
        let mut state = [0.0f32; 128];
        let mut ut = [0i8; 128];
        let mut acc = [0i32; 8];
        let mut av = [0.0f32; 128];
        let (state, ut, acc, av) =
            (state.head_mut(d)?, ut.head_mut(d)?, acc.head_mut(r + 2)?, av.head_mut(d)?);
        for (x, &al) in av.iter_mut().zip(w.ssm.a_log) {
            *x = -libm::expf(al);
        }
        let xp = &w.ssm.x_proj;
        for (tt, ctt) in cc.iter_mut().enumerate() {
            for (o, row) in ut.iter_mut().zip(u.chunks_exact(l)) {
                *o = row.get(tt).copied().unwrap_or(0);
            }
            linear_q(ut, qu.zero, xp.w, xp.bias, acc);
            let mut dr = [0.0f32; 8];
            for ((v, &aj), &deq) in dr.iter_mut().zip(acc.iter()).zip(xp.deq) {
                *v = aj as f32 * deq;
            }
            let (Some(&bt), Some(&ct)) = (dr.get(r), dr.get(r + 1)) else {
                return Err(Error::Internal);
            };
            *ctt = ct;
            let dr = dr.head(r)?;
            let lanes = state.iter_mut().zip(ut.iter()).zip(av.iter()).zip(w.ssm.dt_b);
            let lanes = lanes.zip(w.ssm.dt_w.chunks_exact(r)).zip(h.chunks_exact_mut(l));
            for (((((st, &utc), &avc), &dtb), dtw), hrow) in lanes {
                let mut dt = dtb;
                for (&wj, &drj) in dtw.iter().zip(dr) {
                    dt += wj * drj;
                }
                let delta = softplus(dt);
                let uv = qu.dequantize(utc);
                *st = libm::expf(delta * avc) * *st + delta * bt * uv;
                if let Some(ho) = hrow.get_mut(tt) {
                    *ho = *st;
                }
            }
        }
    }
    // y_t = C_t h'_t + D u_t, LN(y) * SiLU(z), quantised over `a` (dead by now).
    let qz = q.p(base + k::Z);
    let qg = q.p(base + k::GATED);
    {
        let mut y = [0.0f32; 128];
        let mut yn = [0.0f32; 128];
        let (y, yn) = (y.head_mut(d)?, yn.head_mut(d)?);
        let (rr, pp) = (rp[0] as isize, rp[1] as isize);
        let [f1, f3, f5] = w.ssm.fuse;
        for (tt, &ct) in cc.iter().enumerate() {
            let (ri, pi) = ((tt / rp[1]) as isize, (tt % rp[1]) as isize);
            let per_ch = y.iter_mut().zip(h.chunks_exact(l)).zip(u.chunks_exact(l)).zip(w.ssm.d);
            for (ch, (((yc, hrow), uc), &dc)) in per_ch.enumerate() {
                let (k1, k3, k5) = (f1.span(9 * ch, 9)?, f3.span(9 * ch, 9)?, f5.span(9 * ch, 9)?);
                let mut hf = 0.0f32;
                for (kw, dil) in [(k1, 1isize), (k3, 3), (k5, 5)] {
                    let mut acc = 0.0f32;
                    for (dr, krow) in (-1..=1isize).zip(kw.chunks_exact(3)) {
                        // (max, min and checked_rem_euclid: clamp and rem_euclid can panic.)
                        let rr_i = (ri + dil * dr).max(0).min(rr - 1) as usize;
                        for (dp, &kv) in (-1..=1isize).zip(krow) {
                            let pc = (pi + dil * dp).checked_rem_euclid(pp).unwrap_or(0) as usize;
                            acc += kv * hrow.get(rr_i * rp[1] + pc).copied().unwrap_or(0.0);
                        }
                    }
                    hf += acc;
                }
                *yc = ct * hf + dc * qu.dequantize(uc.get(tt).copied().unwrap_or(0));
            }
            layer_norm_vec(y, w.ssm.out_norm.gamma, w.ssm.out_norm.beta, yn);
            for ((&v, zc), ac) in yn.iter().zip(z.chunks_exact(l)).zip(a.chunks_exact_mut(l)) {
                if let (Some(&zv), Some(av)) = (zc.get(tt), ac.get_mut(tt)) {
                    *av = qg.quantize(v * silu(qz.dequantize(zv)));
                }
            }
        }
    }
    let op = &w.ssm.out_proj;
    pointwise_q(
        Pointwise { cin: d, cout: c, n: l },
        a,
        qg.zero,
        op.w,
        op.bias,
        q.rq(op, base + k::OUT, false),
        t,
    );
    tell(base + k::GATED, a);
    tell(base + k::OUT, t);
    residual(q, x, base + k::X1, t, base + k::OUT, base + k::X2);
    tell(base + k::X2, x);
    // x = x + dw3x3(x)
    polar_dw3x3_q(
        dw(c, rp, 1),
        x,
        q.z(base + k::X2),
        w.dw2.w,
        w.dw2.bias,
        q.rq(&w.dw2, base + k::DW2, false),
        t,
    );
    tell(base + k::DW2, t);
    residual(q, x, base + k::X2, t, base + k::DW2, base + k::X3);
    tell(base + k::X3, x);
    // x = x + MLP(LN(x)), per position.
    let (qx3, qln, qx4) = (q.p(base + k::X3), q.p(base + k::LN2), q.p(base + k::X4));
    let gelu = lut(w.gelu)?;
    let mut xv = [0.0f32; 32];
    let mut xn = [0.0f32; 32];
    let mut xnq = [0i8; 32];
    let mut hid = [0i8; 128];
    let mut out = [0i8; 32];
    let mut xq = [0i8; 32];
    let mut res = [0i8; 32];
    let (xv, xn, xnq, hid) =
        (xv.head_mut(c)?, xn.head_mut(c)?, xnq.head_mut(c)?, hid.head_mut(4 * c)?);
    let (out, xq, res) = (out.head_mut(c)?, xq.head_mut(c)?, res.head_mut(c)?);
    for tt in 0..l {
        for ((o, v), row) in xq.iter_mut().zip(xv.iter_mut()).zip(x.chunks_exact(l)) {
            *o = row.get(tt).copied().unwrap_or(0);
            *v = qx3.dequantize(*o);
        }
        layer_norm_vec(xv, w.ln2.gamma, w.ln2.beta, xn);
        qln.quantize_slice(xn, xnq);
        linear_requant_q(
            xnq,
            qln.zero,
            w.fc1.w,
            w.fc1.bias,
            q.rq(&w.fc1, base + k::FC1, false),
            hid,
        );
        tell(base + k::FC1, hid);
        lut_q_inplace(gelu, hid);
        tell(base + k::GELU, hid);
        linear_requant_q(
            hid,
            q.z(base + k::GELU),
            w.fc2.w,
            w.fc2.bias,
            q.rq(&w.fc2, base + k::FC2, false),
            out,
        );
        let ins =
            [q.add_in(xq, base + k::X3, base + k::X4), q.add_in(out, base + k::FC2, base + k::X4)];
        tell(base + k::LN2, xnq);
        tell(base + k::FC2, out);
        add_q(&ins, qx4.zero, false, res);
        for (row, &v) in x.chunks_exact_mut(l).zip(res.iter()) {
            if let Some(o) = row.get_mut(tt) {
                *o = v;
            }
        }
    }
    tell(base + k::X4, x);
    Ok(())
}

/// LayerNorm over channels at every position: dequantise, normalise in f32, quantise.
#[allow(clippy::too_many_arguments)]
fn layer_norm_q(
    x: &[i8],
    qx: QParams,
    gamma: &[f32],
    beta: &[f32],
    c: usize,
    l: usize,
    out: &mut [i8],
    qy: QParams,
) {
    let mut v = [0.0f32; 64];
    let mut n = [0.0f32; 64];
    let (Some(v), Some(n)) = (v.get_mut(..c), n.get_mut(..c)) else { return };
    if l == 0 {
        return;
    }
    for t in 0..l {
        for (vc, row) in v.iter_mut().zip(x.chunks_exact(l)) {
            *vc = qx.dequantize(row.get(t).copied().unwrap_or(0));
        }
        layer_norm_vec(v, gamma, beta, n);
        for (&nc, row) in n.iter().zip(out.chunks_exact_mut(l)) {
            if let Some(o) = row.get_mut(t) {
                *o = qy.quantize(nc);
            }
        }
    }
}

/// Block 7 in int8: the 1x1 at the polar cells the table reads.
#[allow(clippy::too_many_arguments)]
fn voxelise(
    w: &QConv<'_>,
    q: &Q<'_>,
    cin: usize,
    f_l: usize,
    z_l: usize,
    x: &[i8],
    x_id: u16,
    out_id: u16,
    cell: &[i16],
    slot: &[u8],
    out: &mut [i8],
) {
    let l = x.len().checked_div(cin).unwrap_or(0);
    let n = cell.len();
    if l == 0 || n == 0 {
        return;
    }
    let zx = q.z(x_id);
    let rq = q.rq(w, out_id, false);
    for (i, (&ce, &sl)) in cell.iter().zip(slot).enumerate() {
        for (c, out_c) in out.chunks_exact_mut(n).take(f_l).enumerate() {
            let Some(y) = out_c.get_mut(i) else { continue };
            *y = if ce < 0 {
                rq.zero as i8
            } else {
                let o = c * z_l + usize::from(sl);
                let pidx = ce as usize;
                let w_o = w.w.chunks_exact(cin).nth(o).unwrap_or_default();
                let mut acc: i32 = 0;
                for (&wk, x_k) in w_o.iter().zip(x.chunks_exact(l)) {
                    acc += (i32::from(x_k.get(pidx).copied().unwrap_or(0)) - zx) * i32::from(wk);
                }
                rq.output(o, acc.saturating_add(w.bias.get(o).copied().unwrap_or(0)))
            };
        }
    }
}

const fn vox(s: [usize; 3]) -> usize {
    s[0] * s[1] * s[2]
}

fn relu_copy(x: &[i8], z: i32, out: &mut [i8]) {
    let z = z.clamp(-128, 127) as i8;
    for (o, &v) in out.iter_mut().zip(x) {
        *o = v.max(z);
    }
}

#[allow(clippy::too_many_arguments)]
fn axis_conv(
    k: &QConv<'_>,
    q: &Q<'_>,
    c: usize,
    size: [usize; 3],
    axis: usize,
    d: usize,
    stride: usize,
    x: &[i8],
    x_id: u16,
    out_id: u16,
    out: &mut [i8],
) -> Result<[usize; 3], Error> {
    let shape = Conv3d::along(c, size, axis, d, stride);
    let o = shape.out_size();
    conv3d_q(
        shape,
        x.head(c * vox(size))?,
        q.z(x_id),
        k.w,
        k.bias,
        q.rq(k, out_id, false),
        out.head_mut(c * vox(o))?,
    );
    Ok(o)
}

#[allow(clippy::too_many_arguments)]
fn pw(
    k: &QConv<'_>,
    q: &Q<'_>,
    cin: usize,
    cout: usize,
    n: usize,
    relu: bool,
    x: &[i8],
    x_id: u16,
    out_id: u16,
    out: &mut [i8],
) -> Result<(), Error> {
    pointwise_q(
        Pointwise { cin, cout, n },
        x.head(cin * n)?,
        q.z(x_id),
        k.w,
        k.bias,
        q.rq(k, out_id, relu),
        out.head_mut(cout * n)?,
    );
    Ok(())
}

/// Bottleneck3D in int8 (ids as [`crate::qtensor::BOTTLENECK`]).
#[allow(clippy::too_many_arguments)]
fn bottleneck(
    w: &Bottleneck<'_>,
    q: &Q<'_>,
    c: usize,
    size: [usize; 3],
    d: usize,
    x: &[i8],
    x_id: u16,
    out: &mut [i8],
    bn: &mut [&mut [i8]; 8],
    q0: u16,
) -> Result<(), Error> {
    let qq = c / 4;
    let n = vox(size);
    let m = qq * n;
    let [o1, o2, o3, o4, t, ..] = bn;
    pw(&w.conv1, q, c, qq, n, true, x, x_id, q0, o1)?;
    axis_conv(&w.conv_z, q, qq, size, 2, d, 1, o1, q0, q0 + 1, o2)?;
    relu_copy(o2.head(m)?, q.z(q0 + 1), t.head_mut(m)?);
    axis_conv(&w.conv_y, q, qq, size, 1, d, 1, t, q0 + 1, q0 + 2, o4)?;
    let ins = [q.add_in(o4.head(m)?, q0 + 2, q0 + 3), q.add_in(o2.head(m)?, q0 + 1, q0 + 3)];
    add_q(&ins, q.z(q0 + 3), false, o3.head_mut(m)?);
    relu_copy(o3.head(m)?, q.z(q0 + 3), o1.head_mut(m)?);
    axis_conv(&w.conv_x, q, qq, size, 0, d, 1, o1, q0 + 3, q0 + 4, o4)?;
    // o4 = conv_x + o2 + o3; only R(o4) is read, so the ReLU is fused into the sum.
    let ins = [
        q.add_in(o4.head(m)?, q0 + 4, q0 + 5),
        q.add_in(o2.head(m)?, q0 + 1, q0 + 5),
        q.add_in(o3.head(m)?, q0 + 3, q0 + 5),
    ];
    add_q(&ins, q.z(q0 + 5), true, t.head_mut(m)?);
    pw(&w.conv5, q, qq, c, n, false, t, q0 + 5, q0 + 6, out)?;
    // out = R(conv5 + x), written over conv5's output.
    let cn = c * n;
    let ratio_o = add_ratio(q.p(q0 + 6).scale, q.p(q0 + 7).scale);
    let others = [q.add_in(x.head(cn)?, x_id, q0 + 7)];
    crate::qops::elementwise::add_q_inplace(
        out.head_mut(cn)?,
        q.z(q0 + 6),
        ratio_o,
        &others,
        q.z(q0 + 7),
        true,
    );
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn process(
    w: &[Bottleneck<'_>; 3],
    q: &Q<'_>,
    c: usize,
    size: [usize; 3],
    x: &[i8],
    x_id: u16,
    ping: &mut [i8],
    pong: &mut [i8],
    bn: &mut [&mut [i8]; 8],
    q0: u16,
) -> Result<(), Error> {
    let k = qt::BOTTLENECK_COUNT;
    let [w0, w1, w2] = w;
    bottleneck(w0, q, c, size, 1, x, x_id, ping, bn, q0)?;
    bottleneck(w1, q, c, size, 2, ping, q0 + 7, pong, bn, q0 + k)?;
    bottleneck(w2, q, c, size, 3, pong, q0 + k + 7, ping, bn, q0 + 2 * k)
}

#[allow(clippy::too_many_arguments)]
fn pool(
    k: &QConv<'_>,
    q: &Q<'_>,
    cin: usize,
    cout: usize,
    size: [usize; 3],
    axes: PoolAxes,
    x: &[i8],
    x_id: u16,
    out_id: u16,
    out: &mut [i8],
) -> Result<[usize; 3], Error> {
    let shape = PoolPointwise { cin, cout, size, axes };
    let o = shape.out_size();
    pool_pointwise_q(
        shape,
        x.head(cin * vox(size))?,
        q.z(x_id),
        k.w,
        k.bias,
        q.rq(k, out_id, false),
        out.head_mut(cout * vox(o))?,
    );
    Ok(o)
}

/// Down in int8; the result (quantised as `q0 + 11`) lands in `bn[7]`'s first `2c x size/8`.
#[allow(clippy::too_many_arguments)]
fn down(
    w: &Down<'_>,
    q: &Q<'_>,
    c: usize,
    size: [usize; 3],
    x: &[i8],
    x_id: u16,
    bn: &mut [&mut [i8]; 8],
    q0: u16,
) -> Result<(), Error> {
    let qq = c / 4;
    let n = vox(size);
    let [o1, o2, s2, t, o3, s3, s4, o4] = bn;
    pw(&w.conv1, q, c, qq, n, true, x, x_id, q0, o1)?;
    let sz2 = axis_conv(&w.conv_z, q, qq, size, 2, 1, 2, o1, q0, q0 + 1, o2)?;
    let m2 = qq * vox(sz2);
    let sz3 = pool(&w.sc2, q, qq, qq, sz2, PoolAxes::Y, o2, q0 + 1, q0 + 2, s2)?;
    let m3 = qq * vox(sz3);
    relu_copy(o2.head(m2)?, q.z(q0 + 1), t.head_mut(m2)?);
    axis_conv(&w.conv_y, q, qq, sz2, 1, 1, 2, t, q0 + 1, q0 + 3, o3)?;
    {
        let ins = [q.add_in(o3.head(m3)?, q0 + 3, q0 + 4), q.add_in(s2.head(m3)?, q0 + 2, q0 + 4)];
        add_q(&ins, q.z(q0 + 4), false, t.head_mut(m3)?);
        for (o, &v) in o3.iter_mut().zip(t.head(m3)?) {
            *o = v;
        }
    }
    let sz4 = pool(&w.sc3, q, qq, qq, sz3, PoolAxes::X, s2, q0 + 2, q0 + 5, s3)?;
    let m4 = qq * vox(sz4);
    pool(&w.sc4, q, qq, qq, sz3, PoolAxes::X, o3, q0 + 4, q0 + 6, s4)?;
    relu_copy(o3.head(m3)?, q.z(q0 + 4), t.head_mut(m3)?);
    axis_conv(&w.conv_x, q, qq, sz3, 0, 1, 2, t, q0 + 4, q0 + 7, o2)?;
    {
        let ins = [
            q.add_in(o2.head(m4)?, q0 + 7, q0 + 8),
            q.add_in(s3.head(m4)?, q0 + 5, q0 + 8),
            q.add_in(s4.head(m4)?, q0 + 6, q0 + 8),
        ];
        add_q(&ins, q.z(q0 + 8), true, t.head_mut(m4)?);
    }
    let n4 = vox(sz4);
    // conv5 into s2, the residual into o1, their sum into o4 (bn[7]).
    pw(&w.conv5, q, qq, 2 * c, n4, false, t, q0 + 8, q0 + 9, s2)?;
    pool(&w.sc_res, q, c, 2 * c, size, PoolAxes::Xyz, x, x_id, q0 + 10, o1)?;
    let k = 2 * c * n4;
    let ins = [q.add_in(s2.head(k)?, q0 + 9, q0 + 11), q.add_in(o1.head(k)?, q0 + 10, q0 + 11)];
    add_q(&ins, q.z(q0 + 11), true, o4.head_mut(k)?);
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn up(
    k: &QConv<'_>,
    q: &Q<'_>,
    cin: usize,
    cout: usize,
    size: [usize; 3],
    x: &[i8],
    x_id: u16,
    out_id: u16,
    out: &mut [i8],
) -> Result<(), Error> {
    let shape = ConvTranspose3dX2 { cin, cout, size };
    let o = vox(shape.out_size());
    conv_transpose3d_x2_q(
        shape,
        x.head(cin * vox(size))?,
        q.z(x_id),
        k.w,
        k.bias,
        q.rq(k, out_id, true),
        out.head_mut(cout * o)?,
    );
    Ok(())
}

/// ASPP-dw in int8: `out = R(x + sum of the three branches)` with one rounding (ids as
/// `q0 + 4 d + k`, the sum at `q0 + 12`). Branch results go to `out`, `t3` and `t2`; `t1` and
/// `t2` are each branch's scratch.
#[allow(clippy::too_many_arguments)]
fn aspp(
    w: &Aspp<'_>,
    q: &Q<'_>,
    c: usize,
    size: [usize; 3],
    x: &[i8],
    x_id: u16,
    out: &mut [i8],
    t1: &mut [i8],
    t2: &mut [i8],
    t3: &mut [i8],
    q0: u16,
) -> Result<(), Error> {
    let n = vox(size);
    let m = c * n;
    for (bi, br) in w.branch.iter().enumerate() {
        let d = bi + 1;
        let qb = q0 + 4 * bi as u16;
        let dwc = Conv3d {
            cin: c,
            cout: c,
            groups: c,
            size,
            kernel: [3; 3],
            stride: [1; 3],
            dilation: [d; 3],
        };
        let [k0, k1, k2, k3] = br;
        conv3d_q(dwc, x.head(m)?, q.z(x_id), k0.w, k0.bias, q.rq(k0, qb, false), t1.head_mut(m)?);
        pw(k1, q, c, c, n, true, t1, qb, qb + 1, t2)?;
        conv3d_q(
            dwc,
            t2.head(m)?,
            q.z(qb + 1),
            k2.w,
            k2.bias,
            q.rq(k2, qb + 2, false),
            t1.head_mut(m)?,
        );
        let dst: &mut [i8] = match bi {
            0 => out,
            1 => t3,
            _ => t2,
        };
        pw(k3, q, c, c, n, false, t1, qb + 2, qb + 3, dst)?;
    }
    let ratio_b0 = add_ratio(q.p(q0 + 3).scale, q.p(q0 + 12).scale);
    let others = [
        q.add_in(x.head(m)?, x_id, q0 + 12),
        q.add_in(t3.head(m)?, q0 + 7, q0 + 12),
        q.add_in(t2.head(m)?, q0 + 11, q0 + 12),
    ];
    crate::qops::elementwise::add_q_inplace(
        out.head_mut(m)?,
        q.z(q0 + 3),
        ratio_b0,
        &others,
        q.z(q0 + 12),
        true,
    );
    Ok(())
}

/// The folded cosine cost (f32 island) from the int8 hidden, quantised.
fn cost(v: &Vocab<'_>, q: &Q<'_>, hid: usize, h: &[i8], out: &mut [i8]) -> Result<(), Error> {
    let n = h.len().checked_div(hid).ok_or(Error::Internal)?;
    if n == 0 {
        return Err(Error::Internal);
    }
    let qh = q.p(qt::DIST + 2);
    let qc = q.p(qt::COST);
    let mut hv = [0.0f32; 64];
    let hv = hv.head_mut(hid)?;
    for i in 0..n {
        for (x, row) in hv.iter_mut().zip(h.chunks_exact(n)) {
            *x = qh.dequantize(row.get(i).copied().unwrap_or(0));
        }
        let mut s = v.b_sq;
        for ((&hr, gram_r), &gr) in hv.iter().zip(v.gram.chunks_exact(hid)).zip(v.g) {
            let mut gh = 0.0;
            for (&gv, &hc) in gram_r.iter().zip(hv.iter()) {
                gh += gv * hc;
            }
            s += hr * gh + 2.0 * gr * hr;
        }
        let nv = libm::sqrtf(s.max(0.0)).max(1e-8);
        let classes = v.t_b.iter().zip(v.m.chunks_exact(hid)).zip(v.t_norm);
        for (((&tb, m_l), &tn), out_l) in classes.zip(out.chunks_exact_mut(n)).take(v.len()) {
            let mut dot = tb;
            for (&mk, &x) in m_l.iter().zip(hv.iter()) {
                dot += mk * x;
            }
            if let Some(o) = out_l.get_mut(i) {
                *o = qc.quantize(dot / (nv * tn.max(1e-8)));
            }
        }
    }
    Ok(())
}

const MAX_D: usize = 8;
const MAX_NC: usize = 16;

/// OCA in int8; the attention and the softmax are f32 islands.
#[allow(clippy::too_many_arguments)]
fn oca(
    w: &crate::weights::OcaT<'_, Int8>,
    v: &Vocab<'_>,
    q: &Q<'_>,
    d: usize,
    size: [usize; 3],
    cost: &[i8],
    eg: &mut [i8],
    f: &mut [i8],
    t: [&mut [i8]; 3],
    x: &mut [i8],
    p: &mut [i8],
) -> Result<(), Error> {
    let [ta, tb, tc] = t;
    use qt::oca as k;
    let o = |id: u16| qt::OCA + id;
    let n = vox(size);
    let nc = v.len();
    let dn = d * n;
    if nc > MAX_NC || d > MAX_D || n == 0 {
        return Err(Error::Internal);
    }
    for l in 0..nc {
        let emb = &w.embed;
        conv3d_q(
            Conv3d::dense(1, d, size, [3, 3, 3]),
            cost.span(l * n, n)?,
            q.z(qt::COST),
            emb.w,
            emb.bias,
            q.rq(emb, o(k::EMBED), true),
            eg.head_mut(dn)?,
        );
        pw(&w.fuse, q, d + 8, d, n, true, eg, o(k::EMBED), o(k::FUSE), f)?;
        let xl = x.span_mut(l * dn, dn)?;
        aspp(&w.aspp, q, d, size, f.head(dn)?, o(k::FUSE), xl, ta, tb, tc, o(k::ASPP))?;
    }
    // Class aggregation per voxel.
    let (qx, qln1, qx1, qln2, qx2) =
        (q.p(o(k::ASPP + 12)), q.p(o(k::LN1)), q.p(o(k::X1)), q.p(o(k::LN2)), q.p(o(k::X2)));
    let mut tok = [[0.0f32; MAX_D]; MAX_NC];
    let mut qv = [[0.0f32; MAX_D]; MAX_NC];
    let mut kv = [[0.0f32; MAX_D]; MAX_NC];
    let mut vv = [[0.0f32; MAX_D]; MAX_NC];
    let (mut xn, mut xnq, mut acc) = ([0.0f32; MAX_D], [0i8; MAX_D], [0i32; MAX_D]);
    let (mut hid, mut f2) = ([0i8; 2 * MAX_D], [0i8; MAX_D]);
    let (mut x1q, mut x2q) = ([0i8; MAX_D], [0i8; MAX_D]);
    let (xn, xnq, acc) = (xn.head_mut(d)?, xnq.head_mut(d)?, acc.head_mut(d)?);
    let (hid, f2) = (hid.head_mut(2 * d)?, f2.head_mut(d)?);
    let (x1q, x2q) = (x1q.head_mut(d)?, x2q.head_mut(d)?);
    let cin_qk = d + 8;
    for i in 0..n {
        let rows = tok.iter_mut().zip(&mut qv).zip(&mut kv).zip(&mut vv).enumerate().take(nc);
        for (l, (((tok_l, qv_l), kv_l), vv_l)) in rows {
            let tok_l = tok_l.head_mut(d)?;
            for (tc, row) in tok_l.iter_mut().zip(x.span(l * dn, dn)?.chunks_exact(n)) {
                *tc = qx.dequantize(row.get(i).copied().unwrap_or(0));
            }
            layer_norm_vec(tok_l, w.ln1.gamma, w.ln1.beta, xn);
            qln1.quantize_slice(xn, xnq);
            for (lin, bias, out) in [(&w.q, &v.q_bias, qv_l), (&w.k, &v.k_bias, kv_l)] {
                let lanes = out.iter_mut().zip(lin.w.chunks_exact(cin_qk)).zip(lin.deq);
                for (((y, w_row), &deq), &b) in lanes.zip(bias.span(l * d, d)?) {
                    let mut a = b;
                    for (&xq, &wq) in xnq.iter().zip(w_row) {
                        a += (i32::from(xq) - qln1.zero) * i32::from(wq);
                    }
                    *y = elu_plus_one(a as f32 * deq);
                }
            }
            linear_q(xnq, qln1.zero, w.v.w, w.v.bias, acc);
            for ((y, &a), &deq) in vv_l.iter_mut().zip(acc.iter()).zip(w.v.deq) {
                *y = a as f32 * deq;
            }
        }
        let mut sm = [[0.0f32; MAX_D]; MAX_D];
        let mut z = [0.0f32; MAX_D];
        for (kv_m, vv_m) in kv.iter().zip(&vv).take(nc) {
            for ((za, sm_a), &ka) in z.iter_mut().zip(sm.iter_mut()).zip(kv_m).take(d) {
                *za += ka;
                for (s, &vb) in sm_a.iter_mut().zip(vv_m).take(d) {
                    *s += ka * vb;
                }
            }
        }
        let rows = tok.iter_mut().zip(&qv).enumerate().take(nc);
        for (l, (tok_l, qv_l)) in rows {
            let mut den = 0.0;
            for (&qa, &za) in qv_l.iter().zip(&z).take(d) {
                den += qa * za;
            }
            den += 1e-6;
            let tok_l = tok_l.head_mut(d)?;
            for (bb, tb) in tok_l.iter_mut().enumerate() {
                let mut num = 0.0;
                for (&qa, sm_a) in qv_l.iter().zip(&sm).take(d) {
                    num += qa * sm_a.get(bb).copied().unwrap_or(0.0);
                }
                *tb += num / den;
            }
            qx1.quantize_slice(tok_l, x1q);
            for (tc, &xq) in tok_l.iter_mut().zip(x1q.iter()) {
                *tc = qx1.dequantize(xq);
            }
            layer_norm_vec(tok_l, w.ln2.gamma, w.ln2.beta, xn);
            qln2.quantize_slice(xn, xnq);
            linear_requant_q(
                xnq,
                qln2.zero,
                w.fc1.w,
                w.fc1.bias,
                q.rq(&w.fc1, o(k::FC1), true),
                hid,
            );
            let rq2 = q.rq(&w.fc2, o(k::FC2), false);
            linear_requant_q(hid, q.z(o(k::FC1)), w.fc2.w, w.fc2.bias, rq2, f2);
            let ins = [q.add_in(x1q, o(k::X1), o(k::X2)), q.add_in(f2, o(k::FC2), o(k::X2))];
            add_q(&ins, qx2.zero, false, x2q);
            for (row, &xq) in x.span_mut(l * dn, dn)?.chunks_exact_mut(n).zip(x2q.iter()) {
                if let Some(xo) = row.get_mut(i) {
                    *xo = xq;
                }
            }
        }
    }
    // Head per class, then softmax over classes of head + cost (f32 island).
    for l in 0..nc {
        let hd = &w.head;
        conv3d_q(
            Conv3d::dense(d, 1, size, [3, 3, 3]),
            x.span(l * dn, dn)?,
            qx2.zero,
            hd.w,
            hd.bias,
            q.rq(hd, o(k::HEAD), false),
            p.span_mut(l * n, n)?,
        );
    }
    let (qh, qc, qp) = (q.p(o(k::HEAD)), q.p(qt::COST), q.p(o(k::P)));
    let mut s = [0.0f32; MAX_NC];
    for i in 0..n {
        let mut mx = f32::NEG_INFINITY;
        for (l, sl) in s.iter_mut().enumerate().take(nc) {
            let at = |m: &[i8]| m.get(l * n + i).copied().unwrap_or(0);
            *sl = qh.dequantize(at(p)) + qc.dequantize(at(cost));
            mx = mx.max(*sl);
        }
        let mut sum = 0.0;
        for v in s.iter_mut().take(nc) {
            *v = libm::expf(*v - mx);
            sum += *v;
        }
        for (l, &sl) in s.iter().enumerate().take(nc) {
            if let Some(po) = p.get_mut(l * n + i) {
                *po = qp.quantize(sl / sum);
            }
        }
    }
    Ok(())
}

/// The merge on int8 outputs: novel entries compared by `cost + p` dequantised.
fn merge(
    v: &Vocab<'_>,
    q: &Q<'_>,
    grid: [usize; 3],
    y: &[u8],
    cost: &[i8],
    p: &[i8],
    labels: &mut [u8],
) {
    let half = (grid[0] / 2) * (grid[1] / 2) * (grid[2] / 2);
    let (qc, qp) = (q.p(qt::COST), q.p(qt::OCA + qt::oca::P));
    use crate::blocks::merge::cell;
    let score = |l: usize, j: usize| {
        qc.dequantize(cell(cost, half, l, j)) + qp.dequantize(cell(p, half, l, j))
    };
    crate::blocks::merge::merge_by(v, grid, y, score, labels);
}
