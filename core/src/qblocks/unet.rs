//! Block 8 in int8: the cube UNet (MonoScene's Bottleneck3D and Down, the transposed up
//! conv), and the 3D helpers the head and OCA share (ASPP-dw, the dense 3x3x3, the 1x1).
//!
//! Sums are one integer sum of their terms, each rescaled to the sum's quantisation, with
//! one rounding; a ReLU that only feeds one conv is fused into the sum before it.

use super::{QContext, QTensor};
use crate::error::Error;
use crate::observer::Observer;
use crate::ops::conv3d::Conv3d;
use crate::ops::conv_transpose3d::ConvTranspose3dX2;
use crate::ops::pointwise::Pointwise;
use crate::ops::pool_pointwise::{PoolAxes, PoolPointwise};
use crate::qops::add_ratio;
use crate::qops::conv3d::conv3d_q;
use crate::qops::conv_transpose3d::conv_transpose3d_x2_q;
use crate::qops::elementwise::{add_q, add_q_inplace};
use crate::qops::pointwise::pointwise_q;
use crate::qops::pool_pointwise::pool_pointwise_q;
use crate::qtensor::{aspp as ka, bottleneck as kb, down as kd};
use crate::schedule::{vox, Volume};
use crate::span::Span;
use crate::weights::{AsppT, BottleneckT, DownT, Int8, QConv};

type Aspp<'a> = AsppT<'a, Int8>;
type Bottleneck<'a> = BottleneckT<'a, Int8>;
type Down<'a> = DownT<'a, Int8>;

/// Where a layer writes: the buffer and the tensor id it is quantised as.
pub type QOut<'b> = (&'b mut [i8], u16);

/// A 1x1 (`relu` fused or not) over `shape.n` voxels.
///
/// # Errors
/// [`Error::Internal`] for buffers shorter than the shape.
pub fn pw<O: Observer>(
    cx: &QContext<'_, '_, O>,
    k: &QConv<'_>,
    (shape, relu): (Pointwise, bool),
    x: QTensor<'_>,
    (out, out_id): QOut<'_>,
) -> Result<(), Error> {
    let Pointwise { cin, cout, n } = shape;
    let rq = cx.requant(k, out_id, relu);
    let (x_q, out) = (x.data.head(cin * n)?, out.head_mut(cout * n)?);
    pointwise_q(shape, x_q, cx.zero(x.id), k.w, k.bias, rq, out);
    Ok(())
}

/// A 3D conv (`relu` fused or not); returns the output size.
///
/// # Errors
/// [`Error::Internal`] for buffers shorter than the shape.
pub fn conv3d<O: Observer>(
    cx: &QContext<'_, '_, O>,
    k: &QConv<'_>,
    (shape, relu): (Conv3d, bool),
    x: QTensor<'_>,
    (out, out_id): QOut<'_>,
) -> Result<[usize; 3], Error> {
    let o = shape.out_size();
    let rq = cx.requant(k, out_id, relu);
    let (x_q, out) =
        (x.data.head(shape.cin * vox(shape.size))?, out.head_mut(shape.cout * vox(o))?);
    conv3d_q(shape, x_q, cx.zero(x.id), k.w, k.bias, rq, out);
    Ok(o)
}

/// A pooled 1x1 (a MonoScene AvgPool shortcut); returns the output size.
fn pool<O: Observer>(
    cx: &QContext<'_, '_, O>,
    k: &QConv<'_>,
    shape: PoolPointwise,
    x: QTensor<'_>,
    (out, out_id): QOut<'_>,
) -> Result<[usize; 3], Error> {
    let o = shape.out_size();
    let rq = cx.requant(k, out_id, false);
    let x_q = x.data.head(shape.cin * vox(shape.size))?;
    let out = out.head_mut(shape.cout * vox(o))?;
    pool_pointwise_q(shape, x_q, cx.zero(x.id), k.w, k.bias, rq, out);
    Ok(o)
}

/// `out = R(ConvTranspose3d(k3, s2, p1, op1)(x))`: every axis doubles.
///
/// # Errors
/// [`Error::Internal`] for buffers shorter than the shape.
pub fn up<O: Observer>(
    cx: &mut QContext<'_, '_, O>,
    k: &QConv<'_>,
    shape: ConvTranspose3dX2,
    x: QTensor<'_>,
    (out, out_id): QOut<'_>,
) -> Result<(), Error> {
    let ConvTranspose3dX2 { cin, cout, size } = shape;
    let rq = cx.requant(k, out_id, true);
    let x_q = x.data.head(cin * vox(size))?;
    let out = out.head_mut(cout * vox(shape.out_size()))?;
    conv_transpose3d_x2_q(shape, x_q, cx.zero(x.id), k.w, k.bias, rq, out);
    cx.report(out_id, out);
    Ok(())
}

/// `x <- R?(x + t)` in place, the sum quantised as `out`.
pub fn residual<O: Observer>(
    cx: &mut QContext<'_, '_, O>,
    (x, x_id): QOut<'_>,
    t: QTensor<'_>,
    (out, relu): (u16, bool),
) {
    let ratio_x = add_ratio(cx.params(x_id).scale, cx.params(out).scale);
    add_q_inplace(x, cx.zero(x_id), ratio_x, &[cx.summand(t, out)], cx.zero(out), relu);
    cx.report(out, x);
}

/// `out = max(x, z)`: the ReLU of an int8 tensor of zero point `z`.
fn relu_copy(x: &[i8], z: i32, out: &mut [i8]) {
    let z = z.clamp(-128, 127) as i8;
    for (o, &v) in out.iter_mut().zip(x) {
        *o = v.max(z);
    }
}

/// Bottleneck3D(c, d), stride 1, on `level`: `out = R(conv5(R(o4)) + x)`, tensors
/// `q0 + k` for `k` of [`crate::qtensor::bottleneck`].
///
/// # Errors
/// [`Error::Internal`] for buffers shorter than the level.
pub fn bottleneck<O: Observer>(
    cx: &mut QContext<'_, '_, O>,
    (w, d): (&Bottleneck<'_>, usize),
    level: Volume,
    x: QTensor<'_>,
    out: &mut [i8],
    bn: &mut [&mut [i8]; 8],
    q0: u16,
) -> Result<(), Error> {
    let Volume { c, size } = level;
    let (q, n) = (c / 4, vox(size));
    let m = q * n;
    let id = |k: u16| q0 + k;
    let along = |axis| (Conv3d::along(q, size, axis, d, 1), false);
    let [o1, o2, o3, o4, t, ..] = bn;
    pw(cx, &w.conv1, (Pointwise { cin: c, cout: q, n }, true), x, (o1, id(kb::O1)))?;
    cx.report(id(kb::O1), o1.head(m)?);
    conv3d(cx, &w.conv_z, along(2), QTensor { data: o1, id: id(kb::O1) }, (o2, id(kb::O2)))?;
    cx.report(id(kb::O2), o2.head(m)?);
    relu_copy(o2.head(m)?, cx.zero(id(kb::O2)), t.head_mut(m)?);
    conv3d(cx, &w.conv_y, along(1), QTensor { data: t, id: id(kb::O2) }, (o4, id(kb::CONV_Y)))?;
    cx.report(id(kb::CONV_Y), o4.head(m)?);
    let sum = [
        cx.summand(QTensor { data: o4.head(m)?, id: id(kb::CONV_Y) }, id(kb::O3)),
        cx.summand(QTensor { data: o2.head(m)?, id: id(kb::O2) }, id(kb::O3)),
    ];
    add_q(&sum, cx.zero(id(kb::O3)), false, o3.head_mut(m)?);
    cx.report(id(kb::O3), o3.head(m)?);
    relu_copy(o3.head(m)?, cx.zero(id(kb::O3)), o1.head_mut(m)?);
    conv3d(cx, &w.conv_x, along(0), QTensor { data: o1, id: id(kb::O3) }, (o4, id(kb::CONV_X)))?;
    cx.report(id(kb::CONV_X), o4.head(m)?);
    // o4 = conv_x + o2 + o3; only R(o4) is read, so the ReLU is fused into the sum.
    let sum = [
        cx.summand(QTensor { data: o4.head(m)?, id: id(kb::CONV_X) }, id(kb::O4)),
        cx.summand(QTensor { data: o2.head(m)?, id: id(kb::O2) }, id(kb::O4)),
        cx.summand(QTensor { data: o3.head(m)?, id: id(kb::O3) }, id(kb::O4)),
    ];
    add_q(&sum, cx.zero(id(kb::O4)), true, t.head_mut(m)?);
    cx.report(id(kb::O4), t.head(m)?);
    let conv5 = (Pointwise { cin: q, cout: c, n }, false);
    pw(cx, &w.conv5, conv5, QTensor { data: t, id: id(kb::O4) }, (&mut *out, id(kb::CONV5)))?;
    cx.report(id(kb::CONV5), out.head(c * n)?);
    // out = R(conv5 + x), written over conv5's output.
    let x = QTensor { data: x.data.head(c * n)?, id: x.id };
    residual(cx, (out.head_mut(c * n)?, id(kb::CONV5)), x, (id(kb::OUT), true));
    Ok(())
}

/// Process: three bottlenecks with dilations 1, 2, 3, `x -> ping -> pong -> ping`; `q0` is
/// the first bottleneck's first id.
///
/// # Errors
/// As [`bottleneck`].
pub fn process<O: Observer>(
    cx: &mut QContext<'_, '_, O>,
    w: &[Bottleneck<'_>; 3],
    level: Volume,
    x: QTensor<'_>,
    [ping, pong]: [&mut [i8]; 2],
    bn: &mut [&mut [i8]; 8],
    q0: u16,
) -> Result<(), Error> {
    let k = kb::COUNT;
    let [w0, w1, w2] = w;
    bottleneck(cx, (w0, 1), level, x, ping, bn, q0)?;
    let y = QTensor { data: ping, id: q0 + kb::OUT };
    bottleneck(cx, (w1, 2), level, y, pong, bn, q0 + k)?;
    let y = QTensor { data: pong, id: q0 + k + kb::OUT };
    bottleneck(cx, (w2, 3), level, y, ping, bn, q0 + 2 * k)
}

/// Down(c -> 2c) of `level`, tensors `q0 + k` for `k` of [`crate::qtensor::down`]; the
/// result lands in `bn[7]`'s first `2c x size/8`.
///
/// # Errors
/// [`Error::Internal`] for buffers shorter than the level.
pub fn down<O: Observer>(
    cx: &mut QContext<'_, '_, O>,
    w: &Down<'_>,
    level: Volume,
    x: QTensor<'_>,
    bn: &mut [&mut [i8]; 8],
    q0: u16,
) -> Result<(), Error> {
    let Volume { c, size } = level;
    let (q, n) = (c / 4, vox(size));
    let id = |k: u16| q0 + k;
    let [o1, o2, s2, t, o3, s3, s4, o4] = bn;
    pw(cx, &w.conv1, (Pointwise { cin: c, cout: q, n }, true), x, (o1, id(kd::O1)))?;
    cx.report(id(kd::O1), o1.head(q * n)?);
    let conv_z = (Conv3d::along(q, size, 2, 1, 2), false);
    let sz2 =
        conv3d(cx, &w.conv_z, conv_z, QTensor { data: o1, id: id(kd::O1) }, (o2, id(kd::O2)))?;
    let m2 = q * vox(sz2);
    cx.report(id(kd::O2), o2.head(m2)?);
    let pool_y = PoolPointwise { cin: q, cout: q, size: sz2, axes: PoolAxes::Y };
    let sz3 = pool(cx, &w.sc2, pool_y, QTensor { data: o2, id: id(kd::O2) }, (s2, id(kd::S2)))?;
    let m3 = q * vox(sz3);
    cx.report(id(kd::S2), s2.head(m3)?);
    relu_copy(o2.head(m2)?, cx.zero(id(kd::O2)), t.head_mut(m2)?);
    let conv_y = (Conv3d::along(q, sz2, 1, 1, 2), false);
    conv3d(cx, &w.conv_y, conv_y, QTensor { data: t, id: id(kd::O2) }, (o3, id(kd::CONV_Y)))?;
    cx.report(id(kd::CONV_Y), o3.head(m3)?);
    let sum = [
        cx.summand(QTensor { data: o3.head(m3)?, id: id(kd::CONV_Y) }, id(kd::O3)),
        cx.summand(QTensor { data: s2.head(m3)?, id: id(kd::S2) }, id(kd::O3)),
    ];
    add_q(&sum, cx.zero(id(kd::O3)), false, t.head_mut(m3)?);
    o3.head_mut(m3)?.copy_from_slice(t.head(m3)?);
    cx.report(id(kd::O3), o3.head(m3)?);
    let pool_x = PoolPointwise { cin: q, cout: q, size: sz3, axes: PoolAxes::X };
    let sz4 = pool(cx, &w.sc3, pool_x, QTensor { data: s2, id: id(kd::S2) }, (s3, id(kd::S3)))?;
    let m4 = q * vox(sz4);
    cx.report(id(kd::S3), s3.head(m4)?);
    pool(cx, &w.sc4, pool_x, QTensor { data: o3, id: id(kd::O3) }, (s4, id(kd::S4)))?;
    cx.report(id(kd::S4), s4.head(m4)?);
    relu_copy(o3.head(m3)?, cx.zero(id(kd::O3)), t.head_mut(m3)?);
    let conv_x = (Conv3d::along(q, sz3, 0, 1, 2), false);
    conv3d(cx, &w.conv_x, conv_x, QTensor { data: t, id: id(kd::O3) }, (o2, id(kd::CONV_X)))?;
    cx.report(id(kd::CONV_X), o2.head(m4)?);
    // o4 = conv_x + s3 + s4, with the ReLU that follows fused.
    let sum = [
        cx.summand(QTensor { data: o2.head(m4)?, id: id(kd::CONV_X) }, id(kd::O4)),
        cx.summand(QTensor { data: s3.head(m4)?, id: id(kd::S3) }, id(kd::O4)),
        cx.summand(QTensor { data: s4.head(m4)?, id: id(kd::S4) }, id(kd::O4)),
    ];
    add_q(&sum, cx.zero(id(kd::O4)), true, t.head_mut(m4)?);
    cx.report(id(kd::O4), t.head(m4)?);
    let n4 = vox(sz4);
    let k = 2 * c * n4;
    // conv5 into s2, the residual into o1, their sum into o4 (bn[7]).
    let conv5 = (Pointwise { cin: q, cout: 2 * c, n: n4 }, false);
    pw(cx, &w.conv5, conv5, QTensor { data: t, id: id(kd::O4) }, (s2, id(kd::CONV5)))?;
    cx.report(id(kd::CONV5), s2.head(k)?);
    let pool_res = PoolPointwise { cin: c, cout: 2 * c, size, axes: PoolAxes::Xyz };
    pool(cx, &w.sc_res, pool_res, x, (o1, id(kd::RES)))?;
    cx.report(id(kd::RES), o1.head(k)?);
    let sum = [
        cx.summand(QTensor { data: s2.head(k)?, id: id(kd::CONV5) }, id(kd::OUT)),
        cx.summand(QTensor { data: o1.head(k)?, id: id(kd::RES) }, id(kd::OUT)),
    ];
    add_q(&sum, cx.zero(id(kd::OUT)), true, o4.head_mut(k)?);
    cx.report(id(kd::OUT), o4.head(k)?);
    Ok(())
}

/// ASPP-dw(c, [1, 2, 3]) on `level`: `out = R(x + sum of the three branches)` with one
/// rounding, tensors `q0 + k` for `k` of [`crate::qtensor::aspp`]. Branch results go to
/// `out`, `t3` and `t2`; `t1` and `t2` are each branch's scratch.
///
/// # Errors
/// [`Error::Internal`] for buffers shorter than the level.
pub fn aspp<O: Observer>(
    cx: &mut QContext<'_, '_, O>,
    w: &Aspp<'_>,
    level: Volume,
    x: QTensor<'_>,
    out: &mut [i8],
    [t1, t2, t3]: [&mut [i8]; 3],
    q0: u16,
) -> Result<(), Error> {
    let Volume { c, size } = level;
    let (n, m) = (vox(size), level.len());
    let pw_c = |relu| (Pointwise { cin: c, cout: c, n }, relu);
    for (bi, br) in w.branch.iter().enumerate() {
        let qb = q0 + ka::BRANCH * bi as u16;
        let dw = (Conv3d::depthwise(c, size, bi + 1), false);
        let [k0, k1, k2, k3] = br;
        conv3d(cx, k0, dw, x, (&mut *t1, qb + ka::DW1))?;
        cx.report(qb + ka::DW1, t1.head(m)?);
        pw(cx, k1, pw_c(true), QTensor { data: t1, id: qb + ka::DW1 }, (&mut *t2, qb + ka::PW1))?;
        cx.report(qb + ka::PW1, t2.head(m)?);
        conv3d(cx, k2, dw, QTensor { data: t2, id: qb + ka::PW1 }, (&mut *t1, qb + ka::DW2))?;
        cx.report(qb + ka::DW2, t1.head(m)?);
        let dst: &mut [i8] = match bi {
            0 => out,
            1 => t3,
            _ => t2,
        };
        pw(cx, k3, pw_c(false), QTensor { data: t1, id: qb + ka::DW2 }, (&mut *dst, qb + ka::PW2))?;
        cx.report(qb + ka::PW2, dst.head(m)?);
    }
    let b = |k: u16| q0 + ka::BRANCH * k + ka::PW2;
    let ratio_b0 = add_ratio(cx.params(b(0)).scale, cx.params(q0 + ka::SUM).scale);
    let others = [
        cx.summand(QTensor { data: x.data.head(m)?, id: x.id }, q0 + ka::SUM),
        cx.summand(QTensor { data: t3.head(m)?, id: b(1) }, q0 + ka::SUM),
        cx.summand(QTensor { data: t2.head(m)?, id: b(2) }, q0 + ka::SUM),
    ];
    let out = out.head_mut(m)?;
    add_q_inplace(out, cx.zero(b(0)), ratio_b0, &others, cx.zero(q0 + ka::SUM), true);
    cx.report(q0 + ka::SUM, out);
    Ok(())
}

/// The residual sum against its one-rounding formula and the f32 sum of the dequantised
/// tensors, `relu_copy` against `max`, and the 1x1 against a naive one.
#[cfg(test)]
mod tests {
    use super::*;
    use crate::qblocks::tests::{biases, multipliers, pairs, ratio, ref_output, Record, Table};
    use crate::qops::testutil::Rng;
    use std::vec;
    use std::vec::Vec;

    /// `x / 2^16` rounded to nearest, ties away from zero.
    fn round16(x: i64) -> i64 {
        let q = (x.abs() + (1 << 15)) >> 16;
        if x < 0 {
            -q
        } else {
            q
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn residual_is_one_rounding_of_the_sum() {
        let mut rng = Rng::new(801);
        let mut informative = 0;
        for case in 0..200 {
            // Ids 0 (x), 1 (t), 2 (the sum); the sum's range covers about both summands'.
            let (sx, st) = (rng.uniform(0.005, 0.05), rng.uniform(0.005, 0.05));
            let so = (sx + st) * rng.uniform(0.6, 1.2);
            let table = Table::new(&[(sx, rng.zero()), (st, rng.zero()), (so, rng.zero())]);
            let relu = rng.range(0, 2) == 0;
            let n = rng.range(1, 100);
            let (x0, t) = (rng.i8s(n), rng.i8s(n));
            let mut obs = Record::default();
            let mut cx = QContext::new(table.view(), &mut obs);
            let (px, pt, po) = (cx.params(0), cx.params(1), cx.params(2));
            let mut x = x0.clone();
            residual(&mut cx, (&mut x, 0), QTensor { data: &t, id: 1 }, (2, relu));
            let (ax, at) = (ratio(sx, so), ratio(st, so));
            let lo = if relu { i64::from(po.zero) } else { -128 };
            let mut seen = [false; 256];
            for i in 0..n {
                let dx = i64::from(x0[i]) - i64::from(px.zero);
                let dt = i64::from(t[i]) - i64::from(pt.zero);
                let want = (i64::from(po.zero) + round16(dx * ax + dt * at)).clamp(lo, 127);
                assert_eq!(i64::from(x[i]), want, "case {case}: index {i}");
                // Within one step of the f32 sum of the dequantised values, quantised.
                let mut r = px.dequantize(x0[i]) + pt.dequantize(t[i]);
                if relu {
                    r = r.max(0.0);
                }
                let f = po.quantize(r);
                assert!(
                    (i32::from(x[i]) - i32::from(f)).abs() <= 1,
                    "case {case}: {} vs {f}",
                    x[i]
                );
                seen[(i32::from(x[i]) + 128) as usize] = true;
            }
            informative += usize::from(seen.iter().filter(|&&s| s).count() >= 16);
            assert_eq!(obs.tensors, [(2, x.clone(), po)], "case {case}: reported as the sum");
        }
        assert!(informative >= 50, "{informative}");
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn relu_copy_is_the_max_with_the_zero_point() {
        let mut rng = Rng::new(802);
        for case in 0..100 {
            let n = rng.range(0, 50);
            let x = rng.i8s(n);
            let z = rng.zero();
            let mut got = vec![0x55; n];
            relu_copy(&x, z, &mut got);
            let want: Vec<i8> = x.iter().map(|&v| i32::from(v).max(z) as i8).collect();
            assert_eq!(got, want, "case {case}: zero point {z}");
        }
        // A zero point past int8 (never in a parsed table) clamps instead of wrapping.
        let mut out = [0i8; 3];
        relu_copy(&[-128, 0, 127], 300, &mut out);
        assert_eq!(out, [127; 3]);
        relu_copy(&[-128, 0, 127], -300, &mut out);
        assert_eq!(out, [-128, 0, 127]);
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn pw_matches_a_naive_1x1_on_the_tables_zero_points() {
        let mut rng = Rng::new(803);
        for case in 0..100 {
            let shape =
                Pointwise { cin: rng.range(1, 9), cout: rng.range(1, 6), n: rng.range(1, 30) };
            let Pointwise { cin, cout, n } = shape;
            let table = Table::random(&mut rng, 2);
            let relu = rng.range(0, 2) == 0;
            let k = rng.i8s(cout * cin);
            let bias = biases(&mut rng, cout, cin);
            let mult = multipliers(&mut rng, cout, cin);
            let rq = pairs(&mult);
            // Buffers longer than the shape: only the head is read and written.
            let x = rng.i8s(cin * n + 3);
            let mut got = vec![0x55; cout * n + 3];
            let mut obs = Record::default();
            let cx = QContext::new(table.view(), &mut obs);
            let (zx, zy) = (cx.zero(0), cx.zero(1));
            let layer = QConv { w: &k, bias: &bias, rq: &rq };
            pw(&cx, &layer, (shape, relu), QTensor { data: &x, id: 0 }, (&mut got, 1)).unwrap();
            for o in 0..cout {
                for j in 0..n {
                    let sum: i64 = (0..cin)
                        .map(|c| {
                            (i64::from(x[c * n + j]) - i64::from(zx)) * i64::from(k[o * cin + c])
                        })
                        .sum();
                    let want = ref_output(sum, bias[o], mult[o], zy, relu);
                    assert_eq!(got[o * n + j], want, "case {case}: {shape:?} o {o} j {j}");
                }
            }
            assert_eq!(got[cout * n..], [0x55; 3], "case {case}: wrote past the shape");
            // Buffers shorter than the shape are an error, not a panic.
            let short = pw(
                &cx,
                &layer,
                (shape, relu),
                QTensor { data: &x[..cin * n - 1], id: 0 },
                (&mut got, 1),
            );
            assert_eq!(short, Err(Error::Internal));
            let short = pw(
                &cx,
                &layer,
                (shape, relu),
                QTensor { data: &x, id: 0 },
                (&mut got[..cout * n - 1], 1),
            );
            assert_eq!(short, Err(Error::Internal));
        }
    }
}
