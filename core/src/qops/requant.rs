//! The int8 number format and requantisation (`docs/QUANTIZATION.md`, "Numbers" and
//! "Requantisation").
//!
//! - [`srdhm`], [`rdbpot`], [`rdbpot_i64`]: gemmlowp's `SaturatingRoundingDoublingHighMul` and
//!   `RoundingDivideByPOT`, the two roundings of the TFLite / CMSIS-NN convention.
//! - [`Multiplier`]: a real multiplier `M > 0` as `m * 2^(shift - 31)`, applied to an i32
//!   accumulator with [`Multiplier::apply`]; [`Multiplier::from_f64`] builds it at conversion.
//! - [`Requant`] and [`requantize`]: the output stage every conv-like kernel ends with,
//!   `q_y = clamp(z_y + requant(acc, M[o]), lo, 127)`.
//! - [`QParams`]: a per-tensor scale and zero point, with the f32 quantise / dequantise of the
//!   f32 islands; [`add_ratio`]: the fixed-point ratio of a tensor sum.

/// `SaturatingRoundingDoublingHighMul`: `a * b / 2^31`, rounded to nearest with ties towards
/// `+inf`, saturated.
///
/// `srdhm(a, b) = a == b == i32::MIN ? i32::MAX : (a b + (a b >= 0 ? 2^30 : 1 - 2^30)) / 2^31`
/// in i64 with truncating division, exactly as `docs/QUANTIZATION.md`. The only input whose
/// result does not fit is `(i32::MIN, i32::MIN)` (`2^31`), which saturates.
#[inline]
pub fn srdhm(a: i32, b: i32) -> i32 {
    if a == i32::MIN && b == i32::MIN {
        return i32::MAX;
    }
    // The nudged truncating division is floor((a b + 2^30) / 2^31) for either sign of a b:
    // for a b < 0, trunc((a b + 1 - 2^30) / 2^31) = floor((a b + 1 - 2^30 + 2^31 - 1) / 2^31).
    // |a b| <= 2^62 - 2^31 here, so the sum cannot overflow and the quotient fits an i32.
    ((i64::from(a) * i64::from(b) + (1i64 << 30)) >> 31) as i32
}

/// `RoundingDivideByPOT`: `x / 2^exponent` rounded to nearest with ties away from zero.
///
/// `mask = 2^e - 1`, `threshold = (mask >> 1) + (x < 0 ? 1 : 0)`,
/// `rdbpot(x, e) = (x >> e) + ((x & mask) > threshold ? 1 : 0)` (`>>` arithmetic). An
/// `exponent` above 31 is treated as 31 (never reached: [`Multiplier::apply`] shifts right by at
/// most 31).
#[inline]
pub fn rdbpot(x: i32, exponent: u32) -> i32 {
    let e = exponent.min(31);
    // 2^31 - 1 at e = 31 still fits: build the mask in u32.
    let mask = ((1u32 << e) - 1) as i32;
    let threshold = (mask >> 1) + i32::from(x < 0);
    (x >> e) + i32::from((x & mask) > threshold)
}

/// [`rdbpot`] on an i64 (the bilinear blend and the tensor sum accumulate in i64). An
/// `exponent` above 63 is treated as 63.
#[inline]
pub fn rdbpot_i64(x: i64, exponent: u32) -> i64 {
    let e = exponent.min(63);
    let mask = ((1u64 << e) - 1) as i64;
    let threshold = (mask >> 1) + i64::from(x < 0);
    (x >> e) + i64::from((x & mask) > threshold)
}

/// A real multiplier `M = m * 2^(shift - 31)`, `m` in `[2^30, 2^31)`, `shift` in
/// `[-31, 30]`: `M` in `[2^-32, 2^30)`; or [`Multiplier::ZERO`], `M = 0`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Multiplier {
    /// Mantissa, in `[2^30, 2^31)`.
    pub m: i32,
    /// Exponent, in [`Multiplier::MIN_SHIFT`, `Multiplier::MAX_SHIFT`].
    pub shift: i32,
}

impl Multiplier {
    /// Smallest shift (`M >= 2^-32`).
    pub const MIN_SHIFT: i32 = -31;
    /// Largest shift (`M < 2^30`).
    pub const MAX_SHIFT: i32 = 30;
    /// `M = 0` (`m = 0`): every accumulator maps to 0, so the output is `z_y`. The converter's
    /// stand-in for a multiplier below `2^-32`, whose products round to 0 anyway.
    pub const ZERO: Self = Self { m: 0, shift: 0 };

    /// The nearest multiplier to `real`: `m = round(f * 2^31)` for `real = f * 2^e`,
    /// `f` in `[0.5, 1)`, `shift = e` (`m = 2^31` renormalised to `2^30`, `shift + 1`).
    ///
    /// Returns `None` unless `real` is finite and positive and the shift lands in
    /// `[-31, 30]`: every `real` in `[2^-32, 2^30)` but the few just below `2^30` that round up
    /// to it. The relative error is at most `2^-31`. Host-side conversion code; f64 math only.
    pub fn from_f64(real: f64) -> Option<Self> {
        if !(real.is_finite() && real > 0.0) {
            return None;
        }
        let (f, e) = libm::frexp(real);
        let mut m = libm::round(f * 2_147_483_648.0) as i64; // in [2^30, 2^31]
        let mut shift = e;
        if m == 1i64 << 31 {
            m = 1i64 << 30;
            shift += 1;
        }
        let multiplier = Self { m: m as i32, shift };
        multiplier.is_valid().then_some(multiplier)
    }

    /// The conv multiplier `M = s_x s_w / s_y`, evaluated in f64 in that order
    /// (`(s_x * s_w) / s_y`), then [`Multiplier::from_f64`].
    pub fn from_scales(s_x: f32, s_w: f32, s_y: f32) -> Option<Self> {
        Self::from_f64(f64::from(s_x) * f64::from(s_w) / f64::from(s_y))
    }

    /// Whether `m` is in `[2^30, 2^31)` or 0 ([`Multiplier::ZERO`]) and `shift` in
    /// `[-31, 30]` (the weight parser's check).
    pub const fn is_valid(self) -> bool {
        (self.m == 0 || self.m >= 1 << 30)
            && self.shift >= Self::MIN_SHIFT
            && self.shift <= Self::MAX_SHIFT
    }

    /// `[m, shift]`, one row of a blob's `rq` table ([`Requant::mult`]).
    pub const fn to_pair(self) -> [i32; 2] {
        [self.m, self.shift]
    }

    /// The real value `m * 2^(shift - 31)`.
    pub fn to_f64(self) -> f64 {
        libm::scalbn(f64::from(self.m), self.shift - 31)
    }

    /// `rdbpot(srdhm(sat(x * 2^left), m), right)`, `left = max(shift, 0)`,
    /// `right = max(-shift, 0)`: `x * M` with the convention's two roundings.
    ///
    /// Total: a `shift` outside `[-31, 30]` (not [`Multiplier::is_valid`]) is clamped into it
    /// and any `m` is used as is (`m = 0` gives 0), so no input panics.
    #[inline]
    pub fn apply(self, x: i32) -> i32 {
        let shift = self.shift.clamp(Self::MIN_SHIFT, Self::MAX_SHIFT);
        let left = shift.max(0) as u32;
        let right = (-shift).max(0) as u32;
        rdbpot(srdhm(x.saturating_mul(1 << left), self.m), right)
    }
}

/// One output value: `clamp(z_y + m.apply(acc), lo, 127)`, the addition saturating.
///
/// `lo` is `-128`, or `max(z_y, -128)` for a fused ReLU ([`Requant::floor`]); a `lo` above 127
/// gives 127.
#[inline]
pub fn requantize(acc: i32, m: Multiplier, zero: i32, lo: i32) -> i8 {
    zero.saturating_add(m.apply(acc)).max(lo).min(127) as i8
}

/// [`requantize`] with one channel's constants worked out once: the shifts, the rounding mask
/// and half of it (a kernel's epilogue builds one per output channel and call).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Requantizer {
    m: i32,
    left: u32,
    right: u32,
    mask: i32,
    half: i32,
    zero: i32,
    lo: i32,
}

impl Requantizer {
    /// The requantisation of channel multiplier `m` to zero point `zero` with lower clamp `lo`.
    pub const fn new(m: Multiplier, zero: i32, lo: i32) -> Self {
        let shift = if m.shift < Multiplier::MIN_SHIFT {
            Multiplier::MIN_SHIFT
        } else if m.shift > Multiplier::MAX_SHIFT {
            Multiplier::MAX_SHIFT
        } else {
            m.shift
        };
        let (left, right) = if shift >= 0 { (shift as u32, 0) } else { (0, (-shift) as u32) };
        let mask = ((1u32 << right) - 1) as i32;
        Self { m: m.m, left, right, mask, half: mask >> 1, zero, lo }
    }

    /// `requantize(acc, m, zero, lo)`, the same bits for every input: the lean form unless the
    /// mantissa is `i32::MIN` (a loop-invariant branch the compiler can hoist out of a
    /// kernel's output loop).
    #[inline(always)]
    pub fn apply(&self, acc: i32) -> i8 {
        if self.is_lean() {
            self.apply_lean(acc)
        } else {
            self.apply_saturating(acc)
        }
    }

    /// `out[i] = apply(sat(bias + accs[i]))` over a row of outputs, the form of
    /// [`Requantizer::apply`] picked once for the row (the same bits).
    #[inline(always)]
    pub fn apply_row(&self, bias: i32, accs: impl Iterator<Item = i32>, out: &mut [i8]) {
        let pairs = out.iter_mut().zip(accs);
        match (self.is_lean(), self.shifts_left()) {
            (true, false) => {
                pairs.for_each(|(y, a)| *y = self.apply_lean_with::<false>(bias.saturating_add(a)))
            }
            (true, true) => {
                pairs.for_each(|(y, a)| *y = self.apply_lean_with::<true>(bias.saturating_add(a)))
            }
            (false, _) => {
                pairs.for_each(|(y, a)| *y = self.apply_saturating(bias.saturating_add(a)))
            }
        }
    }

    /// [`Requantizer::apply`] with the saturation of the high multiply (the general form).
    #[inline(always)]
    fn apply_saturating(&self, acc: i32) -> i8 {
        let x = if self.left == 0 { acc } else { acc.saturating_mul(1 << self.left) };
        // srdhm: floor((x m + 2^30) / 2^31); only x = m = i32::MIN gives 2^31, saturated.
        let v = (i64::from(x) * i64::from(self.m) + (1i64 << 30)) >> 31;
        let v = v.min(i64::from(i32::MAX)) as i32;
        // rdbpot(v, right).
        let r = (v >> self.right) + i32::from((v & self.mask) > self.half + i32::from(v < 0));
        self.zero.saturating_add(r).max(self.lo).min(127) as i8
    }

    /// Whether [`Requantizer::apply_lean`] gives [`Requantizer::apply`]'s bits: a mantissa
    /// other than `i32::MIN` (every valid multiplier's), so that the doubling high multiply
    /// cannot saturate (`|x m| <= 2^62 - 2^31`, its rounded `/ 2^31` fits an i32).
    #[inline(always)]
    pub const fn is_lean(&self) -> bool {
        self.m != i32::MIN
    }

    /// [`Requantizer::apply`] without the saturation of the high multiply, which only
    /// `m = i32::MIN` can reach: the same bits whenever [`Requantizer::is_lean`] (a kernel's
    /// epilogue checks it once per channel).
    #[inline(always)]
    pub fn apply_lean(&self, acc: i32) -> i8 {
        if self.left == 0 {
            self.apply_lean_with::<false>(acc)
        } else {
            self.apply_lean_with::<true>(acc)
        }
    }

    /// Whether the multiplier shifts the accumulator left (`shift > 0`) before the high
    /// multiply; a kernel's epilogue picks [`Requantizer::apply_lean_with`] by it once per
    /// channel.
    #[inline(always)]
    pub const fn shifts_left(&self) -> bool {
        self.left != 0
    }

    /// The [`Folded`] form of `x -> apply(sat(bias + x - zsum))`, when it gives the same bits: a
    /// lean mantissa, no left shift, a right shift from 1 to 22, `|bias| < 2^29`, `|zsum| <
    /// 2^26` and an int8 zero point and lower clamp; `None` otherwise (the kernel keeps this
    /// form then).
    pub fn folded(&self, bias: i32, zsum: i32) -> Option<Folded> {
        let fits = self.is_lean()
            && self.m >= 0
            && self.left == 0
            && (1..=22).contains(&self.right)
            && bias.unsigned_abs() < 1 << 29
            && zsum.unsigned_abs() < 1 << 26
            && (-128..=127).contains(&self.zero)
            && (-128..=127).contains(&self.lo);
        fits.then(|| Folded {
            b2: 2 * (bias - zsum),
            m: self.m,
            hz: (1 << (self.right - 1)) + self.zero * (1 << self.right),
            right: self.right,
            lo: self.lo,
        })
    }

    /// [`Requantizer::apply_lean`] with the left shift known: `LEFT` must be
    /// [`Requantizer::shifts_left`] (with `LEFT = false` and a left shift the result is wrong).
    #[inline(always)]
    pub fn apply_lean_with<const LEFT: bool>(&self, acc: i32) -> i8 {
        let x = if LEFT { acc.saturating_mul(1 << self.left) } else { acc };
        let v = ((i64::from(x) * i64::from(self.m) + (1i64 << 30)) >> 31) as i32;
        let r = (v >> self.right) + i32::from((v & self.mask) > self.half + i32::from(v < 0));
        self.zero.saturating_add(r).max(self.lo).min(127) as i8
    }
}

/// A channel's output stage with its bias, the kernel's zero-point fold and the output zero
/// point folded into two constants, for a raw dot product `dot` (the column fast path's
/// epilogue): `apply(dot) = Requantizer::apply(sat(bias + dot - zsum))`, the same bits, for
/// every `dot` with `|dot - zsum| < 2^25` (a reduction of at most 1,028 terms of `|x w| <=
/// 255 * 128`), built by [`Requantizer::folded`] where it holds.
///
/// Why it is exact: with `|bias| < 2^29` the saturating bias add cannot saturate and
/// `acc = bias + dot - zsum` has `|acc| < 2^30`, so `2 acc = 2 dot + b2` with
/// `b2 = 2 (bias - zsum)` fits an i32 and the doubling high multiply
/// `floor((acc m + 2^30) / 2^31)` is `(2 acc m + 2^31) >> 32` (`smmulr` on the Cortex-M7), a
/// `v` with `|v| < 2^30`. gemmlowp's rounding divide `(v >> r) + ((v & mask) > mask / 2 +
/// (v < 0))` equals `(v + 2^(r - 1) - (v < 0)) >> r` for `r >= 1` (for `v = q 2^r + rem`:
/// the carry out of `rem + 2^(r - 1) - (v < 0)` is 1 exactly when `rem > 2^(r - 1) - 1 +
/// (v < 0)`), and adding the zero point before the shift as `zero 2^r` adds it after; for
/// `r <= 22` none of it leaves the i32 range, so the clamp is the only saturation left.
/// `v + hz` (`hz = 2^(r - 1) + zero 2^r`) is one rounding high multiply-add (`smmlar` on the
/// Cortex-M), and with `m >= 0` (built only then) the sign of `v` is that of `2 acc` wherever
/// it matters: `2 acc >= 0` gives `v >= 0`, `2 acc < 0` gives `v <= 0`, and at `v = 0` one less
/// on `hz` does not cross a multiple of `2^r` (its low `r` bits are `2^(r - 1) >= 1`): the
/// second high multiply that `v`'s own sign needs is saved.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Folded {
    b2: i32,
    m: i32,
    hz: i32,
    right: u32,
    lo: i32,
}

impl Folded {
    /// The output for the raw dot product `dot` (see the type's docs for its range).
    #[inline(always)]
    pub fn apply(&self, dot: i32) -> i8 {
        self.apply_with::<true>(dot)
    }

    /// [`Folded::apply`] over a row, the lower clamp dropped once for the row where it is
    /// -128 (no fused ReLU: the int8 clamp covers it).
    #[inline(always)]
    pub fn apply_row(&self, dots: impl Iterator<Item = i32>, out: &mut [i8]) {
        let pairs = out.iter_mut().zip(dots);
        if self.lo == -128 {
            pairs.for_each(|(y, dot)| *y = self.apply_with::<false>(dot));
        } else {
            pairs.for_each(|(y, dot)| *y = self.apply_with::<true>(dot));
        }
    }

    /// [`Folded::apply_row`] over a slice of dot products, out of line. The right shift is made
    /// a constant of the loop (one instantiation per shift, 1 to 22): LLVM then folds it into
    /// the saturation (`ssat r, #8, r, asr #n`), one instruction a value less (7.5 to 6.25 a
    /// value on the Cortex-M55). Inlined into a kernel's loop nest, LLVM kept the stage's
    /// constants on the stack and reloaded them for every value on the Cortex-M55; with the
    /// shifts' copies inlined the Cortex-M7's pass ran 0.9 % more than out of line.
    #[inline(never)]
    pub fn apply_slice(&self, dots: &[i32], out: &mut [i8]) {
        if cfg!(o3n_dot_packed) {
            // (Four values a step: 25 instructions per four on the Cortex-M7 against 30 as one
            // zip; on the Cortex-M55, whose zip runs in a low-overhead loop, +0.7 %.)
            self.apply_quads(dots, out);
        } else {
            self.by_shift(Outputs { dots, out: out.iter_mut() });
        }
    }

    /// [`Folded::apply_slice`] four values a step (the Cortex-M7's form; tested on every host).
    #[inline(always)]
    fn apply_quads(&self, dots: &[i32], out: &mut [i8]) {
        let n = dots.len().min(out.len());
        if let (Some(dots), Some(out)) = (dots.get(..n), out.get_mut(..n)) {
            self.by_shift(Quads { dots, out });
        }
    }

    /// [`Folded::apply_slice`] into every `step`-th value of `out` from its first (`step`
    /// floored at 1), as many as `dots` has (or `out` holds).
    #[inline(never)]
    pub fn apply_strided(&self, dots: &[i32], out: &mut [i8], step: usize) {
        self.by_shift(Outputs { dots, out: out.iter_mut().step_by(step.max(1)) });
    }

    /// `run.at::<R>(self)` with the stage's right shift as the constant `R` (one arm per shift
    /// from 1 to 22, the range [`Requantizer::folded`] builds).
    #[inline(always)]
    fn by_shift(&self, run: impl ByShift) {
        match self.right {
            1 => run.at::<1>(self),
            2 => run.at::<2>(self),
            3 => run.at::<3>(self),
            4 => run.at::<4>(self),
            5 => run.at::<5>(self),
            6 => run.at::<6>(self),
            7 => run.at::<7>(self),
            8 => run.at::<8>(self),
            9 => run.at::<9>(self),
            10 => run.at::<10>(self),
            11 => run.at::<11>(self),
            12 => run.at::<12>(self),
            13 => run.at::<13>(self),
            14 => run.at::<14>(self),
            15 => run.at::<15>(self),
            16 => run.at::<16>(self),
            17 => run.at::<17>(self),
            18 => run.at::<18>(self),
            19 => run.at::<19>(self),
            20 => run.at::<20>(self),
            21 => run.at::<21>(self),
            22 => run.at::<22>(self),
            // (Never: not a folded stage's shift.)
            _ => run.at::<0>(self),
        }
    }

    /// [`Folded::apply`], the lower clamp applied when `FLOOR` (without it, right only for a
    /// lower clamp of -128).
    #[inline(always)]
    fn apply_with<const FLOOR: bool>(&self, dot: i32) -> i8 {
        self.apply_by::<FLOOR>(dot, self.right)
    }

    /// [`Folded::apply_with`] with the right shift `right` (the stage's own).
    #[inline(always)]
    fn apply_by<const FLOOR: bool>(&self, dot: i32, right: u32) -> i8 {
        let x2 = self.b2.wrapping_add(dot.wrapping_mul(2));
        // v + hz in one high multiply-add (`smmlar`), v's sign taken from x2's.
        let v_hz = ((i64::from(x2) * i64::from(self.m) + (1 << 31)) >> 32) as i32 + self.hz;
        let y = ((v_hz + (x2 >> 31)) >> right).clamp(-128, 127);
        if FLOOR {
            y.max(self.lo) as i8
        } else {
            y as i8
        }
    }
}

/// A loop of [`Folded`] outputs run with the right shift as a constant (`R`; 0 for the
/// stage's own at run time): LLVM folds a constant shift into the saturation (`ssat r, #8, r,
/// asr #n`). (A closure called with the constant in each arm instead: LLVM merged the arms
/// back into one call with the shift as a variable.)
trait ByShift {
    fn at<const R: u32>(self, f: &Folded);
}

/// [`Folded::apply_slice`]'s loop, four values a step (cut to one length first).
struct Quads<'a> {
    dots: &'a [i32],
    out: &'a mut [i8],
}

impl ByShift for Quads<'_> {
    #[inline(always)]
    fn at<const R: u32>(self, f: &Folded) {
        let right = if R == 0 { f.right } else { R };
        let (mut d4, mut o4) = (self.dots.chunks_exact(4), self.out.chunks_exact_mut(4));
        if f.lo == -128 {
            for (d, o) in (&mut d4).zip(&mut o4) {
                o.iter_mut().zip(d).for_each(|(y, &dot)| *y = f.apply_by::<false>(dot, right));
            }
        } else {
            for (d, o) in (&mut d4).zip(&mut o4) {
                o.iter_mut().zip(d).for_each(|(y, &dot)| *y = f.apply_by::<true>(dot, right));
            }
        }
        let tail = o4.into_remainder().iter_mut().zip(d4.remainder());
        tail.for_each(|(y, &dot)| *y = f.apply_by::<true>(dot, right));
    }
}

/// [`Folded::apply_slice`]'s and [`Folded::apply_strided`]'s loop: `dots` into `out`'s values.
struct Outputs<'a, I> {
    dots: &'a [i32],
    out: I,
}

impl<'a, I: Iterator<Item = &'a mut i8>> ByShift for Outputs<'a, I> {
    #[inline(always)]
    fn at<const R: u32>(self, f: &Folded) {
        let right = if R == 0 { f.right } else { R };
        let pairs = self.out.zip(self.dots);
        if f.lo == -128 {
            pairs.for_each(|(y, &dot)| *y = f.apply_by::<false>(dot, right));
        } else {
            pairs.for_each(|(y, &dot)| *y = f.apply_by::<true>(dot, right));
        }
    }
}

/// The output stage of a conv-like int8 kernel: per output channel multipliers, the output
/// zero point and the fused ReLU.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Requant<'a> {
    /// `M[o] = s_x s_w[o] / s_y` as `(m, shift)` pairs, `[cout, 2]`, the weight blob's `rq`
    /// layout (so a kernel reads it in place): channel `o`'s multiplier is
    /// `Multiplier { m: mult[2 o], shift: mult[2 o + 1] }`.
    pub mult: &'a [i32],
    /// Output zero point `z_y`, in `[-128, 127]`.
    pub zero: i32,
    /// Fused ReLU: the output is clamped below at `z_y` (real 0) instead of -128.
    pub relu: bool,
}

impl Requant<'_> {
    /// Output channels, `mult.len() / 2`.
    #[inline]
    pub fn channels(&self) -> usize {
        self.mult.len() / 2
    }

    /// The multiplier of output channel `o`; zero (every output at the zero point) for
    /// `o >= channels()`, which the kernels rule out (they debug-assert `channels() == cout`).
    #[inline]
    pub fn multiplier(&self, o: usize) -> Multiplier {
        match self.mult.get(2 * o..2 * o + 2) {
            Some(&[m, shift]) => Multiplier { m, shift },
            _ => Multiplier { m: 0, shift: 0 },
        }
    }

    /// Lower clamp of the output: `max(z_y, -128)` with ReLU (`z_y` clamped into the int8
    /// range), else -128.
    #[inline]
    pub fn floor(&self) -> i32 {
        if self.relu {
            self.zero.clamp(-128, 127)
        } else {
            -128
        }
    }

    /// Output value of channel `o` for the accumulator `acc` (bias included).
    ///
    /// # Panics
    /// If `o >= channels()`.
    #[inline]
    pub fn output(&self, o: usize, acc: i32) -> i8 {
        requantize(acc, self.multiplier(o), self.zero, self.floor())
    }
}

/// Per-tensor affine quantisation, `real = scale * (q - zero)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct QParams {
    /// Scale `s > 0`.
    pub scale: f32,
    /// Zero point `z`, in `[-128, 127]`.
    pub zero: i32,
    /// `1 / s` in f32 (stored in the blob beside `s`).
    pub inv_scale: f32,
}

impl QParams {
    /// The smallest scale [`QParams::from_range`] gives.
    pub const MIN_SCALE: f64 = 1e-8;

    /// Parameters from a stored scale and zero point; `inv_scale = 1 / scale` in f32.
    pub fn new(scale: f32, zero: i32) -> Self {
        Self { scale, zero, inv_scale: 1.0 / scale }
    }

    /// Parameters of a calibrated range `[lo, hi]`, widened to include 0:
    /// `s = max((hi - lo) / 255, 1e-8)` evaluated in f64 and stored as f32, then
    /// `z = clamp(round(-128 - lo / s), -128, 127)` in f64 with the stored `s`, and
    /// `inv_scale = 1 / s` in f32.
    ///
    /// A NaN bound counts as 0 and an infinite one as `±f32::MAX`, so the result always has a
    /// finite positive scale and an int8 zero point.
    pub fn from_range(lo: f32, hi: f32) -> Self {
        let widen =
            |b: f32, lo: f32, hi: f32| if b.is_nan() { 0.0 } else { f64::from(b.clamp(lo, hi)) };
        let lo = widen(lo, -f32::MAX, 0.0);
        let hi = widen(hi, 0.0, f32::MAX);
        let scale = ((hi - lo) / 255.0).max(Self::MIN_SCALE) as f32;
        let zero = libm::round(-128.0 - lo / f64::from(scale)).clamp(-128.0, 127.0) as i32;
        Self::new(scale, zero)
    }

    /// `clamp(round(r * inv_scale) + z, -128, 127)` in f32, rounding as `libm::roundf` (ties
    /// away from zero) through [`round_to_i32`]. Saturates; NaN gives `z` (clamped).
    #[inline]
    pub fn quantize(&self, r: f32) -> i8 {
        round_to_i32(r * self.inv_scale).saturating_add(self.zero).clamp(-128, 127) as i8
    }

    /// `(q - z) as f32 * scale`.
    #[inline]
    pub fn dequantize(&self, q: i8) -> f32 {
        i32::from(q).saturating_sub(self.zero) as f32 * self.scale
    }

    /// [`QParams::quantize`] elementwise.
    ///
    /// # Shapes
    /// `q.len() == r.len()`.
    ///
    /// # Panics
    /// Debug builds assert the lengths match; a release build converts the shorter prefix.
    pub fn quantize_slice(&self, r: &[f32], q: &mut [i8]) {
        debug_assert_eq!(r.len(), q.len());
        q.iter_mut().zip(r).for_each(|(q, &r)| *q = self.quantize(r));
    }

    /// [`QParams::dequantize`] elementwise.
    ///
    /// # Shapes
    /// `r.len() == q.len()`.
    ///
    /// # Panics
    /// Debug builds assert the lengths match; a release build converts the shorter prefix.
    pub fn dequantize_slice(&self, q: &[i8], r: &mut [f32]) {
        debug_assert_eq!(r.len(), q.len());
        r.iter_mut().zip(q).for_each(|(r, &q)| *r = self.dequantize(q));
    }
}

/// `libm::roundf(t) as i32` (ties away from zero; `as` saturates and maps NaN to 0), without
/// the libm call: the truncation `i = t as i32` (one conversion instruction) corrected by the
/// fraction `t - i`, which is exact: below `2^23` in magnitude `i` is exact in f32 and `t - i`
/// is a multiple of `t`'s unit in the last place smaller than 1 in magnitude, so it has at most
/// 23 significant bits; from `2^23` on `t` is an integer and the fraction is 0. Past the i32
/// range (and for infinities) `i` saturates and the correction saturates with it; NaN gives 0
/// and a NaN fraction, which corrects nothing. The unit test compares it with `libm::roundf`
/// on every 1021st bit pattern and on the ties.
#[inline]
pub fn round_to_i32(t: f32) -> i32 {
    let i = t as i32;
    let frac = t - i as f32;
    if frac >= 0.5 {
        i.saturating_add(1)
    } else if frac <= -0.5 {
        i.saturating_sub(1)
    } else {
        i
    }
}

/// The fixed-point ratio of one summand of a tensor sum, `A = round(s_in / s_out * 2^16)`,
/// evaluated in f64 and saturated to i32 (a NaN ratio gives 0).
pub fn add_ratio(s_in: f32, s_out: f32) -> i32 {
    libm::round(f64::from(s_in) / f64::from(s_out) * 65536.0) as i32
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::qops::testutil::*;

    const HALF: i64 = 1 << 30;

    #[test]
    fn round_to_i32_is_roundf_as_i32() {
        let want = |t: f32| libm::roundf(t) as i32;
        // A spread of bit patterns (every sign, exponent and most mantissa bits), fewer under
        // Miri.
        let step = if cfg!(miri) { 1 << 22 } else { 1021 };
        for bits in (0..=u32::MAX).step_by(step) {
            let t = f32::from_bits(bits);
            assert_eq!(round_to_i32(t), want(t), "{t:e} ({bits:#010x})");
        }
        // Ties, their neighbours, the ends of the exact range and of i32, the specials.
        let around = |v: f32| [v, f32::from_bits(v.to_bits() + 1), f32::from_bits(v.to_bits() - 1)];
        let mut cases = vec![0.0f32, -0.0, f32::NAN, f32::INFINITY, f32::NEG_INFINITY, f32::MAX];
        for k in -600..=600 {
            let tie = k as f32 + 0.5;
            cases.extend(around(tie));
            cases.push(k as f32);
        }
        for e in [22, 23, 24, 30, 31, 32] {
            let p = (1u64 << e) as f32;
            for v in [p, -p] {
                cases.extend(around(v));
                cases.extend([v + 0.5, v - 0.5]);
            }
        }
        for t in cases {
            assert_eq!(round_to_i32(t), want(t), "{t:e}");
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn srdhm_matches_floor_reference() {
        // Edge operands: the extremes, zero, +-1, and products exactly half-way between two
        // results (a * b = k * 2^31 +- 2^30).
        let edges = [i32::MIN, i32::MIN + 1, -(1 << 30), -3, -1, 0, 1, 3, 1 << 30, i32::MAX];
        for &a in &edges {
            for &b in &edges {
                assert_eq!(srdhm(a, b), ref_srdhm(a, b), "srdhm({a}, {b})");
            }
        }
        assert_eq!(srdhm(i32::MIN, i32::MIN), i32::MAX);
        assert_eq!(srdhm(i32::MIN, i32::MAX), -i32::MAX);
        // Ties: a * b / 2^31 = +-0.5 and +-1.5 go up (towards +inf).
        assert_eq!(srdhm(1, 1 << 30), 1); // 0.5 -> 1
        assert_eq!(srdhm(-1, 1 << 30), 0); // -0.5 -> 0
        assert_eq!(srdhm(3, 1 << 30), 2); // 1.5 -> 2
        assert_eq!(srdhm(-3, 1 << 30), -1); // -1.5 -> -1
        assert_eq!(srdhm(-3, (1 << 30) + 1), -2); // just below -1.5
        let mut rng = Rng::new(1);
        for _ in 0..100_000 {
            let (a, b) = (rng.i32(), rng.i32());
            assert_eq!(srdhm(a, b), ref_srdhm(a, b), "srdhm({a}, {b})");
            // And products that land on a tie.
            let k = rng.range(0, 1 << 20) as i64 - (1 << 19);
            let ab = k * (1 << 31) + if rng.range(0, 2) == 0 { HALF } else { -HALF };
            if let (Ok(a), true) = (i32::try_from(ab / (1 << 15)), ab % (1 << 15) == 0) {
                assert_eq!(srdhm(a, 1 << 15), ref_srdhm(a, 1 << 15), "tie {a}");
            }
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn rdbpot_rounds_half_away_from_zero() {
        for e in 0..=31u32 {
            for x in [i32::MIN, i32::MIN + 1, -(1 << 20) - 1, -3, -2, -1, 0, 1, 2, 3, i32::MAX] {
                assert_eq!(rdbpot(x, e), ref_rdbpot(x.into(), e) as i32, "rdbpot({x}, {e})");
            }
        }
        // Negative half-way values go down, positive ones up.
        assert_eq!(rdbpot(-1, 1), -1); // -0.5
        assert_eq!(rdbpot(-3, 1), -2); // -1.5
        assert_eq!(rdbpot(-2, 2), -1); // -0.5
        assert_eq!(rdbpot(-6, 2), -2); // -1.5
        assert_eq!(rdbpot(-5, 2), -1); // -1.25
        assert_eq!(rdbpot(-7, 2), -2); // -1.75
        assert_eq!(rdbpot(1, 1), 1);
        assert_eq!(rdbpot(6, 2), 2);
        assert_eq!(rdbpot(5, 2), 1);
        // i32::MIN / 2^31 = -1 exactly; / 2^30 = -2.
        assert_eq!(rdbpot(i32::MIN, 31), -1);
        assert_eq!(rdbpot(i32::MIN, 30), -2);
        assert_eq!(rdbpot(i32::MAX, 31), 1); // 0.99999...
        assert_eq!(rdbpot(i32::MIN + 1, 31), -1);
        assert_eq!(rdbpot(-(1 << 30), 31), -1); // -0.5
        assert_eq!(rdbpot(1 << 30, 31), 1); // 0.5
        assert_eq!(rdbpot(-(1 << 30) + 1, 31), 0);
        // Exponents beyond 31 act as 31.
        assert_eq!(rdbpot(i32::MIN, 40), rdbpot(i32::MIN, 31));
        let mut rng = Rng::new(2);
        for _ in 0..100_000 {
            let x = rng.i32() >> rng.range(0, 31);
            let e = rng.range(0, 32) as u32;
            assert_eq!(rdbpot(x, e), ref_rdbpot(x.into(), e) as i32, "rdbpot({x}, {e})");
            let x64 = (rng.next_u64() as i64) >> rng.range(0, 63);
            let e64 = rng.range(0, 64) as u32;
            assert_eq!(rdbpot_i64(x64, e64) as i128, ref_rdbpot(x64.into(), e64), "{x64} {e64}");
        }
        for e in 0..=63u32 {
            for x in [i64::MIN, i64::MIN + 1, -3, -1, 0, 1, 3, i64::MAX] {
                assert_eq!(rdbpot_i64(x, e) as i128, ref_rdbpot(x.into(), e), "{x} {e}");
            }
        }
        assert_eq!(rdbpot_i64(-(3 << 27), 28), -2); // -1.5
        assert_eq!(rdbpot_i64(3 << 27, 28), 2);
        assert_eq!(rdbpot_i64(i64::MIN, 63), -1);
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn multiplier_apply_matches_reference_on_every_shift() {
        let mut rng = Rng::new(3);
        for shift in Multiplier::MIN_SHIFT..=Multiplier::MAX_SHIFT {
            for _ in 0..3000 {
                let m = Multiplier { m: rng.range(1 << 30, 1 << 31) as i32, shift };
                let x = rng.i32() >> rng.range(0, 31);
                assert_eq!(m.apply(x), ref_apply(x.into(), m), "{m:?} x {x}");
            }
            for x in [i32::MIN, i32::MIN + 1, -1, 0, 1, i32::MAX] {
                for m in [1 << 30, (1 << 30) + 1, i32::MAX] {
                    let m = Multiplier { m, shift };
                    assert_eq!(m.apply(x), ref_apply(x.into(), m), "{m:?} x {x}");
                }
            }
        }
        // Close to the real product: double rounding costs at most one unit.
        for _ in 0..100_000 {
            let real = libm::exp2(f64::from(rng.uniform(-31.0, 8.0)));
            let m = Multiplier::from_f64(real).unwrap();
            let x = rng.i32() >> rng.range(0, 31);
            let want = x as f64 * m.to_f64();
            let shifted = i64::from(x) << m.shift.max(0);
            if i32::try_from(shifted).is_ok() {
                let got = m.apply(x) as f64;
                assert!((got - want).abs() <= 1.0, "{m:?} x {x}: {got} vs {want}");
            }
        }
        // i32::MIN and saturation of the left shift.
        // With M >= 1 the left shift saturates first: |x| >= 2^30 comes out near 2^30 M.
        let one = Multiplier::from_f64(1.0).unwrap();
        assert_eq!(one, Multiplier { m: 1 << 30, shift: 1 });
        assert_eq!(one.apply(-(1 << 29)), -(1 << 29));
        assert_eq!(one.apply(i32::MIN), -(1 << 30));
        assert_eq!(one.apply(i32::MAX), 1 << 30);
        let half = Multiplier::from_f64(0.5).unwrap();
        assert_eq!(half.apply(i32::MIN), -(1 << 30));
        assert_eq!(half.apply(-3), -1); // -1.5: srdhm's tie goes up
        assert_eq!(half.apply(3), 2);
        let big = Multiplier::from_f64(1e9).unwrap();
        assert_eq!(big.apply(5), ref_apply(5, big));
        assert_eq!(big.apply(-5), -big.m); // srdhm(i32::MIN, m) = -m
        assert!(big.apply(5) >= 1 << 30);
        // The documented double rounding: 3 / 8 = 0.375 -> srdhm 1.5 -> 2 -> rdbpot(2, 2) = 1.
        assert_eq!(Multiplier::from_f64(0.125).unwrap().apply(3), 1);
        // An out-of-range shift is clamped, never a panic.
        let wild = Multiplier { m: 1 << 30, shift: 100 };
        assert_eq!(wild.apply(1), Multiplier { shift: 30, ..wild }.apply(1));
        let wild = Multiplier { m: 1 << 30, shift: -100 };
        assert_eq!(wild.apply(i32::MIN), Multiplier { shift: -31, ..wild }.apply(i32::MIN));
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn from_f64_round_trips_and_rejects_out_of_range() {
        let mut rng = Rng::new(4);
        for _ in 0..100_000 {
            let real = libm::exp2(f64::from(rng.uniform(-32.0, 29.999)));
            let m = Multiplier::from_f64(real).unwrap();
            assert!(m.is_valid(), "{real}: {m:?}");
            let rel = (m.to_f64() - real).abs() / real;
            assert!(rel <= libm::exp2(-31.0), "{real}: {m:?} rel {rel}");
        }
        // Powers of two are exact; the ends of the range.
        for e in -31..30 {
            let m = Multiplier::from_f64(libm::exp2(e as f64)).unwrap();
            assert_eq!(m, Multiplier { m: 1 << 30, shift: e + 1 }, "2^{e}");
        }
        let lowest = Multiplier::from_f64(libm::exp2(-32.0)).unwrap();
        assert_eq!(lowest, Multiplier { m: 1 << 30, shift: -31 });
        let top = Multiplier::from_f64(libm::exp2(30.0) - 1.0).unwrap();
        assert_eq!(top, Multiplier { m: i32::MAX - 1, shift: 30 });
        // Rounding the mantissa up to 2^31 renormalises.
        let up = Multiplier::from_f64(1.0 - libm::exp2(-40.0)).unwrap();
        assert_eq!(up, Multiplier { m: 1 << 30, shift: 1 });
        for bad in [
            0.0,
            -1.0,
            -0.0,
            f64::NAN,
            f64::INFINITY,
            libm::exp2(30.0),
            libm::exp2(30.0) - 0.125, // rounds up to 2^30
            libm::exp2(-33.0),
            f64::MIN_POSITIVE,
        ] {
            assert_eq!(Multiplier::from_f64(bad), None, "{bad}");
        }
        assert!(!Multiplier { m: (1 << 30) - 1, shift: 0 }.is_valid());
        assert!(!Multiplier { m: -(1 << 30), shift: 0 }.is_valid());
        assert!(Multiplier::ZERO.is_valid());
        assert_eq!([Multiplier::ZERO.apply(i32::MIN), Multiplier::ZERO.apply(i32::MAX)], [0, 0]);
        assert_eq!(Multiplier { m: 5, shift: -7 }.to_pair(), [5, -7]);
        assert!(!Multiplier { m: 1 << 30, shift: 31 }.is_valid());
        assert_eq!(Multiplier::from_scales(0.5, 0.25, 2.0), Multiplier::from_f64(0.0625));
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn qparams_from_range_known_values() {
        let p = QParams::from_range(0.0, 1.0);
        assert_eq!((p.scale, p.zero), ((1.0f64 / 255.0) as f32, -128));
        assert_eq!(p.inv_scale, 1.0 / p.scale);
        assert_eq!(QParams::from_range(-1.0, 0.0).zero, 127);
        // s = 1 exactly: z = round(-128 + 127.5) = round(-0.5) rounds away from zero.
        let one = QParams::from_range(-127.5, 127.5);
        assert_eq!((one.scale, one.zero), (1.0, -1));
        // Widened to include 0.
        assert_eq!(QParams::from_range(0.5, 2.0), QParams::from_range(0.0, 2.0));
        assert_eq!(QParams::from_range(-3.0, -1.0), QParams::from_range(-3.0, 0.0));
        // Degenerate and non-finite ranges still give a usable scale.
        let flat = QParams::from_range(0.0, 0.0);
        assert_eq!((flat.scale, flat.zero), (1e-8f64 as f32, -128));
        assert_eq!(QParams::from_range(f32::NAN, f32::NAN), flat);
        let wide = QParams::from_range(f32::NEG_INFINITY, f32::INFINITY);
        assert!(wide.scale.is_finite() && wide.scale > 0.0 && (-128..=127).contains(&wide.zero));
        // Real 0 is exactly representable and the ends map to the ends.
        let mut rng = Rng::new(5);
        for _ in 0..10_000 {
            let lo = -rng.uniform(0.0, 10.0);
            let hi = rng.uniform(0.0, 10.0);
            let p = QParams::from_range(lo, hi);
            assert!((-128..=127).contains(&p.zero));
            assert_eq!(p.dequantize(p.zero as i8), 0.0);
            if hi - lo > 1e-3 {
                assert!((p.quantize(lo) as i32 + 128).abs() <= 1, "{lo} {hi} {p:?}");
                assert!((p.quantize(hi) as i32 - 127).abs() <= 1, "{lo} {hi} {p:?}");
            }
        }
    }

    #[test]
    fn quantize_saturates_and_rounds_half_away() {
        let p = QParams::new(1.0, 0);
        assert_eq!(
            [p.quantize(2.5), p.quantize(-2.5), p.quantize(0.5), p.quantize(-0.5)],
            [3, -3, 1, -1]
        );
        assert_eq!([p.quantize(2.4999), p.quantize(-2.4999)], [2, -2]);
        assert_eq!([p.quantize(127.4), p.quantize(127.5), p.quantize(1e30)], [127, 127, 127]);
        assert_eq!([p.quantize(-128.4), p.quantize(-1e30)], [-128, -128]);
        assert_eq!([p.quantize(f32::INFINITY), p.quantize(f32::NEG_INFINITY)], [127, -128]);
        let shifted = QParams::new(0.5, 10);
        assert_eq!(shifted.quantize(f32::NAN), 10);
        assert_eq!(shifted.quantize(1.25), 13); // 2.5 -> 3, + 10
        assert_eq!(shifted.quantize(-1.25), 7);
        assert_eq!(shifted.quantize(100.0), 127);
        assert_eq!(QParams::new(1.0, 120).quantize(10.0), 127); // saturates after the add
        for q in i8::MIN..=i8::MAX {
            assert_eq!(shifted.quantize(shifted.dequantize(q)), q);
        }
        let mut q = [0i8; 3];
        let mut r = [0.0f32; 3];
        shifted.quantize_slice(&[0.0, 0.5, -0.5], &mut q);
        assert_eq!(q, [10, 11, 9]);
        shifted.dequantize_slice(&q, &mut r);
        assert_eq!(r, [0.0, 0.5, -0.5]);
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn requantizer_is_requantize() {
        let mut rng = Rng::new(6);
        let edges = [i32::MIN, i32::MIN + 1, -(1 << 30), -3, -1, 0, 1, 3, 1 << 30, i32::MAX];
        for shift in -40..=40 {
            for _ in 0..400 {
                let m = match rng.range(0, 4) {
                    0 => rng.pick(&edges),
                    1 => rng.i32(),
                    _ => rng.range(1 << 30, 1 << 31) as i32,
                };
                let m = Multiplier { m, shift };
                let (zero, lo) = (rng.int(-200, 200) as i32, rng.int(-200, 200) as i32);
                let q = Requantizer::new(m, zero, lo);
                let (bias, row) = (rng.i32() >> rng.range(0, 31), [rng.i32() >> 8, 0, -1, 1 << 20]);
                let mut got = [0i8; 4];
                q.apply_row(bias, row.into_iter(), &mut got);
                assert_eq!(got, row.map(|a| q.apply(bias.saturating_add(a))), "row {m:?}");
                for _ in 0..8 {
                    let acc = if rng.range(0, 4) == 0 {
                        rng.pick(&edges)
                    } else {
                        rng.i32() >> rng.range(0, 31)
                    };
                    assert_eq!(q.apply(acc), requantize(acc, m, zero, lo), "{m:?} {acc}");
                    assert_eq!(q.apply_saturating(acc), requantize(acc, m, zero, lo), "{m:?}");
                    if q.is_lean() {
                        let want = requantize(acc, m, zero, lo);
                        assert_eq!(q.apply_lean(acc), want, "{m:?}");
                        let with = if q.shifts_left() {
                            q.apply_lean_with::<true>(acc)
                        } else {
                            q.apply_lean_with::<false>(acc)
                        };
                        assert_eq!(with, want, "{m:?}");
                    }
                }
            }
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn folded_is_the_requantizer_on_the_raw_dot() {
        let mut rng = Rng::new(7);
        let (mut folded, mut ties) = (0, 0);
        for shift in -33..=2 {
            for _ in 0..600 {
                let m = match rng.range(0, 5) {
                    0 => rng.pick(&[0, 1, -1, 1 << 30, i32::MAX, i32::MIN + 1]),
                    1 => rng.i32(),
                    _ => rng.range(1 << 30, 1 << 31) as i32,
                };
                let m = Multiplier { m, shift };
                let zero = rng.int(-128, 127) as i32;
                let lo = if rng.range(0, 2) == 0 { -128 } else { zero };
                let q = Requantizer::new(m, zero, lo);
                let edge = rng.pick(&[0, 1, -1, (1 << 29) - 1, 1 - (1 << 29), 1 << 29]);
                let bias = if rng.range(0, 3) == 0 { edge } else { rng.i32() >> rng.range(2, 31) };
                let zsum = rng.i32() >> rng.range(6, 31);
                let Some(f) = q.folded(bias, zsum) else {
                    let out =
                        m.shift >= 0 || m.shift < -22 || m.m < 0 || zsum.unsigned_abs() >= 1 << 26;
                    assert!(out || bias.unsigned_abs() >= 1 << 29, "{m:?} {bias} {zsum}");
                    continue;
                };
                folded += 1;
                let (mut dots, mut wants) = ([0i32; 16], [0i8; 16]);
                for (d, w) in dots.iter_mut().zip(&mut wants) {
                    let lim = (1 << 25) - 1;
                    let e = match rng.range(0, 4) {
                        0 => rng.pick(&[lim, -lim, 0, 1, -1]),
                        1 => {
                            // Near a tie of the rounding divide: v = q 2^r + 2^(r - 1).
                            let r = (-shift).clamp(1, 31);
                            let v = (rng.i32() >> (r + 8)) * (1 << r) + (1 << (r - 1));
                            (i64::from(v) * (1 << 31) / i64::from(m.m.max(1)) - i64::from(bias))
                                .clamp(-i64::from(lim), i64::from(lim))
                                as i32
                        }
                        _ => rng.i32() >> rng.range(7, 31),
                    };
                    let dot = e.wrapping_add(zsum);
                    let (acc, r) = (i64::from(bias) + i64::from(e), (-shift).clamp(1, 31));
                    let v = (acc * i64::from(m.m) + (1 << 30)) >> 31;
                    ties += usize::from(v & ((1 << r) - 1) == 1 << (r - 1));
                    let want = q.apply(bias.saturating_add(dot.wrapping_sub(zsum)));
                    assert_eq!(f.apply(dot), want, "{m:?} bias {bias} zsum {zsum} dot {dot}");
                    let mut row = [0i8; 1];
                    f.apply_row([dot].into_iter(), &mut row);
                    assert_eq!(row[0], want, "row: {m:?} bias {bias} zsum {zsum} dot {dot}");
                    (*d, *w) = (dot, want);
                }
                // The slice form: the shift a constant of its loop.
                let mut got = [0i8; 16];
                f.apply_slice(&dots, &mut got);
                assert_eq!(got, wants, "slice: {m:?} bias {bias} zsum {zsum}");
                // Four at a time, with a tail of three.
                let mut quads = [0i8; 15];
                f.apply_quads(&dots, &mut quads);
                assert_eq!(quads[..], wants[..15], "quads: {m:?} bias {bias} zsum {zsum}");
                // Strided: every third value, the others untouched.
                let mut strided = [99i8; 48];
                f.apply_strided(&dots, &mut strided, 3);
                for (i, &v) in strided.iter().enumerate() {
                    let want = if i % 3 == 0 { wants[i / 3] } else { 99 };
                    assert_eq!(v, want, "strided {i}: {m:?} bias {bias} zsum {zsum}");
                }
            }
        }
        assert!(folded > 10_000 && ties > 10_000, "{folded} {ties}");
    }

    #[test]
    fn add_ratio_known_values() {
        assert_eq!(add_ratio(0.1, 0.1), 65536);
        assert_eq!(add_ratio(0.5, 1.0), 32768);
        assert_eq!(add_ratio(3.0, 131_072.0), 2); // 1.5 rounds away from zero
        assert_eq!(add_ratio(1.0, 3.0), 21845); // 21845.33
        assert_eq!(add_ratio(1e30, 1e-30), i32::MAX);
        assert_eq!(add_ratio(f32::NAN, 1.0), 0);
    }

    #[test]
    fn requant_output_stage() {
        let [a, b] = [Multiplier::from_f64(0.5).unwrap(), Multiplier::from_f64(1.0).unwrap()];
        let mult = [a.to_pair(), b.to_pair()].concat();
        let rq = Requant { mult: &mult, zero: -10, relu: false };
        assert_eq!((rq.channels(), rq.multiplier(1)), (2, b));
        assert_eq!(rq.output(0, 10), -5);
        assert_eq!(rq.output(1, -200), -128);
        assert_eq!(rq.output(1, 200), 127);
        assert_eq!(rq.output(1, i32::MAX), 127);
        let relu = Requant { relu: true, ..rq };
        assert_eq!(relu.floor(), -10);
        assert_eq!(relu.output(1, -5), -10);
        assert_eq!(relu.output(1, 5), -5);
        // A wild zero point never panics.
        assert_eq!(Requant { zero: 1000, ..relu }.output(0, 0), 127);
        assert_eq!(Requant { zero: i32::MIN, ..rq }.output(0, -5), -128);
    }
}
