//! Block 8: the cube UNet (MonoScene's Bottleneck3D, SPEC section 3), and the 3D helpers the
//! head and OCA share (ASPP-dw, the transposed up conv).

use crate::ops::activation::{add_inplace, relu_inplace};
use crate::ops::conv3d::{conv3d, Conv3d};
use crate::ops::conv_transpose3d::{conv_transpose3d_x2, ConvTranspose3dX2};
use crate::ops::pointwise::{pointwise, Pointwise};
use crate::ops::pool_pointwise::{pool_pointwise, PoolAxes, PoolPointwise};
use crate::ops::Act;
use crate::weights::{Aspp, Bottleneck, Conv, Down};

const fn vox(s: [usize; 3]) -> usize {
    s[0] * s[1] * s[2]
}

/// 1x1 over a volume.
pub fn pw(k: &Conv<'_>, cin: usize, cout: usize, n: usize, act: Act, x: &[f32], out: &mut [f32]) {
    pointwise(Pointwise { cin, cout, n }, &x[..cin * n], k.w, Some(k.b), act, &mut out[..cout * n]);
}

/// An axis conv (kernel 3 along `axis`) with dilation and stride along that axis.
#[allow(clippy::too_many_arguments)] // geometry (c, size, axis, dilation, stride) + weights + in/out
fn axis_conv(
    k: &Conv<'_>,
    c: usize,
    size: [usize; 3],
    axis: usize,
    d: usize,
    stride: usize,
    x: &[f32],
    out: &mut [f32],
) -> [usize; 3] {
    let mut kernel = [1; 3];
    let mut st = [1; 3];
    let mut dil = [1; 3];
    kernel[axis] = 3;
    st[axis] = stride;
    dil[axis] = d;
    let shape = Conv3d { cin: c, cout: c, groups: 1, size, kernel, stride: st, dilation: dil };
    let o = shape.out_size();
    conv3d(shape, &x[..c * vox(size)], k.w, Some(k.b), Act::Identity, &mut out[..c * vox(o)]);
    o
}

fn relu_copy(x: &[f32], out: &mut [f32]) {
    for (o, &v) in out.iter_mut().zip(x) {
        *o = v.max(0.0);
    }
}

/// Bottleneck3D(c, d), stride 1: `out = R(conv5(R(o4)) + x)`.
///
/// # Shapes
/// `x`, `out`: `c x size`; `bn`: at least 5 buffers of `c/4 x size`.
pub fn bottleneck(
    w: &Bottleneck<'_>,
    c: usize,
    size: [usize; 3],
    d: usize,
    x: &[f32],
    out: &mut [f32],
    bn: &mut [&mut [f32]; 8],
) {
    let q = c / 4;
    let n = vox(size);
    let m = q * n;
    let [o1, o2, o3, o4, t, ..] = bn;
    pw(&w.conv1, c, q, n, Act::Relu, x, o1);
    axis_conv(&w.conv_z, q, size, 2, d, 1, o1, o2);
    relu_copy(&o2[..m], &mut t[..m]);
    axis_conv(&w.conv_y, q, size, 1, d, 1, t, o3);
    add_inplace(&mut o3[..m], &o2[..m]);
    relu_copy(&o3[..m], &mut t[..m]);
    axis_conv(&w.conv_x, q, size, 0, d, 1, t, o4);
    add_inplace(&mut o4[..m], &o2[..m]);
    add_inplace(&mut o4[..m], &o3[..m]);
    relu_inplace(&mut o4[..m]);
    pw(&w.conv5, q, c, n, Act::Identity, o4, out);
    add_inplace(&mut out[..c * n], &x[..c * n]);
    relu_inplace(&mut out[..c * n]);
}

/// Process: three bottlenecks with dilations 1, 2, 3, `x -> ping -> pong -> ping`.
pub fn process(
    w: &[Bottleneck<'_>; 3],
    c: usize,
    size: [usize; 3],
    x: &[f32],
    ping: &mut [f32],
    pong: &mut [f32],
    bn: &mut [&mut [f32]; 8],
) {
    bottleneck(&w[0], c, size, 1, x, ping, bn);
    bottleneck(&w[1], c, size, 2, ping, pong, bn);
    bottleneck(&w[2], c, size, 3, pong, ping, bn);
}

fn pool(
    k: &Conv<'_>,
    cin: usize,
    cout: usize,
    size: [usize; 3],
    axes: PoolAxes,
    x: &[f32],
    out: &mut [f32],
) -> [usize; 3] {
    let shape = PoolPointwise { cin, cout, size, axes };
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

/// Down(c -> 2c): the strided Bottleneck3D with its AvgPool shortcuts as 2-tap (8-tap) convs.
///
/// # Shapes
/// `x`: `c x size`; `out`: `2c x size/2`; `bn`: 8 buffers of at least `c/4 x size`.
pub fn down(
    w: &Down<'_>,
    c: usize,
    size: [usize; 3],
    x: &[f32],
    out: &mut [f32],
    bn: &mut [&mut [f32]; 8],
) {
    let q = c / 4;
    let n = vox(size);
    let [o1, o2, s2, t, o3, s3, s4, o4] = bn;
    pw(&w.conv1, c, q, n, Act::Relu, x, o1);
    let sz2 = axis_conv(&w.conv_z, q, size, 2, 1, 2, o1, o2);
    let sz3 = pool(&w.sc2, q, q, sz2, PoolAxes::Y, o2, s2);
    let m2 = q * vox(sz2);
    relu_copy(&o2[..m2], &mut t[..m2]);
    axis_conv(&w.conv_y, q, sz2, 1, 1, 2, t, o3);
    let m3 = q * vox(sz3);
    add_inplace(&mut o3[..m3], &s2[..m3]);
    let sz4 = pool(&w.sc3, q, q, sz3, PoolAxes::X, s2, s3);
    pool(&w.sc4, q, q, sz3, PoolAxes::X, o3, s4);
    relu_copy(&o3[..m3], &mut t[..m3]);
    axis_conv(&w.conv_x, q, sz3, 0, 1, 2, t, o4);
    let m4 = q * vox(sz4);
    add_inplace(&mut o4[..m4], &s3[..m4]);
    add_inplace(&mut o4[..m4], &s4[..m4]);
    relu_inplace(&mut o4[..m4]);
    let n4 = vox(sz4);
    pw(&w.conv5, q, 2 * c, n4, Act::Identity, o4, out);
    // The residual: AvgPool3d(2) then the 1x1, into o1 (free by now).
    pool(&w.sc_res, c, 2 * c, size, PoolAxes::Xyz, x, o1);
    add_inplace(&mut out[..2 * c * n4], &o1[..2 * c * n4]);
    relu_inplace(&mut out[..2 * c * n4]);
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

/// ASPP-dw(c, [1, 2, 3]): `out = R(x + sum_d pw2(dw2(R(pw1(dw1(x))))))`.
///
/// # Shapes
/// `x`, `out`, `ta`, `tb`: `c x size`.
pub fn aspp(
    w: &Aspp<'_>,
    c: usize,
    size: [usize; 3],
    x: &[f32],
    out: &mut [f32],
    ta: &mut [f32],
    tb: &mut [f32],
) {
    let n = vox(size);
    let m = c * n;
    for (bi, br) in w.branch.iter().enumerate() {
        let d = bi + 1;
        let dwc = Conv3d {
            cin: c,
            cout: c,
            groups: c,
            size,
            kernel: [3; 3],
            stride: [1; 3],
            dilation: [d; 3],
        };
        conv3d(dwc, &x[..m], br[0].w, Some(br[0].b), Act::Identity, &mut ta[..m]);
        pw(&br[1], c, c, n, Act::Relu, ta, tb);
        conv3d(dwc, &tb[..m], br[2].w, Some(br[2].b), Act::Identity, &mut ta[..m]);
        if bi == 0 {
            pw(&br[3], c, c, n, Act::Identity, ta, out);
        } else {
            pw(&br[3], c, c, n, Act::Identity, ta, tb);
            add_inplace(&mut out[..m], &tb[..m]);
        }
    }
    for (o, &xv) in out[..m].iter_mut().zip(&x[..m]) {
        *o = (xv + *o).max(0.0);
    }
}
