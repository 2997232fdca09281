//! Test support for the int8 kernels: a seeded PRNG (the SplitMix64 of `ops`' tests, which are
//! private to that module), a reference requantisation in i128 written from the rounding rules
//! rather than from gemmlowp's bit tricks, random quantisation cases for the oracle tests and
//! the float-side quantiser of the "close to f32" tests.

pub use std::vec;
pub use std::vec::Vec;

use super::requant::{Multiplier, QParams, Requant};

/// SplitMix64 (Steele, Lea, Flood 2014).
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed ^ 0x9E37_79B9_7F4A_7C15)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform integer in `lo..hi` (`hi > lo`).
    pub fn range(&mut self, lo: usize, hi: usize) -> usize {
        assert!(hi > lo, "empty range {lo}..{hi}");
        lo + (self.next_u64() % (hi - lo) as u64) as usize
    }

    /// Uniform integer in `lo..=hi`.
    pub fn int(&mut self, lo: i64, hi: i64) -> i64 {
        assert!(hi >= lo);
        lo + (self.next_u64() % (hi - lo + 1) as u64) as i64
    }

    pub fn i32(&mut self) -> i32 {
        self.next_u64() as i32
    }

    /// Uniform element of `items`.
    pub fn pick<T: Copy>(&mut self, items: &[T]) -> T {
        items[self.range(0, items.len())]
    }

    /// Uniform float in `[lo, hi)`.
    pub fn uniform(&mut self, lo: f32, hi: f32) -> f32 {
        let unit = (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32;
        lo + (hi - lo) * unit
    }

    pub fn vec(&mut self, n: usize, lo: f32, hi: f32) -> Vec<f32> {
        (0..n).map(|_| self.uniform(lo, hi)).collect()
    }

    /// Uniform int8 values over the whole range.
    pub fn i8s(&mut self, n: usize) -> Vec<i8> {
        (0..n).map(|_| self.next_u64() as i8).collect()
    }

    /// A zero point in `[-128, 127]`, the ends more often than uniform.
    pub fn zero(&mut self) -> i32 {
        match self.range(0, 6) {
            0 => -128,
            1 => 127,
            _ => self.int(-128, 127) as i32,
        }
    }
}

/// `floor((a b + 2^30) / 2^31)`: round to nearest, ties up, the value gemmlowp's nudge and
/// truncation give; `(i32::MIN, i32::MIN)` saturates.
pub fn ref_srdhm(a: i32, b: i32) -> i32 {
    if a == i32::MIN && b == i32::MIN {
        return i32::MAX;
    }
    (i128::from(a) * i128::from(b) + (1 << 30)).div_euclid(1 << 31) as i32
}

/// `x / 2^e` rounded to nearest, ties away from zero, by sign and magnitude.
pub fn ref_rdbpot(x: i128, e: u32) -> i128 {
    if e == 0 {
        return x;
    }
    let d = 1i128 << e;
    let q = (x.abs() + d / 2) / d;
    if x < 0 {
        -q
    } else {
        q
    }
}

/// The requantisation of `docs/QUANTIZATION.md` on the references above (valid multipliers).
pub fn ref_apply(x: i64, m: Multiplier) -> i32 {
    assert!(m.is_valid(), "{m:?}");
    if m.m == 0 {
        return 0;
    }
    let left = m.shift.max(0) as u32;
    let right = (-m.shift).max(0) as u32;
    let xs = (i128::from(x) << left).clamp(i32::MIN.into(), i32::MAX.into()) as i32;
    ref_rdbpot(ref_srdhm(xs, m.m).into(), right) as i32
}

/// One output of a conv-like layer from its tap sum (bias excluded): the bias added with
/// saturation, requantised, offset by the zero point and clamped.
pub fn ref_output(sum: i64, bias: i32, m: Multiplier, zy: i32, relu: bool) -> i8 {
    assert!(i32::try_from(sum).is_ok(), "tap sum {sum} overflows i32");
    let acc = (i64::from(bias) + sum).clamp(i32::MIN.into(), i32::MAX.into());
    let lo = if relu { zy.max(-128) } else { -128 };
    (i64::from(zy) + i64::from(ref_apply(acc, m))).clamp(lo.into(), 127) as i8
}

/// Random quantisation parameters for an oracle test of a layer with `cout` outputs and
/// `taps` multiply-adds per output.
pub struct QCase {
    pub zx: i32,
    pub zy: i32,
    pub relu: bool,
    pub bias: Vec<i32>,
    pub mult: Vec<Multiplier>,
    /// `mult` as the blob's `(m, shift)` pairs.
    pub pairs: Vec<i32>,
}

impl QCase {
    pub fn random(rng: &mut Rng, cout: usize, taps: usize) -> Self {
        // A tap adds about +-7500 (uniform int8 against a uniform zero point): scale the
        // multiplier so that outputs spread over the int8 range, sometimes far outside it.
        let spread = 7500.0 * libm::sqrt(taps.max(1) as f64);
        let wild = rng.range(0, 8) == 0;
        let mult: Vec<Multiplier> = (0..cout)
            .map(|_| {
                if wild && rng.range(0, 8) == 0 {
                    return Multiplier::ZERO;
                }
                let real = if wild {
                    libm::exp2(f64::from(rng.uniform(-32.0, 10.0)))
                } else {
                    60.0 / spread * libm::exp2(f64::from(rng.uniform(-3.0, 3.0)))
                };
                Multiplier::from_f64(real).unwrap()
            })
            .collect();
        let bias = match rng.range(0, 4) {
            0 => vec![0; cout],
            1 => (0..cout)
                .map(|_| rng.pick(&[i32::MIN, i32::MAX, i32::MIN + 7, i32::MAX - 7, 0]))
                .collect(),
            _ => {
                let b = 3.0 * spread as f32;
                (0..cout).map(|_| rng.uniform(-b, b) as i32).collect()
            }
        };
        let pairs = pairs(&mult);
        Self { zx: rng.zero(), zy: rng.zero(), relu: rng.range(0, 2) == 0, bias, mult, pairs }
    }

    pub fn rq(&self) -> Requant<'_> {
        Requant { mult: &self.pairs, zero: self.zy, relu: self.relu }
    }

    /// The reference output of channel `o` for the tap sum `sum`.
    pub fn out(&self, o: usize, sum: i64) -> i8 {
        ref_output(sum, self.bias[o], self.mult[o], self.zy, self.relu)
    }
}

/// Multipliers as the blob's `(m, shift)` pairs.
pub fn pairs(mult: &[Multiplier]) -> Vec<i32> {
    mult.iter().flat_map(|m| m.to_pair()).collect()
}

/// Inclusive range of `v`.
pub fn range_of(v: &[f32]) -> (f32, f32) {
    v.iter().fold((f32::MAX, f32::MIN), |(lo, hi), &x| (lo.min(x), hi.max(x)))
}

/// Random activations with their quantisation: the int8 tensor and its exact real values.
pub fn quantised_input(rng: &mut Rng, n: usize, lo: f32, hi: f32) -> (Vec<i8>, Vec<f32>, QParams) {
    let p = QParams::from_range(lo, hi);
    let q: Vec<i8> = rng.vec(n, lo, hi).iter().map(|&r| p.quantize(r)).collect();
    let r = q.iter().map(|&q| p.dequantize(q)).collect();
    (q, r, p)
}

/// A float layer quantised per output channel as `docs/QUANTIZATION.md` prescribes, with the
/// dequantised weights and bias that the f32 kernel runs on.
pub struct QLayer {
    pub qw: Vec<i8>,
    pub w: Vec<f32>,
    pub qb: Vec<i32>,
    pub b: Vec<f32>,
    /// Accumulator unit per output channel, `s_x s_w[o]` (over `taps` for a pool shortcut).
    pub unit: Vec<f64>,
}

impl QLayer {
    /// `s_w[o] = max |w[o, ...]| / 127` over the weights whose output channel is `chan(i)`;
    /// `q_b = round(b / unit)`, `unit = s_x s_w[o] / div` (`div` = pool taps, else 1).
    pub fn new(
        w: &[f32],
        b: &[f32],
        cout: usize,
        chan: impl Fn(usize) -> usize,
        s_x: f32,
        div: f64,
    ) -> Self {
        let mut max = vec![0.0f32; cout];
        for (i, &v) in w.iter().enumerate() {
            max[chan(i)] = max[chan(i)].max(v.abs());
        }
        let sw: Vec<f64> =
            max.iter().map(|&m| if m > 0.0 { f64::from(m) / 127.0 } else { 1.0 }).collect();
        let unit = Self::units(s_x, &sw, div);
        Self::from_units(w, b, chan, &sw, unit)
    }

    pub fn units(s_x: f32, sw: &[f64], div: f64) -> Vec<f64> {
        sw.iter().map(|&s| f64::from(s_x) * s / div).collect()
    }

    /// Weights quantised with per-weight scales `sw_of(i)`, bias in units `unit[o]`.
    pub fn from_units(
        w: &[f32],
        b: &[f32],
        chan: impl Fn(usize) -> usize,
        sw: &[f64],
        unit: Vec<f64>,
    ) -> Self {
        Self::from_units_by(w, b, |i| (chan(i), sw[chan(i)]), unit)
    }

    /// As [`QLayer::from_units`] with the weight scale given per weight (`(chan, scale)`).
    pub fn from_units_by(
        w: &[f32],
        b: &[f32],
        chan_scale: impl Fn(usize) -> (usize, f64),
        unit: Vec<f64>,
    ) -> Self {
        let mut qw = Vec::with_capacity(w.len());
        let mut dw = Vec::with_capacity(w.len());
        for (i, &v) in w.iter().enumerate() {
            let (_, s) = chan_scale(i);
            let q = libm::round(f64::from(v) / s).clamp(-127.0, 127.0);
            qw.push(q as i8);
            dw.push((q * s) as f32);
        }
        let qb: Vec<i32> = b
            .iter()
            .zip(&unit)
            .map(|(&b, &u)| libm::round(f64::from(b) / u).clamp(-2e9, 2e9) as i32)
            .collect();
        let db = qb.iter().zip(&unit).map(|(&q, &u)| (f64::from(q) * u) as f32).collect();
        Self { qw, w: dw, qb, b: db, unit }
    }

    /// `M[o] = unit[o] / s_y`, as `(m, shift)` pairs.
    pub fn mult(&self, y: &QParams) -> Vec<i32> {
        let m: Vec<Multiplier> = self
            .unit
            .iter()
            .map(|&u| Multiplier::from_f64(u / f64::from(y.scale)).unwrap())
            .collect();
        pairs(&m)
    }
}

/// Asserts the int8 result is within `tol` output steps of the f32 result quantised with the
/// same parameters. Returns whether the case was informative (the outputs take at least 16
/// values), which the callers count so that the comparison is not vacuous overall.
#[track_caller]
pub fn assert_lsb(got: &[i8], want: &[f32], y: &QParams, tol: i32, what: &str) -> bool {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let mut seen = [false; 256];
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let q = y.quantize(w);
        let d = (i32::from(g) - i32::from(q)).abs();
        assert!(d <= tol, "{what}: index {i}: int8 {g}, f32 {w} -> {q} (|diff| {d} > {tol})");
        seen[(i32::from(g) + 128) as usize] = true;
    }
    seen.iter().filter(|&&s| s).count() >= 16
}
