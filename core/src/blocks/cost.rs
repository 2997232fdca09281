//! Blocks 10 and 11: the distiller's last layer folded into the cosine cost (SPEC section 6):
//! `V . T~_l = h . m_l + t_b_l` and `|V|^2 = h^T G h + 2 g . h + |b|^2`, so no 512-d embedding
//! is formed.

use super::unet::pw;
use crate::observer::Observer;
use crate::ops::Act;
use crate::qtensor::DIST;
use crate::schedule::DISTIL_TILE;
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
    pw(&w[1], hid, hid, n, Act::Relu, h1, h2);
    // The int8 pass computes the first two layers a tile of voxels at a time: report them so.
    for j0 in (0..n).step_by(DISTIL_TILE) {
        let m = DISTIL_TILE.min(n - j0);
        for (id, h) in [(DIST, &*h1), (DIST + 1, &*h2)] {
            for row in h.chunks_exact(n) {
                obs.tensor(id, &row[j0..j0 + m]);
            }
        }
    }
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

/// Voxels per call of [`cosine4`].
pub(crate) const LANES: usize = 4;

/// [`cosine`] of [`LANES`] voxels at once, `hv4[k]` the voxels' hidden channel `k`: per voxel
/// the same operations in the same order (so the same bits), one voxel per lane, which LLVM
/// makes four-lane `vmul.f32` / `vadd.f32` on Helium (`cosine`'s sums are sequential).
pub(crate) fn cosine4(
    v: &Vocab<'_>,
    hv4: &[[f32; LANES]],
    mut emit: impl FnMut(usize, [f32; LANES]),
) {
    let hid = hv4.len();
    if hid == 0 {
        return;
    }
    let mut q = [v.b_sq; LANES];
    for ((hr, gram_r), &gr) in hv4.iter().zip(v.gram.chunks_exact(hid)).zip(v.g) {
        let mut gh = [0.0f32; LANES];
        for (&gv, hc) in gram_r.iter().zip(hv4) {
            for (a, &h) in gh.iter_mut().zip(hc) {
                *a += gv * h;
            }
        }
        for ((qv, &h), &g) in q.iter_mut().zip(hr).zip(&gh) {
            *qv += h * g + 2.0 * gr * h;
        }
    }
    let nv = q.map(|qv| libm::sqrtf(qv.max(0.0)).max(1e-8));
    let entries = v.t_b.iter().zip(v.m.chunks_exact(hid)).zip(v.t_norm).take(v.len());
    for (l, ((&tb, m_l), &tn)) in entries.enumerate() {
        let mut dot = [tb; LANES];
        for (&mk, x) in m_l.iter().zip(hv4) {
            for (d, &h) in dot.iter_mut().zip(x) {
                *d += mk * h;
            }
        }
        let tn = tn.max(1e-8);
        let mut c = [0.0f32; LANES];
        for ((c, &d), &n) in c.iter_mut().zip(&dot).zip(&nv) {
            *c = d / (n * tn);
        }
        emit(l, c);
    }
}

/// The folded cost against the cosine of the explicit embedding `V = W h + b` (f64), and the
/// distiller against a naive three-layer 1x1 MLP.
#[cfg(test)]
mod tests {
    use super::*;
    use crate::merge::tests::{parse, VocabData};
    use crate::qops::testutil::Rng;
    use std::vec;
    use std::vec::Vec;

    const HID: usize = 32;

    /// A vocabulary folded from the last layer `W` (`emb x HID`), `b` and the text embeddings
    /// `t` (`nc x emb`), in f64 (SPEC section 6).
    fn folded(w: &[f32], b: &[f32], t: &[Vec<f32>]) -> VocabData {
        let emb = b.len();
        let mut d = VocabData::new(&vec![0; t.len()]);
        let wf = |e: usize, k: usize| f64::from(w[e * HID + k]);
        for (l, tl) in t.iter().enumerate() {
            for k in 0..HID {
                d.m[l * HID + k] =
                    (0..emb).map(|e| wf(e, k) * f64::from(tl[e])).sum::<f64>() as f32;
            }
            d.t_b[l] = (0..emb).map(|e| f64::from(tl[e]) * f64::from(b[e])).sum::<f64>() as f32;
            d.t_norm[l] = libm::sqrt(tl.iter().map(|&x| f64::from(x) * f64::from(x)).sum()) as f32;
        }
        for r in 0..HID {
            for c in 0..HID {
                d.gram[r * HID + c] = (0..emb).map(|e| wf(e, r) * wf(e, c)).sum::<f64>() as f32;
            }
            d.g[r] = (0..emb).map(|e| wf(e, r) * f64::from(b[e])).sum::<f64>() as f32;
        }
        d.b_sq = b.iter().map(|&x| f64::from(x) * f64::from(x)).sum::<f64>() as f32;
        d
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn cosine_of_four_voxels_is_that_of_each_voxel_bit_for_bit() {
        let mut rng = Rng::new(1102);
        for _ in 0..40 {
            let (emb, nc) = (rng.range(1, 24), rng.range(1, 17));
            let w = rng.vec(emb * HID, -0.3, 0.3);
            let b = rng.vec(emb, -1.0, 1.0);
            let t: Vec<Vec<f32>> = (0..nc).map(|_| rng.vec(emb, -1.0, 1.0)).collect();
            let words = folded(&w, &b, &t).blob();
            let v = parse(&words);
            // Some voxels all zero (the 1e-8 floor), the others in [-1, 1].
            let zero = rng.range(0, LANES + 1);
            let hv4: Vec<[f32; LANES]> = (0..HID)
                .map(|_| {
                    core::array::from_fn(|q| if q == zero { 0.0 } else { rng.uniform(-1.0, 1.0) })
                })
                .collect();
            let mut four = vec![[f32::NAN; LANES]; nc];
            cosine4(&v, &hv4, |l, c| four[l] = c);
            for q in 0..LANES {
                let hv: Vec<f32> = hv4.iter().map(|x| x[q]).collect();
                let mut one = vec![f32::NAN; nc];
                cosine(&v, &hv, |l, c| one[l] = c);
                for l in 0..nc {
                    assert_eq!(four[l][q].to_bits(), one[l].to_bits(), "lane {q} entry {l}");
                }
            }
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn cost_is_the_cosine_of_the_unfolded_embedding() {
        let mut rng = Rng::new(1101);
        for case in 0..20 {
            let (emb, nc, n) = (rng.range(1, 24), rng.range(1, 17), rng.range(1, 6));
            let w = rng.vec(emb * HID, -0.3, 0.3);
            let b = rng.vec(emb, -1.0, 1.0);
            let t: Vec<Vec<f32>> = (0..nc).map(|_| rng.vec(emb, -1.0, 1.0)).collect();
            let words = folded(&w, &b, &t).blob();
            let v = parse(&words);
            let h = rng.vec(HID * n, 0.0, 1.0);
            let mut got = vec![f32::NAN; nc * n];
            cost(&v, HID, &h, &mut got);
            for i in 0..n {
                let ve: Vec<f64> = (0..emb)
                    .map(|e| {
                        let dot: f64 = (0..HID)
                            .map(|k| f64::from(w[e * HID + k]) * f64::from(h[k * n + i]))
                            .sum();
                        dot + f64::from(b[e])
                    })
                    .collect();
                let nv = libm::sqrt(ve.iter().map(|x| x * x).sum()).max(1e-8);
                for (l, tl) in t.iter().enumerate() {
                    let nt = libm::sqrt(tl.iter().map(|&x| f64::from(x).powi(2)).sum());
                    let dot: f64 = ve.iter().zip(tl).map(|(a, &b)| a * f64::from(b)).sum();
                    let want = dot / (nv * nt.max(1e-8));
                    let g = f64::from(got[l * n + i]);
                    // The fold rounds |V|^2 and V . T to f32 (relative 1e-7 each), then the
                    // square root and the division: below 1e-5 on a cosine here (8.5e-6 at most).
                    assert!(
                        (g - want).abs() <= 2e-5,
                        "case {case}: voxel {i} entry {l}: {g} vs {want}"
                    );
                }
            }
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn cost_clamps_only_zero_norms() {
        // h = 0: V = b. A short text embedding (|T| = 1e-4) is still a unit direction; an
        // all-zero one clamps |T| at 1e-8 (and V . T = 0).
        let t = [vec![1e-4, 0.0, 0.0], vec![0.0; 3], vec![0.0, 2.0, 0.0]];
        let words = folded(&[0.25; 3 * HID], &[1.0, 0.0, 0.0], &t).blob();
        let mut got = [f32::NAN; 3];
        cost(&parse(&words), HID, &[0.0; HID], &mut got);
        assert!((got[0] - 1.0).abs() <= 1e-6 && got[1..] == [0.0, 0.0], "{got:?}");
        // A short V (|V| = 1e-4) is a unit direction too.
        let words = folded(&[0.25; 3 * HID], &[1e-4, 0.0, 0.0], &t).blob();
        cost(&parse(&words), HID, &[0.0; HID], &mut got);
        assert!((got[0] - 1.0).abs() <= 1e-5 && got[1..] == [0.0, 0.0], "{got:?}");
        // b = 0 too: V = 0, |V| clamps at 1e-8 and every cost is 0.
        let words = folded(&[0.25; 3 * HID], &[0.0; 3], &t).blob();
        cost(&parse(&words), HID, &[0.0; HID], &mut got);
        assert_eq!(got, [0.0; 3]);
    }

    #[derive(Default)]
    struct Tensors(Vec<(u16, Vec<f32>)>);

    impl Observer for Tensors {
        fn tensor(&mut self, id: u16, data: &[f32]) {
            self.0.push((id, data.to_vec()));
        }
    }

    #[test]
    fn distil_is_three_relu_1x1s_reported_as_dist() {
        let mut rng = Rng::new(1102);
        let (f3d, hid, n) = (5, 4, 3);
        let ws = [
            rng.vec(hid * f3d, -1.0, 1.0),
            rng.vec(hid * hid, -1.0, 1.0),
            rng.vec(hid * hid, -1.0, 1.0),
        ];
        let bs = [rng.vec(hid, -0.5, 0.5), rng.vec(hid, -0.5, 0.5), rng.vec(hid, -0.5, 0.5)];
        let convs = [0, 1, 2].map(|k| Conv { w: &ws[k], b: &bs[k] });
        let x = rng.vec(f3d * n, -1.0, 1.0);
        let (mut h1, mut h2, mut out) =
            (vec![0.0; hid * n], vec![0.0; hid * n], vec![0.0; hid * n]);
        let mut obs = Tensors::default();
        distil(&convs, [f3d, hid], n, &x, [&mut h1, &mut h2, &mut out], &mut obs);
        // Naive: per voxel, relu(W x + b) three times, in f64.
        let mut want = [Vec::new(), Vec::new(), Vec::new()];
        for i in 0..n {
            let mut a: Vec<f64> = (0..f3d).map(|c| f64::from(x[c * n + i])).collect();
            for k in 0..3 {
                a = (0..hid)
                    .map(|o| {
                        let s: f64 = a
                            .iter()
                            .enumerate()
                            .map(|(c, &v)| f64::from(ws[k][o * a.len() + c]) * v)
                            .sum();
                        (s + f64::from(bs[k][o])).max(0.0)
                    })
                    .collect();
                want[k].push(a.clone());
            }
        }
        for (k, got) in [&h1, &h2, &out].into_iter().enumerate() {
            for i in 0..n {
                for o in 0..hid {
                    let (g, w) = (f64::from(got[o * n + i]), want[k][i][o]);
                    assert!((g - w).abs() <= 1e-5, "layer {k} voxel {i} channel {o}: {g} vs {w}");
                }
            }
        }
        // The first two layers a tile and a channel at a time (one tile here), then the last.
        let mut want: Vec<(u16, Vec<f32>)> = Vec::new();
        for (id, h) in [(DIST, &h1), (DIST + 1, &h2)] {
            want.extend(h.chunks_exact(n).map(|row| (id, row.to_vec())));
        }
        want.push((DIST + 2, out.clone()));
        assert_eq!(obs.0, want);
    }
}
