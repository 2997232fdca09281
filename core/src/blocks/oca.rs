//! Block 12: Occupancy Cost Aggregation (SPEC section 6), streamed one class at a time through
//! the embedding and the spatial aggregation, then class aggregation in place.

use super::unet::{aspp, conv333, pw};
use crate::ops::activation::elu_plus_one;
use crate::ops::layer_norm::layer_norm_vec;
use crate::ops::pointwise::linear;
use crate::ops::Act;
use crate::pipeline::Observer;
use crate::qtensor::{oca as q, OCA};
use crate::vocab::Vocab;
use crate::weights::Oca;

/// Guidance width of SPEC section 6.
pub const GUIDE: usize = 8;
/// Largest d_o this kernel is written for (the tiny preset has 8).
pub const MAX_D: usize = 8;
const MAX_NC: usize = 16;

/// Scratch of the OCA, each `d_o x n` unless noted.
pub struct Scratch<'s> {
    /// `(d_o + 8) x n`: the class embedding, then `gs`, so `[x; gs]` is one buffer.
    pub eg: &'s mut [f32],
    /// The fused features.
    pub f: &'s mut [f32],
    /// ASPP temporaries.
    pub ta: &'s mut [f32],
    /// See `ta`.
    pub tb: &'s mut [f32],
}

/// `p = softmax_l(head(aggregate(cost))_l + cost_l)`.
///
/// # Shapes
/// `v3d`: `F x size`; `cost`, `p`: `Nc x n`; `x`: `Nc x d_o x n` (n = voxels of `size`).
#[allow(clippy::too_many_arguments)]
pub fn oca<O: Observer>(
    w: &Oca<'_>,
    v: &Vocab<'_>,
    f3d: usize,
    d: usize,
    size: [usize; 3],
    v3d: &[f32],
    cost: &[f32],
    x: &mut [f32],
    p: &mut [f32],
    s: &mut Scratch<'_>,
    obs: &mut O,
) {
    let n = size[0] * size[1] * size[2];
    let nc = v.len();
    let dn = d * n;
    // gs = R(1x1(V3D -> 8)) into the second part of [x; gs].
    pw(&w.gs, f3d, GUIDE, n, Act::Relu, v3d, &mut s.eg[dn..]);
    obs.tensor(OCA + q::GS, &s.eg[dn..]);
    for l in 0..nc {
        conv333(&w.embed, 1, d, size, Act::Relu, &cost[l * n..(l + 1) * n], &mut s.eg[..dn]);
        obs.tensor(OCA + q::EMBED, &s.eg[..dn]);
        pw(&w.fuse, d + GUIDE, d, n, Act::Relu, s.eg, s.f);
        obs.tensor(OCA + q::FUSE, &s.f[..dn]);
        let xl = &mut x[l * dn..(l + 1) * dn];
        aspp(&w.aspp, d, size, &s.f[..dn], xl, s.ta, s.tb, obs, OCA + q::ASPP);
    }
    aggregate(w, v, d, n, x, obs);
    for l in 0..nc {
        let pl = &mut p[l * n..(l + 1) * n];
        conv333(&w.head, d, 1, size, Act::Identity, &x[l * dn..(l + 1) * dn], pl);
        obs.tensor(OCA + q::HEAD, pl);
    }
    for (pv, &cv) in p.iter_mut().zip(cost).take(nc * n) {
        *pv += cv;
    }
    softmax_classes(p, nc, n);
    obs.tensor(OCA + q::P, &p[..nc * n]);
}

/// Class aggregation at every voxel, tokens = the Nc classes, linear attention, in place.
fn aggregate<O: Observer>(
    w: &Oca<'_>,
    v: &Vocab<'_>,
    d: usize,
    n: usize,
    x: &mut [f32],
    obs: &mut O,
) {
    let nc = v.len();
    let dn = d * n;
    let mut tok = [[0.0f32; MAX_D]; MAX_NC];
    let mut q = [[0.0f32; MAX_D]; MAX_NC];
    let mut k = [[0.0f32; MAX_D]; MAX_NC];
    let mut val = [[0.0f32; MAX_D]; MAX_NC];
    let mut inp = [0.0f32; MAX_D + GUIDE];
    let mut xn = [0.0f32; MAX_D];
    let mut hid = [0.0f32; 2 * MAX_D];
    let mut out = [0.0f32; MAX_D];
    for i in 0..n {
        for l in 0..nc {
            for c in 0..d {
                tok[l][c] = x[l * dn + c * n + i];
            }
            layer_norm_vec(&tok[l][..d], w.ln1.gamma, w.ln1.beta, &mut xn[..d]);
            obs.tensor(OCA + q::LN1, &xn[..d]);
            inp[..d].copy_from_slice(&xn[..d]);
            inp[d..d + GUIDE].copy_from_slice(&v.guidance[l * GUIDE..(l + 1) * GUIDE]);
            linear(&inp[..d + GUIDE], w.q.w, Some(w.q.b), Act::Identity, &mut q[l][..d]);
            linear(&inp[..d + GUIDE], w.k.w, Some(w.k.b), Act::Identity, &mut k[l][..d]);
            linear(&xn[..d], w.v.w, Some(w.v.b), Act::Identity, &mut val[l][..d]);
            for c in 0..d {
                q[l][c] = elu_plus_one(q[l][c]);
                k[l][c] = elu_plus_one(k[l][c]);
            }
        }
        // S = sum_m phi(k_m) v_m^T, z = sum_m phi(k_m).
        let mut sm = [[0.0f32; MAX_D]; MAX_D];
        let mut z = [0.0f32; MAX_D];
        for m in 0..nc {
            for a in 0..d {
                z[a] += k[m][a];
                for b in 0..d {
                    sm[a][b] += k[m][a] * val[m][b];
                }
            }
        }
        for l in 0..nc {
            let mut den = 0.0;
            for a in 0..d {
                den += q[l][a] * z[a];
            }
            den += 1e-6;
            for b in 0..d {
                let mut num = 0.0;
                for a in 0..d {
                    num += q[l][a] * sm[a][b];
                }
                tok[l][b] += num / den;
            }
            obs.tensor(OCA + q::X1, &tok[l][..d]);
            // x = x + MLP(LN(x)): d_o -> 2 d_o R -> d_o.
            layer_norm_vec(&tok[l][..d], w.ln2.gamma, w.ln2.beta, &mut xn[..d]);
            obs.tensor(OCA + q::LN2, &xn[..d]);
            linear(&xn[..d], w.fc1.w, Some(w.fc1.b), Act::Relu, &mut hid[..2 * d]);
            obs.tensor(OCA + q::FC1, &hid[..2 * d]);
            linear(&hid[..2 * d], w.fc2.w, Some(w.fc2.b), Act::Identity, &mut out[..d]);
            obs.tensor(OCA + q::FC2, &out[..d]);
            for c in 0..d {
                out[c] += tok[l][c];
                x[l * dn + c * n + i] = out[c];
            }
            obs.tensor(OCA + q::X2, &out[..d]);
        }
    }
}

/// Softmax over the class axis of `p` (`nc x n`) at every voxel.
fn softmax_classes(p: &mut [f32], nc: usize, n: usize) {
    for i in 0..n {
        let mut mx = f32::NEG_INFINITY;
        for l in 0..nc {
            mx = mx.max(p[l * n + i]);
        }
        let mut sum = 0.0;
        for l in 0..nc {
            let e = libm::expf(p[l * n + i] - mx);
            p[l * n + i] = e;
            sum += e;
        }
        for l in 0..nc {
            p[l * n + i] /= sum;
        }
    }
}
