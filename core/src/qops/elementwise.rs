//! int8 elementwise operators: the n-ary tensor sum, lookup-table nonlinearities and the
//! first-maximum argmax (`docs/QUANTIZATION.md`, "Sum of tensors", "Elementwise
//! nonlinearities", "Argmax").

pub use crate::ops::activation::Strided;

use super::check_zero;
use super::requant::{rdbpot_i64, QParams};

/// One summand of [`add_q`]: an int8 tensor, its zero point and its ratio
/// `A = round(s / s_y * 2^16)` ([`super::add_ratio`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct AddInput<'a> {
    /// The tensor.
    pub q: &'a [i8],
    /// Its zero point.
    pub zero: i32,
    /// `round(s / s_y * 2^16)`.
    pub ratio: i32,
}

/// Lower clamp of an output: `max(z, -128)` with ReLU, else -128.
#[inline]
fn floor(zero: i32, relu: bool) -> i64 {
    if relu {
        i64::from(zero.clamp(-128, 127))
    } else {
        -128
    }
}

/// `clamp(z_y + rdbpot(sum, 16), lo, 127)`.
#[inline]
fn sum_output(sum: i64, zero: i32, lo: i64) -> i8 {
    (i64::from(zero) + rdbpot_i64(sum, 16)).max(lo).min(127) as i8
}

/// Sum of int8 tensors with one rounding:
/// `out = clamp(z_y + rdbpot(sum_i (q_i - z_i) * A_i, 16), lo, 127)`, accumulated in i64 (no
/// overflow for any ratio: each term is below `2^39`), `lo = max(z_y, -128)` with a fused ReLU,
/// else -128. No inputs gives `z_y` (clamped).
///
/// # Shapes
/// Every `inputs[i].q` has `output.len()` elements.
///
/// # Panics
/// Debug builds assert the lengths and int8 zero points; the pipeline guarantees them from the
/// fixed preset. Release builds never panic: a too-short input leaves the output unwritten.
pub fn add_q(inputs: &[AddInput<'_>], zero: i32, relu: bool, output: &mut [i8]) {
    check_zero(zero);
    for input in inputs {
        debug_assert_eq!(input.q.len(), output.len());
        check_zero(input.zero);
    }
    if inputs.iter().any(|input| input.q.len() < output.len()) {
        return;
    }
    let lo = floor(zero, relu);
    let summands = inputs.iter().map(|input| (input.zero, input.ratio));
    if let Some(c) = lean_constant(summands) {
        return sum_lean(output, None, inputs, (c, zero, lo as i32));
    }
    for (idx, y) in output.iter_mut().enumerate() {
        *y = sum_output(terms(inputs, idx, 0), zero, lo);
    }
}

/// Where the sum's terms fit i32 on every path ([`sum_lean`]): `sum_i |A_i| < 2^23`, so that
/// the constant `-sum_i z_i A_i` and any partial sum with the `q_i A_i` stay within
/// `256 sum_i |A_i| < 2^31`. Then the constant; `None` otherwise (the i64 path).
fn lean_constant(summands: impl Iterator<Item = (i32, i32)>) -> Option<i32> {
    let (mut magnitude, mut c) = (0i64, 0i64);
    for (zero, ratio) in summands {
        magnitude += i64::from(ratio).abs();
        c -= i64::from(zero) * i64::from(ratio);
    }
    (magnitude < 1 << 23).then_some(c as i32)
}

/// Elements per tile of [`sum_lean`]'s i32 sums.
const LEAN_TILE: usize = 64;

/// The tensor sum in i32, exact where [`lean_constant`] gave `c`: per tile of [`LEAN_TILE`]
/// elements `c + sum_i q_i A_i` (the same integer as `sum_i (q_i - z_i) A_i`), one input at a
/// time, then `clamp(z_y + rdbpot(sum, 16), lo, 127)` into `out`. `first` is `out`'s own ratio
/// where `out` is also the first summand (the in-place sum).
fn sum_lean(
    out: &mut [i8],
    first: Option<i32>,
    others: &[AddInput<'_>],
    (c, zero, lo): (i32, i32, i32),
) {
    if lo == -128 {
        sum_lean_in::<false>(out, first, others, (c, zero, lo));
    } else {
        sum_lean_in::<true>(out, first, others, (c, zero, lo));
    }
}

/// [`sum_lean`], the lower clamp applied when `FLOOR` (without it, right only for `lo = -128`:
/// the int8 clamp covers it, one `ssat`). The sum has `|s| <= 255 sum_i |A_i| < 2^31 - 2^23`,
/// so `rdbpot(s, 16)` is `(s + 2^15 - (s < 0)) >> 16` (the identity of
/// [`super::requant::Folded`]'s docs: no i32 overflow on the way).
#[inline(always)]
fn sum_lean_in<const FLOOR: bool>(
    out: &mut [i8],
    first: Option<i32>,
    others: &[AddInput<'_>],
    (c, zero, lo): (i32, i32, i32),
) {
    let fin = |s: i32| {
        let y = zero + ((s + (1 << 15) + (s >> 31)) >> 16);
        if FLOOR {
            y.max(lo).min(127) as i8
        } else {
            y.clamp(-128, 127) as i8
        }
    };
    // Two summands (a tensor sum's usual case): one pass, no tile.
    match (first, others) {
        (Some(a), [b]) if b.q.len() >= out.len() => {
            for (y, &v) in out.iter_mut().zip(b.q) {
                *y = fin(c + i32::from(*y) * a + i32::from(v) * b.ratio);
            }
            return;
        }
        (None, [a, b]) if a.q.len() >= out.len() && b.q.len() >= out.len() => {
            for ((y, &u), &v) in out.iter_mut().zip(a.q).zip(b.q) {
                *y = fin(c + i32::from(u) * a.ratio + i32::from(v) * b.ratio);
            }
            return;
        }
        _ => {}
    }
    let mut acc = [0i32; LEAN_TILE];
    for (t, out) in out.chunks_mut(LEAN_TILE).enumerate() {
        let (base, n) = (t * LEAN_TILE, out.len());
        let acc = acc.get_mut(..n).unwrap_or_default();
        match first {
            Some(a) => {
                for (s, &q) in acc.iter_mut().zip(out.iter()) {
                    *s = c + i32::from(q) * a;
                }
            }
            None => acc.fill(c),
        }
        for input in others {
            let q = input.q.get(base..base + n).unwrap_or_default();
            for (s, &v) in acc.iter_mut().zip(q) {
                *s += i32::from(v) * input.ratio;
            }
        }
        for (y, &s) in out.iter_mut().zip(acc.iter()) {
            *y = fin(s);
        }
    }
}

/// `start + sum_i (q_i[idx] - z_i) * A_i` (an index past an input, which the callers rule out,
/// adds nothing).
#[inline]
fn terms(inputs: &[AddInput<'_>], idx: usize, start: i64) -> i64 {
    let mut sum = start;
    for input in inputs {
        if let Some(&q) = input.q.get(idx) {
            sum += (i64::from(q) - i64::from(input.zero)) * i64::from(input.ratio);
        }
    }
    sum
}

/// [`add_q`] in place: `dst` (zero point `dst_zero`, ratio `dst_ratio`) is the first summand
/// and receives the sum (the residual adds `x = x + f(x)`).
///
/// # Shapes
/// Every `others[i].q` has `dst.len()` elements.
///
/// # Panics
/// As [`add_q`].
pub fn add_q_inplace(
    dst: &mut [i8],
    dst_zero: i32,
    dst_ratio: i32,
    others: &[AddInput<'_>],
    zero: i32,
    relu: bool,
) {
    check_zero(zero);
    check_zero(dst_zero);
    for input in others {
        debug_assert_eq!(input.q.len(), dst.len());
        check_zero(input.zero);
    }
    if others.iter().any(|input| input.q.len() < dst.len()) {
        return;
    }
    let lo = floor(zero, relu);
    let summands =
        [(dst_zero, dst_ratio)].into_iter().chain(others.iter().map(|i| (i.zero, i.ratio)));
    if let Some(c) = lean_constant(summands) {
        return sum_lean(dst, Some(dst_ratio), others, (c, zero, lo as i32));
    }
    for (idx, y) in dst.iter_mut().enumerate() {
        let first = (i64::from(*y) - i64::from(dst_zero)) * i64::from(dst_ratio);
        *y = sum_output(terms(others, idx, first), zero, lo);
    }
}

/// The table index of `q`: `q + 128` (so `T[0]` is for -128, `T[255]` for 127).
#[inline]
pub fn lut_index(q: i8) -> usize {
    (i32::from(q) + 128) as usize
}

/// A nonlinearity's table, `T[q + 128] = quantize_y(f(s_x (q - z_x)))` (host-side, at
/// conversion: [`QParams::dequantize`] then `f` then [`QParams::quantize`], in f32).
pub fn lut_from_fn(x: &QParams, y: &QParams, f: impl Fn(f32) -> f32, table: &mut [i8; 256]) {
    for (k, t) in table.iter_mut().enumerate() {
        *t = y.quantize(f(x.dequantize((k as i32 - 128) as i8)));
    }
}

/// `output[i] = table[input[i] + 128]` (an elementwise nonlinearity on int8).
///
/// # Shapes
/// `output.len() == input.len()`.
///
/// # Panics
/// Debug builds assert the lengths match; a release build maps the shorter prefix.
pub fn lut_q(table: &[i8; 256], input: &[i8], output: &mut [i8]) {
    debug_assert_eq!(input.len(), output.len());
    for (y, &q) in output.iter_mut().zip(input) {
        *y = table[lut_index(q)];
    }
}

/// [`lut_q`] in place.
pub fn lut_q_inplace(table: &[i8; 256], data: &mut [i8]) {
    for q in data.iter_mut() {
        *q = table[lut_index(*q)];
    }
}

/// Index `k < set.len` of the first maximum of `data[set.offset + k * set.stride]` (int8
/// logits of one tensor share a quantisation, so comparing `q` compares the real values);
/// 0 for an empty set.
///
/// # Shapes
/// `data.len() > offset + (len - 1) * stride` when `len >= 1`.
///
/// # Panics
/// Debug builds assert the set lies inside `data`. Release builds never panic: members past
/// the end of `data` are skipped (0 if the first is). The pipeline derives the set from the
/// preset, so neither happens.
pub fn argmax_q(data: &[i8], set: Strided) -> usize {
    if set.len == 0 {
        return 0;
    }
    debug_assert!(set.offset + (set.len - 1) * set.stride < data.len());
    let at = |k: usize| data.get(set.offset + k * set.stride).copied();
    let Some(mut best_v) = at(0) else { return 0 };
    let mut best = 0;
    for k in 1..set.len {
        if let Some(v) = at(k) {
            if v > best_v {
                (best, best_v) = (k, v);
            }
        }
    }
    best
}

/// Per position of `logits` (`k x n`, `n = out.len()`), the first index of the largest class:
/// [`argmax_q`] with `Strided { offset: j, stride: n, len: k }`, as a byte.
///
/// # Shapes
/// `logits.len() == k * out.len()`, `1 <= k <= 256`.
///
/// # Panics
/// Debug builds assert the shapes; the pipeline guarantees them from the fixed preset.
/// Release builds never panic (as [`argmax_q`]).
pub fn argmax_classes_q(logits: &[i8], k: usize, out: &mut [u8]) {
    debug_assert!((1..=256).contains(&k));
    debug_assert_eq!(logits.len(), k * out.len());
    let n = out.len();
    for (j, o) in out.iter_mut().enumerate() {
        *o = argmax_q(logits, Strided { offset: j, stride: n, len: k }) as u8;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::activation::{gelu_tanh, silu};
    use crate::qops::requant::add_ratio;
    use crate::qops::testutil::*;

    fn oracle(inputs: &[(Vec<i8>, i32, i32)], zy: i32, relu: bool, n: usize) -> Vec<i8> {
        (0..n)
            .map(|i| {
                let sum: i128 = inputs
                    .iter()
                    .map(|(q, z, a)| (i128::from(q[i]) - i128::from(*z)) * i128::from(*a))
                    .sum();
                let lo = if relu { i128::from(zy) } else { -128 };
                (i128::from(zy) + ref_rdbpot(sum, 16)).clamp(lo, 127) as i8
            })
            .collect()
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn add_matches_oracle() {
        let mut rng = Rng::new(701);
        for case in 0..500 {
            let n = rng.range(0, 300);
            let k = rng.range(0, 5);
            let wild = rng.range(0, 6) == 0;
            let inputs: Vec<(Vec<i8>, i32, i32)> = (0..k)
                .map(|_| {
                    let ratio = if wild {
                        rng.pick(&[i32::MAX, i32::MIN, 0, 1, -1])
                    } else {
                        rng.int(0, 4 << 16) as i32
                    };
                    (rng.i8s(n), rng.zero(), ratio)
                })
                .collect();
            let (zy, relu) = (rng.zero(), rng.range(0, 2) == 0);
            let views: Vec<AddInput<'_>> =
                inputs.iter().map(|(q, z, a)| AddInput { q, zero: *z, ratio: *a }).collect();
            let mut got = vec![0x55; n];
            add_q(&views, zy, relu, &mut got);
            let want = oracle(&inputs, zy, relu, n);
            assert_eq!(got, want, "case {case}");
            if let Some((first, rest)) = views.split_first() {
                let mut dst = first.q.to_vec();
                add_q_inplace(&mut dst, first.zero, first.ratio, rest, zy, relu);
                assert_eq!(dst, want, "case {case}: in place");
            }
        }
        // The i32 path at its bound (sum |A| = 2^23 - 1) and the i64 path just past it, every
        // term at its extreme (q - z = +-255).
        for total in [(1 << 23) - 1, 1 << 23] {
            for signs in [[1, 1, 1], [1, -1, 1], [-1, -1, -1]] {
                let ratios = [total / 3, total / 3, total - 2 * (total / 3)];
                let q: Vec<i8> = vec![-128, 127, -128, 127];
                let inputs: Vec<(Vec<i8>, i32, i32)> = (0..3)
                    .map(|i| {
                        let q = if signs[i] > 0 {
                            q.clone()
                        } else {
                            q.iter().map(|&v| -1 - v).collect()
                        };
                        (q, if signs[i] > 0 { 127 } else { -128 }, signs[i] * ratios[i])
                    })
                    .collect();
                let views: Vec<AddInput<'_>> =
                    inputs.iter().map(|(q, z, a)| AddInput { q, zero: *z, ratio: *a }).collect();
                let mut got = vec![0x55; 4];
                add_q(&views, 0, false, &mut got);
                assert_eq!(got, oracle(&inputs, 0, false, 4), "sum |A| {total}, {signs:?}");
                let mut dst = inputs[0].0.clone();
                add_q_inplace(&mut dst, inputs[0].1, inputs[0].2, &views[1..], 0, false);
                assert_eq!(dst, got, "in place: sum |A| {total}, {signs:?}");
            }
        }
        // Half-way sums round away from zero: (q - z) * A = +-1.5 * 2^16.
        let mut out = [0i8; 2];
        add_q(&[AddInput { q: &[3, -3], zero: 0, ratio: 1 << 15 }], 0, false, &mut out);
        assert_eq!(out, [2, -2]);
        add_q(&[], 5, false, &mut out);
        assert_eq!(out, [5, 5]);
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn add_is_close_to_f32() {
        // Three tensors with their own ranges, summed into the calibrated output range.
        let mut rng = Rng::new(702);
        let mut informative = 0;
        for case in 0..100 {
            let n = rng.range(50, 300);
            let k = rng.range(1, 4);
            let relu = rng.range(0, 2) == 0;
            let parts: Vec<_> = (0..k)
                .map(|_| {
                    let (lo, hi) = (-rng.uniform(0.0, 3.0), rng.uniform(0.1, 3.0));
                    quantised_input(&mut rng, n, lo, hi)
                })
                .collect();
            let want: Vec<f32> = (0..n)
                .map(|i| {
                    let s: f32 = parts.iter().map(|(_, r, _)| r[i]).sum();
                    if relu {
                        s.max(0.0)
                    } else {
                        s
                    }
                })
                .collect();
            let (ylo, yhi) = range_of(&want);
            let y = QParams::from_range(ylo, yhi);
            let views: Vec<AddInput<'_>> = parts
                .iter()
                .map(|(q, _, p)| AddInput { q, zero: p.zero, ratio: add_ratio(p.scale, y.scale) })
                .collect();
            let mut got = vec![0; n];
            add_q(&views, y.zero, relu, &mut got);
            informative +=
                usize::from(assert_lsb(&got, &want, &y, 1, &std::format!("case {case}")));
        }
        assert!(informative >= 50, "{informative}");
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn lut_indexing_and_tables() {
        let mut table = [0i8; 256];
        for (k, t) in table.iter_mut().enumerate() {
            *t = (255 - k as i32 - 128) as i8; // q -> -1 - q
        }
        let mut out = [0i8; 4];
        lut_q(&table, &[-128, -1, 0, 127], &mut out);
        assert_eq!(out, [127, 0, -1, -128]);
        assert_eq!(lut_index(-128), 0);
        assert_eq!(lut_index(127), 255);
        assert_eq!(lut_index(0), (0i8 as u8 ^ 0x80) as usize);
        let mut data = [5i8, -7];
        lut_q_inplace(&table, &mut data);
        assert_eq!(data, [-6, 6]);

        // SiLU and GELU tables against their definition and within one step of the function.
        let mut rng = Rng::new(703);
        for f in [silu as fn(f32) -> f32, gelu_tanh] {
            for _ in 0..20 {
                let x = QParams::from_range(-rng.uniform(0.1, 8.0), rng.uniform(0.1, 8.0));
                let (lo, hi) = (f(-8.0).min(-0.3), f(8.0));
                let y = QParams::from_range(lo, hi);
                lut_from_fn(&x, &y, f, &mut table);
                for q in i8::MIN..=i8::MAX {
                    let r = x.dequantize(q);
                    assert_eq!(table[lut_index(q)], y.quantize(f(r)));
                    let back = y.dequantize(table[lut_index(q)]);
                    let fr = f(r).clamp(y.dequantize(-128), y.dequantize(127));
                    assert!((back - fr).abs() <= 0.5001 * y.scale, "{q}: {back} vs {fr}");
                }
            }
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn argmax_takes_the_first_maximum() {
        let data = [3i8, 7, 7, -128, 7];
        assert_eq!(argmax_q(&data, Strided { offset: 0, stride: 1, len: 5 }), 1);
        assert_eq!(argmax_q(&data, Strided { offset: 0, stride: 2, len: 3 }), 1); // 3, 7, 7
        assert_eq!(argmax_q(&data, Strided { offset: 3, stride: 1, len: 1 }), 0);
        assert_eq!(argmax_q(&data, Strided { offset: 0, stride: 1, len: 0 }), 0);
        assert_eq!(argmax_q(&[-128; 4], Strided { offset: 0, stride: 1, len: 4 }), 0);
        let mut rng = Rng::new(704);
        for _ in 0..200 {
            let (k, n) = (rng.range(1, 7), rng.range(1, 50));
            // Few distinct values: many ties.
            let logits: Vec<i8> = (0..k * n).map(|_| rng.int(-2, 1) as i8).collect();
            let mut got = vec![0xFF; n];
            argmax_classes_q(&logits, k, &mut got);
            for j in 0..n {
                let col: Vec<i8> = (0..k).map(|c| logits[c * n + j]).collect();
                let max = *col.iter().max().unwrap();
                let first = col.iter().position(|&v| v == max).unwrap();
                assert_eq!(usize::from(got[j]), first);
                // Same as the f32 head's argmax on the dequantised logits.
                let p = QParams::new(0.37, rng.zero());
                let deq: Vec<f32> = logits.iter().map(|&q| p.dequantize(q)).collect();
                let mut f = vec![0u8; n];
                crate::blocks::head::argmax(&deq, k, &mut f);
                assert_eq!(f[j], got[j]);
            }
        }
    }
}
