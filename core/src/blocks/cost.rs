//! Blocks 10 and 11: the distiller's last layer folded into the cosine cost (SPEC section 6):
//! `V . T~_l = h . m_l + t_b_l` and `|V|^2 = h^T G h + 2 g . h + |b|^2`, so no 512-d embedding
//! is formed.

use crate::vocab::Vocab;

/// `cost[l, i] = (h_i . m_l + t_b_l) / (max(|V_i|, 1e-8) max(|T~_l|, 1e-8))`, `|V_i|^2` clamped
/// at 0.
///
/// # Shapes
/// `h`: `hid x n` (the distiller's hidden); `cost`: `Nc x n`.
pub fn cost(v: &Vocab<'_>, hid: usize, h: &[f32], cost: &mut [f32]) {
    let n = h.len() / hid;
    let nc = v.len();
    let mut hv = [0.0f32; 64];
    let hv = &mut hv[..hid];
    for i in 0..n {
        for (k, x) in hv.iter_mut().enumerate() {
            *x = h[k * n + i];
        }
        let mut q = v.b_sq;
        for (r, &hr) in hv.iter().enumerate() {
            let mut gh = 0.0;
            for (c, &hc) in hv.iter().enumerate() {
                gh += v.gram[r * hid + c] * hc;
            }
            q += hr * gh + 2.0 * v.g[r] * hr;
        }
        let nv = libm::sqrtf(q.max(0.0)).max(1e-8);
        for l in 0..nc {
            let mut dot = v.t_b[l];
            for (k, &x) in hv.iter().enumerate() {
                dot += v.m[l * hid + k] * x;
            }
            cost[l * n + i] = dot / (nv * v.t_norm[l].max(1e-8));
        }
    }
}
