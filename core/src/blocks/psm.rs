//! Blocks 5 and 6: P-SMamba on the polar BEV grid (SPEC section 4) and the polar down.
//!
//! The spiral scan is the raster order of the `R x P` grid with r outer, which is the memory
//! order of a channel-first `C x R x P` map: position `t = r * P + p`.

use crate::observer::Observer;
use crate::ops::activation::{add_inplace, gelu_tanh, relu_inplace, silu, softplus};
use crate::ops::layer_norm::{layer_norm, layer_norm_inplace, layer_norm_vec, LayerNorm};
use crate::ops::pointwise::{linear, pointwise, Pointwise};
use crate::ops::polar::{polar_dw3x3, PolarDw3x3};
use crate::ops::Act;
use crate::qtensor::psm as q;
use crate::weights::{Conv, PsmBlock};

/// Scratch of one block, each at least the size noted (the pipeline passes the plan's buffers).
pub struct Scratch<'s> {
    /// `C x L`.
    pub t: &'s mut [f32],
    /// `D x L` each.
    pub a: &'s mut [f32],
    /// The gate `z`.
    pub z: &'s mut [f32],
    /// `u = SiLU(dw3x3(a))`.
    pub u: &'s mut [f32],
    /// The scan state h over the whole sequence.
    pub h: &'s mut [f32],
    /// `h'`, then `y`.
    pub y: &'s mut [f32],
    /// `C_t`, `L`.
    pub cc: &'s mut [f32],
}

fn dw(c: usize, rp: [usize; 2], dilation: usize, stride: usize) -> PolarDw3x3 {
    PolarDw3x3 { c, r: rp[0], p: rp[1], dilation, stride }
}

/// One P-SMamba block on `x` (`C x R x P`), in place; `base` is the block's first
/// [`crate::qtensor`] id.
pub fn block<O: Observer>(
    w: &PsmBlock<'_>,
    c: usize,
    rp: [usize; 2],
    x: &mut [f32],
    s: &mut Scratch<'_>,
    obs: &mut O,
    base: u16,
) {
    let l = rp[0] * rp[1];
    let d = 2 * c;
    let r = c.div_ceil(16);
    let cl = c * l;
    let dl = d * l;
    let t = &mut s.t[..cl];
    // x = x + dw3x3(x)
    polar_dw3x3(dw(c, rp, 1, 1), x, w.dw1.w, Some(w.dw1.b), Act::Identity, t);
    obs.tensor(base + q::DW1, t);
    add_inplace(x, t);
    obs.tensor(base + q::X1, x);
    // x = x + SSM(LN(x))
    layer_norm(LayerNorm { c, n: l }, x, w.ln1.gamma, w.ln1.beta, t);
    obs.tensor(base + q::LN1, t);
    let (a, z) = (&mut s.a[..dl], &mut s.z[..dl]);
    let (wa, wz) = w.ssm.in_proj.w.split_at(d * c);
    pointwise(Pointwise { cin: c, cout: d, n: l }, t, wa, None, Act::Identity, a);
    pointwise(Pointwise { cin: c, cout: d, n: l }, t, wz, None, Act::Identity, z);
    obs.tensor(base + q::A, a);
    let u = &mut s.u[..dl];
    polar_dw3x3(dw(d, rp, 1, 1), a, w.ssm.conv.w, Some(w.ssm.conv.b), Act::Identity, u);
    obs.tensor(base + q::CONV, u);
    for v in u.iter_mut() {
        *v = silu(*v);
    }
    obs.tensor(base + q::U, u);
    // The int8 pass computes `z` per position where its gate needs it: report it so.
    let mut zt = [0.0f32; 128];
    let zt = &mut zt[..d];
    for t in 0..l {
        for (v, row) in zt.iter_mut().zip(z.chunks_exact(l)) {
            *v = row[t];
        }
        obs.tensor(base + q::Z, zt);
    }
    let (h, cc) = (&mut s.h[..dl], &mut s.cc[..l]);
    scan(w, d, r, l, u, h, cc);
    // h' = sum_k dw_k(h), k = 1, 3, 5; `a` is free again and holds each term.
    let y = &mut s.y[..dl];
    polar_dw3x3(dw(d, rp, 1, 1), h, w.ssm.fuse[0], None, Act::Identity, y);
    for (k, dil) in [(1, 3), (2, 5)] {
        polar_dw3x3(dw(d, rp, dil, 1), h, w.ssm.fuse[k], None, Act::Identity, a);
        add_inplace(y, a);
    }
    // y = C_t h'_t + D u_t; LN(y) * SiLU(z); out_proj.
    for ((y_row, u_row), &dskip) in y.chunks_exact_mut(l).zip(u.chunks_exact(l)).zip(w.ssm.d) {
        for ((yv, &uv), &ct) in y_row.iter_mut().zip(u_row).zip(cc.iter()) {
            *yv = ct * *yv + dskip * uv;
        }
    }
    layer_norm_inplace(LayerNorm { c: d, n: l }, y, w.ssm.out_norm.gamma, w.ssm.out_norm.beta);
    for (yv, &zv) in y.iter_mut().zip(z.iter()) {
        *yv *= silu(zv);
    }
    obs.tensor(base + q::GATED, y);
    pointwise(Pointwise { cin: d, cout: c, n: l }, y, w.ssm.out_proj.w, None, Act::Identity, t);
    obs.tensor(base + q::OUT, t);
    add_inplace(x, t);
    obs.tensor(base + q::X2, x);
    // x = x + dw3x3(x)
    polar_dw3x3(dw(c, rp, 1, 1), x, w.dw2.w, Some(w.dw2.b), Act::Identity, t);
    obs.tensor(base + q::DW2, t);
    add_inplace(x, t);
    obs.tensor(base + q::X3, x);
    // x = x + MLP(LN(x)), per position.
    mlp(w, c, l, x, obs, base);
    obs.tensor(base + q::X4, x);
}

/// The selective scan (N = 1) with `x_proj`, `dt_proj` and softplus evaluated per position:
/// `h_t = exp(delta_t A) h_{t-1} + delta_t B_t u_t`; stores `h` and `C_t`.
fn scan(w: &PsmBlock<'_>, d: usize, r: usize, l: usize, u: &[f32], h: &mut [f32], cc: &mut [f32]) {
    let mut state = [0.0f32; 128];
    let mut ut = [0.0f32; 128];
    let mut a = [0.0f32; 128];
    let mut xdbc = [0.0f32; 8];
    let (state, ut, a) = (&mut state[..d], &mut ut[..d], &mut a[..d]);
    let xdbc = &mut xdbc[..r + 2];
    for (av, &al) in a.iter_mut().zip(w.ssm.a_log) {
        *av = -libm::expf(al);
    }
    for t in 0..l {
        for ch in 0..d {
            ut[ch] = u[ch * l + t];
        }
        linear(ut, w.ssm.x_proj.w, None, Act::Identity, xdbc);
        let (dr, bc) = xdbc.split_at(r);
        let (b, c) = (bc[0], bc[1]);
        cc[t] = c;
        for ch in 0..d {
            let mut acc = w.ssm.dt_b[ch];
            for (j, &drj) in dr.iter().enumerate() {
                acc += w.ssm.dt_w[ch * r + j] * drj;
            }
            let delta = softplus(acc);
            state[ch] = libm::expf(delta * a[ch]) * state[ch] + delta * b * ut[ch];
            h[ch * l + t] = state[ch];
        }
    }
}

fn mlp<O: Observer>(w: &PsmBlock<'_>, c: usize, l: usize, x: &mut [f32], obs: &mut O, base: u16) {
    let mut xv = [0.0f32; 32];
    let mut xn = [0.0f32; 32];
    let mut hid = [0.0f32; 128];
    let mut out = [0.0f32; 32];
    let (xv, xn, hid, out) = (&mut xv[..c], &mut xn[..c], &mut hid[..4 * c], &mut out[..c]);
    for t in 0..l {
        for ch in 0..c {
            xv[ch] = x[ch * l + t];
        }
        layer_norm_vec(xv, w.ln2.gamma, w.ln2.beta, xn);
        obs.tensor(base + q::LN2, xn);
        linear(xn, w.fc1.w, Some(w.fc1.b), Act::Identity, hid);
        obs.tensor(base + q::FC1, hid);
        for v in hid.iter_mut() {
            *v = gelu_tanh(*v);
        }
        obs.tensor(base + q::GELU, hid);
        linear(hid, w.fc2.w, Some(w.fc2.b), Act::Identity, out);
        obs.tensor(base + q::FC2, out);
        for ch in 0..c {
            x[ch * l + t] = xv[ch] + out[ch];
        }
    }
}

/// Block 6's polar down: `1x1 C->C R`, depthwise 3x3 stride 2 R, `1x1 C->2C`.
///
/// # Shapes
/// `x`: `C x R x P`; temporaries `[t1, t2]`: `C x R x P`, `C x R/2 x P/2`; `out`:
/// `2C x R/2 x P/2`.
pub fn polar_down<O: Observer>(
    w: &[Conv<'_>; 3],
    c: usize,
    rp: [usize; 2],
    x: &[f32],
    [t1, t2]: [&mut [f32]; 2],
    out: &mut [f32],
    obs: &mut O,
) {
    let l = rp[0] * rp[1];
    pointwise(Pointwise { cin: c, cout: c, n: l }, x, w[0].w, Some(w[0].b), Act::Relu, t1);
    obs.tensor(crate::qtensor::PDOWN, t1);
    polar_dw3x3(dw(c, rp, 1, 2), t1, w[1].w, Some(w[1].b), Act::Identity, t2);
    relu_inplace(t2);
    obs.tensor(crate::qtensor::PDOWN + 1, t2);
    let l2 = rp[0].div_ceil(2) * rp[1].div_ceil(2);
    let shape = Pointwise { cin: c, cout: 2 * c, n: l2 };
    pointwise(shape, t2, w[2].w, Some(w[2].b), Act::Identity, out);
    obs.tensor(crate::qtensor::PDOWN + 2, out);
}
