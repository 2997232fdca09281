//! int8 depthwise 3x3 convolution on the polar BEV grid, the quantised twin of
//! [`crate::ops::polar::polar_dw3x3`] (the P-SMamba `dw3x3`s and the strided polar down).
//!
//! Boundaries are index maps, not padding: ring `r -> clamp(r, 0, R - 1)`, azimuth
//! `p -> p mod P`. Every tap reads a real input value, so no tap is skipped.

pub use crate::ops::polar::PolarDw3x3;

use super::requant::{Requant, Requantizer};
use super::row::{finish, mac_wrap, three_taps_outlined, Stage, TILE};
use super::{any_zero, check_layer};

/// int8 depthwise 3x3 conv on a polar map with clamped rings and wrapped azimuth:
/// `acc[c, i, j] = sat(bias[c] + sum_{dr, dp} (x[c, clamp(s*i + d*dr, 0, R-1),
/// (s*j + d*dp) mod P] - zx) * w[c, dr + 1, dp + 1])`, `out = clamp(z_y + M[c] acc, lo, 127)`.
///
/// # Shapes
/// - `input`: `c x r x p`, zero point `zx`
/// - `weight`: `[c, 1, 3, 3]`; `bias`: `c`; `rq.mult`: `c` pairs
/// - `output`: `c x ceil(r/s) x ceil(p/s)`
///
/// # Panics
/// Debug builds assert the slice lengths, `stride` in {1, 2}, `r >= 1`,
/// `1 <= dilation < p` and int8 zero points; the pipeline guarantees them from the fixed preset.
/// A release build never panics: a too-short slice leaves outputs unwritten.
///
/// Runs `polar_fast` when the rings fit it, otherwise [`polar_dw3x3_q_rows`]; both give the
/// same bits.
pub fn polar_dw3x3_q(
    shape: PolarDw3x3,
    input: &[i8],
    zx: i32,
    weight: &[i8],
    bias: &[i32],
    rq: Requant<'_>,
    output: &mut [i8],
) {
    if !polar_fast(shape, input, zx, (weight, bias, rq), output) {
        polar_dw3x3_q_rows(shape, input, zx, weight, bias, rq, output);
    }
}

/// Longest wrap-padded ring (`P + 2 d`) of `polar_fast`.
const RING_MAX: usize = 512;

/// [`polar_dw3x3_q`] one output ring at a time: its three input rings (clamped) centred
/// (`x - zx`) into i16 rows wrap-padded by `d` bins either side (each input ring copied once
/// per channel while the next output rings still read it: copying it for every output ring
/// that reads it, through a chain of the three parts, took about 60 % of the kernel on the
/// Cortex-M7), then every output bin gets the row's three taps in one pass. The same exact sums as the row kernel, in another order;
/// `false` (nothing written) when the lengths are not exact or a padded ring is above
/// [`RING_MAX`].
fn polar_fast(
    shape: PolarDw3x3,
    input: &[i8],
    zx: i32,
    (weight, bias, rq): (&[i8], &[i32], Requant<'_>),
    output: &mut [i8],
) -> bool {
    let (r, p, d, s) = (shape.r, shape.p, shape.dilation, shape.stride);
    let (out_r, out_p) = (shape.out_r(), shape.out_p());
    let exact = input.len() == shape.input_len()
        && weight.len() == shape.weight_len()
        && output.len() == shape.output_len()
        && bias.len() == shape.c
        && rq.mult.len() == 2 * shape.c
        && (s == 1 || s == 2)
        && d >= 1
        && d < p
        && p + 2 * d <= RING_MAX;
    if !exact || any_zero([out_r, out_p, r, p]) {
        return false;
    }
    let (zero, lo) = (rq.zero, rq.floor());
    let mut rows = [[0i16; RING_MAX]; 3];
    let mut acc = [0i32; RING_MAX];
    let acc = acc.get_mut(..out_p).unwrap_or_default();
    let last = r - 1;
    let per_channel = output
        .chunks_exact_mut((out_r * out_p).max(1))
        .zip(input.chunks_exact((r * p).max(1)))
        .zip(weight.chunks_exact(9));
    for (c, ((out_c, x), wk)) in per_channel.enumerate() {
        let q = Requantizer::new(rq.multiplier(c), zero, lo);
        let b = bias.get(c).copied().unwrap_or(0);
        // 9 taps: |acc| <= 9 * 255 * 128 < 2^25, the folded stage's range.
        let fold = q.folded(b, 0);
        // The ring each of the three padded rows holds: an output ring shares two of its input
        // rings with the next (stride 1), each copied once.
        let mut held = [usize::MAX; 3];
        for (i, out_row) in out_c.chunks_exact_mut(out_p).enumerate() {
            acc.fill(0);
            let ring_of = |dr: usize| (s * i + d * dr).saturating_sub(d).min(last);
            let needed = [ring_of(0), ring_of(1), ring_of(2)];
            for (dr, wrow) in wk.chunks_exact(3).enumerate() {
                let ring = ring_of(dr);
                // The row holding the ring, else one holding none of this output's rings.
                let slot = match held.iter().position(|&h| h == ring) {
                    Some(j) => j,
                    None => {
                        let j = held.iter().position(|h| !needed.contains(h)).unwrap_or(dr);
                        if let (Some(row), Some(h)) = (rows.get_mut(j), held.get_mut(j)) {
                            let src = x.get(ring * p..(ring + 1) * p).unwrap_or_default();
                            wrap_centred(src, zx, d, row);
                            *h = ring;
                        }
                        j
                    }
                };
                let Some(row) = rows.get(slot) else { continue };
                let w = |k: usize| wrow.get(k).map_or(0, |&v| i32::from(v));
                let (w0, w1, w2) = (w(0), w(1), w(2));
                let n = s * (out_p - 1) + 1;
                let (Some(r0), Some(r1), Some(r2)) =
                    (row.get(..n), row.get(d..d + n), row.get(2 * d..2 * d + n))
                else {
                    continue;
                };
                if s == 1 {
                    three_taps_outlined(acc, [r0, r1, r2], [w0, w1, w2]);
                } else {
                    // (s = 2, the only other stride `fits` lets through, as a constant: with the
                    // variable LLVM no longer saw it nonzero, and kept step_by's panic.)
                    let taps = r0.iter().step_by(2).zip(r1.iter().step_by(2));
                    for (a, ((&v0, &v1), &v2)) in acc.iter_mut().zip(taps.zip(r2.iter().step_by(2)))
                    {
                        *a = *a + w0 * i32::from(v0) + w1 * i32::from(v1) + w2 * i32::from(v2);
                    }
                }
            }
            match fold {
                Some(f) => f.apply_slice(acc, out_row),
                None => q.apply_row(b, acc.iter().copied(), out_row),
            }
        }
    }
    true
}

/// A ring `src` (`P` bins) centred (`x - zx`) into `row` wrap-padded by `d` bins either side:
/// padded bin `b` holds bin `(b - d) mod P` (the last `d` bins, the ring, the first `d`).
#[inline(always)]
fn wrap_centred(src: &[i8], zx: i32, d: usize, row: &mut [i16]) {
    let p = src.len();
    let centred = |v: i8| (i32::from(v) - zx) as i16;
    let (Some(left), Some(first)) = (src.get(p.saturating_sub(d)..), src.get(..d.min(p))) else {
        return;
    };
    let (l, rest) = row.split_at_mut(d.min(row.len()));
    let (m, r) = rest.split_at_mut(p.min(rest.len()));
    for ((o, &v), (o2, &v2)) in l.iter_mut().zip(left).zip(r.iter_mut().zip(first)) {
        (*o, *o2) = (centred(v), centred(v2));
    }
    for (o, &v) in m.iter_mut().zip(src) {
        *o = centred(v);
    }
}

/// [`polar_dw3x3_q`] by tiles of i32 accumulators: the oracle of `polar_fast`, and the kernel
/// of the layers outside it.
pub fn polar_dw3x3_q_rows(
    shape: PolarDw3x3,
    input: &[i8],
    zx: i32,
    weight: &[i8],
    bias: &[i32],
    rq: Requant<'_>,
    output: &mut [i8],
) {
    debug_assert!(shape.stride == 1 || shape.stride == 2, "stride {}", shape.stride);
    debug_assert!(shape.r >= 1);
    debug_assert!(shape.dilation >= 1 && shape.dilation < shape.p, "dilation {}", shape.dilation);
    debug_assert_eq!(weight.len(), shape.weight_len());
    debug_assert_eq!(input.len(), shape.input_len());
    debug_assert_eq!(output.len(), shape.output_len());
    check_layer(9, shape.c, bias, &rq, zx);
    let (r, p, d, s) = (shape.r, shape.p, shape.dilation, shape.stride);
    let (out_r, out_p) = (shape.out_r(), shape.out_p());
    if any_zero([out_r, out_p, out_r * out_p, r, p, r * p]) {
        return;
    }
    let last = r as isize - 1;
    let mut tile = [0i32; TILE];
    let per_channel = output
        .chunks_exact_mut((out_r * out_p).max(1))
        .zip(input.chunks_exact((r * p).max(1)))
        .zip(weight.chunks_exact(9));
    for (c, ((out_c, x), wk)) in per_channel.enumerate() {
        for (i, out_row) in out_c.chunks_exact_mut(out_p).enumerate() {
            for (t, out_tile) in out_row.chunks_mut(TILE).enumerate() {
                let acc = &mut tile[..out_tile.len().min(TILE)];
                acc.fill(0);
                let j0 = (s * t * TILE) as isize;
                for (dr, wrow) in wk.chunks_exact(3).enumerate() {
                    let q = ((s * i + d * dr) as isize - d as isize).max(0).min(last) as usize;
                    let row = x.chunks_exact(p).nth(q).unwrap_or_default();
                    for (dp, &wv) in wrow.iter().enumerate() {
                        let first = j0 + (d * dp) as isize - d as isize;
                        mac_wrap(acc, row, zx, i32::from(wv), s, first);
                    }
                }
                finish(out_tile, acc, Stage::of(&rq, bias, c));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::activation::Act;
    use crate::ops::polar::polar_dw3x3;
    use crate::qops::requant::{Multiplier, QParams};
    use crate::qops::testutil::*;

    /// Definition on an explicitly padded map: `d` rings above and below repeat the edge rings
    /// (clamp), `d` bins either side come from the other end (wrap); taps then index the padded
    /// map at `(s*i + d*kr, s*j + d*kp)`.
    fn oracle(s: PolarDw3x3, x: &[i8], w: &[i8], case: &QCase) -> Vec<i8> {
        let (r, p, d) = (s.r, s.p, s.dilation);
        let (pr, pp) = (r + 2 * d, p + 2 * d);
        let mut padded = vec![0i64; s.c * pr * pp];
        for c in 0..s.c {
            for a in 0..pr {
                let ring = (a as isize - d as isize).clamp(0, r as isize - 1) as usize;
                for b in 0..pp {
                    let bin = (b as isize - d as isize).rem_euclid(p as isize) as usize;
                    padded[(c * pr + a) * pp + b] =
                        i64::from(x[(c * r + ring) * p + bin]) - i64::from(case.zx);
                }
            }
        }
        let (or, op) = (s.out_r(), s.out_p());
        let mut out = vec![0i8; s.output_len()];
        for c in 0..s.c {
            for i in 0..or {
                for j in 0..op {
                    let mut sum = 0i64;
                    for kr in 0..3 {
                        for kp in 0..3 {
                            let v = padded
                                [(c * pr + s.stride * i + d * kr) * pp + s.stride * j + d * kp];
                            sum += i64::from(w[c * 9 + kr * 3 + kp]) * v;
                        }
                    }
                    out[(c * or + i) * op + j] = case.out(c, sum);
                }
            }
        }
        out
    }

    fn random_shape(rng: &mut Rng) -> PolarDw3x3 {
        let p = rng.range(2, 100);
        PolarDw3x3 {
            c: rng.range(1, 5),
            r: rng.range(1, 12),
            p,
            dilation: rng.range(1, p.min(7)),
            stride: rng.range(1, 3),
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn matches_padded_oracle_on_random_and_preset_shapes() {
        let mut rng = Rng::new(301);
        let mut shapes: Vec<_> = (0..400).map(|_| random_shape(&mut rng)).collect();
        shapes.extend([
            PolarDw3x3 { c: 2, r: 32, p: 90, dilation: 1, stride: 1 },
            PolarDw3x3 { c: 2, r: 32, p: 90, dilation: 1, stride: 2 },
            PolarDw3x3 { c: 2, r: 16, p: 45, dilation: 1, stride: 1 },
            PolarDw3x3 { c: 2, r: 16, p: 45, dilation: 5, stride: 1 },
        ]);
        for (n, s) in shapes.into_iter().enumerate() {
            let case = QCase::random(&mut rng, s.c, 9);
            let x = rng.i8s(s.input_len());
            let w = rng.i8s(s.weight_len());
            let mut got = vec![0x55; s.output_len()];
            polar_dw3x3_q(s, &x, case.zx, &w, &case.bias, case.rq(), &mut got);
            assert_eq!(got, oracle(s, &x, &w, &case), "case {n}: {s:?}");
            let mut rows = vec![0x33; s.output_len()];
            polar_dw3x3_q_rows(s, &x, case.zx, &w, &case.bias, case.rq(), &mut rows);
            assert_eq!(rows, got, "case {n}: {s:?}");
            let fits = polar_fast(s, &x, case.zx, (&w, &case.bias, case.rq()), &mut rows);
            assert!(fits, "case {n}: {s:?}");
        }
    }

    #[test]
    fn rings_clamp_and_azimuth_wraps() {
        // R = 2, P = 3, q = ring * 10 + bin, zx = 0, M = 1: tap (-1, -1) at (0, 0) reads ring 0,
        // bin 2; tap (+1, +1) at ring 1 reads ring 1 (clamped), bin + 1 wrapped.
        let s = PolarDw3x3 { c: 1, r: 2, p: 3, dilation: 1, stride: 1 };
        let x = [0, 1, 2, 10, 11, 12];
        let one = Multiplier::from_f64(1.0).unwrap().to_pair();
        let rq = Requant { mult: &one, zero: 0, relu: false };
        let mut w = [0i8; 9];
        w[0] = 1;
        let mut out = [0i8; 6];
        polar_dw3x3_q(s, &x, 0, &w, &[0], rq, &mut out);
        assert_eq!(out, [2, 0, 1, 2, 0, 1]);
        let mut w = [0i8; 9];
        w[8] = 1;
        polar_dw3x3_q(s, &x, 0, &w, &[1], rq, &mut out);
        assert_eq!(out, [12, 13, 11, 12, 13, 11]);
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn is_close_to_f32() {
        let mut rng = Rng::new(302);
        let mut informative = 0;
        for n in 0..100 {
            let s = random_shape(&mut rng);
            let relu = rng.range(0, 2) == 0;
            let (qx, x, px) = quantised_input(&mut rng, s.input_len(), -1.0, 2.0);
            let w = rng.vec(s.weight_len(), -1.0, 1.0);
            let b = rng.vec(s.c, -0.5, 0.5);
            let layer = QLayer::new(&w, &b, s.c, |i| i / 9, px.scale, 1.0);
            let act = if relu { Act::Relu } else { Act::Identity };
            let mut want = vec![0.0; s.output_len()];
            polar_dw3x3(s, &x, &layer.w, Some(&layer.b), act, &mut want);
            let (ylo, yhi) = range_of(&want);
            let y = QParams::from_range(ylo, yhi);
            let mult = layer.mult(&y);
            let rq = Requant { mult: &mult, zero: y.zero, relu };
            let mut got = vec![0; s.output_len()];
            polar_dw3x3_q(s, &qx, px.zero, &layer.qw, &layer.qb, rq, &mut got);
            informative +=
                usize::from(assert_lsb(&got, &want, &y, 1, &std::format!("case {n}: {s:?}")));
        }
        assert!(informative >= 50, "{informative}");
    }
}
