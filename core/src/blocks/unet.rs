//! Block 8: the cube UNet (MonoScene's Bottleneck3D, SPEC section 3), and the 3D helpers the
//! head and OCA share (ASPP-dw, the transposed up conv).

use crate::observer::Observer;
use crate::ops::activation::{add_inplace, relu_inplace};
use crate::ops::conv3d::{conv3d, Conv3d};
use crate::ops::conv_transpose3d::{conv_transpose3d_x2, ConvTranspose3dX2};
use crate::ops::pointwise::{pointwise, Pointwise};
use crate::ops::pool_pointwise::{pool_pointwise, PoolAxes, PoolPointwise};
use crate::ops::Act;
use crate::qtensor::{aspp as ka, bottleneck as kb, down as kd};
use crate::schedule::{vox, Volume};
use crate::weights::{Aspp, Bottleneck, Conv, Down};

/// 1x1 over a volume.
pub fn pw(k: &Conv<'_>, cin: usize, cout: usize, n: usize, act: Act, x: &[f32], out: &mut [f32]) {
    pointwise(Pointwise { cin, cout, n }, &x[..cin * n], k.w, Some(k.b), act, &mut out[..cout * n]);
}

/// An axis conv ([`Conv3d::along`]: kernel 3 along one axis, with its dilation and stride);
/// returns the output size.
fn axis_conv(k: &Conv<'_>, shape: Conv3d, x: &[f32], out: &mut [f32]) -> [usize; 3] {
    let o = shape.out_size();
    let (c, size) = (shape.cin, shape.size);
    conv3d(shape, &x[..c * vox(size)], k.w, Some(k.b), Act::Identity, &mut out[..c * vox(o)]);
    o
}

fn relu_copy(x: &[f32], out: &mut [f32]) {
    for (o, &v) in out.iter_mut().zip(x) {
        *o = v.max(0.0);
    }
}

/// Bottleneck3D(c, d), stride 1, on `level`: `out = R(conv5(R(o4)) + x)`. `q0` is its first
/// [`crate::qtensor`] id ([`crate::qtensor::bottleneck`]).
///
/// # Shapes
/// `x`, `out`: `c x size`; `bn`: at least 5 buffers of `c/4 x size`.
pub fn bottleneck<O: Observer>(
    (w, d): (&Bottleneck<'_>, usize),
    level: Volume,
    x: &[f32],
    out: &mut [f32],
    bn: &mut [&mut [f32]; 8],
    obs: &mut O,
    q0: u16,
) {
    let Volume { c, size } = level;
    let q = c / 4;
    let n = vox(size);
    let m = q * n;
    let [o1, o2, o3, o4, t, ..] = bn;
    let along = |axis| Conv3d::along(q, size, axis, d, 1);
    pw(&w.conv1, c, q, n, Act::Relu, x, o1);
    obs.tensor(q0 + kb::O1, &o1[..m]);
    axis_conv(&w.conv_z, along(2), o1, o2);
    obs.tensor(q0 + kb::O2, &o2[..m]);
    relu_copy(&o2[..m], &mut t[..m]);
    axis_conv(&w.conv_y, along(1), t, o3);
    obs.tensor(q0 + kb::CONV_Y, &o3[..m]);
    add_inplace(&mut o3[..m], &o2[..m]);
    obs.tensor(q0 + kb::O3, &o3[..m]);
    relu_copy(&o3[..m], &mut t[..m]);
    axis_conv(&w.conv_x, along(0), t, o4);
    obs.tensor(q0 + kb::CONV_X, &o4[..m]);
    add_inplace(&mut o4[..m], &o2[..m]);
    add_inplace(&mut o4[..m], &o3[..m]);
    obs.tensor(q0 + kb::O4, &o4[..m]);
    relu_inplace(&mut o4[..m]);
    pw(&w.conv5, q, c, n, Act::Identity, o4, out);
    obs.tensor(q0 + kb::CONV5, &out[..c * n]);
    add_inplace(&mut out[..c * n], &x[..c * n]);
    relu_inplace(&mut out[..c * n]);
    obs.tensor(q0 + kb::OUT, &out[..c * n]);
}

/// Process: three bottlenecks with dilations 1, 2, 3, `x -> ping -> pong -> ping`; `q0` is
/// the first bottleneck's first [`crate::qtensor`] id.
pub fn process<O: Observer>(
    w: &[Bottleneck<'_>; 3],
    level: Volume,
    x: &[f32],
    [ping, pong]: [&mut [f32]; 2],
    bn: &mut [&mut [f32]; 8],
    obs: &mut O,
    q0: u16,
) {
    let k = kb::COUNT;
    bottleneck((&w[0], 1), level, x, ping, bn, obs, q0);
    bottleneck((&w[1], 2), level, ping, pong, bn, obs, q0 + k);
    bottleneck((&w[2], 3), level, pong, ping, bn, obs, q0 + 2 * k);
}

/// A pooled 1x1 (a MonoScene AvgPool shortcut); returns the output size.
fn pool(k: &Conv<'_>, shape: PoolPointwise, x: &[f32], out: &mut [f32]) -> [usize; 3] {
    let PoolPointwise { cin, cout, size, .. } = shape;
    let o = shape.out_size();
    pool_pointwise(
        shape,
        &x[..cin * vox(size)],
        k.w,
        Some(k.b),
        Act::Identity,
        &mut out[..cout * vox(o)],
    );
    o
}

/// Down(c -> 2c) of `level`: the strided Bottleneck3D with its AvgPool shortcuts as 2-tap
/// (8-tap) convs. `q0` is its first [`crate::qtensor`] id ([`crate::qtensor::down`]).
///
/// # Shapes
/// `x`: `c x size`; `out`: `2c x size/2`; `bn`: 8 buffers of at least `c/4 x size`.
pub fn down<O: Observer>(
    w: &Down<'_>,
    level: Volume,
    x: &[f32],
    out: &mut [f32],
    bn: &mut [&mut [f32]; 8],
    obs: &mut O,
    q0: u16,
) {
    let Volume { c, size } = level;
    let q = c / 4;
    let n = vox(size);
    let [o1, o2, s2, t, o3, s3, s4, o4] = bn;
    pw(&w.conv1, c, q, n, Act::Relu, x, o1);
    obs.tensor(q0 + kd::O1, &o1[..q * n]);
    let sz2 = axis_conv(&w.conv_z, Conv3d::along(q, size, 2, 1, 2), o1, o2);
    let m2 = q * vox(sz2);
    obs.tensor(q0 + kd::O2, &o2[..m2]);
    let sz3 = pool(&w.sc2, PoolPointwise { cin: q, cout: q, size: sz2, axes: PoolAxes::Y }, o2, s2);
    let m3 = q * vox(sz3);
    obs.tensor(q0 + kd::S2, &s2[..m3]);
    relu_copy(&o2[..m2], &mut t[..m2]);
    axis_conv(&w.conv_y, Conv3d::along(q, sz2, 1, 1, 2), t, o3);
    obs.tensor(q0 + kd::CONV_Y, &o3[..m3]);
    add_inplace(&mut o3[..m3], &s2[..m3]);
    obs.tensor(q0 + kd::O3, &o3[..m3]);
    let pool_x = PoolPointwise { cin: q, cout: q, size: sz3, axes: PoolAxes::X };
    let sz4 = pool(&w.sc3, pool_x, s2, s3);
    let m4 = q * vox(sz4);
    obs.tensor(q0 + kd::S3, &s3[..m4]);
    pool(&w.sc4, pool_x, o3, s4);
    obs.tensor(q0 + kd::S4, &s4[..m4]);
    relu_copy(&o3[..m3], &mut t[..m3]);
    axis_conv(&w.conv_x, Conv3d::along(q, sz3, 0, 1, 2), t, o4);
    obs.tensor(q0 + kd::CONV_X, &o4[..m4]);
    add_inplace(&mut o4[..m4], &s3[..m4]);
    add_inplace(&mut o4[..m4], &s4[..m4]);
    obs.tensor(q0 + kd::O4, &o4[..m4]);
    relu_inplace(&mut o4[..m4]);
    let n4 = vox(sz4);
    pw(&w.conv5, q, 2 * c, n4, Act::Identity, o4, out);
    obs.tensor(q0 + kd::CONV5, &out[..2 * c * n4]);
    // The residual: AvgPool3d(2) then the 1x1, into o1 (free by now).
    pool(&w.sc_res, PoolPointwise { cin: c, cout: 2 * c, size, axes: PoolAxes::Xyz }, x, o1);
    obs.tensor(q0 + kd::RES, &o1[..2 * c * n4]);
    add_inplace(&mut out[..2 * c * n4], &o1[..2 * c * n4]);
    relu_inplace(&mut out[..2 * c * n4]);
    obs.tensor(q0 + kd::OUT, &out[..2 * c * n4]);
}

/// `out = R(ConvTranspose3d(k3, s2, p1, op1)(x))`: every axis doubles.
pub fn up(k: &Conv<'_>, cin: usize, cout: usize, size: [usize; 3], x: &[f32], out: &mut [f32]) {
    let shape = ConvTranspose3dX2 { cin, cout, size };
    let o = vox(shape.out_size());
    conv_transpose3d_x2(
        shape,
        &x[..cin * vox(size)],
        k.w,
        Some(k.b),
        Act::Relu,
        &mut out[..cout * o],
    );
}

/// A dense 3x3x3 conv, zero padding 1.
pub fn conv333(
    k: &Conv<'_>,
    cin: usize,
    cout: usize,
    size: [usize; 3],
    act: Act,
    x: &[f32],
    out: &mut [f32],
) {
    let shape = Conv3d::dense(cin, cout, size, [3, 3, 3]);
    conv3d(shape, &x[..cin * vox(size)], k.w, Some(k.b), act, &mut out[..cout * vox(size)]);
}

/// ASPP-dw(c, [1, 2, 3]) on `level`: `out = R(x + sum_d pw2(dw2(R(pw1(dw1(x))))))`. `q0` is
/// its first [`crate::qtensor`] id ([`crate::qtensor::aspp`]).
///
/// # Shapes
/// `x`, `out`, the temporaries `[ta, tb]`: `c x size`.
pub fn aspp<O: Observer>(
    w: &Aspp<'_>,
    level: Volume,
    x: &[f32],
    out: &mut [f32],
    [ta, tb]: [&mut [f32]; 2],
    obs: &mut O,
    q0: u16,
) {
    let Volume { c, size } = level;
    let n = vox(size);
    let m = c * n;
    for (bi, br) in w.branch.iter().enumerate() {
        let qb = q0 + ka::BRANCH * bi as u16;
        let dwc = Conv3d::depthwise(c, size, bi + 1);
        conv3d(dwc, &x[..m], br[0].w, Some(br[0].b), Act::Identity, &mut ta[..m]);
        obs.tensor(qb + ka::DW1, &ta[..m]);
        pw(&br[1], c, c, n, Act::Relu, ta, tb);
        obs.tensor(qb + ka::PW1, &tb[..m]);
        conv3d(dwc, &tb[..m], br[2].w, Some(br[2].b), Act::Identity, &mut ta[..m]);
        obs.tensor(qb + ka::DW2, &ta[..m]);
        if bi == 0 {
            pw(&br[3], c, c, n, Act::Identity, ta, out);
            obs.tensor(qb + ka::PW2, &out[..m]);
        } else {
            pw(&br[3], c, c, n, Act::Identity, ta, tb);
            obs.tensor(qb + ka::PW2, &tb[..m]);
            add_inplace(&mut out[..m], &tb[..m]);
        }
    }
    for (o, &xv) in out[..m].iter_mut().zip(&x[..m]) {
        *o = (xv + *o).max(0.0);
    }
    obs.tensor(q0 + ka::SUM, &out[..m]);
}
