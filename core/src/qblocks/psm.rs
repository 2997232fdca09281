//! Blocks 5 and 6 in int8: P-SMamba on the polar grid (SPEC section 4) and the polar down.
//! LayerNorm, the selective scan, the state fusion and the gate are f32 islands on
//! dequantised values; everything else is int8.
//!
//! A block's tensors are `base + k` for `k` of [`crate::qtensor::psm`].

use super::unet::residual;
use super::{lut, QContext, QTensor};
use crate::error::Error;
use crate::observer::Observer;
use crate::ops::activation::{silu, softplus};
use crate::ops::layer_norm::{layer_norm_vec, LayerNorm};
use crate::ops::pointwise::Pointwise;
use crate::ops::polar::PolarDw3x3;
use crate::qops::elementwise::{add_q, lut_q_inplace};
use crate::qops::pointwise::{linear_q, linear_requant_q, pointwise_q};
use crate::qops::polar::polar_dw3x3_q;
use crate::qops::{QParams, Requant};
use crate::qtensor as qt;
use crate::qtensor::psm as k;
use crate::span::Span;
use crate::weights::{Int8, Norm, PsmBlockT, QConv};

type PsmBlock<'a> = PsmBlockT<'a, Int8>;

/// Scratch of one block (the plan's buffers): `t` is `C x L`, `a`, `z`, `u` and `h` are
/// `D x L` (D = 2C), `cc` is `L`.
pub struct Scratch<'s> {
    /// The residual branches' outputs.
    pub t: &'s mut [i8],
    /// `a` of `in_proj`, then the gated `y`.
    pub a: &'s mut [i8],
    /// The gate `z`.
    pub z: &'s mut [i8],
    /// `u = SiLU(dw3x3(a))`.
    pub u: &'s mut [i8],
    /// The scan state over the whole sequence (f32).
    pub h: &'s mut [f32],
    /// `C_t` per position (f32).
    pub cc: &'s mut [f32],
}

/// `C` channels over the `R x P` polar grid.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Polar {
    /// Channels.
    pub c: usize,
    /// Rings R and azimuth bins P.
    pub rp: [usize; 2],
}

impl Polar {
    const fn positions(&self) -> usize {
        self.rp[0] * self.rp[1]
    }
    /// The stride-1 depthwise 3x3 over `c` channels of this grid.
    const fn dw(&self, c: usize, dilation: usize) -> PolarDw3x3 {
        PolarDw3x3 { c, r: self.rp[0], p: self.rp[1], dilation, stride: 1 }
    }
}

/// A polar depthwise 3x3 layer of `k` writing tensor `out_id`.
fn dw3x3<O: Observer>(
    cx: &QContext<'_, '_, O>,
    k: &QConv<'_>,
    (shape, relu): (PolarDw3x3, bool),
    x: QTensor<'_>,
    out: &mut [i8],
    out_id: u16,
) {
    let rq = cx.requant(k, out_id, relu);
    polar_dw3x3_q(shape, x.data, cx.zero(x.id), k.w, k.bias, rq, out);
}

/// One P-SMamba block on `x` (`C x R x P`, quantised as `x_id`), in place; on return `x` is
/// quantised as `base + X4`.
///
/// # Errors
/// [`Error::Internal`] for scratch or weights the plan and the blob's parse rule out.
pub fn block<O: Observer>(
    cx: &mut QContext<'_, '_, O>,
    w: &PsmBlock<'_>,
    g: Polar,
    x: &mut [i8],
    x_id: u16,
    base: u16,
    s: &mut Scratch<'_>,
) -> Result<(), Error> {
    let l = g.positions();
    let (c, d) = (g.c, 2 * g.c);
    if l == 0 || g.rp[1] == 0 || c == 0 {
        return Err(Error::Internal);
    }
    let t = s.t.head_mut(c * l)?;
    // x = x + dw3x3(x)
    dw3x3(cx, &w.dw1, (g.dw(c, 1), false), QTensor { data: x, id: x_id }, t, base + k::DW1);
    cx.report(base + k::DW1, t);
    residual(cx, (x, x_id), QTensor { data: t, id: base + k::DW1 }, (base + k::X1, false));
    // LN (f32) per position, quantised.
    let (qx1, qln1) = (cx.params(base + k::X1), cx.params(base + k::LN1));
    layer_norm_q((x, qx1), &w.ln1, LayerNorm { c, n: l }, t, qln1);
    cx.report(base + k::LN1, t);
    let (a, z, u) = (s.a.head_mut(d * l)?, s.z.head_mut(d * l)?, s.u.head_mut(d * l)?);
    in_proj(cx, w, g, QTensor { data: t, id: base + k::LN1 }, [&mut *a, &mut *z], base)?;
    // u = SiLU(dw3x3(a))
    let cv = &w.ssm.conv;
    dw3x3(cx, cv, (g.dw(d, 1), false), QTensor { data: a, id: base + k::A }, u, base + k::CONV);
    cx.report(base + k::A, a);
    cx.report(base + k::Z, z);
    cx.report(base + k::CONV, u);
    lut_q_inplace(lut(w.ssm.silu)?, u);
    cx.report(base + k::U, u);
    let (h, cc) = (s.h.head_mut(d * l)?, s.cc.head_mut(l)?);
    let u = QTensor { data: u, id: base + k::U };
    scan(cx, w, g, u, [&mut *h, &mut *cc])?;
    // y_t = C_t h'_t + D u_t, LN(y) * SiLU(z), quantised over `a` (dead by now).
    gate(cx, w, g, (h, cc), u, (z, base + k::Z), (a, base + k::GATED))?;
    let op = &w.ssm.out_proj;
    let rq = cx.requant(op, base + k::OUT, false);
    let zg = cx.zero(base + k::GATED);
    pointwise_q(Pointwise { cin: d, cout: c, n: l }, a, zg, op.w, op.bias, rq, t);
    cx.report(base + k::GATED, a);
    cx.report(base + k::OUT, t);
    let out = QTensor { data: t, id: base + k::OUT };
    residual(cx, (x, base + k::X1), out, (base + k::X2, false));
    // x = x + dw3x3(x)
    let x2 = QTensor { data: x, id: base + k::X2 };
    dw3x3(cx, &w.dw2, (g.dw(c, 1), false), x2, t, base + k::DW2);
    cx.report(base + k::DW2, t);
    let dw2 = QTensor { data: t, id: base + k::DW2 };
    residual(cx, (x, base + k::X2), dw2, (base + k::X3, false));
    // x = x + MLP(LN(x)), per position.
    mlp(cx, w, g, x, base)?;
    cx.report(base + k::X4, x);
    Ok(())
}

/// `in_proj`: rows `[a; z]` of one 1x1, each with its own output quantisation.
fn in_proj<O: Observer>(
    cx: &QContext<'_, '_, O>,
    w: &PsmBlock<'_>,
    g: Polar,
    x: QTensor<'_>,
    [a, z]: [&mut [i8]; 2],
    base: u16,
) -> Result<(), Error> {
    let (c, d) = (g.c, 2 * g.c);
    let ip = &w.ssm.in_proj;
    let (wa, wz) = ip.w.split_at_checked(d * c).ok_or(Error::Internal)?;
    let (ba, bz) = ip.bias.split_at_checked(d).ok_or(Error::Internal)?;
    let (ra, rz) = ip.rq.split_at_checked(2 * d).ok_or(Error::Internal)?;
    let shape = Pointwise { cin: c, cout: d, n: g.positions() };
    let zx = cx.zero(x.id);
    let rq_a = Requant { mult: ra, zero: cx.zero(base + k::A), relu: false };
    pointwise_q(shape, x.data, zx, wa, ba, rq_a, a);
    let rq_z = Requant { mult: rz, zero: cx.zero(base + k::Z), relu: false };
    pointwise_q(shape, x.data, zx, wz, bz, rq_z, z);
    Ok(())
}

/// The selective scan (N = 1, f32 island): per position, `x_proj`'s accumulators dequantised
/// to `[dt; B; C]`, `dt_proj` and softplus, then `h_t = exp(delta_t A) h_{t-1} + delta_t B_t
/// u_t`; stores `h` (`D x L`) and `C_t` (`L`).
fn scan<O: Observer>(
    cx: &QContext<'_, '_, O>,
    w: &PsmBlock<'_>,
    g: Polar,
    u: QTensor<'_>,
    [h, cc]: [&mut [f32]; 2],
) -> Result<(), Error> {
    let (l, d, r) = (g.positions(), 2 * g.c, g.c.div_ceil(16));
    if l == 0 || r == 0 {
        return Err(Error::Internal);
    }
    let qu = cx.params(u.id);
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
        for (o, row) in ut.iter_mut().zip(u.data.chunks_exact(l)) {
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
    Ok(())
}

/// The state fusion `h' = sum_k dw_k(h)` (dilations 1, 3, 5), `y_t = C_t h'_t + D u_t`, then
/// `LN(y) * SiLU(z)` quantised into `out` (f32 island, one position at a time).
fn gate<O: Observer>(
    cx: &QContext<'_, '_, O>,
    w: &PsmBlock<'_>,
    g: Polar,
    (h, cc): (&[f32], &[f32]),
    u: QTensor<'_>,
    (z, z_id): (&[i8], u16),
    (out, out_id): (&mut [i8], u16),
) -> Result<(), Error> {
    let (l, d, rp) = (g.positions(), 2 * g.c, g.rp);
    if l == 0 || rp[1] == 0 {
        return Err(Error::Internal);
    }
    let (qu, qz, qg) = (cx.params(u.id), cx.params(z_id), cx.params(out_id));
    let mut y = [0.0f32; 128];
    let mut yn = [0.0f32; 128];
    let (y, yn) = (y.head_mut(d)?, yn.head_mut(d)?);
    let (rr, pp) = (rp[0] as isize, rp[1] as isize);
    let [f1, f3, f5] = w.ssm.fuse;
    for (tt, &ct) in cc.iter().enumerate() {
        let (ri, pi) = ((tt / rp[1]) as isize, (tt % rp[1]) as isize);
        let per_ch = y.iter_mut().zip(h.chunks_exact(l)).zip(u.data.chunks_exact(l)).zip(w.ssm.d);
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
        for ((&v, zc), oc) in yn.iter().zip(z.chunks_exact(l)).zip(out.chunks_exact_mut(l)) {
            if let (Some(&zv), Some(o)) = (zc.get(tt), oc.get_mut(tt)) {
                *o = qg.quantize(v * silu(qz.dequantize(zv)));
            }
        }
    }
    Ok(())
}

/// `x = x + MLP(LN2(x))` per position (LN an f32 island, fc1, GELU as a table, fc2 int8), in
/// place: `x` from `base + X3` to `base + X4`.
fn mlp<O: Observer>(
    cx: &mut QContext<'_, '_, O>,
    w: &PsmBlock<'_>,
    g: Polar,
    x: &mut [i8],
    base: u16,
) -> Result<(), Error> {
    let (c, l) = (g.c, g.positions());
    if l == 0 {
        return Err(Error::Internal);
    }
    let (qx3, qln, qx4) =
        (cx.params(base + k::X3), cx.params(base + k::LN2), cx.params(base + k::X4));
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
    let (rq1, rq2) =
        (cx.requant(&w.fc1, base + k::FC1, false), cx.requant(&w.fc2, base + k::FC2, false));
    let (x3_in, fc2_in) =
        (cx.rescale(base + k::X3, base + k::X4), cx.rescale(base + k::FC2, base + k::X4));
    for tt in 0..l {
        for ((o, v), row) in xq.iter_mut().zip(xv.iter_mut()).zip(x.chunks_exact(l)) {
            *o = row.get(tt).copied().unwrap_or(0);
            *v = qx3.dequantize(*o);
        }
        layer_norm_vec(xv, w.ln2.gamma, w.ln2.beta, xn);
        qln.quantize_slice(xn, xnq);
        linear_requant_q(xnq, qln.zero, w.fc1.w, w.fc1.bias, rq1, hid);
        cx.report(base + k::FC1, hid);
        lut_q_inplace(gelu, hid);
        cx.report(base + k::GELU, hid);
        linear_requant_q(hid, cx.zero(base + k::GELU), w.fc2.w, w.fc2.bias, rq2, out);
        let ins = [x3_in.of(xq), fc2_in.of(out)];
        cx.report(base + k::LN2, xnq);
        cx.report(base + k::FC2, out);
        add_q(&ins, qx4.zero, false, res);
        for (row, &v) in x.chunks_exact_mut(l).zip(res.iter()) {
            if let Some(o) = row.get_mut(tt) {
                *o = v;
            }
        }
    }
    Ok(())
}

/// LayerNorm over channels at every position: dequantise, normalise in f32, quantise.
fn layer_norm_q(
    (x, qx): (&[i8], QParams),
    norm: &Norm<'_>,
    shape: LayerNorm,
    out: &mut [i8],
    qy: QParams,
) {
    let LayerNorm { c, n: l } = shape;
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
        layer_norm_vec(v, norm.gamma, norm.beta, n);
        for (&nc, row) in n.iter().zip(out.chunks_exact_mut(l)) {
            if let Some(o) = row.get_mut(t) {
                *o = qy.quantize(nc);
            }
        }
    }
}

/// Block 6's polar down on stage 1's output `x` (`C x R x P`): `1x1 C->C R`, depthwise 3x3
/// stride 2 R, `1x1 C->2C` (tensors `PDOWN + 0..3`), through the temporaries `[t1, t2]`.
pub fn polar_down<O: Observer>(
    cx: &mut QContext<'_, '_, O>,
    w: &[QConv<'_>; 3],
    g: Polar,
    x: QTensor<'_>,
    [t1, t2]: [&mut [i8]; 2],
    out: &mut [i8],
) {
    let (c, [r, p]) = (g.c, g.rp);
    let [w0, w1, w2] = w;
    let (q0, q1, q2) = (qt::PDOWN, qt::PDOWN + 1, qt::PDOWN + 2);
    let rq0 = cx.requant(w0, q0, true);
    pointwise_q(
        Pointwise { cin: c, cout: c, n: r * p },
        x.data,
        cx.zero(x.id),
        w0.w,
        w0.bias,
        rq0,
        t1,
    );
    cx.report(q0, t1);
    let strided = PolarDw3x3 { c, r, p, dilation: 1, stride: 2 };
    dw3x3(cx, w1, (strided, true), QTensor { data: t1, id: q0 }, t2, q1);
    cx.report(q1, t2);
    let n2 = strided.out_r() * strided.out_p();
    let rq2 = cx.requant(w2, q2, false);
    pointwise_q(Pointwise { cin: c, cout: 2 * c, n: n2 }, t2, cx.zero(q1), w2.w, w2.bias, rq2, out);
    cx.report(q2, out);
}
