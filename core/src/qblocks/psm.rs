//! Blocks 5 and 6 in int8: P-SMamba on the polar grid (SPEC section 4) and the polar down.
//! LayerNorm, the selective scan, the state fusion and the gate are f32 islands on
//! dequantised values; everything else is int8.
//!
//! A block's tensors are `base + k` for `k` of [`crate::qtensor::psm`].

use super::unet::residual;
use super::{lut, QContext, QTensor};
use crate::error::Error;
use crate::observer::Observer;
use crate::ops::activation::{silu, softplus};
use crate::ops::layer_norm::{layer_norm_vec, LayerNorm};
use crate::ops::pointwise::Pointwise;
use crate::ops::polar::PolarDw3x3;
use crate::qops::elementwise::{add_q, lut_q, lut_q_inplace};
use crate::qops::pointwise::{linear_batch_q, pointwise_q, PreparedLinear};
use crate::qops::polar::polar_dw3x3_q;
use crate::qops::{QParams, Requant};
use crate::qtensor as qt;
use crate::qtensor::psm as k;
use crate::span::Span;
use crate::weights::{Int8, Norm, PsmBlockT, QConv};

type PsmBlock<'a> = PsmBlockT<'a, Int8>;

/// Scratch of one block (the plan's buffers): `t` is `C x L`, `a` and `u` are `D x L`
/// (D = 2C), `h` is `D x` [`h_rings`]`(R) x P`, `cc` is `L`. The gate `z` is never stored: it
/// is computed per position where the gate needs it.
pub struct Scratch<'s> {
    /// The residual branches' outputs.
    pub t: &'s mut [i8],
    /// `a` of `in_proj`, then the gated `y`.
    pub a: &'s mut [i8],
    /// `u = SiLU(dw3x3(a))`.
    pub u: &'s mut [i8],
    /// The scan state of the last [`h_rings`] rings (f32), ring `r` in slot `r % h_rings`.
    pub h: &'s mut [f32],
    /// `C_t` per position (f32).
    pub cc: &'s mut [f32],
}

/// The state fusion's reach in rings: its widest stencil (dilation 5) reads `h` of rings
/// `r - 5 ..= r + 5` for ring `r`'s `h'`.
const REACH: usize = 5;

/// Rings of scan state a block keeps at once (SPEC section 4's 11-ring window): all `R` when
/// `R <= 2 REACH + 1`.
pub const fn h_rings(r: usize) -> usize {
    if r < 2 * REACH + 1 {
        r
    } else {
        2 * REACH + 1
    }
}

/// `C` channels over the `R x P` polar grid.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Polar {
    /// Channels.
    pub c: usize,
    /// Rings R and azimuth bins P.
    pub rp: [usize; 2],
}

impl Polar {
    const fn positions(&self) -> usize {
        self.rp[0] * self.rp[1]
    }
    /// The stride-1 depthwise 3x3 over `c` channels of this grid.
    const fn dw(&self, c: usize, dilation: usize) -> PolarDw3x3 {
        PolarDw3x3 { c, r: self.rp[0], p: self.rp[1], dilation, stride: 1 }
    }
}

/// A polar depthwise 3x3 layer of `k` writing tensor `out_id`.
fn dw3x3<O: Observer>(
    cx: &QContext<'_, '_, O>,
    k: &QConv<'_>,
    (shape, relu): (PolarDw3x3, bool),
    x: QTensor<'_>,
    out: &mut [i8],
    out_id: u16,
) {
    let rq = cx.requant(k, out_id, relu);
    polar_dw3x3_q(shape, x.data, cx.zero(x.id), k.w, k.bias, rq, out);
}

/// One P-SMamba block on `x` (`C x R x P`, quantised as `x_id`), in place; on return `x` is
/// quantised as `base + X4`.
///
/// # Errors
/// [`Error::Internal`] for scratch or weights the plan and the blob's parse rule out.
pub fn block<O: Observer>(
    cx: &mut QContext<'_, '_, O>,
    w: &PsmBlock<'_>,
    g: Polar,
    x: &mut [i8],
    x_id: u16,
    base: u16,
    s: &mut Scratch<'_>,
) -> Result<(), Error> {
    let l = g.positions();
    let (c, d) = (g.c, 2 * g.c);
    if l == 0 || g.rp[1] == 0 || c == 0 {
        return Err(Error::Internal);
    }
    let t = s.t.head_mut(c * l)?;
    // x = x + dw3x3(x)
    dw3x3(cx, &w.dw1, (g.dw(c, 1), false), QTensor { data: x, id: x_id }, t, base + k::DW1);
    cx.report(base + k::DW1, t);
    residual(cx, (x, x_id), QTensor { data: t, id: base + k::DW1 }, (base + k::X1, false));
    // LN (f32) per position, quantised.
    let (qx1, qln1) = (cx.params(base + k::X1), cx.params(base + k::LN1));
    layer_norm_q((x, qx1), &w.ln1, LayerNorm { c, n: l }, t, qln1);
    cx.report(base + k::LN1, t);
    let (a, u) = (s.a.head_mut(d * l)?, s.u.head_mut(d * l)?);
    in_proj_a(cx, w, g, QTensor { data: t, id: base + k::LN1 }, a, base)?;
    // u = SiLU(dw3x3(a))
    let cv = &w.ssm.conv;
    dw3x3(cx, cv, (g.dw(d, 1), false), QTensor { data: a, id: base + k::A }, u, base + k::CONV);
    cx.report(base + k::A, a);
    cx.report(base + k::CONV, u);
    lut_q_inplace(lut(w.ssm.silu)?, u);
    cx.report(base + k::U, u);
    let (h, cc) = (s.h.head_mut(d * h_rings(g.rp[0]) * g.rp[1])?, s.cc.head_mut(l)?);
    let u = QTensor { data: u, id: base + k::U };
    let ln1 = QTensor { data: t, id: base + k::LN1 };
    // The scan, ring by ring, and ring `r`'s gate as soon as ring `r + REACH` is scanned:
    // y_t = C_t h'_t + D u_t, LN(y) * SiLU(z), quantised over `a` (dead by now).
    let mut scan = Scan::new(cx, w, g, u)?;
    let gate = Gate::new(cx, w, g, u, ln1, base)?;
    let mut next = 0;
    for ring in 0..g.rp[0] {
        scan.ring(w, ring, h, cc)?;
        while next + REACH <= ring {
            gate.ring(cx, w, next, (h, cc), a)?;
            next += 1;
        }
    }
    while next < g.rp[0] {
        gate.ring(cx, w, next, (h, cc), a)?;
        next += 1;
    }
    let op = &w.ssm.out_proj;
    let rq = cx.requant(op, base + k::OUT, false);
    let zg = cx.zero(base + k::GATED);
    pointwise_q(Pointwise { cin: d, cout: c, n: l }, a, zg, op.w, op.bias, rq, t);
    cx.report(base + k::GATED, a);
    cx.report(base + k::OUT, t);
    let out = QTensor { data: t, id: base + k::OUT };
    residual(cx, (x, base + k::X1), out, (base + k::X2, false));
    // x = x + dw3x3(x)
    let x2 = QTensor { data: x, id: base + k::X2 };
    dw3x3(cx, &w.dw2, (g.dw(c, 1), false), x2, t, base + k::DW2);
    cx.report(base + k::DW2, t);
    let dw2 = QTensor { data: t, id: base + k::DW2 };
    residual(cx, (x, base + k::X2), dw2, (base + k::X3, false));
    // x = x + MLP(LN(x)), per position.
    mlp(cx, w, g, x, base)?;
    cx.report(base + k::X4, x);
    Ok(())
}

/// `in_proj`'s rows `a` as one 1x1 over the whole map (its rows `z` are [`Gate`]'s, per
/// position).
fn in_proj_a<O: Observer>(
    cx: &QContext<'_, '_, O>,
    w: &PsmBlock<'_>,
    g: Polar,
    x: QTensor<'_>,
    a: &mut [i8],
    base: u16,
) -> Result<(), Error> {
    let (c, d) = (g.c, 2 * g.c);
    let ip = &w.ssm.in_proj;
    let (wa, ba, ra) = (ip.w.head(d * c)?, ip.bias.head(d)?, ip.rq.head(2 * d)?);
    let shape = Pointwise { cin: c, cout: d, n: g.positions() };
    let rq_a = Requant { mult: ra, zero: cx.zero(base + k::A), relu: false };
    pointwise_q(shape, x.data, cx.zero(x.id), wa, ba, rq_a, a);
    Ok(())
}

/// The selective scan (N = 1, f32 island), one ring at a time in the spiral order: per
/// position, `x_proj`'s accumulators dequantised to `[dt; B; C]`, `dt_proj` and softplus, then
/// `h_t = exp(delta_t A) h_{t-1} + delta_t B_t u_t`; stores `h` in the ring's slot of the
/// window and `C_t`.
struct Scan<'u> {
    g: Polar,
    u: &'u [i8],
    qu: QParams,
    state: [f32; 128],
    av: [f32; 128],
}

impl<'u> Scan<'u> {
    fn new<O: Observer>(
        cx: &QContext<'_, '_, O>,
        w: &PsmBlock<'_>,
        g: Polar,
        u: QTensor<'u>,
    ) -> Result<Self, Error> {
        let d = 2 * g.c;
        if g.positions() == 0 || d > 128 {
            return Err(Error::Internal);
        }
        let mut av = [0.0f32; 128];
        for (x, &al) in av.iter_mut().zip(w.ssm.a_log) {
            *x = -libm::expf(al);
        }
        Ok(Self { g, u: u.data, qu: cx.params(u.id), state: [0.0; 128], av })
    }

    /// Scans ring `ring` (after rings `0 .. ring`).
    fn ring(
        &mut self,
        w: &PsmBlock<'_>,
        ring: usize,
        h: &mut [f32],
        cc: &mut [f32],
    ) -> Result<(), Error> {
        let (l, d, r, [rr, pp]) =
            (self.g.positions(), 2 * self.g.c, self.g.c.div_ceil(16), self.g.rp);
        let slot = ring.checked_rem(h_rings(rr)).ok_or(Error::Internal)? * pp;
        let window = h_rings(rr) * pp;
        if l == 0 || r == 0 || window == 0 {
            return Err(Error::Internal);
        }
        let (state, av) = (self.state.head_mut(d)?, self.av.head(d)?);
        let mut ut = [0i8; 128];
        let mut acc = [0i32; 8];
        let (ut, acc) = (ut.head_mut(d)?, acc.head_mut(r + 2)?);
        let xp = &w.ssm.x_proj;
        let x_proj = PreparedLinear::new(xp.w, d, self.qu.zero);
        for (p, ctt) in cc.span_mut(ring * pp, pp)?.iter_mut().enumerate() {
            let tt = ring * pp + p;
            for (o, row) in ut.iter_mut().zip(self.u.chunks_exact(l)) {
                *o = row.get(tt).copied().unwrap_or(0);
            }
            x_proj.sums(ut, xp.bias, acc);
            let mut dr = [0.0f32; 8];
            for ((v, &aj), &deq) in dr.iter_mut().zip(acc.iter()).zip(xp.deq) {
                *v = aj as f32 * deq;
            }
            let (Some(&bt), Some(&ct)) = (dr.get(r), dr.get(r + 1)) else {
                return Err(Error::Internal);
            };
            *ctt = ct;
            let dr = dr.head(r)?;
            let lanes = state.iter_mut().zip(ut.iter()).zip(av.iter()).zip(w.ssm.dt_b);
            let lanes = lanes.zip(w.ssm.dt_w.chunks_exact(r)).zip(h.chunks_exact_mut(window));
            for (((((st, &utc), &avc), &dtb), dtw), hrow) in lanes {
                let mut dt = dtb;
                for (&wj, &drj) in dtw.iter().zip(dr) {
                    dt += wj * drj;
                }
                let delta = softplus(dt);
                let uv = self.qu.dequantize(utc);
                *st = libm::expf(delta * avc) * *st + delta * bt * uv;
                if let Some(ho) = hrow.get_mut(slot + p) {
                    *ho = *st;
                }
            }
        }
        Ok(())
    }
}

/// The state fusion `h' = sum_k dw_k(h)` (dilations 1, 3, 5) over the ring window,
/// `y_t = C_t h'_t + D u_t`, then `LN(y) * SiLU(z)` quantised into `out` (f32 island, one
/// position at a time), with `z` (`in_proj`'s rows past `a`) computed for that position from
/// `LN1(x)` and reported.
struct Gate<'b> {
    g: Polar,
    u: &'b [i8],
    ln1: &'b [i8],
    z_rq: Requant<'b>,
    z_w: &'b [i8],
    z_b: &'b [i32],
    qs: [QParams; 4],
    ids: [u16; 2],
    /// `SiLU(z)` of every int8 `z` (index `z as u8`): the same f32 values as computing it per
    /// position, one `expf` per code instead of one per position and channel.
    silu_z: [f32; 256],
}

impl<'b> Gate<'b> {
    fn new<O: Observer>(
        cx: &QContext<'_, '_, O>,
        w: &'b PsmBlock<'_>,
        g: Polar,
        u: QTensor<'b>,
        ln1: QTensor<'b>,
        base: u16,
    ) -> Result<Self, Error> {
        let (c, d) = (g.c, 2 * g.c);
        if g.positions() == 0 || g.rp[1] == 0 || d > 128 || c > 64 {
            return Err(Error::Internal);
        }
        let ip = &w.ssm.in_proj;
        let (z_w, z_b) = (ip.w.span(d * c, d * c)?, ip.bias.span(d, d)?);
        let z_rq =
            Requant { mult: ip.rq.span(2 * d, 2 * d)?, zero: cx.zero(base + k::Z), relu: false };
        let (z_id, out_id) = (base + k::Z, base + k::GATED);
        let qs = [cx.params(u.id), cx.params(z_id), cx.params(out_id), cx.params(ln1.id)];
        let qz = qs[1];
        let silu_z = core::array::from_fn(|code| silu(qz.dequantize(code as u8 as i8)));
        let (u, ln1, ids) = (u.data, ln1.data, [z_id, out_id]);
        Ok(Self { g, u, ln1, z_rq, z_w, z_b, qs, ids, silu_z })
    }

    /// Gates ring `ring` (rings up to `ring + REACH` scanned, none past `ring + REACH` yet
    /// over the window's slots of rings `ring - REACH ..`).
    fn ring<O: Observer>(
        &self,
        cx: &mut QContext<'_, '_, O>,
        w: &PsmBlock<'_>,
        ring: usize,
        (h, cc): (&[f32], &[f32]),
        out: &mut [i8],
    ) -> Result<(), Error> {
        let (c, d, l, rp) = (self.g.c, 2 * self.g.c, self.g.positions(), self.g.rp);
        let [qu, _, qg, qln] = self.qs;
        let (slots, pp) = (h_rings(rp[0]), rp[1]);
        let window = slots * pp;
        if l == 0 || window == 0 {
            return Err(Error::Internal);
        }
        let mut y = [0.0f32; 128];
        let mut yn = [0.0f32; 128];
        // z for the next Z_BATCH positions of the ring, position-major.
        let mut xs = [0i8; Z_BATCH * 64];
        let mut zs = [0i8; Z_BATCH * 128];
        let (y, yn) = (y.head_mut(d)?, yn.head_mut(d)?);
        let [f1, f3, f5] = w.ssm.fuse;
        // `y` of the QUAD positions from `q0` on, per channel (QUAD_MAX_D channels).
        let mut y4 = [[0.0f32; QUAD]; QUAD_MAX_D];
        let mut q0 = usize::MAX;
        let cring = cc.span(ring * pp, pp)?;
        for (p, &ct) in cring.iter().enumerate() {
            let tt = ring * pp + p;
            if p % Z_BATCH == 0 {
                let nb = Z_BATCH.min(pp - p);
                let xs = xs.head_mut(nb * c)?;
                for (j, x_j) in xs.chunks_exact_mut(c.max(1)).enumerate() {
                    for (o, row) in x_j.iter_mut().zip(self.ln1.chunks_exact(l)) {
                        *o = row.get(tt + j).copied().unwrap_or(0);
                    }
                }
                let shape = Pointwise { cin: c, cout: d, n: nb };
                let zs = zs.head_mut(nb * d)?;
                linear_batch_q(shape, xs, qln.zero, self.z_w, self.z_b, self.z_rq, zs);
            }
            let zt = zs.span((p % Z_BATCH) * d, d)?;
            // Four interior positions at a time (their taps one step apart along the row): the
            // same terms in the same order per position, four lanes per multiply and add.
            let quad_start = p >= 5 && (p - 5) % QUAD == 0 && p + QUAD + 4 < pp && d <= QUAD_MAX_D;
            let in_quad = p.checked_sub(q0).is_some_and(|q| q < QUAD);
            if quad_start || !in_quad {
                let taps = self.taps(ring, p, slots);
                if quad_start {
                    let ct4 = cring.span(p, QUAD)?;
                    let [s1, s3, s5] = taps.map(|row| [row[0], row[3], row[6]]);
                    let per_ch = y4.iter_mut().zip(h.chunks_exact(window));
                    let per_ch = per_ch.zip(self.u.chunks_exact(l)).zip(w.ssm.d);
                    for (ch, (((y_ch, hrow), uc), &dc)) in per_ch.enumerate().take(d) {
                        let (k1, k3, k5) =
                            (f1.span(9 * ch, 9)?, f3.span(9 * ch, 9)?, f5.span(9 * ch, 9)?);
                        let (a1, a3, a5) = (
                            taps9x4::<1>(k1, hrow, s1),
                            taps9x4::<3>(k3, hrow, s3),
                            taps9x4::<5>(k5, hrow, s5),
                        );
                        let lanes = y_ch.iter_mut().zip(ct4).zip(uc.span(tt, QUAD)?);
                        for (q, ((yq, &ctq), &uq)) in lanes.enumerate() {
                            let hf = 0.0f32 + a1[q] + a3[q] + a5[q];
                            *yq = ctq * hf + dc * qu.dequantize(uq);
                        }
                    }
                    q0 = p;
                } else {
                    // Away from the azimuth seam each dilation's three taps of a ring are one
                    // slice of the window row, read at fixed steps (no per-tap range check);
                    // the same terms in the same order as the 27 offsets.
                    let interior = p >= 5 && p + 5 < pp;
                    let starts = taps.map(|row| [row[0], row[3], row[6]]);
                    let per_ch = y.iter_mut().zip(h.chunks_exact(window));
                    let per_ch = per_ch.zip(self.u.chunks_exact(l)).zip(w.ssm.d);
                    for (ch, (((yc, hrow), uc), &dc)) in per_ch.enumerate() {
                        let (k1, k3, k5) =
                            (f1.span(9 * ch, 9)?, f3.span(9 * ch, 9)?, f5.span(9 * ch, 9)?);
                        let mut hf = 0.0f32;
                        if interior {
                            let [s1, s3, s5] = starts;
                            hf += taps9::<1>(k1, hrow, s1);
                            hf += taps9::<3>(k3, hrow, s3);
                            hf += taps9::<5>(k5, hrow, s5);
                        } else {
                            for (kw, at) in [k1, k3, k5].into_iter().zip(&taps) {
                                let mut acc = 0.0f32;
                                for (&kv, &i) in kw.iter().zip(at) {
                                    acc += kv * hrow.get(i).copied().unwrap_or(0.0);
                                }
                                hf += acc;
                            }
                        }
                        *yc = ct * hf + dc * qu.dequantize(uc.get(tt).copied().unwrap_or(0));
                    }
                }
            }
            // A quad's position: its `y`, computed above for the four.
            if let Some(q) = p.checked_sub(q0).filter(|&q| q < QUAD) {
                for (yc, y_ch) in y.iter_mut().zip(&y4) {
                    *yc = y_ch.get(q).copied().unwrap_or(0.0);
                }
            }
            layer_norm_vec(y, w.ssm.out_norm.gamma, w.ssm.out_norm.beta, yn);
            cx.report(self.ids[0], zt);
            for ((&v, &zv), oc) in yn.iter().zip(zt.iter()).zip(out.chunks_exact_mut(l)) {
                if let Some(o) = oc.get_mut(tt) {
                    *o = qg.quantize(v * self.silu_z[usize::from(zv as u8)]);
                }
            }
        }
        Ok(())
    }

    /// The window offsets of position `p` of ring `ring`'s 27 fusion taps (3 dilations x 3 x
    /// 3), the same for every channel: the ring clamped, then its slot; the azimuth wrapped.
    fn taps(&self, ring: usize, p: usize, slots: usize) -> [[usize; 9]; 3] {
        let (rr, pp) = (self.g.rp[0] as isize, self.g.rp[1]);
        let (ri, pi, ppi) = (ring as isize, p as isize, pp as isize);
        let mut taps = [[0usize; 9]; 3];
        for (row, dil) in taps.iter_mut().zip([1isize, 3, 5]) {
            for (dr, three) in (-1..=1isize).zip(row.chunks_exact_mut(3)) {
                // (max, min and checked_rem_euclid: clamp and rem_euclid can panic.)
                let rr_i = (ri + dil * dr).max(0).min(rr - 1) as usize;
                let at = rr_i.checked_rem(slots).unwrap_or(0) * pp;
                for (dp, t) in (-1..=1isize).zip(three) {
                    *t = at + (pi + dil * dp).checked_rem_euclid(ppi).unwrap_or(0) as usize;
                }
            }
        }
        taps
    }
}

/// Positions per batch of the gate's `z` projection ([`linear_batch_q`]): 64 rather than 32
/// (one call, its 8 KiB tile zeroed, per 64) took 0.14 % (M7) and 0.2 % (M55) off the pass for
/// 6 KiB of stack. (The MLP's batches at 64 took 0.4 % more but raised the stack's high-water
/// mark to 63 KiB of 64 on the M7: they stay at 32.)
const Z_BATCH: usize = 64;

/// Positions per group of the gate's vectorised state fusion ([`taps9x4`]).
const QUAD: usize = 4;

/// Channels up to which the gate fuses [`QUAD`] positions at a time (the `tiny` model's 32 and
/// 64; wider blocks fuse one position at a time).
const QUAD_MAX_D: usize = 64;

/// [`taps9`] for the four positions `p .. p + 3` of a row, `starts` those of `p` (each
/// position's taps one step right of the previous one's): per position the same terms in the
/// same order from 0, a tap outside `hrow` read as 0.
#[inline(always)]
fn taps9x4<const D: usize>(kw: &[f32], hrow: &[f32], starts: [usize; 3]) -> [f32; QUAD] {
    match taps9x4_inside::<D>(kw, hrow, starts) {
        Some(acc) => acc,
        None => taps9x4_checked::<D>(kw, hrow, starts),
    }
}

/// [`taps9x4`] when each of the three rows' taps lies inside `hrow` (`None` otherwise): one
/// range check a row, then no branch, which LLVM makes four-lane `vmul.f32` / `vadd.f32` on
/// Helium (the same terms in the same order; it kept the per-tap form scalar).
#[inline(always)]
fn taps9x4_inside<const D: usize>(
    kw: &[f32],
    hrow: &[f32],
    starts: [usize; 3],
) -> Option<[f32; QUAD]> {
    let mut acc = [0.0f32; QUAD];
    for (k3, s) in kw.chunks_exact(3).zip(starts) {
        let row = hrow.get(s..s.checked_add(2 * D + QUAD)?)?;
        for (j, &k) in k3.iter().enumerate() {
            let h = row.get(D * j..D * j + QUAD)?;
            for (a, &v) in acc.iter_mut().zip(h) {
                *a += k * v;
            }
        }
    }
    Some(acc)
}

/// [`taps9x4`] with a range check per tap, a tap outside `hrow` read as 0.
#[inline(always)]
fn taps9x4_checked<const D: usize>(kw: &[f32], hrow: &[f32], starts: [usize; 3]) -> [f32; QUAD] {
    let mut acc = [0.0f32; QUAD];
    for (k3, s) in kw.chunks_exact(3).zip(starts) {
        for (j, &k) in k3.iter().enumerate() {
            let at = s + D * j;
            match hrow.get(at..at + QUAD) {
                Some(h) => {
                    for (a, &v) in acc.iter_mut().zip(h) {
                        *a += k * v;
                    }
                }
                None => {
                    for (q, a) in acc.iter_mut().enumerate() {
                        *a += k * hrow.get(at + q).copied().unwrap_or(0.0);
                    }
                }
            }
        }
    }
    acc
}

/// One dilation's 3 x 3 taps of the state fusion away from the azimuth seam:
/// `sum_(r, j) kw[3 r + j] h[starts[r] + D j]`, accumulated in that order from 0 (the general
/// loop's order), a tap outside `hrow` read as 0 as there.
#[inline(always)]
fn taps9<const D: usize>(kw: &[f32], hrow: &[f32], starts: [usize; 3]) -> f32 {
    let mut acc = 0.0f32;
    for (k3, s) in kw.chunks_exact(3).zip(starts) {
        let at = |i: usize| hrow.get(i).copied().unwrap_or(0.0);
        let (a, b, c) = match hrow.get(s..=s + 2 * D) {
            Some(row) => {
                let v = |x: Option<&f32>| x.copied().unwrap_or(0.0);
                (v(row.first()), v(row.get(D)), v(row.last()))
            }
            None => (at(s), at(s + D), at(s + 2 * D)),
        };
        let k = |j: usize| k3.get(j).copied().unwrap_or(0.0);
        acc += k(0) * a;
        acc += k(1) * b;
        acc += k(2) * c;
    }
    acc
}

/// Positions per batch of [`mlp`]'s layers.
const MLP_BATCH: usize = 32;

/// `x = x + MLP(LN2(x))` per position (LN an f32 island, fc1, GELU as a table, fc2 int8), in
/// place: `x` from `base + X3` to `base + X4`. The positions go in batches of [`MLP_BATCH`],
/// position-major, through [`linear_batch_q`]; every position's values are those of the
/// position alone, and its reports follow the batch in the f32 block's order (LN2, FC1, GELU,
/// FC2 of one position, then the next).
fn mlp<O: Observer>(
    cx: &mut QContext<'_, '_, O>,
    w: &PsmBlock<'_>,
    g: Polar,
    x: &mut [i8],
    base: u16,
) -> Result<(), Error> {
    const C: usize = 32;
    let (c, l) = (g.c, g.positions());
    if l == 0 || c == 0 || c > C {
        return Err(Error::Internal);
    }
    let (qx3, qln, qx4) =
        (cx.params(base + k::X3), cx.params(base + k::LN2), cx.params(base + k::X4));
    let gelu = lut(w.gelu)?;
    let (mut xv, mut xn) = ([0.0f32; C], [0.0f32; C]);
    let (mut xq, mut xnq) = ([0i8; MLP_BATCH * C], [0i8; MLP_BATCH * C]);
    let (mut hid, mut act) = ([0i8; MLP_BATCH * 4 * C], [0i8; MLP_BATCH * 4 * C]);
    let (mut out, mut res) = ([0i8; MLP_BATCH * C], [0i8; MLP_BATCH * C]);
    let (xv, xn) = (xv.head_mut(c)?, xn.head_mut(c)?);
    let (rq1, rq2) =
        (cx.requant(&w.fc1, base + k::FC1, false), cx.requant(&w.fc2, base + k::FC2, false));
    let (x3_in, fc2_in) =
        (cx.rescale(base + k::X3, base + k::X4), cx.rescale(base + k::FC2, base + k::X4));
    let zg = cx.zero(base + k::GELU);
    for t0 in (0..l).step_by(MLP_BATCH) {
        let nb = MLP_BATCH.min(l - t0);
        let (xq, xnq, out) = (xq.head_mut(nb * c)?, xnq.head_mut(nb * c)?, out.head_mut(nb * c)?);
        let res = res.head_mut(nb * c)?;
        let (hid, act) = (hid.head_mut(nb * 4 * c)?, act.head_mut(nb * 4 * c)?);
        for (j, (xq_j, xnq_j)) in xq.chunks_exact_mut(c).zip(xnq.chunks_exact_mut(c)).enumerate() {
            for ((o, v), row) in xq_j.iter_mut().zip(xv.iter_mut()).zip(x.chunks_exact(l)) {
                *o = row.get(t0 + j).copied().unwrap_or(0);
                *v = qx3.dequantize(*o);
            }
            layer_norm_vec(xv, w.ln2.gamma, w.ln2.beta, xn);
            qln.quantize_slice(xn, xnq_j);
        }
        let fc1 = Pointwise { cin: c, cout: 4 * c, n: nb };
        linear_batch_q(fc1, xnq, qln.zero, w.fc1.w, w.fc1.bias, rq1, hid);
        lut_q(gelu, hid, act);
        let fc2 = Pointwise { cin: 4 * c, cout: c, n: nb };
        linear_batch_q(fc2, act, zg, w.fc2.w, w.fc2.bias, rq2, out);
        // X4 = X3 + FC2, element by element: the batch's positions at once.
        add_q(&[x3_in.of(xq), fc2_in.of(out)], qx4.zero, false, res);
        let per_position = xnq
            .chunks_exact(c)
            .zip(hid.chunks_exact(4 * c).zip(act.chunks_exact(4 * c)))
            .zip(out.chunks_exact(c).zip(res.chunks_exact(c)));
        for (j, ((xnq_j, (hid_j, act_j)), (out_j, res_j))) in per_position.enumerate() {
            cx.report(base + k::LN2, xnq_j);
            cx.report(base + k::FC1, hid_j);
            cx.report(base + k::GELU, act_j);
            cx.report(base + k::FC2, out_j);
            for (row, &v) in x.chunks_exact_mut(l).zip(res_j.iter()) {
                if let Some(o) = row.get_mut(t0 + j) {
                    *o = v;
                }
            }
        }
    }
    Ok(())
}

/// LayerNorm over channels at every position: dequantise, normalise in f32, quantise.
fn layer_norm_q(
    (x, qx): (&[i8], QParams),
    norm: &Norm<'_>,
    shape: LayerNorm,
    out: &mut [i8],
    qy: QParams,
) {
    let LayerNorm { c, n: l } = shape;
    let mut v = [0.0f32; 64];
    let mut n = [0.0f32; 64];
    let (Some(v), Some(n)) = (v.get_mut(..c), n.get_mut(..c)) else { return };
    if l == 0 {
        return;
    }
    for t in 0..l {
        for (vc, row) in v.iter_mut().zip(x.chunks_exact(l)) {
            *vc = qx.dequantize(row.get(t).copied().unwrap_or(0));
        }
        layer_norm_vec(v, norm.gamma, norm.beta, n);
        for (&nc, row) in n.iter().zip(out.chunks_exact_mut(l)) {
            if let Some(o) = row.get_mut(t) {
                *o = qy.quantize(nc);
            }
        }
    }
}

/// Block 6's polar down on stage 1's output `x` (`C x R x P`): `1x1 C->C R`, depthwise 3x3
/// stride 2 R, `1x1 C->2C` (tensors `PDOWN + 0..3`), through the temporaries `[t1, t2]`.
pub fn polar_down<O: Observer>(
    cx: &mut QContext<'_, '_, O>,
    w: &[QConv<'_>; 3],
    g: Polar,
    x: QTensor<'_>,
    [t1, t2]: [&mut [i8]; 2],
    out: &mut [i8],
) {
    let (c, [r, p]) = (g.c, g.rp);
    let [w0, w1, w2] = w;
    let (q0, q1, q2) = (qt::PDOWN, qt::PDOWN + 1, qt::PDOWN + 2);
    let rq0 = cx.requant(w0, q0, true);
    pointwise_q(
        Pointwise { cin: c, cout: c, n: r * p },
        x.data,
        cx.zero(x.id),
        w0.w,
        w0.bias,
        rq0,
        t1,
    );
    cx.report(q0, t1);
    let strided = PolarDw3x3 { c, r, p, dilation: 1, stride: 2 };
    dw3x3(cx, w1, (strided, true), QTensor { data: t1, id: q0 }, t2, q1);
    cx.report(q1, t2);
    let n2 = strided.out_r() * strided.out_p();
    let rq2 = cx.requant(w2, q2, false);
    pointwise_q(Pointwise { cin: c, cout: 2 * c, n: n2 }, t2, cx.zero(q1), w2.w, w2.bias, rq2, out);
    cx.report(q2, out);
}

/// The int8 LayerNorm against a naive f64 LayerNorm of the dequantised input, the polar down
/// against naive 1x1s and a naive clamped-ring, wrapped-azimuth depthwise 3x3, and one
/// P-SMamba block against the f32 block on the dequantised input with the weights quantised
/// from f32 ones (calibrated on that block's tensors).
#[cfg(test)]
mod tests {
    use super::*;
    use crate::blocks::psm as f32_psm;
    use crate::ops::activation::gelu_tanh;
    use crate::qblocks::decoder::tests::Layer;
    use crate::qblocks::tests::{Record, Table};
    use crate::qops::elementwise::lut_from_fn;
    use crate::qops::testutil::{assert_lsb, quantised_input, range_of, QLayer, Rng};
    use crate::weights::{Conv, PsmBlock as F32Block, QLin, SsmT};
    use std::format;
    use std::vec;
    use std::vec::Vec;

    /// The four-position fusion taps against the one-position form at each of the four
    /// positions, bit for bit, starts inside, across and past the end of the row; the
    /// branch-free form answers exactly where every row's taps lie inside.
    fn fusion_taps_case<const D: usize>(rng: &mut Rng) {
        let n = rng.range(1, 40);
        let hrow = rng.vec(n, -3.0, 3.0);
        let kw = rng.vec(9, -1.0, 1.0);
        let starts = [0; 3].map(|_| rng.range(0, n + 4));
        let four = taps9x4::<D>(&kw, &hrow, starts);
        for (q, &v) in four.iter().enumerate() {
            let one = taps9::<D>(&kw, &hrow, starts.map(|s| s + q));
            assert_eq!(v.to_bits(), one.to_bits(), "D {D} starts {starts:?} q {q}");
        }
        let inside = starts.iter().all(|&s| s + 2 * D + QUAD <= n);
        let fast = taps9x4_inside::<D>(&kw, &hrow, starts);
        assert_eq!(fast.is_some(), inside, "D {D} n {n} starts {starts:?}");
        if let Some(fast) = fast {
            assert_eq!(fast.map(f32::to_bits), four.map(f32::to_bits));
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn fusion_taps_of_four_positions_are_those_of_one_at_a_time() {
        let mut rng = Rng::new(502);
        for _ in 0..400 {
            fusion_taps_case::<1>(&mut rng);
            fusion_taps_case::<3>(&mut rng);
            fusion_taps_case::<5>(&mut rng);
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn layer_norm_q_is_within_a_step_of_a_naive_f64_layer_norm() {
        let mut rng = Rng::new(501);
        let mut informative = 0;
        for case in 0..100 {
            let (c, l) = (rng.range(1, 65), rng.range(1, 8));
            let qx = QParams::new(rng.uniform(0.002, 0.2), rng.zero());
            let qy = QParams::from_range(rng.uniform(-4.0, -1.0), rng.uniform(1.0, 4.0));
            let x = rng.i8s(c * l);
            let (gamma, beta) = (rng.vec(c, 0.5, 1.5), rng.vec(c, -0.5, 0.5));
            let norm = Norm { gamma: &gamma, beta: &beta };
            let mut got = vec![0x55; c * l];
            layer_norm_q((&x, qx), &norm, LayerNorm { c, n: l }, &mut got, qy);
            let mut naive = vec![0.0f32; c * l];
            for t in 0..l {
                let v: Vec<f64> = (0..c).map(|k| f64::from(qx.dequantize(x[k * l + t]))).collect();
                let mean = v.iter().sum::<f64>() / c as f64;
                let var = v.iter().map(|a| (a - mean) * (a - mean)).sum::<f64>() / c as f64;
                for k in 0..c {
                    let y = (v[k] - mean) / libm::sqrt(var + 1e-5) * f64::from(gamma[k])
                        + f64::from(beta[k]);
                    naive[k * l + t] = y as f32;
                }
            }
            let what = format!("case {case}: {c} channels, {l} positions");
            informative += usize::from(assert_lsb(&got, &naive, &qy, 1, &what));
        }
        assert!(informative >= 30, "{informative}");
        // Past the island's 64 channels nothing is written.
        let (x, g) = ([0i8; 65], [1.0f32; 65]);
        let mut out = [0x55i8; 65];
        let norm = Norm { gamma: &g, beta: &g };
        let q = QParams::new(0.1, 0);
        layer_norm_q((&x, q), &norm, LayerNorm { c: 65, n: 1 }, &mut out, q);
        assert_eq!(out, [0x55; 65]);
    }

    /// Naive depthwise polar 3x3 of `k` (`[c, 3, 3]`) on `x` (`c x r x p`, zero point `zx`):
    /// rings clamped, azimuth wrapped, output `ceil(r/s) x ceil(p/s)`.
    fn polar_dw(k: &Layer, x: &[i8], zx: i32, [c, r, p, s]: [usize; 4], zy: i32) -> Vec<i8> {
        let (or, op) = (r.div_ceil(s), p.div_ceil(s));
        let mut y = vec![0i8; c * or * op];
        for ch in 0..c {
            for i in 0..or {
                for j in 0..op {
                    let mut sum = 0i64;
                    for dr in 0..3 {
                        let ring = (s * i + dr).saturating_sub(1).min(r - 1);
                        for dp in 0..3 {
                            let az = (s * j + dp + p - 1) % p;
                            let q = i64::from(x[(ch * r + ring) * p + az]) - i64::from(zx);
                            sum += q * i64::from(k.w[ch * 9 + dr * 3 + dp]);
                        }
                    }
                    y[(ch * or + i) * op + j] = k.out(ch, sum, zy, true);
                }
            }
        }
        y
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn polar_down_is_a_relu_1x1_a_strided_relu_dw3x3_and_a_1x1() {
        let mut rng = Rng::new(502);
        for case in 0..60 {
            let (c, r, p) = (rng.range(1, 5), rng.range(1, 7), rng.range(2, 10));
            let (l, l2) = (r * p, r.div_ceil(2) * p.div_ceil(2));
            let w = [
                Layer::random(&mut rng, c, c),
                Layer::random(&mut rng, c, 9),
                Layer::random(&mut rng, 2 * c, c),
            ];
            let table = Table::random(&mut rng, usize::from(qt::PDOWN) + 3);
            let x = rng.i8s(c * l);
            let (mut t1, mut t2, mut out) =
                (vec![0x55; c * l], vec![0x55; c * l2], vec![0; 2 * c * l2]);
            let mut obs = Record::default();
            let mut cx = QContext::new(table.view(), &mut obs);
            let q = [0, qt::PDOWN, qt::PDOWN + 1, qt::PDOWN + 2].map(|id| cx.params(id));
            let g = Polar { c, rp: [r, p] };
            let convs = [0, 1, 2].map(|k| w[k].conv());
            polar_down(
                &mut cx,
                &convs,
                g,
                QTensor { data: &x, id: 0 },
                [&mut t1, &mut t2],
                &mut out,
            );
            let want1 = w[0].pw(&x, q[0].zero, l, (q[1].zero, true));
            let want2 = polar_dw(&w[1], &want1, q[1].zero, [c, r, p, 2], q[2].zero);
            let want3 = w[2].pw(&want2, q[2].zero, l2, (q[3].zero, false));
            assert_eq!((&t1, &t2, &out), (&want1, &want2, &want3), "case {case}: {g:?}");
            let reports = vec![
                (qt::PDOWN, want1, q[1]),
                (qt::PDOWN + 1, want2, q[2]),
                (qt::PDOWN + 2, want3, q[3]),
            ];
            assert_eq!(obs.tensors, reports, "case {case}");
        }
    }

    /// Every f32 tensor the f32 block hands its observer, in order.
    #[derive(Default)]
    struct Trace(Vec<(u16, Vec<f32>)>);

    impl Observer for Trace {
        fn tensor(&mut self, id: u16, data: &[f32]) {
            self.0.push((id, data.to_vec()));
        }
    }

    /// The f32 parameters of one block of `c` channels (`D = 2c`, `r = ceil(c / 16)`) but
    /// its convs', drawn so that every tensor stays within a few units.
    struct Params {
        ln1: [Vec<f32>; 2],
        dt_w: Vec<f32>,
        dt_b: Vec<f32>,
        a_log: Vec<f32>,
        skip: Vec<f32>,
        fuse: [Vec<f32>; 3],
        out_norm: [Vec<f32>; 2],
        ln2: [Vec<f32>; 2],
    }

    /// A conv's `(weight, bias)` (zeros for a bias-free one), in the order
    /// `[dw1, in_proj, conv, x_proj, out_proj, dw2, fc1, fc2]`.
    type Convs = [(Vec<f32>, Vec<f32>); 8];

    /// Output channels and the input channels of each weight (per output) of [`Convs`].
    fn conv_shapes(c: usize) -> [(usize, usize); 8] {
        let (d, r) = (2 * c, c.div_ceil(16));
        [(c, 9), (2 * d, c), (d, 9), (r + 2, d), (c, d), (c, 9), (4 * c, c), (c, 4 * c)]
    }

    fn random_block(rng: &mut Rng, c: usize) -> (Params, Convs) {
        let d = 2 * c;
        let r = c.div_ceil(16);
        let norm = |rng: &mut Rng, n: usize| [rng.vec(n, 0.8, 1.2), rng.vec(n, -0.1, 0.1)];
        let p = Params {
            ln1: norm(rng, c),
            dt_w: rng.vec(d * r, -0.5, 0.5),
            dt_b: rng.vec(d, -1.0, 0.0),
            a_log: rng.vec(d, -1.0, 1.0),
            skip: rng.vec(d, 0.1, 0.4),
            fuse: [0, 1, 2].map(|_| rng.vec(9 * d, -0.5, 0.5)),
            out_norm: norm(rng, d),
            ln2: norm(rng, c),
        };
        // Weights about 1 / sqrt(fan-in) (x_proj's three times that, so that the scan's state
        // weighs in y about as much as the skip); biases only where the layer has one.
        let biased = [true, false, true, false, false, true, true, true];
        let shapes = conv_shapes(c);
        let convs = core::array::from_fn(|i| {
            let (cout, taps) = shapes[i];
            let gain = if i == 3 { 3.0 } else { 1.0 };
            let a = gain / libm::sqrtf(taps as f32);
            let b = if biased[i] { rng.vec(cout, -0.1, 0.1) } else { vec![0.0; cout] };
            (rng.vec(cout * taps, -a, a), b)
        });
        (p, convs)
    }

    /// A LayerNorm's `[gamma, beta]`.
    fn norm(n: &[Vec<f32>; 2]) -> Norm<'_> {
        Norm { gamma: &n[0], beta: &n[1] }
    }

    /// The f32 block of `p` with the convs `convs`.
    fn f32_block<'a>(p: &'a Params, convs: &'a Convs) -> F32Block<'a> {
        let conv = |k: usize| Conv { w: &convs[k].0, b: &convs[k].1 };
        F32Block {
            dw1: conv(0),
            ln1: norm(&p.ln1),
            ssm: SsmT {
                in_proj: conv(1),
                conv: conv(2),
                silu: (),
                x_proj: conv(3),
                dt_w: &p.dt_w,
                dt_b: &p.dt_b,
                a_log: &p.a_log,
                d: &p.skip,
                fuse: [&p.fuse[0], &p.fuse[1], &p.fuse[2]],
                out_norm: norm(&p.out_norm),
                out_proj: conv(4),
            },
            dw2: conv(5),
            ln2: norm(&p.ln2),
            fc1: conv(6),
            gelu: (),
            fc2: conv(7),
        }
    }

    /// Runs the f32 block on `x` in place; returns what it reported.
    fn run_f32(w: &F32Block<'_>, g: Polar, x: &mut [f32], base: u16) -> Trace {
        let (l, d) = (g.rp[0] * g.rp[1], 2 * g.c);
        let mut buf = [0, 1, 2, 3, 4, 5].map(|_| vec![0.0f32; d * l]);
        let mut cc = vec![0.0f32; l];
        let [t, a, z, u, h, y] = &mut buf;
        let mut s = f32_psm::Scratch { t, a, z, u, h, y, cc: &mut cc };
        let mut trace = Trace::default();
        f32_psm::block(w, g.c, g.rp, x, &mut s, &mut trace, base);
        trace
    }

    /// The block of C = 16 (r = 1) on a 2 x 6 grid (the fusion's dilation 5 needs P > 5): the
    /// input is id 0, the block's tensors `BASE + k`.
    const G: Polar = Polar { c: 16, rp: [2, 6] };
    const BASE: u16 = 1;

    /// The int8 block's scratch for `cl` = C x L (`D x L` twice that), filled with `junk`
    /// (`cc` with NaN).
    struct QScratch {
        i8s: [Vec<i8>; 3],
        h: Vec<f32>,
        cc: Vec<f32>,
    }

    impl QScratch {
        fn new(junk: i8, cl: usize, l: usize) -> Self {
            let i8s = [cl, 2 * cl, 2 * cl].map(|len| vec![junk; len]);
            Self { i8s, h: vec![f32::from(junk); 2 * cl], cc: vec![f32::NAN; l] }
        }

        fn view(&mut self) -> Scratch<'_> {
            let [t, a, u] = &mut self.i8s;
            Scratch { t, a, u, h: &mut self.h, cc: &mut self.cc }
        }
    }

    /// What one int8 block run leaves: `x` and the tensors it reported.
    type QRun = (Vec<i8>, Vec<(u16, Vec<i8>, QParams)>);

    /// One block in int8 (run twice, on scratch holding different garbage) and in f32 on the
    /// dequantised input with the dequantised weights.
    struct Run {
        /// The int8 block's output and what it reported, per run.
        q: [QRun; 2],
        /// The quantisation of every id (the table).
        qs: Vec<QParams>,
        /// The f32 block's output and what it reported.
        real: (Vec<f32>, Trace),
    }

    fn run_both(seed: u64) -> Run {
        run_on(seed, G)
    }

    /// [`run_both`] on the grid `g`.
    fn run_on(seed: u64, g: Polar) -> Run {
        let mut rng = Rng::new(seed);
        let (c, l) = (g.c, g.rp[0] * g.rp[1]);
        let d = 2 * c;
        let (p, raw) = random_block(&mut rng, c);
        let (xq, xr, px) = quantised_input(&mut rng, c * l, -1.0, 1.0);
        // Calibrate every tensor's range on the f32 block (a tenth wider).
        let mut x = xr.clone();
        let calib = run_f32(&f32_block(&p, &raw), g, &mut x, BASE);
        let mut qs = vec![px];
        for kk in 0..k::COUNT {
            let (mut lo, mut hi) = (0.0f32, 0.0f32);
            for (_, t) in calib.0.iter().filter(|t| t.0 == BASE + kk) {
                let (a, b) = range_of(t);
                (lo, hi) = (lo.min(a), hi.max(b));
            }
            qs.push(QParams::from_range(1.1 * lo, 1.1 * hi));
        }
        let q = |kk: u16| qs[usize::from(BASE + kk)];
        // Quantise each conv per output channel for its input's scale.
        let inputs = [k::LN1, k::A, k::U, k::GATED, k::X2, k::LN2, k::GELU].map(|kk| BASE + kk);
        let inputs = [&[0][..], &inputs].concat();
        let shapes = conv_shapes(c);
        let ql: Vec<QLayer> = (0..8)
            .map(|i| {
                let taps = shapes[i].1;
                let (w, b) = &raw[i];
                QLayer::new(w, b, shapes[i].0, |j| j / taps, qs[usize::from(inputs[i])].scale, 1.0)
            })
            .collect();
        let outs = [k::DW1, k::A, k::CONV, k::U, k::OUT, k::DW2, k::FC1, k::FC2];
        let mut rq: Vec<Vec<i32>> = (0..8).map(|i| ql[i].mult(&q(outs[i]))).collect();
        // in_proj's rows [a; z] requantise to their own tensors.
        rq[1] = ql[1].mult(&q(k::A))[..2 * d]
            .iter()
            .chain(&ql[1].mult(&q(k::Z))[2 * d..])
            .copied()
            .collect();
        let deq: Vec<f32> = ql[3].unit.iter().map(|&u| u as f32).collect();
        let (mut silu_t, mut gelu_t) = ([0i8; 256], [0i8; 256]);
        lut_from_fn(&q(k::CONV), &q(k::U), silu, &mut silu_t);
        lut_from_fn(&q(k::FC1), &q(k::GELU), gelu_tanh, &mut gelu_t);
        let qc = |i: usize| QConv { w: &ql[i].qw, bias: &ql[i].qb, rq: &rq[i] };
        let wq = PsmBlock {
            dw1: qc(0),
            ln1: norm(&p.ln1),
            ssm: SsmT {
                in_proj: qc(1),
                conv: qc(2),
                silu: &silu_t,
                x_proj: QLin { w: &ql[3].qw, bias: &ql[3].qb, deq: &deq },
                dt_w: &p.dt_w,
                dt_b: &p.dt_b,
                a_log: &p.a_log,
                d: &p.skip,
                fuse: [&p.fuse[0], &p.fuse[1], &p.fuse[2]],
                out_norm: norm(&p.out_norm),
                out_proj: qc(4),
            },
            dw2: qc(5),
            ln2: norm(&p.ln2),
            fc1: qc(6),
            gelu: &gelu_t,
            fc2: qc(7),
        };
        let table: Vec<(f32, i32)> = qs.iter().map(|q| (q.scale, q.zero)).collect();
        let table = Table::new(&table);
        let runs = [0x55i8, 0x2A].map(|junk| {
            let mut s = QScratch::new(junk, c * l, l);
            // The scan state: the window only.
            s.h.truncate(2 * c * h_rings(g.rp[0]) * g.rp[1]);
            let mut obs = Record::default();
            let mut cx = QContext::new(table.view(), &mut obs);
            let mut x = xq.clone();
            block(&mut cx, &wq, g, &mut x, 0, BASE, &mut s.view())
                .expect("a block the plan allows");
            (x, obs.tensors)
        });
        let deq_convs: Convs = core::array::from_fn(|i| (ql[i].w.clone(), ql[i].b.clone()));
        let mut x = xr;
        let trace = run_f32(&f32_block(&p, &deq_convs), g, &mut x, BASE);
        Run { q: runs, qs, real: (x, trace) }
    }

    /// The largest and the mean distance of `got` from `want`, in steps of `q`.
    fn steps(got: &[i8], want: &[f32], q: QParams) -> (f32, f32) {
        assert_eq!(got.len(), want.len());
        let e = got.iter().zip(want).map(|(&g, &r)| (q.dequantize(g) - r).abs() / q.scale);
        let (max, sum) = e.fold((0.0f32, 0.0f32), |(m, s), e| (m.max(e), s + e));
        (max, sum / got.len() as f32)
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn block_is_close_to_the_f32_block_on_the_dequantised_input() {
        // Measured over 40 seeds: X4 within 3.0 of its steps (mean 0.61), every tensor within
        // 6.9 of its own (`gelu`, `gated`; the mean 1.1 at most, `out`). The bounds still
        // catch the state fusion's azimuth mirrored, its dilation 5 taken as 3, or the skip
        // term 10% off.
        for seed in 0..8 {
            let run = run_both(510 + seed);
            let x4 = run.qs[usize::from(BASE + k::X4)];
            let (max, mean) = steps(&run.q[0].0, &run.real.0, x4);
            assert!(max <= 4.0 && mean <= 1.0, "seed {seed}: X4 max {max} mean {mean} steps");
            for kk in 0..k::COUNT {
                // All slices of the tensor (one per position for the MLP's), in order.
                let id = BASE + kk;
                let qp = run.qs[usize::from(id)];
                let got: Vec<i8> = run.q[0]
                    .1
                    .iter()
                    .filter(|t| t.0 == id)
                    .flat_map(|t| {
                        assert_eq!(t.2, qp, "seed {seed}: tensor {kk} reported as its id");
                        t.1.clone()
                    })
                    .collect();
                let want: Vec<f32> =
                    run.real.1 .0.iter().filter(|t| t.0 == id).flat_map(|t| t.1.clone()).collect();
                let (max, mean) = steps(&got, &want, qp);
                assert!(
                    max <= 8.0 && mean <= 1.5,
                    "seed {seed}: tensor {kk}: max {max} mean {mean} steps"
                );
            }
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn block_with_more_rings_than_the_state_window_is_close_to_the_f32_block() {
        // 14 rings: the scan keeps 11 of them, reusing the slots of rings 0 .. 2 for rings
        // 11 .. 13, and gates each ring once the state fusion's reach is scanned. A slot or a
        // gate taken too early shows as errors of many steps (the f32 block keeps all of h).
        let g = Polar { c: 16, rp: [14, 6] };
        assert_eq!(h_rings(g.rp[0]), 11);
        for seed in 0..3 {
            let run = run_on(530 + seed, g);
            let x4 = run.qs[usize::from(BASE + k::X4)];
            let (max, mean) = steps(&run.q[0].0, &run.real.0, x4);
            assert!(max <= 4.0 && mean <= 1.0, "seed {seed}: X4 max {max} mean {mean} steps");
            let gated = run.qs[usize::from(BASE + k::GATED)];
            let pick = |t: &[(u16, Vec<i8>, QParams)]| -> Vec<i8> {
                t.iter().filter(|t| t.0 == BASE + k::GATED).flat_map(|t| t.1.clone()).collect()
            };
            let want: Vec<f32> = run
                .real
                .1
                 .0
                .iter()
                .filter(|t| t.0 == BASE + k::GATED)
                .flat_map(|t| t.1.clone())
                .collect();
            let (max, mean) = steps(&pick(&run.q[0].1), &want, gated);
            assert!(max <= 8.0 && mean <= 1.5, "seed {seed}: gated max {max} mean {mean} steps");
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn block_is_deterministic_and_leaves_x_quantised_as_x4() {
        let run = run_both(520);
        let [(x, reports), again] = &run.q;
        assert_eq!((x, reports), (&again.0, &again.1), "scratch garbage changed the result");
        let x4 = run.qs[usize::from(BASE + k::X4)];
        assert_eq!(reports.last(), Some(&(BASE + k::X4, x.clone(), x4)));
        // All 17 tensors, in schedule order, each slice of the f32 pass's length (`z` and the
        // MLP's per position).
        let (c, l) = (G.c, G.rp[0] * G.rp[1]);
        let d = 2 * c;
        let mut want: Vec<(u16, usize)> =
            [(k::DW1, c), (k::X1, c), (k::LN1, c), (k::A, d), (k::CONV, d), (k::U, d)]
                .map(|(kk, ch)| (BASE + kk, ch * l))
                .to_vec();
        // The gate's `z`, per position.
        want.extend((0..l).map(|_| (BASE + k::Z, d)));
        want.extend(
            [(k::GATED, d), (k::OUT, c), (k::X2, c), (k::DW2, c), (k::X3, c)]
                .map(|(kk, ch)| (BASE + kk, ch * l)),
        );
        for _ in 0..l {
            let mlp = [(k::LN2, c), (k::FC1, 4 * c), (k::GELU, 4 * c), (k::FC2, c)];
            want.extend(mlp.map(|(kk, n)| (BASE + kk, n)));
        }
        want.push((BASE + k::X4, c * l));
        let got: Vec<(u16, usize)> = reports.iter().map(|t| (t.0, t.1.len())).collect();
        assert_eq!(got, want);
        let mut ids: Vec<u16> = got.iter().map(|t| t.0).collect();
        ids.sort_unstable();
        ids.dedup();
        assert_eq!(ids, (BASE..BASE + k::COUNT).collect::<Vec<u16>>());
    }

    #[test]
    fn block_reports_in_the_f32_passs_order() {
        // Under Miri a smaller grid (every tensor of the block, a fraction of the work): this
        // is the one test that takes the whole int8 block through the interpreter.
        let run = if cfg!(miri) { run_on(521, Polar { c: 4, rp: [2, 6] }) } else { run_both(521) };
        let got: Vec<(u16, usize)> = run.q[0].1.iter().map(|t| (t.0, t.1.len())).collect();
        let want: Vec<(u16, usize)> = run.real.1 .0.iter().map(|t| (t.0, t.1.len())).collect();
        assert_eq!(got, want);
    }

    #[test]
    fn block_rejects_shapes_the_plan_rules_out() {
        let w = PsmBlock::default();
        let table = Table::new(&[(0.1, 0)]);
        let mut obs = Record::default();
        let mut cx = QContext::new(table.view(), &mut obs);
        let mut s = QScratch::new(0, 32, 8);
        let mut s = s.view();
        let mut x = vec![0i8; 64];
        for g in
            [Polar { c: 0, rp: [2, 6] }, Polar { c: 4, rp: [0, 6] }, Polar { c: 4, rp: [2, 0] }]
        {
            assert_eq!(block(&mut cx, &w, g, &mut x, 0, 1, &mut s), Err(Error::Internal), "{g:?}");
        }
        // Scratch shorter than C x L.
        let g = Polar { c: 4, rp: [4, 6] };
        assert_eq!(block(&mut cx, &w, g, &mut x, 0, 1, &mut s), Err(Error::Internal));
        assert!(obs.tensors.is_empty());
    }
}
