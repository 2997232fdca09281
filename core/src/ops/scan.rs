//! The P-SMamba selective scan with state size N = 1 (`SPEC.md` section 4):
//! `h_t = exp(delta_t * A) * h_{t-1} + delta_t * B_t * u_t`, `h_0 = 0`, in f32, over the spiral
//! (raster, ring-outer) order of the polar grid, independently per channel.
//!
//! [`selective_scan`] runs the whole sequence. [`scan_range`] runs any window of positions from a
//! caller-kept running state and writes `h` with its own row stride, so the pipeline can scan one
//! ring at a time into an 11-ring buffer (ring `r` at slot `r % 11`) and run the state fusion
//! ([`polar_dw3x3_window_acc`](super::polar::polar_dw3x3_window_acc)) behind it, never storing
//! `h` whole. Both produce identical bits for the same positions.

/// Geometry of a whole-sequence [`selective_scan`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Scan {
    /// Channels (`D = 2C` in a P-SMamba block).
    pub d: usize,
    /// Sequence length (`L = R * P`).
    pub l: usize,
}

impl Scan {
    /// Length of `u`, `delta` and `h`, `d * l`.
    pub const fn len(&self) -> usize {
        self.d * self.l
    }
    /// Whether the sequence is empty.
    pub const fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// One recurrence step: `exp(delta * a) * h + (delta * b) * u`.
#[inline]
pub fn scan_step(h: f32, u: f32, delta: f32, a: f32, b: f32) -> f32 {
    libm::expf(delta * a) * h + delta * b * u
}

/// The selective scan over a whole sequence from `h_0 = 0`.
///
/// # Shapes
/// - `u`, `delta`, `h`: `d x l` (channel-first)
/// - `a`: `d` (already `-exp(A_log)`, N = 1)
/// - `b`: `l` (the input-dependent `B_t`, shared by the channels)
///
/// # Panics
/// Debug builds assert the slice lengths; the pipeline guarantees them from the fixed preset. A
/// release build with a too-short slice panics on an out-of-bounds index.
pub fn selective_scan(shape: Scan, u: &[f32], delta: &[f32], a: &[f32], b: &[f32], h: &mut [f32]) {
    debug_assert_eq!(u.len(), shape.len());
    debug_assert_eq!(delta.len(), shape.len());
    debug_assert_eq!(h.len(), shape.len());
    debug_assert_eq!(a.len(), shape.d);
    debug_assert_eq!(b.len(), shape.l);
    let l = shape.l;
    if l == 0 {
        return;
    }
    for (ch, h_row) in h.chunks_exact_mut(l).enumerate() {
        let mut s = 0.0f32;
        let rows = u[ch * l..][..l].iter().zip(&delta[ch * l..][..l]).zip(b);
        for (y, ((&u, &dt), &b)) in h_row.iter_mut().zip(rows) {
            s = scan_step(s, u, dt, a[ch], b);
            *y = s;
        }
    }
}

/// Geometry of a [`scan_range`]: `len` positions of `d` channels, each channel a row of a
/// strided view.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ScanRange {
    /// Channels.
    pub d: usize,
    /// Positions scanned by this call.
    pub len: usize,
    /// Row stride of `u` and `delta`: element `(ch, k)` is at `ch * in_stride + k` (the
    /// sequence length `L` when they are whole `d x L` tensors sliced at the first position).
    pub in_stride: usize,
    /// Row stride of `h`: element `(ch, k)` is written at `ch * out_stride + k` (`slots * P`
    /// for a ring window, sliced at the ring's slot).
    pub out_stride: usize,
}

impl ScanRange {
    /// Minimum length of a strided view with `d` rows of `len` values and row stride `stride`.
    pub const fn view_len(&self, stride: usize) -> usize {
        if self.d == 0 || self.len == 0 {
            0
        } else {
            (self.d - 1) * stride + self.len
        }
    }
}

/// Advances the scan over `len` consecutive positions `t0 .. t0 + len`, from `state` (= `h` at
/// position `t0 - 1`, zeros before the first position) to `h` at `t0 + len - 1`, writing every
/// intermediate `h`.
///
/// The caller passes the inputs sliced at `t0`: `u = &u_full[t0..]`, `delta = &delta_full[t0..]`
/// with `in_stride = L`, `b = &b_full[t0..t0 + len]`, and `h` sliced where position `t0` goes.
/// Running consecutive ranges from a zeroed `state` gives exactly [`selective_scan`]'s values.
///
/// # Shapes
/// - `state`, `a`: `d`
/// - `u`, `delta`: at least `(d - 1) * in_stride + len`
/// - `b`: `len`
/// - `h`: at least `(d - 1) * out_stride + len`; other elements are left untouched
///
/// # Panics
/// Debug builds assert the slice lengths and `len <= in_stride, out_stride` (rows do not
/// overlap); the pipeline guarantees them from the fixed preset. A release build with a
/// too-short slice panics on an out-of-bounds index.
#[allow(clippy::too_many_arguments)] // state, the four scan inputs, their geometry, the output
pub fn scan_range(
    range: ScanRange,
    state: &mut [f32],
    u: &[f32],
    delta: &[f32],
    a: &[f32],
    b: &[f32],
    h: &mut [f32],
) {
    debug_assert_eq!(state.len(), range.d);
    debug_assert_eq!(a.len(), range.d);
    debug_assert_eq!(b.len(), range.len);
    debug_assert!(range.d <= 1 || (range.len <= range.in_stride && range.len <= range.out_stride));
    debug_assert!(u.len() >= range.view_len(range.in_stride));
    debug_assert!(delta.len() >= range.view_len(range.in_stride));
    debug_assert!(h.len() >= range.view_len(range.out_stride));
    let len = range.len;
    for (ch, s) in state.iter_mut().enumerate() {
        let u_row = &u[ch * range.in_stride..][..len];
        let dt_row = &delta[ch * range.in_stride..][..len];
        let h_row = &mut h[ch * range.out_stride..][..len];
        let mut acc = *s;
        for (y, ((&u, &dt), &b)) in h_row.iter_mut().zip(u_row.iter().zip(dt_row).zip(b)) {
            acc = scan_step(acc, u, dt, a[ch], b);
            *y = acc;
        }
        *s = acc;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::activation::{softplus, Act};
    use crate::ops::polar::{polar_dw3x3, polar_dw3x3_window_acc, PolarDw3x3, RingWindow};
    use crate::ops::testutil::*;

    /// Mamba's `selective_scan_ref` for N = 1, one position at a time over all channels:
    /// `deltaA = exp(delta * A)`, `deltaB_u = delta * B * u`, `x = deltaA * x + deltaB_u`.
    #[allow(clippy::needless_range_loop)] // indexed like the definition
    fn oracle(s: Scan, u: &[f32], delta: &[f32], a: &[f32], b: &[f32]) -> Vec<f32> {
        let mut x = vec![0.0f32; s.d];
        let mut h = vec![0.0f32; s.len()];
        for t in 0..s.l {
            for ch in 0..s.d {
                let i = ch * s.l + t;
                let delta_a = (delta[i] * a[ch]).exp();
                let delta_b_u = delta[i] * b[t] * u[i];
                x[ch] = delta_a * x[ch] + delta_b_u;
                h[i] = x[ch];
            }
        }
        h
    }

    /// Inputs as the SSM makes them: delta = softplus(...) > 0, A = -exp(A_log) < 0.
    fn random_inputs(rng: &mut Rng, s: Scan) -> [Vec<f32>; 4] {
        let u = rng.vec(s.len(), -2.0, 2.0);
        let delta: Vec<f32> = rng.vec(s.len(), -4.0, 2.0).into_iter().map(softplus).collect();
        let a: Vec<f32> = rng.vec(s.d, -2.0, 1.5).into_iter().map(|v| -v.exp()).collect();
        let b = rng.vec(s.l, -1.0, 1.0);
        [u, delta, a, b]
    }

    #[test]
    fn known_values() {
        // d = 1, A = -ln 2, delta = 1: decay 1/2 per step; B u = 1, 2, 4.
        let a = [-core::f32::consts::LN_2];
        let mut h = [0.0; 3];
        selective_scan(Scan { d: 1, l: 3 }, &[1.0, 2.0, 4.0], &[1.0; 3], &a, &[1.0; 3], &mut h);
        assert_close(&h, &[1.0, 2.5, 5.25], 1e-6, 1e-6, "scan");
        // delta scales the input term too: delta = 0 keeps the state unchanged (exp(0) = 1).
        selective_scan(
            Scan { d: 1, l: 3 },
            &[1.0, 2.0, 4.0],
            &[1.0, 0.0, 2.0],
            &a,
            &[1.0; 3],
            &mut h,
        );
        assert_close(&h, &[1.0, 1.0, 8.25], 1e-6, 1e-6, "scan, delta");
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn matches_oracle_on_random_shapes() {
        let mut rng = Rng::new(91);
        for case in 0..200 {
            let s = Scan { d: rng.range(1, 9), l: rng.range(1, 200) };
            let [u, delta, a, b] = random_inputs(&mut rng, s);
            let mut got = vec![f32::NAN; s.len()];
            selective_scan(s, &u, &delta, &a, &b, &mut got);
            let want = oracle(s, &u, &delta, &a, &b);
            assert_close(&got, &want, 1e-5, 1e-5, &std::format!("case {case}: {s:?}"));
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn ranges_resume_the_state_exactly() {
        let mut rng = Rng::new(92);
        for case in 0..200 {
            let s = Scan { d: rng.range(1, 6), l: rng.range(1, 120) };
            let [u, delta, a, b] = random_inputs(&mut rng, s);
            let mut full = vec![0.0; s.len()];
            selective_scan(s, &u, &delta, &a, &b, &mut full);
            // Random consecutive ranges (some empty) into a buffer with a wider row stride.
            let stride = s.l + rng.range(0, 4);
            let mut h = vec![f32::NAN; s.d * stride];
            let mut state = vec![0.0; s.d];
            let mut t0 = 0;
            while t0 < s.l {
                let len = rng.range(0, (s.l - t0).min(17) + 1);
                let r = ScanRange { d: s.d, len, in_stride: s.l, out_stride: stride };
                scan_range(
                    r,
                    &mut state,
                    &u[t0..],
                    &delta[t0..],
                    &a,
                    &b[t0..t0 + len],
                    &mut h[t0..],
                );
                t0 += len;
            }
            for ch in 0..s.d {
                assert_eq!(h[ch * stride..][..s.l], full[ch * s.l..][..s.l], "case {case}: {s:?}");
                assert_eq!(state[ch], full[ch * s.l + s.l - 1], "case {case}: final state");
            }
        }
    }

    /// The pipeline plan of `SPEC.md` section 4: scan ring by ring into an 11-slot window and run
    /// the state fusion `h' = sum_{k in 1, 3, 5} dw3x3_k(h)` five rings behind; every ring of h'
    /// equals the whole-tensor computation bit for bit.
    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn ring_window_plan_equals_whole_h() {
        let mut rng = Rng::new(93);
        for (d, r, p) in [(2, 32, 90), (3, 16, 45), (2, 7, 12), (1, 3, 11)] {
            let s = Scan { d, l: r * p };
            let [u, delta, a, b] = random_inputs(&mut rng, s);
            let dils = [1, 3, 5];
            let w: Vec<Vec<f32>> = dils.iter().map(|_| rng.vec(d * 9, -1.0, 1.0)).collect();
            let conv = |dil| PolarDw3x3 { c: d, r, p, dilation: dil, stride: 1 };

            let mut h = vec![0.0; s.len()];
            selective_scan(s, &u, &delta, &a, &b, &mut h);
            let mut want = vec![0.0; s.len()];
            for (&dil, wk) in dils.iter().zip(&w) {
                let mut part = vec![0.0; s.len()];
                polar_dw3x3(conv(dil), &h, wk, None, Act::Identity, &mut part);
                want.iter_mut().zip(&part).for_each(|(y, v)| *y += v);
            }

            const SLOTS: usize = 11;
            let mut window = vec![f32::NAN; d * SLOTS * p];
            let mut state = vec![0.0; d];
            let mut fused_ring = vec![0.0; d * p];
            let mut got = vec![f32::NAN; s.len()];
            let mut emit = |ring: usize, window: &[f32]| {
                fused_ring.fill(0.0);
                let win = RingWindow { slots: SLOTS, first: ring, count: 1 };
                // Summed one dilation after the other, as the reference adds the three convs.
                let mut part = vec![0.0; d * p];
                for (&dil, wk) in dils.iter().zip(&w) {
                    part.fill(0.0);
                    polar_dw3x3_window_acc(conv(dil), win, window, wk, &mut part);
                    fused_ring.iter_mut().zip(&part).for_each(|(y, v)| *y += v);
                }
                for ch in 0..d {
                    got[(ch * r + ring) * p..][..p].copy_from_slice(&fused_ring[ch * p..][..p]);
                }
            };
            for q in 0..r {
                let t0 = q * p;
                let range = ScanRange { d, len: p, in_stride: s.l, out_stride: SLOTS * p };
                let slot = (q % SLOTS) * p;
                let b_ring = &b[t0..t0 + p];
                scan_range(
                    range,
                    &mut state,
                    &u[t0..],
                    &delta[t0..],
                    &a,
                    b_ring,
                    &mut window[slot..],
                );
                if q >= 5 {
                    emit(q - 5, &window);
                }
            }
            for ring in r.saturating_sub(5)..r {
                emit(ring, &window);
            }
            assert_eq!(got, want, "d {d} r {r} p {p}");
        }
    }
}
