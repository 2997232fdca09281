//! Block 12: Occupancy Cost Aggregation (SPEC section 6), streamed one class at a time through
//! the embedding and the spatial aggregation, then class aggregation in place.

use super::unet::{aspp, conv333, pw};
use crate::observer::Observer;
use crate::ops::activation::elu_plus_one;
use crate::ops::layer_norm::layer_norm_vec;
use crate::ops::pointwise::linear;
use crate::ops::Act;
use crate::qtensor::{oca as q, OCA};
use crate::schedule::Volume;
use crate::vocab::Vocab;
use crate::weights::Oca;

/// Guidance width of SPEC section 6.
pub const GUIDE: usize = 8;
/// Largest d_o this kernel is written for (the tiny preset has 8).
pub const MAX_D: usize = 8;
/// Largest vocabulary this kernel is written for.
pub const MAX_NC: usize = 16;

/// The OCA's buffers: its inputs, outputs and scratch (the scratch each `d_o x n` unless
/// noted).
pub struct Buffers<'s> {
    /// `F x n`: the UNet's output.
    pub v3d: &'s [f32],
    /// `Nc x n`: the cost volume.
    pub cost: &'s [f32],
    /// `Nc x d_o x n`: the aggregated cost.
    pub x: &'s mut [f32],
    /// `Nc x n`: the output, `p`.
    pub p: &'s mut [f32],
    /// `(d_o + 8) x n`: the class embedding, then `gs`, so `[x; gs]` is one buffer.
    pub eg: &'s mut [f32],
    /// The fused features.
    pub f: &'s mut [f32],
    /// ASPP temporaries.
    pub ta: &'s mut [f32],
    /// See `ta`.
    pub tb: &'s mut [f32],
}

/// `p = softmax_l(head(aggregate(cost))_l + cost_l)`, with `d` (d_o) channels per class over
/// the `size` cube (n voxels) of V3D's `f3d` channels.
///
/// # Shapes
/// As [`Buffers`].
pub fn oca<O: Observer>(
    w: &Oca<'_>,
    v: &Vocab<'_>,
    [f3d, d]: [usize; 2],
    size: [usize; 3],
    b: Buffers<'_>,
    obs: &mut O,
) {
    let Buffers { v3d, cost, x, p, eg, f, ta, tb } = b;
    let n = size[0] * size[1] * size[2];
    let nc = v.len();
    let dn = d * n;
    // gs = R(1x1(V3D -> 8)) into the second part of [x; gs].
    pw(&w.gs, f3d, GUIDE, n, Act::Relu, v3d, &mut eg[dn..]);
    obs.tensor(OCA + q::GS, &eg[dn..]);
    let level = Volume { c: d, size };
    for l in 0..nc {
        conv333(&w.embed, 1, d, size, Act::Relu, &cost[l * n..(l + 1) * n], &mut eg[..dn]);
        obs.tensor(OCA + q::EMBED, &eg[..dn]);
        pw(&w.fuse, d + GUIDE, d, n, Act::Relu, eg, f);
        obs.tensor(OCA + q::FUSE, &f[..dn]);
        let xl = &mut x[l * dn..(l + 1) * dn];
        aspp(&w.aspp, level, &f[..dn], xl, [&mut *ta, &mut *tb], obs, OCA + q::ASPP);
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
        let sums = KvSums::of(&k[..nc], &val[..nc], d);
        for l in 0..nc {
            sums.attend(&q[l], d, &mut tok[l][..d]);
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
    let mut s = [0.0f32; MAX_NC];
    let s = &mut s[..nc];
    for i in 0..n {
        for (l, sl) in s.iter_mut().enumerate() {
            *sl = p[l * n + i];
        }
        softmax(s);
        for (l, &sl) in s.iter().enumerate() {
            p[l * n + i] = sl;
        }
    }
}

/// `s <- softmax(s)`, with the maximum subtracted first (f32, in class order; the int8
/// pass's island too).
pub(crate) fn softmax(s: &mut [f32]) {
    let mut mx = f32::NEG_INFINITY;
    for &v in s.iter() {
        mx = mx.max(v);
    }
    let mut sum = 0.0;
    for v in s.iter_mut() {
        *v = libm::expf(*v - mx);
        sum += *v;
    }
    for v in s.iter_mut() {
        *v /= sum;
    }
}

/// The class sums of linear attention at one voxel: `S = sum_m phi(k_m) v_m^T` and
/// `z = sum_m phi(k_m)` (the int8 pass's island too).
pub(crate) struct KvSums {
    sm: [[f32; MAX_D]; MAX_D],
    z: [f32; MAX_D],
}

impl KvSums {
    /// The sums over the tokens' `phi(k)` and `v` (`d` of each row used), in class order.
    pub(crate) fn of(k: &[[f32; MAX_D]], v: &[[f32; MAX_D]], d: usize) -> Self {
        let mut sm = [[0.0f32; MAX_D]; MAX_D];
        let mut z = [0.0f32; MAX_D];
        for (k_m, v_m) in k.iter().zip(v) {
            for ((za, sm_a), &ka) in z.iter_mut().zip(sm.iter_mut()).zip(k_m).take(d) {
                *za += ka;
                for (s, &vb) in sm_a.iter_mut().zip(v_m).take(d) {
                    *s += ka * vb;
                }
            }
        }
        Self { sm, z }
    }

    /// `tok += (phi(q)^T S) / (phi(q)^T z + 1e-6)`: one token's attention output, added.
    pub(crate) fn attend(&self, q: &[f32; MAX_D], d: usize, tok: &mut [f32]) {
        let mut den = 0.0;
        for (&qa, &za) in q.iter().zip(&self.z).take(d) {
            den += qa * za;
        }
        den += 1e-6;
        for (b, tb) in tok.iter_mut().enumerate().take(d) {
            let mut num = 0.0;
            for (&qa, sm_a) in q.iter().zip(&self.sm).take(d) {
                num += qa * sm_a.get(b).copied().unwrap_or(0.0);
            }
            *tb += num / den;
        }
    }
}
