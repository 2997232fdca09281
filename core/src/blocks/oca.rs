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

/// The softmax against a naive f64 softmax, and the linear-attention sums against the naive
/// formula `tok += (q^T S) / (q^T z + 1e-6)` with `S = sum_m k_m v_m^T`, `z = sum_m k_m` (f64).
#[cfg(test)]
mod tests {
    use super::*;
    use crate::qops::testutil::Rng;
    use std::vec::Vec;

    fn naive_softmax(s: &[f32]) -> Vec<f64> {
        let e: Vec<f64> = s.iter().map(|&v| libm::exp(f64::from(v))).collect();
        let sum: f64 = e.iter().sum();
        e.iter().map(|v| v / sum).collect()
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn softmax_matches_naive_f64_and_ignores_a_constant() {
        let mut rng = Rng::new(1201);
        for case in 0..200 {
            // On a 1/256 grid, so that adding an integer is exact in f32.
            let nc = rng.range(1, MAX_NC + 1);
            let s: Vec<f32> =
                (0..nc).map(|_| rng.int(-20 * 256, 20 * 256) as f32 / 256.0).collect();
            let mut got = s.clone();
            softmax(&mut got);
            let want = naive_softmax(&s);
            let sum: f64 = got.iter().map(|&v| f64::from(v)).sum();
            assert!((sum - 1.0).abs() <= 1e-6, "case {case}: sum {sum}");
            for (l, (&g, w)) in got.iter().zip(&want).enumerate() {
                assert!((f64::from(g) - w).abs() <= 1e-6, "case {case} entry {l}: {g} vs {w}");
            }
            // The maximum is subtracted first, so an exact shift gives the same bits.
            let c = rng.int(-50, 50) as f32;
            let mut shifted: Vec<f32> = s.iter().map(|&v| v + c).collect();
            softmax(&mut shifted);
            assert_eq!(shifted, got, "case {case}: shifted by {c}");
        }
    }

    #[test]
    fn softmax_subtracts_the_maximum_first() {
        // exp(1000) overflows f32: without the maximum subtracted this is NaN.
        let mut s = [1000.0, 999.0, -1000.0];
        softmax(&mut s);
        let e = libm::exp(-1.0);
        let want = [1.0 / (1.0 + e), e / (1.0 + e), 0.0];
        for (&g, w) in s.iter().zip(want) {
            assert!((f64::from(g) - w).abs() <= 1e-6, "{s:?}");
        }
        let mut one = [-3.5];
        softmax(&mut one);
        assert_eq!(one, [1.0]);
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn softmax_classes_normalises_each_voxel_over_the_classes() {
        let mut rng = Rng::new(1202);
        let (nc, n) = (5, 7);
        let p = rng.vec(nc * n, -8.0, 8.0);
        let mut got = p.clone();
        softmax_classes(&mut got, nc, n);
        for i in 0..n {
            let col: Vec<f32> = (0..nc).map(|l| p[l * n + i]).collect();
            for (l, w) in naive_softmax(&col).into_iter().enumerate() {
                let g = f64::from(got[l * n + i]);
                assert!((g - w).abs() <= 1e-6, "voxel {i} class {l}: {g} vs {w}");
            }
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn attention_sums_match_the_naive_formula() {
        let mut rng = Rng::new(1203);
        for case in 0..200 {
            let (nc, d) = (rng.range(1, MAX_NC + 1), rng.range(1, MAX_D + 1));
            // phi = elu + 1 > 0 for q and k. Columns past d hold garbage, which must not count.
            let mut row = |lo: f32, hi: f32| {
                let mut r = [1e6f32; MAX_D];
                for x in &mut r[..d] {
                    *x = rng.uniform(lo, hi);
                }
                r
            };
            let k: Vec<[f32; MAX_D]> = (0..nc).map(|_| row(0.01, 2.0)).collect();
            let v: Vec<[f32; MAX_D]> = (0..nc).map(|_| row(-1.0, 1.0)).collect();
            let q = row(0.01, 2.0);
            let tok0 = row(-1.0, 1.0);
            let sums = KvSums::of(&k, &v, d);
            let mut tok = tok0;
            sums.attend(&q, d, &mut tok[..d]);
            let f = |x: f32| f64::from(x);
            let den: f64 =
                (0..d).map(|a| f(q[a]) * (0..nc).map(|m| f(k[m][a])).sum::<f64>()).sum::<f64>()
                    + 1e-6;
            for b in 0..d {
                let num: f64 = (0..d)
                    .map(|a| f(q[a]) * (0..nc).map(|m| f(k[m][a]) * f(v[m][b])).sum::<f64>())
                    .sum();
                let want = f(tok0[b]) + num / den;
                // f32 sums of at most 16 x 8 positive-weighted terms: relative 1e-6 or so.
                let g = f(tok[b]);
                assert!(
                    (g - want).abs() <= 1e-5 * (1.0 + want.abs()),
                    "case {case} b {b}: {g} vs {want}"
                );
            }
            assert_eq!(tok[d..], tok0[d..], "case {case}: attend wrote past d");
        }
    }

    #[test]
    fn attention_of_one_token_returns_its_value() {
        // One token: (q . k) v / (q . k + 1e-6) = v up to 1e-6 relative.
        let (k, v, q) =
            ([[0.5; MAX_D]], [[-0.25, 0.75, 0.0, 1.0, 2.0, -1.0, 0.5, 0.125]], [2.0; MAX_D]);
        let mut tok = [0.0f32; MAX_D];
        KvSums::of(&k, &v, MAX_D).attend(&q, MAX_D, &mut tok);
        for (&t, &w) in tok.iter().zip(&v[0]) {
            assert!((t - w).abs() <= 1e-6, "{tok:?}");
        }
    }
}
