//! The int8 forward pass of O3N-tiny (SPEC section 10, `docs/QUANTIZATION.md`): the block
//! schedule of the f32 pass over int8 activations, with the f32 islands (LayerNorm, the scan,
//! the cosine cost, OCA's attention, the softmax) on dequantised values. Every step is integer
//! arithmetic or f32 arithmetic in a fixed order with `libm`, so the result is the same bits on
//! any target and at any optimisation level.

use crate::arena::Arena;
use crate::blob::Precision;
use crate::blocks::voxelise::Voxelise;
use crate::calib::Calibration;
use crate::error::Error;
use crate::merge::merge_int8;
use crate::observer::{Observer, Summary};
use crate::ops::conv2d::{Conv2dErp, UpConcatConv2dErp};
use crate::ops::conv_transpose3d::ConvTranspose3dX2;
use crate::ops::pointwise::Pointwise;
use crate::plan::{id, qplan_of};
use crate::preset::{Preset, TINY};
use crate::qblocks::psm::Polar;
use crate::qblocks::{cost, decoder, encoder, flosp, head, oca, psm, unet, voxelise};
use crate::qblocks::{QContext, QTensor};
use crate::qops::elementwise::{add_q, argmax_classes_q};
use crate::qtensor as qt;
use crate::qweights::QWeights;
use crate::schedule::{Volume, DECODER, DECODER_OUTPUTS, ENCODER, UNET_LEVEL1, UNET_LEVEL2};
use crate::span::Span;
use crate::vocab::Vocab;

fn f32s(b: &mut [u8]) -> Result<&mut [f32], Error> {
    bytemuck::try_cast_slice_mut(b).map_err(|_| Error::Internal)
}

/// `data` quantised as `id`.
const fn q(data: &[i8], id: u16) -> QTensor<'_> {
    QTensor { data, id }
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

/// The schedule: the blocks of SPEC section 3 in order, each over its arena buffers.
fn run<O: Observer>(
    weights: &QWeights<'_>,
    cal: &Calibration<'_>,
    vocab: &Vocab<'_>,
    a: &mut Arena<'_>,
    obs: &mut O,
) -> Result<(), Error> {
    let p: &Preset = &TINY;
    let m = &weights.model;
    let cx = &mut QContext::new(weights.q, obs);
    let [h, w] = p.image;
    let e = p.enc;
    // (`checked_div`: the compiler cannot see that no scale is 0.)
    let hw = |s: usize| [h.checked_div(s).unwrap_or(0), w.checked_div(s).unwrap_or(0)];

    // Block 0: the input tables.
    {
        let [frame, x0] = a.bytes([id::FRAME, id::X0])?;
        let x0: &mut [i8] = bytemuck::cast_slice_mut(x0);
        encoder::normalise(m.input, frame, x0)?;
        cx.report(qt::INPUT, x0);
        cx.see("00_input", &[3, h, w], q(x0, qt::INPUT))?;
    }

    // Block 1: the encoder.
    let (mut cin, mut size, mut x_id) = (3, [h, w], qt::INPUT);
    for (i, (st, [c0, c1])) in ENCODER.iter().zip(&m.enc).enumerate() {
        let (ei, half) = (e[i], [size[0] / 2, size[1] / 2]);
        let (q0, q1) = (qt::ENC + 2 * i as u16, qt::ENC + 2 * i as u16 + 1);
        let [x, y] = a.i8s([st.src, st.mid])?;
        let shape = Conv2dErp { cin, cout: ei, h: size[0], w: size[1], stride: 2 };
        encoder::conv(cx, c0, shape, q(x, x_id), y, q0);
        cx.report(q0, y);
        let [y, z] = a.i8s([st.mid, st.dst])?;
        let shape = Conv2dErp { cin: ei, cout: ei, h: half[0], w: half[1], stride: 1 };
        encoder::conv(cx, c1, shape, q(y, q0), z, q1);
        cx.report(q1, z);
        cx.see(st.name, &[ei, half[0], half[1]], q(z, q1))?;
        (cin, size, x_id) = (ei, half, q1);
    }

    // Block 2: the decoder and its heads.
    let mut deep_id = qt::ENC + 7;
    for (k, st) in DECODER.iter().enumerate() {
        let ([c_deep, c], [hs, ws]) = (st.channels(p), hw(st.scale()));
        let (q0, q1) = (qt::DEC + 2 * k as u16, qt::DEC + 2 * k as u16 + 1);
        let skip_id = qt::ENC + 2 * st.level as u16 + 1;
        let [deep, skip, mid, rows] = a.i8s([st.deep, st.skip, st.mid, id::UPROWS])?;
        let shape = UpConcatConv2dErp { c_deep, c_skip: c, cout: c, h: hs, w: ws };
        let b = decoder::UpConv { deep: (deep, deep_id), skip: (skip, skip_id), rows };
        decoder::up_conv(cx, &m.dec[k][0], shape, b, mid, q0)?;
        cx.report(q0, mid);
        let [mid, dst] = a.i8s([st.mid, st.dst])?;
        decoder::conv(cx, &m.dec[k][1], [c, hs, ws], q(mid, q0), dst, q1);
        cx.report(q1, dst);
        let [dst, head_out] = a.i8s([st.dst, st.head_out])?;
        let (hk, head_id) =
            (m.heads.get(st.level).ok_or(Error::Internal)?, qt::HEAD + st.level as u16);
        let shape = Pointwise { cin: c, cout: p.f2d, n: hs * ws };
        decoder::head(cx, hk, shape, q(dst, q1), head_out, head_id);
        cx.report(head_id, head_out);
        deep_id = q1;
    }
    for (name, buf, level) in DECODER_OUTPUTS {
        let [f] = a.i8s([buf])?;
        let [hs, ws] = hw(2 << level);
        cx.see(name, &[p.f2d, hs, ws], q(f, qt::HEAD + level as u16))?;
    }

    // Blocks 3 and 4: FLoSP.
    let cube = p.cube(2);
    let v1 = p.cube_voxels();
    let (cyl1, cyl2) = (Polar { c: p.psm[0], rp: p.cyl1 }, Polar { c: p.psm[1], rp: p.cyl2 });
    {
        let [f2, f4, f8, vc1, xp] = a.i8s([id::F2, id::F4, id::F8, id::VC1, id::XP])?;
        let feats = flosp::QFeats { maps: [f2, f4, f8], hw: [hw(2), hw(4), hw(8)], f: p.f2d };
        flosp::cube(cx, &feats, cal, vc1);
        cx.see("03_flosp_cube", &[p.f3d, cube[0], cube[1], cube[2]], q(vc1, qt::VC1))?;
        flosp::cylinder(cx, &feats, cal, (p.cyl_z, &m.collapse), cyl1.c, xp)?;
        cx.see("04_flosp_cylinder", &[cyl1.c, cyl1.rp[0], cyl1.rp[1]], q(xp, qt::CYL))?;
    }

    // Blocks 5 and 6: P-SMamba, the polar down between the stages.
    let stage_out = |b: usize| qt::PSM + b as u16 * qt::psm::COUNT + qt::psm::X4;
    let (stage1, stage2) =
        (stage_out(m.psm1.len() - 1), stage_out(m.psm1.len() + m.psm2.len() - 1));
    {
        let [xp, t, pa, pu, ph, pc, xq] =
            a.bytes([id::XP, id::PS_T, id::PS_A, id::PS_U, id::PS_H, id::PS_C, id::XQ])?;
        let [xp, t, pa, pu, xq] = [xp, t, pa, pu, xq].map(bytemuck::cast_slice_mut::<u8, i8>);
        let (l1, l2) = (cyl1.rp[0] * cyl1.rp[1], cyl2.rp[0] * cyl2.rp[1]);
        let mut s = psm::Scratch { t, a: pa, u: pu, h: f32s(ph)?, cc: f32s(pc)? };
        let mut x_id = qt::CYL;
        for (b, blk) in m.psm1.iter().enumerate() {
            psm::block(cx, blk, cyl1, xp, x_id, qt::PSM + b as u16 * qt::psm::COUNT, &mut s)?;
            x_id = stage_out(b);
        }
        cx.see("05_psm_stage1", &[cyl1.c, cyl1.rp[0], cyl1.rp[1]], q(xp, stage1))?;
        // The polar down's temporaries are the scratch's `t` and `a`, free between the stages.
        let (pd1, pd2) = (s.t.head_mut(cyl1.c * l1)?, s.a.head_mut(cyl1.c * l2)?);
        psm::polar_down(cx, &m.pdown, cyl1, q(xp, stage1), [pd1, pd2], xq);
        let mut x_id = qt::PDOWN + 2;
        for (b, blk) in m.psm2.iter().enumerate().map(|(b, k)| (b + m.psm1.len(), k)) {
            psm::block(cx, blk, cyl2, xq, x_id, qt::PSM + b as u16 * qt::psm::COUNT, &mut s)?;
            x_id = stage_out(b);
        }
        cx.see("06_psm_stage2", &[cyl2.c, cyl2.rp[0], cyl2.rp[1]], q(xq, stage2))?;
    }

    // Block 7: voxelise.
    let (l2c, l3c) = (p.cube(4), p.cube(8));
    {
        let [xp, xq, phi2, phi3] = a.i8s([id::XP, id::XQ, id::PHI2, id::PHI3])?;
        let shape = Voxelise { cin: cyl1.c, f_l: 2 * p.f3d, z_l: 2 };
        voxelise::voxelise(cx, &m.vox[0], shape, q(xp, stage1), cal.p2c_l2(), (phi2, qt::VOX));
        cx.see("07_voxelise_l2", &[2 * p.f3d, l2c[0], l2c[1], l2c[2]], q(phi2, qt::VOX))?;
        let shape = Voxelise { cin: cyl2.c, f_l: 4 * p.f3d, z_l: 1 };
        voxelise::voxelise(cx, &m.vox[1], shape, q(xq, stage2), cal.p2c_l3(), (phi3, qt::VOX + 1));
        cx.see("07_voxelise_l3", &[4 * p.f3d, l3c[0], l3c[1], l3c[2]], q(phi3, qt::VOX + 1))?;
    }

    // Block 8: the cube UNet, in three phases (the buffers of one phase are alive together).
    let f3 = p.f3d;
    let (level1, level2) = (Volume { c: f3, size: cube }, Volume { c: 2 * f3, size: l2c });
    let bottleneck = |b: u16| qt::BOTTLENECK + b * qt::bottleneck::COUNT;
    let down = |d: u16| qt::DOWN + d * qt::down::COUNT;
    for (phase, bufs) in [UNET_LEVEL1, UNET_LEVEL2].into_iter().enumerate() {
        let [x, ping, pong, next, phi, b0, b1, b2, b3, b4, b5, b6, b7] = a.i8s(bufs)?;
        let mut bn = [b0, b1, b2, b3, b4, b5, b6, b7];
        let (level, ws, dw) = match phase {
            0 => (level1, &m.p1, &m.d1),
            _ => (level2, &m.p2, &m.d2),
        };
        let (x_id, q0, d0) = match phase {
            0 => (qt::VC1, bottleneck(0), down(0)),
            _ => (qt::SKIP, bottleneck(3), down(1)),
        };
        unet::process(cx, ws, level, q(x, x_id), [&mut *ping, pong], &mut bn, q0)?;
        let y_id = q0 + 2 * qt::bottleneck::COUNT + qt::bottleneck::OUT;
        unet::down(cx, dw, level, q(ping, y_id), &mut bn, d0)?;
        // The skip: down + Phi, into the next level's input.
        let (skip, len) = (qt::SKIP + phase as u16, 2 * level.len() / 8);
        let d_out = q(bn[7].head(len)?, d0 + qt::down::OUT);
        let ins =
            [cx.summand(d_out, skip), cx.summand(q(phi.head(len)?, qt::VOX + phase as u16), skip)];
        let next = next.head_mut(len)?;
        add_q(&ins, cx.zero(skip), false, next);
        cx.report(skip, next);
    }
    {
        let [l3, l2, u2] = a.i8s([id::L3, id::L2, id::U2])?;
        let (up2, up2_sum) = (qt::UP + qt::up::UP2, qt::UP + qt::up::UP2_SUM);
        let shape = ConvTranspose3dX2 { cin: 4 * f3, cout: 2 * f3, size: l3c };
        unet::up(cx, &m.up2, shape, q(l3, qt::SKIP + 1), (&mut *u2, up2))?;
        unet::residual(cx, (u2, up2), q(l2, qt::SKIP), (up2_sum, false));
        let [u2, vc1, v3d] = a.i8s([id::U2, id::VC1, id::V3D])?;
        let up1 = qt::UP + qt::up::UP1;
        let shape = ConvTranspose3dX2 { cin: 2 * f3, cout: f3, size: l2c };
        unet::up(cx, &m.up1, shape, q(u2, up2_sum), (&mut *v3d, up1))?;
        unet::residual(cx, (v3d, up1), q(vc1, qt::VC1), (qt::V3D, false));
        cx.see("08_unet", &[f3, cube[0], cube[1], cube[2]], q(v3d, qt::V3D))?;
    }

    // Block 9: the occupancy head, reduced to an argmax byte per voxel.
    let g = p.grid;
    {
        let [v3d, hc, hacc, hta, htb, htc] =
            a.i8s([id::V3D, id::HC, id::HACC, id::HTA, id::HTB, id::HTC])?;
        let v3d = q(v3d, qt::V3D);
        let b = head::Buffers { v3d, conv: hc, aspp: hacc, temps: [hta, htb, htc] };
        head::features(cx, m, level1, b)?;
        let [hacc, hu, logits] = a.i8s([id::HACC, id::HU, id::LOGITS])?;
        let aspp = q(hacc, qt::HEAD_ASPP + qt::aspp::SUM);
        head::logits(cx, m, level1, p.occ_classes, head::Tail { aspp, up: hu, logits })?;
        let [logits] = a.i8s([id::LOGITS])?;
        let shape = [p.occ_classes, g[0], g[1], g[2]];
        cx.see("09_occupancy_logits", &shape, q(logits, qt::HEAD_LOGITS))?;
        let [logits, yarg] = a.i8s([id::LOGITS, id::YARG])?;
        argmax_classes_q(logits, p.occ_classes, bytemuck::cast_slice_mut(yarg));
    }

    // Blocks 10 and 11: the distiller, then the folded cosine cost; OCA's guidance.
    let hd = p.dist_hidden;
    let nc = vocab.len();
    {
        let [v3d, tiles, hid, eg] = a.i8s([id::V3D, id::DH1, id::HID, id::EG])?;
        cost::distil(cx, &m.dist, [f3, hd], (v1, q(v3d, qt::V3D)), (tiles, &mut *hid))?;
        cx.see("10_distiller_hidden", &[hd, cube[0], cube[1], cube[2]], q(hid, qt::DIST + 2))?;
        oca::guidance(cx, &m.oca, (f3, p.d_o, v1), q(v3d, qt::V3D), eg)?;
        let [hid, cst] = a.i8s([id::HID, id::COST])?;
        cost::cost(cx, vocab, hd, hid, cst)?;
        cx.see("11_cost", &[nc, cube[0], cube[1], cube[2]], q(cst, qt::COST))?;
    }

    // Block 12: OCA.
    {
        let [cost, eg, f, ota, otb, otc, x, pp] =
            a.i8s([id::COST, id::EG, id::OF, id::OTA, id::OTB, id::OTC, id::X, id::P])?;
        let b = oca::Buffers { cost, eg, f, temps: [ota, otb, otc], x, p: pp };
        oca::oca(cx, &m.oca, vocab, Volume { c: p.d_o, size: cube }, b)?;
        let [pp] = a.i8s([id::P])?;
        cx.see("12_oca", &[nc, cube[0], cube[1], cube[2]], q(pp, qt::OCA + qt::oca::P))?;
    }

    // Block 13: merge.
    let [y, cst, pp, labels] = a.bytes([id::YARG, id::COST, id::P, id::LABELS])?;
    let (qc, qp) = (cx.params(qt::COST), cx.params(qt::OCA + qt::oca::P));
    merge_int8(
        vocab,
        g,
        y,
        (bytemuck::cast_slice(cst), qc),
        (bytemuck::cast_slice(pp), qp),
        labels,
    );
    Ok(())
}
