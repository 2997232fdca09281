//! The f32 forward pass of O3N-tiny: the block schedule of `crate::plan` over one arena.
//!
//! [`infer`] runs weights, calibration and vocabulary (each validated by its `parse`) on one
//! image; [`infer_observed`] also hands every block's output to an [`Observer`] (the host's
//! `o3n trace` and the golden tests use it; `()` observes nothing and costs nothing).

use crate::arena::Arena;
use crate::blocks::flosp::Feats;
use crate::blocks::voxelise::Voxelise;
use crate::blocks::{cost, decoder, encoder, flosp, head, oca, psm, unet, voxelise};
use crate::calib::Calibration;
use crate::error::Error;
use crate::merge::merge;
use crate::observer::{go_on, Observer, Summary};
use crate::ops::activation::add_inplace;
use crate::ops::conv2d::{UpConcat, UpConcatConv2dErp};
use crate::plan::{id, plan};
use crate::preset::{Preset, TINY};
use crate::qtensor as qt;
use crate::schedule::{Volume, DECODER, DECODER_OUTPUTS, ENCODER, UNET_LEVEL1, UNET_LEVEL2};
use crate::vocab::Vocab;
use crate::weights::Weights;

fn see<O: Observer>(
    obs: &mut O,
    name: &'static str,
    shape: &[usize],
    data: &[f32],
) -> Result<(), Error> {
    go_on(obs.block(name, shape, data))
}

/// Run the f32 pass on one image.
///
/// # Shapes
/// - `image`: `96 x 384 x 3` u8 RGB, row-major (the ERP band of the calibration)
/// - `arena`: at least `plan(vocab.len()).peak` bytes ([`crate::plan::ARENA_BYTES`] fits any
///   vocabulary), 4-byte aligned
/// - `labels`: `64 x 64 x 8` u8, x-major, z fastest: vocabulary ids, 254 (occupied, unnamed) or
///   255 (empty)
///
/// # Errors
/// [`Error::WrongImageSize`], [`Error::WrongOutputSize`], [`Error::ArenaTooSmall`],
/// [`Error::ArenaMisaligned`], [`Error::VocabModelMismatch`], [`Error::WrongPrecision`] (an
/// int8 vocabulary). Nothing else can fail: weights,
/// calibration and vocabulary were validated by their `parse`.
pub fn infer(
    weights: &Weights<'_>,
    image: &[u8],
    cal: &Calibration<'_>,
    vocab: &Vocab<'_>,
    arena: &mut [u8],
    labels: &mut [u8],
) -> Result<Summary, Error> {
    infer_observed(weights, image, cal, vocab, arena, labels, &mut ())
}

/// [`infer`], handing every block's output to `obs` (which may stop the pass:
/// [`Error::Stopped`]).
///
/// # Shapes
/// As [`infer`].
///
/// # Errors
/// As [`infer`], and [`Error::Stopped`].
pub fn infer_observed<O: Observer>(
    weights: &Weights<'_>,
    image: &[u8],
    cal: &Calibration<'_>,
    vocab: &Vocab<'_>,
    arena: &mut [u8],
    labels: &mut [u8],
    obs: &mut O,
) -> Result<Summary, Error> {
    let pl = plan(vocab.len());
    let mut a = Arena::checked(
        arena,
        pl,
        image,
        labels,
        (vocab, weights.checksum, crate::blob::Precision::F32),
    )?;
    run(weights, image, cal, vocab, &mut a, labels, obs)?;
    Ok(Summary { arena_bytes: a.used() })
}

fn run<O: Observer>(
    weights: &Weights<'_>,
    image: &[u8],
    cal: &Calibration<'_>,
    vocab: &Vocab<'_>,
    a: &mut Arena<'_>,
    labels: &mut [u8],
    obs: &mut O,
) -> Result<(), Error> {
    let p: &Preset = &TINY;
    let m = &weights.model;
    let [h, w] = p.image;
    let e = p.enc;
    let hw = |s: usize| [h / s, w / s];

    // Block 0 and 1: normalise, encode.
    {
        let [x0] = a.f32s([id::X0])?;
        encoder::normalise(image, x0);
        obs.tensor(qt::INPUT, x0);
        see(obs, "00_input", &[3, h, w], x0)?;
    }
    let mut cin = 3;
    let mut size = [h, w];
    for (i, st) in ENCODER.iter().enumerate() {
        let half = [size[0] / 2, size[1] / 2];
        let [x, y] = a.f32s([st.src, st.mid])?;
        encoder::conv(&m.enc[i][0], cin, e[i], size, 2, x, y);
        obs.tensor(qt::ENC + 2 * i as u16, y);
        let [y, z] = a.f32s([st.mid, st.dst])?;
        encoder::conv(&m.enc[i][1], e[i], e[i], half, 1, y, z);
        obs.tensor(qt::ENC + 2 * i as u16 + 1, z);
        see(obs, st.name, &[e[i], half[0], half[1]], z)?;
        cin = e[i];
        size = half;
    }

    // Block 2: decoder steps to 1/8, 1/4, 1/2, each followed by its head.
    for (k, st) in DECODER.iter().enumerate() {
        let ([c_deep, c], [hs, ws]) = (st.channels(p), hw(st.scale()));
        let shape = UpConcatConv2dErp { c_deep, c_skip: c, cout: c, h: hs, w: ws };
        let [deep, skip, mid, rows] = a.f32s([st.deep, st.skip, st.mid, id::UPROWS])?;
        decoder::up_conv(&m.dec[k][0], shape, UpConcat { deep, skip }, rows, mid);
        obs.tensor(qt::DEC + 2 * k as u16, mid);
        let [mid, dst] = a.f32s([st.mid, st.dst])?;
        decoder::conv(&m.dec[k][1], c, [hs, ws], mid, dst);
        obs.tensor(qt::DEC + 2 * k as u16 + 1, dst);
        let [dst, head_out] = a.f32s([st.dst, st.head_out])?;
        decoder::head(&m.heads[st.level], c, p.f2d, dst, head_out);
        obs.tensor(qt::HEAD + st.level as u16, head_out);
    }
    for (name, buf, level) in DECODER_OUTPUTS {
        let [f] = a.f32s([buf])?;
        let [hs, ws] = hw(2 << level);
        see(obs, name, &[p.f2d, hs, ws], f)?;
    }

    // Blocks 3 and 4: FLoSP on the cube and the cylinder (fused with the Z collapse).
    let cube = p.cube(2);
    let v1 = p.cube_voxels();
    let [r1, p1] = p.cyl1;
    let [r2, p2] = p.cyl2;
    let (c1, c2) = (p.psm[0], p.psm[1]);
    {
        let [f2, f4, f8, vc1, xp] = a.f32s([id::F2, id::F4, id::F8, id::VC1, id::XP])?;
        let feats = Feats { maps: [f2, f4, f8], hw: [hw(2), hw(4), hw(8)], f: p.f2d };
        flosp::cube(&feats, cal, vc1);
        obs.tensor(qt::VC1, vc1);
        see(obs, "03_flosp_cube", &[p.f3d, cube[0], cube[1], cube[2]], vc1)?;
        flosp::cylinder(&feats, cal, p.cyl_z, &m.collapse, c1, xp, obs);
        obs.tensor(qt::CYL, xp);
        see(obs, "04_flosp_cylinder", &[c1, r1, p1], xp)?;
    }

    // Blocks 5 and 6: P-SMamba stages with the polar down between them.
    {
        let [xp, t, pa, pz, pu, ph, py, pc, pd1, pd2, xq] = a.f32s([
            id::XP,
            id::PS_T,
            id::PS_A,
            id::PS_Z,
            id::PS_U,
            id::PS_H,
            id::PS_Y,
            id::PS_C,
            id::PD1,
            id::PD2,
            id::XQ,
        ])?;
        let mut s = psm::Scratch { t, a: pa, z: pz, u: pu, h: ph, y: py, cc: pc };
        for (b, blk) in m.psm1.iter().enumerate() {
            psm::block(blk, c1, [r1, p1], xp, &mut s, obs, qt::PSM + b as u16 * qt::psm::COUNT);
        }
        see(obs, "05_psm_stage1", &[c1, r1, p1], xp)?;
        psm::polar_down(&m.pdown, c1, [r1, p1], xp, [pd1, pd2], xq, obs);
        for (b, blk) in m.psm2.iter().enumerate() {
            let base = qt::PSM + (b + m.psm1.len()) as u16 * qt::psm::COUNT;
            psm::block(blk, c2, [r2, p2], xq, &mut s, obs, base);
        }
        see(obs, "06_psm_stage2", &[c2, r2, p2], xq)?;
    }

    // Block 7: voxelise both stages into the UNet levels.
    let (l2c, l3c) = (p.cube(4), p.cube(8));
    {
        let [xp, xq, phi2, phi3] = a.f32s([id::XP, id::XQ, id::PHI2, id::PHI3])?;
        let shape = Voxelise { cin: c1, f_l: 2 * p.f3d, z_l: 2 };
        voxelise::voxelise(&m.vox[0], shape, xp, cal.p2c_l2(), phi2);
        obs.tensor(qt::VOX, phi2);
        see(obs, "07_voxelise_l2", &[2 * p.f3d, l2c[0], l2c[1], l2c[2]], phi2)?;
        let shape = Voxelise { cin: c2, f_l: 4 * p.f3d, z_l: 1 };
        voxelise::voxelise(&m.vox[1], shape, xq, cal.p2c_l3(), phi3);
        obs.tensor(qt::VOX + 1, phi3);
        see(obs, "07_voxelise_l3", &[4 * p.f3d, l3c[0], l3c[1], l3c[2]], phi3)?;
    }

    // Block 8: the cube UNet, in three phases (the buffers of one phase are alive together).
    let f3 = p.f3d;
    let (level1, level2) = (Volume { c: f3, size: cube }, Volume { c: 2 * f3, size: l2c });
    {
        let [vc1, ua, ub, l2, phi2, b0, b1, b2, b3, b4, b5, b6, b7] = a.f32s(UNET_LEVEL1)?;
        let mut bn = [b0, b1, b2, b3, b4, b5, b6, b7];
        unet::process(&m.p1, level1, vc1, [&mut *ua, ub], &mut bn, obs, qt::BOTTLENECK);
        unet::down(&m.d1, level1, ua, l2, &mut bn, obs, qt::DOWN);
        add_inplace(l2, phi2);
        obs.tensor(qt::SKIP, l2);
    }
    {
        let [l2, va, vb, l3, phi3, b0, b1, b2, b3, b4, b5, b6, b7] = a.f32s(UNET_LEVEL2)?;
        let mut bn = [b0, b1, b2, b3, b4, b5, b6, b7];
        let q0 = qt::BOTTLENECK + 3 * qt::bottleneck::COUNT;
        unet::process(&m.p2, level2, l2, [&mut *va, vb], &mut bn, obs, q0);
        unet::down(&m.d2, level2, va, l3, &mut bn, obs, qt::DOWN + qt::down::COUNT);
        add_inplace(l3, phi3);
        obs.tensor(qt::SKIP + 1, l3);
    }
    {
        let [l3, l2, u2] = a.f32s([id::L3, id::L2, id::U2])?;
        unet::up(&m.up2, 4 * f3, 2 * f3, l3c, l3, u2);
        obs.tensor(qt::UP + qt::up::UP2, u2);
        add_inplace(u2, l2);
        obs.tensor(qt::UP + qt::up::UP2_SUM, u2);
        let [u2, vc1, v3d] = a.f32s([id::U2, id::VC1, id::V3D])?;
        unet::up(&m.up1, 2 * f3, f3, l2c, u2, v3d);
        obs.tensor(qt::UP + qt::up::UP1, v3d);
        add_inplace(v3d, vc1);
        obs.tensor(qt::V3D, v3d);
        see(obs, "08_unet", &[f3, cube[0], cube[1], cube[2]], v3d)?;
    }

    // Block 9: the occupancy head, reduced to an argmax byte per voxel.
    let g = p.grid;
    {
        let [v3d, hc, hacc, hta, htb, hu, logits] =
            a.f32s([id::V3D, id::HC, id::HACC, id::HTA, id::HTB, id::HU, id::LOGITS])?;
        let b = head::Buffers { v3d, conv: hc, aspp: hacc, temps: [hta, htb], up: hu, logits };
        head::occupancy(m, level1, p.occ_classes, b, obs);
        let [logits] = a.f32s([id::LOGITS])?;
        see(obs, "09_occupancy_logits", &[p.occ_classes, g[0], g[1], g[2]], logits)?;
        let [y, logits] = a.bytes([id::YARG, id::LOGITS])?;
        let logits: &[f32] = bytemuck::try_cast_slice(logits).map_err(|_| Error::Internal)?;
        head::argmax(logits, p.occ_classes, y);
    }

    // Blocks 10 and 11: the distiller's hidden layers, then the folded cosine cost.
    let hd = p.dist_hidden;
    let nc = vocab.len();
    {
        let [v3d, dh1, dh2, hid] = a.f32s([id::V3D, id::DH1, id::DH2, id::HID])?;
        cost::distil(&m.dist, [f3, hd], v1, v3d, [dh1, dh2, hid], obs);
        see(obs, "10_distiller_hidden", &[hd, cube[0], cube[1], cube[2]], hid)?;
        let [hid, cst] = a.f32s([id::HID, id::COST])?;
        cost::cost(vocab, hd, hid, cst);
        obs.tensor(qt::COST, cst);
        see(obs, "11_cost", &[nc, cube[0], cube[1], cube[2]], cst)?;
    }

    // Block 12: OCA.
    {
        let [v3d, cost, eg, f, ta, tb, x, pp] =
            a.f32s([id::V3D, id::COST, id::EG, id::OF, id::OTA, id::OTB, id::X, id::P])?;
        let b = oca::Buffers { v3d, cost, x, p: pp, eg, f, ta, tb };
        oca::oca(&m.oca, vocab, [f3, p.d_o], cube, b, obs);
        let [pp] = a.f32s([id::P])?;
        see(obs, "12_oca", &[nc, cube[0], cube[1], cube[2]], pp)?;
    }

    // Block 13: merge.
    let [y, cst, pp] = a.bytes([id::YARG, id::COST, id::P])?;
    let cst: &[f32] = bytemuck::try_cast_slice(cst).map_err(|_| Error::Internal)?;
    let pp: &[f32] = bytemuck::try_cast_slice(pp).map_err(|_| Error::Internal)?;
    merge(vocab, g, y, cst, pp, labels);
    Ok(())
}
