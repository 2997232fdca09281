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
use crate::qops::pointwise::{linear_batch_q, PreparedLinear};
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

/// Tokens per batch of [`aggregate`]'s MLP: whole voxels' classes, at least one voxel.
const MLP_TOKENS: usize = 128;
const _: () = assert!(MLP_TOKENS >= MAX_NC);

/// Class aggregation per voxel (tokens = the classes), in place in `x`: LN1, the q / k / v
/// projections (int8 accumulators dequantised), linear attention and the LN2 MLP; `x` goes
/// from the ASPP's sum to [`k::X2`]. The MLP's two layers run on batches of whole voxels'
/// tokens ([`linear_batch_q`]); each token's values are those of the token alone, and the
/// reports follow each batch in the f32 block's order (a voxel's LN1 for every class, then per
/// class X1, LN2, FC1, FC2, X2).
fn aggregate<O: Observer>(
    cx: &mut QContext<'_, '_, O>,
    w: &Oca<'_>,
    v: &Vocab<'_>,
    (d, n): (usize, usize),
    x: &mut [i8],
) -> Result<(), Error> {
    let o = |id: u16| qt::OCA + id;
    let (nc, dn) = (v.len(), d * n);
    if nc == 0 || d == 0 {
        return Err(Error::Internal);
    }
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
    let mut xn = [0.0f32; MAX_D];
    let xn = xn.head_mut(d)?;
    // The q, k and v rows as one `3 d x d` layer (q's and k's first d columns: the rest of
    // their d + 8 act on the guidance, which the vocabulary's bias carries), and per class its
    // bias `[q_bias_l; k_bias_l; v.bias]`: one raw-sum pass per token for the three.
    let cin_qk = d + GUIDE;
    let mut w_qkv = [0i8; 3 * MAX_D * MAX_D];
    let w_qkv = w_qkv.head_mut(3 * d * d)?;
    let (wq, wk) = (w.q.w.head(d * cin_qk)?, w.k.w.head(d * cin_qk)?);
    let rows_qk = wq.chunks_exact(cin_qk).chain(wk.chunks_exact(cin_qk));
    for (dst, src) in w_qkv.chunks_exact_mut(d.max(1)).zip(rows_qk) {
        dst.copy_from_slice(src.head(d)?);
    }
    w_qkv.span_mut(2 * d * d, d * d)?.copy_from_slice(w.v.w.head(d * d)?);
    let mut b_qkv = [[0i32; 3 * MAX_D]; MAX_NC];
    for (l, b_l) in b_qkv.iter_mut().enumerate().take(nc) {
        b_l.span_mut(0, d)?.copy_from_slice(v.q_bias.span(l * d, d)?);
        b_l.span_mut(d, d)?.copy_from_slice(v.k_bias.span(l * d, d)?);
        b_l.span_mut(2 * d, d)?.copy_from_slice(w.v.bias.head(d)?);
    }
    let qkv = PreparedLinear::new(w_qkv, d, qln1.zero);
    let (deq_q, deq_k, deq_v) = (w.q.deq.head(d)?, w.k.deq.head(d)?, w.v.deq.head(d)?);
    let mut acc = [0i32; 3 * MAX_D];
    let acc = acc.head_mut(3 * d)?;
    // Per token of a batch, position-major: LN1, X1, LN2, FC1, FC2.
    const T: usize = MLP_TOKENS;
    let (mut ln1, mut x1) = ([0i8; T * MAX_D], [0i8; T * MAX_D]);
    let (mut ln2, mut hid, mut f2) = ([0i8; T * MAX_D], [0i8; T * 2 * MAX_D], [0i8; T * MAX_D]);
    let mut x2 = [0i8; T * MAX_D];
    let (rq1, rq2) = (cx.requant(&w.fc1, o(k::FC1), true), cx.requant(&w.fc2, o(k::FC2), false));
    let (x1_in, fc2_in) = (cx.rescale(o(k::X1), o(k::X2)), cx.rescale(o(k::FC2), o(k::X2)));
    let per_batch = (T / nc).max(1);
    // (Chunk sizes floored at 1: nonzero after the check above, but not visibly so to the
    // compiler, which would keep a division's panic.)
    let (d1, ncd) = (d.max(1), (nc * d).max(1));
    for i0 in (0..n).step_by(per_batch) {
        let nv = per_batch.min(n - i0);
        let nt = nv * nc;
        let (ln1, x1, ln2) = (ln1.head_mut(nt * d)?, x1.head_mut(nt * d)?, ln2.head_mut(nt * d)?);
        let (hid, f2, x2) = (hid.head_mut(nt * 2 * d)?, f2.head_mut(nt * d)?, x2.head_mut(nt * d)?);
        // (Voxels by index, not a zip of chunks: LLVM outlined that zip with its division,
        // a panic path the no-panic link check found.)
        for vi in 0..nv {
            let at = vi * ncd;
            let (ln1_v, x1_v, ln2_v) =
                (ln1.span_mut(at, ncd)?, x1.span_mut(at, ncd)?, ln2.span_mut(at, ncd)?);
            let i = i0 + vi;
            let rows = tok.iter_mut().zip(&mut qv).zip(&mut kv).zip(&mut vv);
            for (l, ((((tok_l, qv_l), kv_l), vv_l), xnq)) in
                rows.zip(ln1_v.chunks_exact_mut(d1)).enumerate()
            {
                let tok_l = tok_l.head_mut(d)?;
                for (tc, row) in tok_l.iter_mut().zip(x.span(l * dn, dn)?.chunks_exact(n)) {
                    *tc = qx.dequantize(row.get(i).copied().unwrap_or(0));
                }
                layer_norm_vec(tok_l, w.ln1.gamma, w.ln1.beta, xn);
                qln1.quantize_slice(xn, xnq);
                // The taps cannot overflow (d of them); the vocabulary's bias can, so it is
                // added with saturation, as the kernels add theirs.
                let b_l = b_qkv.get(l).ok_or(Error::Internal)?.head(3 * d)?;
                qkv.sums(xnq, b_l, acc);
                let (a_q, a_kv) = acc.split_at(d);
                let (a_k, a_v) = a_kv.split_at(d);
                for ((y, &a), &deq) in qv_l.iter_mut().zip(a_q).zip(deq_q) {
                    *y = elu_plus_one(a as f32 * deq);
                }
                for ((y, &a), &deq) in kv_l.iter_mut().zip(a_k).zip(deq_k) {
                    *y = elu_plus_one(a as f32 * deq);
                }
                for ((y, &a), &deq) in vv_l.iter_mut().zip(a_v).zip(deq_v) {
                    *y = a as f32 * deq;
                }
            }
            let sums = KvSums::of(kv.head(nc)?, vv.head(nc)?, d);
            // (Slices by index, not a zip of chunks: LLVM outlined that zip with its division.)
            for (l, (tok_l, qv_l)) in tok.iter_mut().zip(&qv).enumerate().take(nc) {
                let (x1q, xnq) = (x1_v.span_mut(l * d, d)?, ln2_v.span_mut(l * d, d)?);
                let tok_l = tok_l.head_mut(d)?;
                sums.attend(qv_l, d, tok_l);
                qx1.quantize_slice(tok_l, x1q);
                for (tc, &xq) in tok_l.iter_mut().zip(x1q.iter()) {
                    *tc = qx1.dequantize(xq);
                }
                layer_norm_vec(tok_l, w.ln2.gamma, w.ln2.beta, xn);
                qln2.quantize_slice(xn, xnq);
            }
        }
        let fc1 = Pointwise { cin: d, cout: 2 * d, n: nt };
        linear_batch_q(fc1, ln2, qln2.zero, w.fc1.w, w.fc1.bias, rq1, hid);
        let fc2 = Pointwise { cin: 2 * d, cout: d, n: nt };
        linear_batch_q(fc2, hid, cx.zero(o(k::FC1)), w.fc2.w, w.fc2.bias, rq2, f2);
        // X2 = X1 + FC2, element by element: the batch's tokens at once.
        add_q(&[x1_in.of(x1), fc2_in.of(f2)], qx2.zero, false, x2);
        for (t, ln1_t) in ln1.chunks_exact(d1).enumerate() {
            cx.report(o(k::LN1), ln1_t);
            if (t + 1) % nc != 0 {
                continue;
            }
            // The voxel's last class: its classes' MLP reports and outputs.
            let (i, t0) = (i0 + t / nc, t + 1 - nc);
            for l in 0..nc {
                let x1q = x1.span(d * (t0 + l), d)?;
                let f2_l = f2.span(d * (t0 + l), d)?;
                cx.report(o(k::X1), x1q);
                cx.report(o(k::LN2), ln2.span(d * (t0 + l), d)?);
                cx.report(o(k::FC1), hid.span(2 * d * (t0 + l), 2 * d)?);
                cx.report(o(k::FC2), f2_l);
                let x2q = x2.span(d * (t0 + l), d)?;
                cx.report(o(k::X2), x2q);
                for (row, &xq) in x.span_mut(l * dn, dn)?.chunks_exact_mut(n).zip(x2q.iter()) {
                    if let Some(xo) = row.get_mut(i) {
                        *xo = xq;
                    }
                }
            }
        }
    }
    Ok(())
}

/// The guidance against a naive 1x1 R; the OCA on a tiny cube: its embedding, fusion and head
/// against naive convs of what it reported, its softmax stage within one step of a naive f64
/// softmax of the dequantised head and cost, and its reports (guidance first) against the f32
/// block's, id by id and length by length.
#[cfg(test)]
mod tests {
    use super::*;
    use crate::blocks::oca as f32_oca;
    use crate::merge::tests::{parse, VocabData};
    use crate::qblocks::decoder::tests::Layer;
    use crate::qblocks::head::tests::conv333;
    use crate::qblocks::tests::{Record, Table};
    use crate::qops::testutil::{assert_lsb, Rng};
    use crate::qops::QParams;
    use crate::weights::{AsppT, Conv, Norm, Oca as F32Oca, QLin};
    use std::format;
    use std::vec;
    use std::vec::Vec;

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn guidance_is_a_relu_1x1_into_the_second_part_of_eg() {
        let mut rng = Rng::new(1301);
        for case in 0..40 {
            let (f3d, d, n) = (rng.range(1, 9), rng.range(1, 9), rng.range(1, 20));
            let gs = Layer::random(&mut rng, GUIDE, f3d);
            let w = Oca { gs: gs.conv(), ..Oca::default() };
            let table = Table::random(&mut rng, usize::from(qt::OCA) + 1);
            let x = rng.i8s(f3d * n);
            let mut eg = vec![0x55; (d + GUIDE) * n];
            let mut obs = Record::default();
            let mut cx = QContext::new(table.view(), &mut obs);
            let (zx, q) = (cx.zero(qt::V3D), cx.params(qt::OCA + k::GS));
            let v3d = QTensor { data: &x, id: qt::V3D };
            guidance(&mut cx, &w, (f3d, d, n), v3d, &mut eg).expect("eg of (d + 8) n");
            let want = gs.pw(&x, zx, n, (q.zero, true));
            assert_eq!(eg[..d * n], vec![0x55; d * n], "case {case}: the embedding's part");
            assert_eq!(eg[d * n..], want, "case {case}");
            assert_eq!(obs.tensors, [(qt::OCA + k::GS, want, q)], "case {case}");
            let mut cx = QContext::new(table.view(), &mut obs);
            for len in [d * n - 1, (d + GUIDE) * n - 1] {
                let r = guidance(&mut cx, &w, (f3d, d, n), v3d, &mut eg[..len]);
                assert_eq!(r, Err(Error::Internal), "case {case}: eg of {len}");
            }
        }
    }

    /// The int8 OCA's layers for `d` channels, and an f32 OCA of the same shapes (random
    /// values: only its reports are compared).
    struct Layers {
        convs: Vec<Layer>,
        lins: [(Vec<i8>, Vec<i32>, Vec<f32>); 3],
        norms: [Vec<f32>; 4],
        f32s: Vec<(Vec<f32>, Vec<f32>)>,
    }

    // Indices into `Layers::convs`: embed, fuse, the ASPP's twelve, fc1, fc2, head.
    const EMBED: usize = 0;
    const FUSE: usize = 1;
    const ASPP: usize = 2;
    const FC1: usize = 14;
    const FC2: usize = 15;
    const HEAD: usize = 16;

    impl Layers {
        fn random(rng: &mut Rng, d: usize, f3d: usize) -> Self {
            let mut shapes = vec![(d, 27), (d, d + GUIDE)];
            for _ in 0..3 {
                shapes.extend([(d, 27), (d, d), (d, 27), (d, d)]);
            }
            shapes.extend([(2 * d, d), (d, 2 * d), (1, 27 * d)]);
            let convs = shapes.iter().map(|&(cout, taps)| Layer::random(rng, cout, taps)).collect();
            // q and k (d + 8 columns, the first d act on the token) and v; accumulators of
            // about 1e5 dequantise to a few units.
            let mut lin = |cin: usize| {
                let bias = (0..d).map(|_| rng.int(-5000, 5000) as i32).collect();
                (rng.i8s(d * cin), bias, rng.vec(d, 1e-5, 5e-5))
            };
            let lins = [lin(d + GUIDE), lin(d + GUIDE), lin(d)];
            let norms = [
                rng.vec(d, 0.5, 1.5),
                rng.vec(d, -0.5, 0.5),
                rng.vec(d, 0.5, 1.5),
                rng.vec(d, -0.5, 0.5),
            ];
            // f32: gs, the 17 convs above, then q, k, v.
            let mut f = vec![(GUIDE, f3d)];
            f.extend(&shapes);
            f.extend([(d, d + GUIDE), (d, d + GUIDE), (d, d)]);
            let f32s = f
                .iter()
                .map(|&(cout, taps)| (rng.vec(cout * taps, -0.3, 0.3), rng.vec(cout, -0.1, 0.1)))
                .collect();
            Self { convs, lins, norms, f32s }
        }

        fn int8(&self) -> Oca<'_> {
            let c = |i: usize| self.convs[i].conv();
            let lin = |i: usize| {
                let (w, bias, deq) = &self.lins[i];
                QLin { w, bias, deq }
            };
            Oca {
                embed: c(EMBED),
                fuse: c(FUSE),
                aspp: AsppT {
                    branch: core::array::from_fn(|b| core::array::from_fn(|j| c(ASPP + 4 * b + j))),
                },
                ln1: Norm { gamma: &self.norms[0], beta: &self.norms[1] },
                q: lin(0),
                k: lin(1),
                v: lin(2),
                ln2: Norm { gamma: &self.norms[2], beta: &self.norms[3] },
                fc1: c(FC1),
                fc2: c(FC2),
                head: c(HEAD),
                ..Oca::default()
            }
        }

        fn f32(&self) -> F32Oca<'_> {
            let c = |i: usize| Conv { w: &self.f32s[i].0, b: &self.f32s[i].1 };
            F32Oca {
                gs: c(0),
                embed: c(1 + EMBED),
                fuse: c(1 + FUSE),
                aspp: AsppT {
                    branch: core::array::from_fn(|b| {
                        core::array::from_fn(|j| c(1 + ASPP + 4 * b + j))
                    }),
                },
                guidance: Conv::default(),
                ln1: Norm { gamma: &self.norms[0], beta: &self.norms[1] },
                q: c(18),
                k: c(19),
                v: c(20),
                ln2: Norm { gamma: &self.norms[2], beta: &self.norms[3] },
                fc1: c(1 + FC1),
                fc2: c(1 + FC2),
                head: c(1 + HEAD),
            }
        }
    }

    /// A table for ids `0..=OCA + P`: random, but `[x; gs]` tied (as the converter ties
    /// them), the head and the cost at scales whose sums spread the softmax, `p` on `[0, 1]`.
    fn table(rng: &mut Rng) -> Table {
        let o = |kk: u16| usize::from(qt::OCA + kk);
        let mut q: Vec<(f32, i32)> =
            (0..=o(k::P)).map(|_| (rng.uniform(0.002, 0.2), rng.zero())).collect();
        q[o(k::GS)] = q[o(k::EMBED)];
        for id in [o(k::HEAD), usize::from(qt::COST)] {
            q[id] = (rng.uniform(0.005, 0.015), rng.zero());
        }
        let p = QParams::from_range(0.0, 1.0);
        q[o(k::P)] = (p.scale, p.zero);
        Table::new(&q)
    }

    /// The slices reported as `id`, in order.
    fn slices(obs: &Record, id: u16) -> Vec<&Vec<i8>> {
        obs.tensors.iter().filter(|t| t.0 == id).map(|t| &t.1).collect()
    }

    /// The OCA's buffers for `nc` classes over `level` (filled with 0x55).
    struct OcaBuffers {
        eg: Vec<i8>,
        f: Vec<i8>,
        temps: [Vec<i8>; 3],
        x: Vec<i8>,
        p: Vec<i8>,
    }

    impl OcaBuffers {
        fn new(level: Volume, nc: usize) -> Self {
            let (dn, n) = (level.len(), level.voxels());
            Self {
                eg: vec![0x55; dn + GUIDE * n],
                f: vec![0x55; dn],
                temps: [0; 3].map(|_| vec![0x55; dn]),
                x: vec![0x55; nc * dn],
                p: vec![0x55; nc * n],
            }
        }

        fn run(
            &mut self,
            cx: &mut QContext<'_, '_, Record>,
            (w, v): (&Oca<'_>, &Vocab<'_>),
            level: Volume,
            cost: &[i8],
        ) -> Result<(), Error> {
            let [ta, tb, tc] = &mut self.temps;
            let b = Buffers {
                cost,
                eg: &mut self.eg,
                f: &mut self.f,
                temps: [ta, tb, tc],
                x: &mut self.x,
                p: &mut self.p,
            };
            oca(cx, w, v, level, b)
        }
    }

    #[derive(Default)]
    struct Lengths(Vec<(u16, usize)>);

    impl crate::observer::Observer for Lengths {
        fn tensor(&mut self, id: u16, data: &[f32]) {
            self.0.push((id, data.len()));
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn oca_embeds_fuses_and_softmaxes_each_voxel_over_the_classes() {
        let mut rng = Rng::new(1302);
        let mut informative = 0;
        for case in 0..8 {
            let (d, nc, f3d) = (rng.range(1, MAX_D + 1), rng.range(2, 6), 3);
            let size = [2, rng.range(1, 3), 2];
            let (n, level) = (vox(size), Volume { c: d, size });
            let dn = d * n;
            let layers = Layers::random(&mut rng, d, f3d);
            let w = layers.int8();
            let words = VocabData::new(&vec![0; nc]).blob();
            let mut v = parse(&words);
            let qk: [Vec<i32>; 2] =
                [0, 1].map(|_| (0..nc * d).map(|_| rng.int(-20_000, 20_000) as i32).collect());
            (v.q_bias, v.k_bias) = (&qk[0], &qk[1]);
            let table = table(&mut rng);
            let gs = Layer::random(&mut rng, GUIDE, f3d);
            let w = Oca { gs: gs.conv(), ..w };
            let (x3d, cost) = (rng.i8s(f3d * n), rng.i8s(nc * n));
            let mut b = OcaBuffers::new(level, nc);
            let mut obs = Record::default();
            let mut cx = QContext::new(table.view(), &mut obs);
            let q = |id: u16| cx.params(id);
            let (qc, qe, qf, qx2, qh, qp) = (
                q(qt::COST),
                q(qt::OCA + k::EMBED),
                q(qt::OCA + k::FUSE),
                q(qt::OCA + k::X2),
                q(qt::OCA + k::HEAD),
                q(qt::OCA + k::P),
            );
            let v3d = QTensor { data: &x3d, id: qt::V3D };
            guidance(&mut cx, &w, (f3d, d, n), v3d, &mut b.eg).expect("eg of (d + 8) n");
            let gsq = b.eg[dn..].to_vec();
            b.run(&mut cx, (&w, &v), level, &cost).expect("a level the kernel is written for");
            let (x, p) = (&b.x, &b.p);
            let (embeds, fused, heads) = (
                slices(&obs, qt::OCA + k::EMBED),
                slices(&obs, qt::OCA + k::FUSE),
                slices(&obs, qt::OCA + k::HEAD),
            );
            assert_eq!((embeds.len(), fused.len(), heads.len()), (nc, nc, nc), "case {case}");
            for l in 0..nc {
                let c_l = &cost[l * n..(l + 1) * n];
                let want = conv333(&layers.convs[EMBED], c_l, qc.zero, (1, size), (qe.zero, true));
                assert_eq!(*embeds[l], want, "case {case}: class {l}'s embedding");
                let cat: Vec<i8> = want.iter().chain(&gsq).copied().collect();
                let want = layers.convs[FUSE].pw(&cat, qe.zero, n, (qf.zero, true));
                assert_eq!(*fused[l], want, "case {case}: class {l}'s [x; gs] fusion");
                let x_l = &x[l * dn..(l + 1) * dn];
                let want = conv333(&layers.convs[HEAD], x_l, qx2.zero, (d, size), (qh.zero, false));
                assert_eq!(*heads[l], want, "case {case}: class {l}'s head");
            }
            let mut naive = vec![0.0f32; nc * n];
            for i in 0..n {
                let s: Vec<f64> = (0..nc)
                    .map(|l| f64::from(qh.dequantize(heads[l][i]) + qc.dequantize(cost[l * n + i])))
                    .collect();
                let mx = s.iter().fold(f64::NEG_INFINITY, |a, &b| a.max(b));
                let sum: f64 = s.iter().map(|&v| libm::exp(v - mx)).sum();
                for l in 0..nc {
                    naive[l * n + i] = (libm::exp(s[l] - mx) / sum) as f32;
                }
            }
            let what = format!("case {case}: against the f64 softmax");
            informative += usize::from(assert_lsb(p, &naive, &qp, 1, &what));
            assert_eq!(obs.tensors.last(), Some(&(qt::OCA + k::P, p.clone(), qp)), "case {case}");
            // The f32 block reports the same ids with the same lengths, in the same order.
            let fw = layers.f32();
            let (v3d, costf) = (vec![0.5f32; f3d * n], vec![0.1f32; nc * n]);
            let [mut xf, mut pf, mut egf, mut ff, mut taf, mut tbf] =
                [nc * dn, nc * n, (d + GUIDE) * n, dn, dn, dn].map(|len| vec![0.0f32; len]);
            let fb = f32_oca::Buffers {
                v3d: &v3d,
                cost: &costf,
                x: &mut xf,
                p: &mut pf,
                eg: &mut egf,
                f: &mut ff,
                ta: &mut taf,
                tb: &mut tbf,
            };
            let mut lens = Lengths::default();
            f32_oca::oca(&fw, &v, [f3d, d], size, fb, &mut lens);
            let got: Vec<(u16, usize)> = obs.tensors.iter().map(|t| (t.0, t.1.len())).collect();
            assert_eq!(got, lens.0, "case {case}: the reports against the f32 pass's");
        }
        assert!(informative >= 4, "{informative}");
    }

    #[test]
    fn oca_rejects_levels_and_vocabularies_the_kernel_is_not_written_for() {
        let mut rng = Rng::new(1303);
        let (nc, size) = (2, [1, 1, 2]);
        let n = vox(size);
        let table = table(&mut rng);
        let words = VocabData::new(&vec![0; nc]).blob();
        let f32_vocab = parse(&words);
        for (case, d) in [(0, MAX_D), (1, MAX_D + 1), (2, 2)] {
            let layers = Layers::random(&mut rng, d, 1);
            let w = layers.int8();
            let qk = vec![0i32; nc * d];
            let mut v = f32_vocab;
            if case != 2 {
                (v.q_bias, v.k_bias) = (&qk, &qk);
            }
            let (cost, level) = (rng.i8s(nc * n), Volume { c: d, size });
            let mut obs = Record::default();
            let mut cx = QContext::new(table.view(), &mut obs);
            // d = MAX_D runs; past it, or without the int8 vocabulary's q and k biases, an
            // error and no panic; so does a cost shorter than the classes'.
            let want = if case == 0 { Ok(()) } else { Err(Error::Internal) };
            let got = OcaBuffers::new(level, nc).run(&mut cx, (&w, &v), level, &cost);
            assert_eq!(got, want, "d {d}");
            let short = OcaBuffers::new(level, nc).run(&mut cx, (&w, &v), level, &cost[1..]);
            assert_eq!(short, Err(Error::Internal), "d {d}: a short cost");
        }
    }
}
