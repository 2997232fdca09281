//! Blocks 10 and 11: the distiller's last layer folded into the cosine cost (SPEC section 6):
//! `V . T~_l = h . m_l + t_b_l` and `|V|^2 = h^T G h + 2 g . h + |b|^2`, so no 512-d embedding
//! is formed.

use super::unet::pw;
use crate::observer::Observer;
use crate::ops::Act;
use crate::qtensor::DIST;
use crate::vocab::Vocab;
use crate::weights::Conv;

/// Block 10: the distiller's three hidden 1x1 R, `f3d -> hid -> hid -> hid`, over `n` voxels.
///
/// # Shapes
/// `v3d`: `f3d x n`; the outputs `[h1, h2, hid]`: `hid x n`.
pub fn distil<O: Observer>(
    w: &[Conv<'_>; 3],
    [f3d, hid]: [usize; 2],
    n: usize,
    v3d: &[f32],
    [h1, h2, out]: [&mut [f32]; 3],
    obs: &mut O,
) {
    pw(&w[0], f3d, hid, n, Act::Relu, v3d, h1);
    obs.tensor(DIST, h1);
    pw(&w[1], hid, hid, n, Act::Relu, h1, h2);
    obs.tensor(DIST + 1, h2);
    pw(&w[2], hid, hid, n, Act::Relu, h2, out);
    obs.tensor(DIST + 2, out);
}

/// `cost[l, i] = (h_i . m_l + t_b_l) / (max(|V_i|, 1e-8) max(|T~_l|, 1e-8))`, `|V_i|^2` clamped
/// at 0.
///
/// # Shapes
/// `h`: `hid x n` (the distiller's hidden); `cost`: `Nc x n`.
pub fn cost(v: &Vocab<'_>, hid: usize, h: &[f32], cost: &mut [f32]) {
    let n = h.len() / hid;
    let mut hv = [0.0f32; 64];
    let hv = &mut hv[..hid];
    for i in 0..n {
        for (k, x) in hv.iter_mut().enumerate() {
            *x = h[k * n + i];
        }
        cosine(v, hv, |l, c| cost[l * n + i] = c);
    }
}

/// The folded cosine cost of one voxel's hidden `hv` against every entry `l`, handed to
/// `emit(l, cost)` in entry order (f32; the int8 pass's island too).
pub(crate) fn cosine(v: &Vocab<'_>, hv: &[f32], mut emit: impl FnMut(usize, f32)) {
    let hid = hv.len();
    if hid == 0 {
        return;
    }
    let mut q = v.b_sq;
    for ((&hr, gram_r), &gr) in hv.iter().zip(v.gram.chunks_exact(hid)).zip(v.g) {
        let mut gh = 0.0;
        for (&gv, &hc) in gram_r.iter().zip(hv) {
            gh += gv * hc;
        }
        q += hr * gh + 2.0 * gr * hr;
    }
    let nv = libm::sqrtf(q.max(0.0)).max(1e-8);
    let entries = v.t_b.iter().zip(v.m.chunks_exact(hid)).zip(v.t_norm).take(v.len());
    for (l, ((&tb, m_l), &tn)) in entries.enumerate() {
        let mut dot = tb;
        for (&mk, &x) in m_l.iter().zip(hv) {
            dot += mk * x;
        }
        emit(l, dot / (nv * tn.max(1e-8)));
    }
}
