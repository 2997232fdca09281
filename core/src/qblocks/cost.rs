//! Blocks 10 and 11 in int8: the distiller's hidden layers, then the folded cosine cost (an
//! f32 island on the dequantised hidden, quantised as [`qt::COST`]).

use super::{QContext, QTensor};
use crate::blocks::cost::{cosine, cosine4, LANES};
use crate::error::Error;
use crate::observer::Observer;
use crate::ops::pointwise::Pointwise;
use crate::qops::pointwise::pointwise_q;
use crate::qtensor as qt;
pub use crate::schedule::DISTIL_TILE;
use crate::span::Span;
use crate::vocab::Vocab;
use crate::weights::QConv;

/// Block 10: the distiller's three hidden 1x1 R, `f3d -> hid -> hid -> hid` over `n` voxels
/// (tensors `DIST + 0..3`), [`DISTIL_TILE`] voxels at a time: the first two layers' outputs
/// are never stored whole (reported a tile and a channel at a time), the last is `out`.
///
/// # Shapes
/// `v3d`: `f3d x n`; `tiles`: `(f3d + 2 hid) x min(n, DISTIL_TILE)`; `out`: `hid x n`.
///
/// # Errors
/// [`Error::Internal`] for buffers shorter than the shapes.
pub fn distil<O: Observer>(
    cx: &mut QContext<'_, '_, O>,
    w: &[QConv<'_>; 3],
    [f3d, hid]: [usize; 2],
    (n, v3d): (usize, QTensor<'_>),
    (tiles, out): (&mut [i8], &mut [i8]),
) -> Result<(), Error> {
    let (x, out) = (v3d.data.head(f3d * n)?, out.head_mut(hid * n)?);
    let tile = DISTIL_TILE.min(n);
    let (xt, rest) = tiles.split_at_mut_checked(f3d * tile).ok_or(Error::Internal)?;
    let (h1, h2) = rest.split_at_mut_checked(hid * tile).ok_or(Error::Internal)?;
    let h2 = h2.head_mut(hid * tile)?;
    let [w0, w1, w2] = w;
    let ids = [qt::DIST, qt::DIST + 1, qt::DIST + 2];
    let rq = [(w0, ids[0]), (w1, ids[1]), (w2, ids[2])].map(|(k, id)| cx.requant(k, id, true));
    let z = [cx.zero(v3d.id), cx.zero(ids[0]), cx.zero(ids[1])];
    let mut j0 = 0;
    while j0 < n {
        // (At least 1 here, as `n` inside the loop; `max` lets the compiler see it.)
        let (m, n) = (tile.min(n - j0).max(1), n.max(1));
        let (xt, h1, h2) = (xt.head_mut(f3d * m)?, h1.head_mut(hid * m)?, h2.head_mut(hid * m)?);
        for (dst, row) in xt.chunks_exact_mut(m).zip(x.chunks_exact(n)) {
            dst.copy_from_slice(row.span(j0, m)?);
        }
        let layer = |cin| Pointwise { cin, cout: hid, n: m };
        pointwise_q(layer(f3d), xt, z[0], w0.w, w0.bias, rq[0], h1);
        for ch in h1.chunks_exact(m) {
            cx.report(ids[0], ch);
        }
        pointwise_q(layer(hid), h1, z[1], w1.w, w1.bias, rq[1], h2);
        for ch in h2.chunks_exact(m) {
            cx.report(ids[1], ch);
        }
        pointwise_q(layer(hid), h2, z[2], w2.w, w2.bias, rq[2], h1);
        for (src, row) in h1.chunks_exact(m).zip(out.chunks_exact_mut(n)) {
            row.span_mut(j0, m)?.copy_from_slice(src);
        }
        j0 += m;
    }
    cx.report(ids[2], out);
    Ok(())
}

/// Block 11: the cosine cost of the hidden `h` (`hid x n`, tensor `DIST + 2`) into `out`
/// (`Nc x n`).
///
/// # Errors
/// [`Error::Internal`] for a hidden width the plan rules out.
pub fn cost<O: Observer>(
    cx: &mut QContext<'_, '_, O>,
    v: &Vocab<'_>,
    hid: usize,
    h: &[i8],
    out: &mut [i8],
) -> Result<(), Error> {
    let n = h.len().checked_div(hid).ok_or(Error::Internal)?;
    if n == 0 {
        return Err(Error::Internal);
    }
    let (qh, qc) = (cx.params(qt::DIST + 2), cx.params(qt::COST));
    // Four voxels at a time (one per lane), the rest one by one: the same f32 island.
    let mut hv4 = [[0.0f32; LANES]; 64];
    let hv4 = hv4.head_mut(hid)?;
    let quads = n - n % LANES;
    for i in (0..quads).step_by(LANES) {
        for (x, row) in hv4.iter_mut().zip(h.chunks_exact(n)) {
            let r = row.span(i, LANES)?;
            for (x, &q) in x.iter_mut().zip(r) {
                *x = qh.dequantize(q);
            }
        }
        cosine4(v, hv4, |l, c| {
            if let Some(o) = out.get_mut(l * n + i..l * n + i + LANES) {
                for (o, &c) in o.iter_mut().zip(&c) {
                    *o = qc.quantize(c);
                }
            }
        });
    }
    let mut hv = [0.0f32; 64];
    let hv = hv.head_mut(hid)?;
    for i in quads..n {
        for (x, row) in hv.iter_mut().zip(h.chunks_exact(n)) {
            *x = qh.dequantize(row.get(i).copied().unwrap_or(0));
        }
        cosine(v, hv, |l, c| {
            if let Some(o) = out.get_mut(l * n + i) {
                *o = qc.quantize(c);
            }
        });
    }
    cx.report(qt::COST, out);
    Ok(())
}

/// The int8 cost against the f32 block's on the dequantised hidden (the same f32 island, so
/// exactly) and, within one step, against the naive f64 cosine of the unfolded embedding; the
/// distiller against three naive 1x1 R with the reference output stage.
#[cfg(test)]
mod tests {
    use super::*;
    use crate::blocks::cost as f32_cost;
    use crate::merge::tests::{parse, VocabData};
    use crate::qblocks::decoder::tests::Layer;
    use crate::qblocks::tests::{Record, Table};
    use crate::qops::testutil::{assert_lsb, Rng};
    use crate::qops::QParams;
    use std::format;
    use std::vec;
    use std::vec::Vec;

    /// The hidden width of the vocabulary blobs of the tests (the tiny preset's).
    const HID: usize = 32;

    /// The vocabulary of the last layer `V = h + b` (`W = I`) and text embeddings `t`, folded:
    /// `m_l = t_l`, `t_b_l = t_l . b`, `|t_l|`, `G = I`, `g = b`, `|b|^2`.
    fn identity_fold(b: &[f32], t: &[Vec<f32>]) -> VocabData {
        let dot = |x: &[f32], y: &[f32]| x.iter().zip(y).map(|(&p, &q)| p * q).sum::<f32>();
        let mut d = VocabData::new(&vec![0; t.len()]);
        for (l, tl) in t.iter().enumerate() {
            d.m[l * HID..(l + 1) * HID].copy_from_slice(tl);
            d.t_b[l] = dot(tl, b);
            d.t_norm[l] = libm::sqrtf(dot(tl, tl));
        }
        for k in 0..HID {
            d.gram[k * HID + k] = 1.0;
        }
        d.g.copy_from_slice(b);
        d.b_sq = dot(b, b);
        d
    }

    /// A table for ids `0..=COST` with the hidden's and the cost's quantisations.
    fn table(qh: QParams, qc: QParams) -> Table {
        let mut q = vec![(1.0, 0); usize::from(qt::COST) + 1];
        q[usize::from(qt::DIST + 2)] = (qh.scale, qh.zero);
        q[usize::from(qt::COST)] = (qc.scale, qc.zero);
        Table::new(&q)
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn cost_quantises_the_f32_cost_of_the_dequantised_hidden() {
        let mut rng = Rng::new(1111);
        let mut informative = 0;
        for case in 0..30 {
            let (nc, n) = (rng.range(1, 17), rng.range(1, 8));
            let b = rng.vec(HID, -0.5, 0.5);
            let t: Vec<Vec<f32>> = (0..nc).map(|_| rng.vec(HID, -1.0, 1.0)).collect();
            let words = identity_fold(&b, &t).blob();
            let v = parse(&words);
            // The hidden is a ReLU's output; the cost's range is sometimes narrower than the
            // cosine's (saturating).
            let qh = QParams::from_range(0.0, rng.uniform(0.5, 4.0));
            let qc = QParams::from_range(rng.uniform(-1.0, -0.4), rng.uniform(0.4, 1.0));
            let table = table(qh, qc);
            let h = rng.i8s(HID * n);
            let mut got = vec![0x55; nc * n];
            let mut obs = Record::default();
            let mut cx = QContext::new(table.view(), &mut obs);
            cost(&mut cx, &v, HID, &h, &mut got).expect("a hidden of 32");
            let hf: Vec<f32> = h.iter().map(|&q| qh.dequantize(q)).collect();
            let mut real = vec![f32::NAN; nc * n];
            f32_cost::cost(&v, HID, &hf, &mut real);
            let want: Vec<i8> = real.iter().map(|&r| qc.quantize(r)).collect();
            assert_eq!(got, want, "case {case}: nc {nc} n {n}");
            let mut naive = vec![0.0f32; nc * n];
            for i in 0..n {
                let ve: Vec<f64> =
                    (0..HID).map(|k| f64::from(hf[k * n + i]) + f64::from(b[k])).collect();
                let nv = libm::sqrt(ve.iter().map(|x| x * x).sum());
                for (l, tl) in t.iter().enumerate() {
                    let nt = libm::sqrt(tl.iter().map(|&x| f64::from(x) * f64::from(x)).sum());
                    let dot: f64 = ve.iter().zip(tl).map(|(x, &y)| x * f64::from(y)).sum();
                    naive[l * n + i] = (dot / (nv * nt)) as f32;
                }
            }
            let what = format!("case {case}: against the f64 cosine");
            informative += usize::from(assert_lsb(&got, &naive, &qc, 1, &what));
            assert_eq!(obs.tensors, [(qt::COST, got, qc)], "case {case}: reported as COST");
        }
        assert!(informative >= 10, "{informative}");
    }

    #[test]
    fn cost_rejects_widths_the_plan_rules_out() {
        let words = VocabData::new(&[0, 1]).blob();
        let v = parse(&words);
        let table = table(QParams::new(0.1, 0), QParams::new(0.01, 0));
        let mut obs = Record::default();
        let mut cx = QContext::new(table.view(), &mut obs);
        let mut out = [0x55i8; 8];
        // No hidden width, fewer values than one voxel's, a width past the island's 64.
        assert_eq!(cost(&mut cx, &v, 0, &[0; 32], &mut out), Err(Error::Internal));
        assert_eq!(cost(&mut cx, &v, HID, &[0; 31], &mut out), Err(Error::Internal));
        assert_eq!(cost(&mut cx, &v, 65, &[0; 65], &mut out), Err(Error::Internal));
        assert_eq!(out, [0x55; 8]);
        assert!(obs.tensors.is_empty());
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn distil_is_three_naive_relu_1x1s_reported_as_dist() {
        let mut rng = Rng::new(1112);
        for case in 0..40 {
            // Up to three tiles of voxels.
            let (f3d, hid, n) = (rng.range(1, 9), rng.range(1, 9), rng.range(1, 3 * DISTIL_TILE));
            let w = [
                Layer::random(&mut rng, hid, f3d),
                Layer::random(&mut rng, hid, hid),
                Layer::random(&mut rng, hid, hid),
            ];
            let table = Table::random(&mut rng, usize::from(qt::DIST) + 3);
            let x = rng.i8s(f3d * n);
            let tile = DISTIL_TILE.min(n);
            let mut tiles = vec![0x55; (f3d + 2 * hid) * tile];
            let mut out = vec![0x55; hid * n];
            let mut obs = Record::default();
            let mut cx = QContext::new(table.view(), &mut obs);
            let p = [qt::V3D, qt::DIST, qt::DIST + 1, qt::DIST + 2].map(|id| cx.params(id));
            let v3d = QTensor { data: &x, id: qt::V3D };
            let convs = [0, 1, 2].map(|k| w[k].conv());
            distil(&mut cx, &convs, [f3d, hid], (n, v3d), (&mut tiles, &mut out))
                .expect("buffers of the shapes");
            // The naive layers over all voxels; the first two reported a tile and a channel
            // at a time, tile by tile.
            let mut want = x.clone();
            let mut layers = Vec::new();
            for k in 0..3 {
                want = w[k].pw(&want, p[k].zero, n, (p[k + 1].zero, true));
                layers.push(want.clone());
            }
            assert_eq!(out, layers[2], "case {case}: the hidden");
            let mut reports = Vec::new();
            for j0 in (0..n).step_by(DISTIL_TILE) {
                let m = DISTIL_TILE.min(n - j0);
                for k in 0..2 {
                    for row in layers[k].chunks_exact(n) {
                        reports.push((qt::DIST + k as u16, row[j0..j0 + m].to_vec(), p[k + 1]));
                    }
                }
            }
            reports.push((qt::DIST + 2, layers[2].clone(), p[3]));
            assert_eq!(obs.tensors, reports, "case {case}");
            // Buffers shorter than the shapes are an error, not a panic.
            let mut cx = QContext::new(table.view(), &mut obs);
            let r = distil(&mut cx, &convs, [f3d, hid], (n, v3d), (&mut tiles[1..], &mut out));
            assert_eq!(r, Err(Error::Internal), "case {case}");
            let r = distil(&mut cx, &convs, [f3d, hid], (n, v3d), (&mut tiles, &mut out[1..]));
            assert_eq!(r, Err(Error::Internal), "case {case}");
            let short = QTensor { data: &x[..f3d * n - 1], id: qt::V3D };
            let r = distil(&mut cx, &convs, [f3d, hid], (n, short), (&mut tiles, &mut out));
            assert_eq!(r, Err(Error::Internal), "case {case}");
        }
    }
}
