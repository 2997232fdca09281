//! Block 12 in int8: OCA (SPEC section 6), streamed one class at a time through the embedding
//! and the spatial aggregation; the class aggregation's attention and the softmax are f32
//! islands (the f32 block's `KvSums` and `softmax`).
//!
//! Tensors are `OCA + k` for `k` of [`crate::qtensor::oca`], one quantisation for all classes.

use super::unet::{aspp, conv3d, pw};
use super::{QContext, QTensor};
use crate::blocks::oca::{softmax, KvSums, GUIDE, MAX_D, MAX_NC};
use crate::error::Error;
use crate::observer::Observer;
use crate::ops::activation::elu_plus_one;
use crate::ops::conv3d::Conv3d;
use crate::ops::layer_norm::layer_norm_vec;
use crate::ops::pointwise::Pointwise;
use crate::qops::elementwise::add_q;
use crate::qops::pointwise::{linear_q, linear_requant_q};
use crate::qtensor::{self as qt, oca as k};
use crate::schedule::{vox, Volume};
use crate::span::Span;
use crate::vocab::Vocab;
use crate::weights::{Int8, OcaT};

type Oca<'a> = OcaT<'a, Int8>;

/// The OCA's buffers (the scratch each `d_o x n` unless noted).
pub struct Buffers<'b> {
    /// `Nc x n`: the cost volume (tensor [`qt::COST`]).
    pub cost: &'b [i8],
    /// `(d_o + 8) x n`: the class embedding, then `gs` (written by the distiller phase).
    pub eg: &'b mut [i8],
    /// The fused features.
    pub f: &'b mut [i8],
    /// The ASPP's three temporaries.
    pub temps: [&'b mut [i8]; 3],
    /// `Nc x d_o x n`: the aggregated cost.
    pub x: &'b mut [i8],
    /// `Nc x n`: the output `p`.
    pub p: &'b mut [i8],
}

/// OCA's guidance `gs = R(1x1(V3D -> 8))` into `eg`'s second part (after `d_o x n`).
///
/// # Errors
/// [`Error::Internal`] for buffers shorter than the plan's.
pub fn guidance<O: Observer>(
    cx: &mut QContext<'_, '_, O>,
    w: &Oca<'_>,
    (f3d, d, n): (usize, usize, usize),
    v3d: QTensor<'_>,
    eg: &mut [i8],
) -> Result<(), Error> {
    let gs = eg.get_mut(d * n..).ok_or(Error::Internal)?;
    let id = qt::OCA + k::GS;
    pw(cx, &w.gs, (Pointwise { cin: f3d, cout: GUIDE, n }, true), v3d, (&mut *gs, id))?;
    cx.report(id, gs);
    Ok(())
}

/// `p = softmax_l(head(aggregate(cost))_l + cost_l)` over the `size` cube, `d` (d_o) channels
/// per class.
///
/// # Errors
/// [`Error::Internal`] for a vocabulary, width or buffers the plan rules out.
pub fn oca<O: Observer>(
    cx: &mut QContext<'_, '_, O>,
    w: &Oca<'_>,
    v: &Vocab<'_>,
    level: Volume,
    b: Buffers<'_>,
) -> Result<(), Error> {
    let Buffers { cost, eg, f, temps: [ta, tb, tc], x, p } = b;
    let o = |id: u16| qt::OCA + id;
    let Volume { c: d, size } = level;
    let n = vox(size);
    let (nc, dn) = (v.len(), d * n);
    if nc > MAX_NC || d > MAX_D || n == 0 {
        return Err(Error::Internal);
    }
    for l in 0..nc {
        let c_l = QTensor { data: cost.span(l * n, n)?, id: qt::COST };
        let embed = (Conv3d::dense(1, d, size, [3, 3, 3]), true);
        conv3d(cx, &w.embed, embed, c_l, (&mut *eg, o(k::EMBED)))?;
        cx.report(o(k::EMBED), eg.head(dn)?);
        let fuse = (Pointwise { cin: d + GUIDE, cout: d, n }, true);
        pw(cx, &w.fuse, fuse, QTensor { data: eg, id: o(k::EMBED) }, (&mut *f, o(k::FUSE)))?;
        cx.report(o(k::FUSE), f.head(dn)?);
        let xl = x.span_mut(l * dn, dn)?;
        let fl = QTensor { data: f.head(dn)?, id: o(k::FUSE) };
        aspp(cx, &w.aspp, level, fl, xl, [&mut *ta, &mut *tb, &mut *tc], o(k::ASPP))?;
    }
    aggregate(cx, w, v, (d, n), x)?;
    // Head per class, then softmax over classes of head + cost (f32 island).
    let head = (Conv3d::dense(d, 1, size, [3, 3, 3]), false);
    for l in 0..nc {
        let xl = QTensor { data: x.span(l * dn, dn)?, id: o(k::X2) };
        let pl = p.span_mut(l * n, n)?;
        conv3d(cx, &w.head, head, xl, (&mut *pl, o(k::HEAD)))?;
        cx.report(o(k::HEAD), pl);
    }
    let (qh, qc, qp) = (cx.params(o(k::HEAD)), cx.params(qt::COST), cx.params(o(k::P)));
    let mut s = [0.0f32; MAX_NC];
    let s = s.head_mut(nc)?;
    for i in 0..n {
        for (l, sl) in s.iter_mut().enumerate() {
            let at = |m: &[i8]| m.get(l * n + i).copied().unwrap_or(0);
            *sl = qh.dequantize(at(p)) + qc.dequantize(at(cost));
        }
        softmax(s);
        for (l, &sl) in s.iter().enumerate() {
            if let Some(po) = p.get_mut(l * n + i) {
                *po = qp.quantize(sl);
            }
        }
    }
    cx.report(o(k::P), p.head(nc * n)?);
    Ok(())
}

/// Class aggregation per voxel (tokens = the classes), in place in `x`: LN1, the q / k / v
/// projections (int8 accumulators dequantised), linear attention and the LN2 MLP; `x` goes
/// from the ASPP's sum to [`k::X2`].
fn aggregate<O: Observer>(
    cx: &mut QContext<'_, '_, O>,
    w: &Oca<'_>,
    v: &Vocab<'_>,
    (d, n): (usize, usize),
    x: &mut [i8],
) -> Result<(), Error> {
    let o = |id: u16| qt::OCA + id;
    let (nc, dn) = (v.len(), d * n);
    let (qx, qln1, qx1, qln2, qx2) = (
        cx.params(o(k::ASPP + qt::aspp::SUM)),
        cx.params(o(k::LN1)),
        cx.params(o(k::X1)),
        cx.params(o(k::LN2)),
        cx.params(o(k::X2)),
    );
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
    let cin_qk = d + GUIDE;
    let (rq1, rq2) = (cx.requant(&w.fc1, o(k::FC1), true), cx.requant(&w.fc2, o(k::FC2), false));
    let (x1_in, fc2_in) = (cx.rescale(o(k::X1), o(k::X2)), cx.rescale(o(k::FC2), o(k::X2)));
    for i in 0..n {
        let rows = tok.iter_mut().zip(&mut qv).zip(&mut kv).zip(&mut vv).enumerate().take(nc);
        for (l, (((tok_l, qv_l), kv_l), vv_l)) in rows {
            let tok_l = tok_l.head_mut(d)?;
            for (tc, row) in tok_l.iter_mut().zip(x.span(l * dn, dn)?.chunks_exact(n)) {
                *tc = qx.dequantize(row.get(i).copied().unwrap_or(0));
            }
            layer_norm_vec(tok_l, w.ln1.gamma, w.ln1.beta, xn);
            qln1.quantize_slice(xn, xnq);
            cx.report(o(k::LN1), xnq);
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
        let sums = KvSums::of(kv.head(nc)?, vv.head(nc)?, d);
        for (l, (tok_l, qv_l)) in tok.iter_mut().zip(&qv).enumerate().take(nc) {
            let tok_l = tok_l.head_mut(d)?;
            sums.attend(qv_l, d, tok_l);
            qx1.quantize_slice(tok_l, x1q);
            cx.report(o(k::X1), x1q);
            for (tc, &xq) in tok_l.iter_mut().zip(x1q.iter()) {
                *tc = qx1.dequantize(xq);
            }
            layer_norm_vec(tok_l, w.ln2.gamma, w.ln2.beta, xn);
            qln2.quantize_slice(xn, xnq);
            cx.report(o(k::LN2), xnq);
            linear_requant_q(xnq, qln2.zero, w.fc1.w, w.fc1.bias, rq1, hid);
            cx.report(o(k::FC1), hid);
            linear_requant_q(hid, cx.zero(o(k::FC1)), w.fc2.w, w.fc2.bias, rq2, f2);
            cx.report(o(k::FC2), f2);
            let ins = [x1_in.of(x1q), fc2_in.of(f2)];
            add_q(&ins, qx2.zero, false, x2q);
            cx.report(o(k::X2), x2q);
            for (row, &xq) in x.span_mut(l * dn, dn)?.chunks_exact_mut(n).zip(x2q.iter()) {
                if let Some(xo) = row.get_mut(i) {
                    *xo = xq;
                }
            }
        }
    }
    Ok(())
}
