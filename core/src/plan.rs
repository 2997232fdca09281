//! The memory plan: every activation buffer of the f32 pass with its size and lifetime (the
//! steps of the block schedule that first write and last read it), packed into one arena by a
//! first-fit allocator evaluated at compile time. Buffers whose lifetimes do not overlap share
//! bytes. [`ARENA_BYTES`] is the arena the `tiny` preset needs with a full 16-entry vocabulary;
//! [`plan`] gives the (smaller) plan for fewer entries.
//!
//! Fusions in the schedule (each exact): the cylinder FLoSP gathers and collapses Z per polar
//! cell (no 128-channel buffer); the distiller's 512-d output is never formed (the folded cost
//! reads the 32-d hidden); the decoder's upsample is computed inside the conv that consumes it
//! (no concat buffer); the voxelise 1x1 is evaluated only at the polar cells the resampling
//! reads; the occupancy logits are reduced to an argmax byte per voxel before the distiller;
//! OCA's `[x; gs]` is one buffer whose second half holds `gs`.

use crate::error::Error;
use crate::preset::{Preset, TINY};
use crate::qblocks::psm::h_rings;
use crate::schedule::{DISTIL_TILE, HEAD_UP_PLANES};

/// Steps of the block schedule, in execution order (a buffer lives from its first to its last
/// step, inclusive).
#[allow(missing_docs)]
pub mod step {
    pub const NORM: u16 = 0;
    pub const ENC: [u16; 8] = [1, 2, 3, 4, 5, 6, 7, 8];
    pub const DEC8A: u16 = 9;
    pub const DEC8B: u16 = 10;
    pub const HEAD8: u16 = 11;
    pub const DEC4A: u16 = 12;
    pub const DEC4B: u16 = 13;
    pub const HEAD4: u16 = 14;
    pub const DEC2A: u16 = 15;
    pub const DEC2B: u16 = 16;
    pub const HEAD2: u16 = 17;
    pub const FLOSP_CUBE: u16 = 18;
    pub const FLOSP_CYL: u16 = 19;
    pub const PSM1: u16 = 20;
    pub const PDOWN: u16 = 21;
    pub const PSM2: u16 = 22;
    pub const VOXELISE: u16 = 23;
    pub const PROCESS1: u16 = 24;
    pub const DOWN1: u16 = 25;
    pub const PROCESS2: u16 = 26;
    pub const DOWN2: u16 = 27;
    pub const UP2: u16 = 28;
    pub const UP1: u16 = 29;
    pub const HEAD: u16 = 30;
    pub const HEAD_UP: u16 = 31;
    pub const DISTILL: u16 = 32;
    pub const COST: u16 = 33;
    pub const OCA: u16 = 34;
    pub const MERGE: u16 = 35;
}

/// One buffer of the plan.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Buf {
    /// Bytes.
    pub bytes: usize,
    /// First step that writes it.
    pub first: u16,
    /// Last step that reads it.
    pub last: u16,
}

/// Buffer ids (indices into [`Plan::offset`]).
#[allow(missing_docs)]
pub mod id {
    pub const X0: usize = 0;
    pub const E2A: usize = 1;
    pub const E2: usize = 2;
    pub const E4A: usize = 3;
    pub const E4: usize = 4;
    pub const E8A: usize = 5;
    pub const E8: usize = 6;
    pub const E16A: usize = 7;
    pub const E16: usize = 8;
    pub const UPROWS: usize = 9;
    pub const D8A: usize = 10;
    pub const D8: usize = 11;
    pub const F8: usize = 12;
    pub const D4A: usize = 13;
    pub const D4: usize = 14;
    pub const F4: usize = 15;
    pub const D2A: usize = 16;
    pub const D2: usize = 17;
    pub const F2: usize = 18;
    pub const VC1: usize = 19;
    pub const XP: usize = 20;
    pub const PS_T: usize = 21;
    pub const PS_A: usize = 22;
    pub const PS_Z: usize = 23;
    pub const PS_U: usize = 24;
    pub const PS_H: usize = 25;
    pub const PS_Y: usize = 26;
    pub const PS_C: usize = 27;
    pub const PD1: usize = 28;
    pub const PD2: usize = 29;
    pub const XQ: usize = 30;
    pub const PHI2: usize = 31;
    pub const PHI3: usize = 32;
    pub const UA: usize = 33;
    pub const UB: usize = 34;
    pub const BN: [usize; 8] = [35, 36, 37, 38, 39, 40, 41, 42];
    pub const L2: usize = 43;
    pub const VA: usize = 44;
    pub const VB: usize = 45;
    pub const L3: usize = 46;
    pub const U2: usize = 47;
    pub const V3D: usize = 48;
    pub const HC: usize = 49;
    pub const HACC: usize = 50;
    pub const HTA: usize = 51;
    pub const HTB: usize = 52;
    pub const HU: usize = 53;
    pub const LOGITS: usize = 54;
    pub const YARG: usize = 55;
    pub const DH1: usize = 56;
    pub const DH2: usize = 57;
    pub const HID: usize = 58;
    pub const COST: usize = 59;
    pub const EG: usize = 60;
    pub const OF: usize = 61;
    pub const OTA: usize = 62;
    pub const OTB: usize = 63;
    pub const X: usize = 64;
    pub const P: usize = 65;
    pub const HTC: usize = 66;
    pub const OTC: usize = 67;
    pub const CAT: usize = 68;
    pub const FRAME: usize = 69;
    pub const LABELS: usize = 70;
    pub const COUNT: usize = 71;
}

/// Alignment of every buffer in the arena.
pub const ALIGN: usize = 16;

/// The buffers of the f32 pass of `p` with `nc` vocabulary entries.
pub const fn buffers(p: &Preset, nc: usize) -> [Buf; id::COUNT] {
    buffers_of(p, nc, false)
}

/// The buffers of the int8 pass: activations take one byte; the scan state `h` and `C_t` stay
/// f32, `h` for a window of rings only (`qblocks::psm::h_rings`); the gate `z` is computed per
/// position, so `PS_Z` is empty; the polar down's temporaries live in `PS_T` and `PS_A`, so
/// `PD1` and `PD2` are empty; the gated `y` is written over `a` (dead by then), so `PS_Y`
/// is empty; the head's up conv is a slab of planes (`HU`) and the distiller's first layers
/// tiles of voxels (`DH1`, `DH2` empty); OCA's `gs` is computed with the distiller, so `V3D`
/// dies there.
pub const fn qbuffers(p: &Preset, nc: usize) -> [Buf; id::COUNT] {
    buffers_of(p, nc, true)
}

const fn buffers_of(p: &Preset, nc: usize, int8: bool) -> [Buf; id::COUNT] {
    use step::*;
    let e = if int8 { 1 } else { 4 };
    // `f!` sizes an activation buffer of `n` elements, `f32!` one that stays f32 in both modes.
    macro_rules! f {
        ($n:expr, $first:expr, $last:expr) => {
            Buf { bytes: $n * e, first: $first, last: $last }
        };
    }
    macro_rules! f32 {
        ($n:expr, $first:expr, $last:expr) => {
            Buf { bytes: $n * 4, first: $first, last: $last }
        };
    }
    let [h, w] = p.image;
    let e = p.enc;
    const fn map2(c: usize, s: usize, h: usize, w: usize) -> usize {
        c * (h / s) * (w / s)
    }
    let l1 = p.cyl1[0] * p.cyl1[1];
    let l2 = p.cyl2[0] * p.cyl2[1];
    let (c1, c2) = (p.psm[0], p.psm[1]);
    // P-SMamba scratch serves both stages: size it for the larger (D = 2C).
    let dl = max(2 * c1 * l1, 2 * c2 * l2);
    let cl = max(c1 * l1, c2 * l2);
    // The int8 scan keeps a window of rings of its state (`h_rings`), the f32 one all of it.
    let hw = max(2 * c1 * h_rings(p.cyl1[0]) * p.cyl1[1], 2 * c2 * h_rings(p.cyl2[0]) * p.cyl2[1]);
    let v1 = p.cube_voxels();
    let v2 = v1 / 8;
    let v3 = v2 / 8;
    let f3 = p.f3d;
    let g = p.grid_voxels();
    let bn = (f3 / 4) * v1; // the largest bottleneck temporary (level 1, c/4 channels)
    let d = p.d_o;
    // OCA runs at 1 / oca_scale of the output grid (the cube for tiny, the full grid for paper).
    let oc = p.cube(p.oca_scale);
    let vo = oc[0] * oc[1] * oc[2];
    // The int8 head's two steps; the f32 head is one call over all of its buffers.
    let (head1, head2) = if int8 { (HEAD, HEAD_UP) } else { (HEAD_UP, HEAD) };
    let up_slab = HEAD_UP_PLANES * p.grid[1] * p.grid[2];
    [
        f!(3 * h * w, NORM, ENC[0]),
        f!(map2(e[0], 2, h, w), ENC[0], ENC[1]),
        f!(map2(e[0], 2, h, w), ENC[1], DEC2A),
        f!(map2(e[1], 4, h, w), ENC[2], ENC[3]),
        f!(map2(e[1], 4, h, w), ENC[3], DEC4A),
        f!(map2(e[2], 8, h, w), ENC[4], ENC[5]),
        f!(map2(e[2], 8, h, w), ENC[5], DEC8A),
        f!(map2(e[3], 16, h, w), ENC[6], ENC[7]),
        f!(map2(e[3], 16, h, w), ENC[7], DEC8A),
        // The f32 fused conv keeps three upsampled rows; the int8 one three per deep channel.
        Buf { bytes: if int8 { up_rows_q(p) } else { 3 * (w / 2) * 4 }, first: DEC8A, last: DEC2A },
        f!(map2(e[2], 8, h, w), DEC8A, DEC8B),
        f!(map2(e[2], 8, h, w), DEC8B, DEC4A),
        f!(map2(p.f2d, 8, h, w), HEAD8, FLOSP_CYL),
        f!(map2(e[1], 4, h, w), DEC4A, DEC4B),
        f!(map2(e[1], 4, h, w), DEC4B, DEC2A),
        f!(map2(p.f2d, 4, h, w), HEAD4, FLOSP_CYL),
        f!(map2(e[0], 2, h, w), DEC2A, DEC2B),
        f!(map2(e[0], 2, h, w), DEC2B, HEAD2),
        f!(map2(p.f2d, 2, h, w), HEAD2, FLOSP_CYL),
        f!(p.f3d * v1, FLOSP_CUBE, UP1),
        f!(c1 * l1, FLOSP_CYL, VOXELISE),
        f!(cl, PSM1, PSM2),
        f!(dl, PSM1, PSM2),
        f!(if int8 { 0 } else { dl }, PSM1, PSM2),
        f!(dl, PSM1, PSM2),
        f32!(if int8 { hw } else { dl }, PSM1, PSM2),
        f!(if int8 { 0 } else { dl }, PSM1, PSM2),
        f32!(max(l1, l2), PSM1, PSM2),
        // The int8 polar down writes its temporaries into the P-SMamba scratch (`PS_T`, `PS_A`).
        f!(if int8 { 0 } else { c1 * l1 }, PDOWN, PDOWN),
        f!(if int8 { 0 } else { c1 * l2 }, PDOWN, PDOWN),
        f!(c2 * l2, PDOWN, VOXELISE),
        f!(2 * f3 * v2, VOXELISE, DOWN1),
        f!(4 * f3 * v3, VOXELISE, DOWN2),
        f!(f3 * v1, PROCESS1, DOWN1),
        f!(f3 * v1, PROCESS1, DOWN1),
        f!(bn, PROCESS1, DOWN2),
        f!(bn, PROCESS1, DOWN2),
        f!(bn, PROCESS1, DOWN2),
        f!(bn, PROCESS1, DOWN2),
        f!(bn, PROCESS1, DOWN2),
        f!(bn, PROCESS1, DOWN2),
        f!(bn, PROCESS1, DOWN2),
        f!(bn, PROCESS1, DOWN2),
        f!(2 * f3 * v2, DOWN1, UP2),
        f!(2 * f3 * v2, PROCESS2, DOWN2),
        f!(2 * f3 * v2, PROCESS2, DOWN2),
        f!(4 * f3 * v3, DOWN2, UP2),
        f!(2 * f3 * v2, UP2, UP1),
        f!(f3 * v1, UP1, if int8 { DISTILL } else { OCA }),
        // The head in two steps: conv and ASPP (HEAD), then the up conv a slab of planes at a
        // time, the 1x1 and the argmax (HEAD_UP; one step for all of the f32 head).
        f!(f3 * v1, HEAD, head1),
        f!(f3 * v1, HEAD, HEAD_UP),
        f!(f3 * v1, HEAD, head1),
        f!(f3 * v1, HEAD, head1),
        f!((f3 / 2) * if int8 { up_slab } else { g }, head2, HEAD_UP),
        f!(p.occ_classes * g, head2, HEAD_UP),
        Buf { bytes: g, first: head2, last: MERGE },
        // The int8 distiller's tiles (its input, two hidden layers) in one buffer.
        f!(
            if int8 { (f3 + 2 * p.dist_hidden) * DISTIL_TILE } else { p.dist_hidden * v1 },
            DISTILL,
            DISTILL
        ),
        f!(if int8 { 0 } else { p.dist_hidden * v1 }, DISTILL, DISTILL),
        f!(p.dist_hidden * v1, DISTILL, COST),
        f!(nc * vo, COST, MERGE),
        f!((d + 8) * vo, if int8 { DISTILL } else { OCA }, OCA),
        f!(d * vo, OCA, OCA),
        f!(d * vo, OCA, OCA),
        f!(d * vo, OCA, OCA),
        f!(nc * d * vo, OCA, OCA),
        f!(nc * vo, OCA, MERGE),
        // The int8 ASPPs keep their three branch outputs for one sum: a third temporary.
        f!(if int8 { f3 * v1 } else { 0 }, HEAD, head1),
        f!(if int8 { d * vo } else { 0 }, OCA, OCA),
        // (Unused: the int8 decoder requantises one map of each concat into the other's
        // quantisation in place.)
        f!(0, DEC8A, DEC2A),
        // The int8 pass's frame and labels live in the arena too (firmware writes the camera
        // frame straight into it and reads the labels out of it): bytes in both modes.
        Buf { bytes: if int8 { 3 * h * w } else { 0 }, first: NORM, last: NORM },
        Buf { bytes: if int8 { g } else { 0 }, first: MERGE, last: MERGE },
    ]
}

/// Bytes of the int8 decoder's upsampled rows: `3 * c_deep * w` at its widest step.
const fn up_rows_q(p: &Preset) -> usize {
    let [_, w] = p.image;
    let e = p.enc;
    max(max(3 * e[3] * (w / 8), 3 * e[2] * (w / 4)), 3 * e[1] * (w / 2))
}

const fn max(a: usize, b: usize) -> usize {
    if a > b {
        a
    } else {
        b
    }
}

/// Offsets of every buffer and the arena's peak.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Plan {
    /// Byte offset of each buffer (16-aligned).
    pub offset: [usize; id::COUNT],
    /// Bytes of each buffer.
    pub bytes: [usize; id::COUNT],
    /// Bytes the arena needs: the highest buffer end.
    pub peak: usize,
    /// What a plan without reuse would need (every buffer its own bytes).
    pub unshared: usize,
}

/// Greedy-by-size packing (the strategy of TFLite Micro's arena planner): the buffers, largest
/// first, each go to the lowest aligned offset that overlaps no already placed buffer alive at
/// the same time.
pub const fn pack(bufs: &[Buf; id::COUNT]) -> Plan {
    // Placement order: by size, descending; ties by id (a stable selection sort).
    let mut order = [0usize; id::COUNT];
    let mut k = 0;
    while k < id::COUNT {
        order[k] = k;
        k += 1;
    }
    let mut a = 0;
    while a < id::COUNT {
        let mut best = a;
        let mut b = a + 1;
        while b < id::COUNT {
            if bufs[order[b]].bytes > bufs[order[best]].bytes {
                best = b;
            }
            b += 1;
        }
        let chosen = order[best];
        let mut c = best;
        while c > a {
            order[c] = order[c - 1];
            c -= 1;
        }
        order[a] = chosen;
        a += 1;
    }
    let mut offset = [0usize; id::COUNT];
    let mut placed = [false; id::COUNT];
    let mut bytes = [0usize; id::COUNT];
    let mut peak = 0;
    let mut unshared = 0;
    let mut n = 0;
    while n < id::COUNT {
        let i = order[n];
        let b = bufs[i];
        bytes[i] = b.bytes;
        unshared += align(b.bytes);
        // Candidates: 0 and the end of every placed buffer alive with this one.
        let mut best = usize::MAX;
        let mut c = 0;
        while c <= id::COUNT {
            let cand = if c == id::COUNT {
                0
            } else if placed[c] {
                align(offset[c] + bufs[c].bytes)
            } else {
                usize::MAX
            };
            if cand < best && fits(bufs, &offset, &placed, i, cand) {
                best = cand;
            }
            c += 1;
        }
        offset[i] = best;
        placed[i] = true;
        if best + b.bytes > peak {
            peak = best + b.bytes;
        }
        n += 1;
    }
    Plan { offset, bytes, peak, unshared }
}

const fn align(x: usize) -> usize {
    x.div_ceil(ALIGN) * ALIGN
}

const fn fits(
    bufs: &[Buf; id::COUNT],
    offset: &[usize; id::COUNT],
    placed: &[bool; id::COUNT],
    i: usize,
    at: usize,
) -> bool {
    let b = bufs[i];
    let mut j = 0;
    while j < id::COUNT {
        if !placed[j] || j == i {
            j += 1;
            continue;
        }
        let o = bufs[j];
        let alive = o.first <= b.last && b.first <= o.last;
        let overlap = offset[j] < at + b.bytes && at < offset[j] + o.bytes;
        if alive && overlap && o.bytes > 0 && b.bytes > 0 {
            return false;
        }
        j += 1;
    }
    true
}

/// The plan of `p`'s f32 (`int8 = false`) or int8 pass for `nc` vocabulary entries.
pub const fn plan_for(p: &Preset, nc: usize, int8: bool) -> Plan {
    pack(&buffers_of(p, nc, int8))
}

/// The buffers of `p`'s f32 or int8 pass (footprint reports).
pub const fn buffers_for(p: &Preset, nc: usize, int8: bool) -> [Buf; id::COUNT] {
    buffers_of(p, nc, int8)
}

/// The plan of the `tiny` f32 pass for `nc` vocabulary entries.
pub const fn plan(nc: usize) -> Plan {
    pack(&buffers(&TINY, nc))
}

/// The plan of the `tiny` int8 pass for `nc` vocabulary entries.
pub const fn qplan(nc: usize) -> Plan {
    pack(&qbuffers(&TINY, nc))
}

/// The `tiny` int8 plans for every vocabulary size `0..=max_vocab`, packed at compile time:
/// the firmware's pass looks its plan up ([`qplan_of`]) rather than packing at run time.
static QPLANS: [Plan; TINY.max_vocab + 1] = {
    let mut t = [qplan(0); TINY.max_vocab + 1];
    let mut nc = 1;
    while nc <= TINY.max_vocab {
        t[nc] = qplan(nc);
        nc += 1;
    }
    t
};

/// [`qplan`] from the compile-time table; [`Error::VocabTooLarge`] past `max_vocab` entries.
pub fn qplan_of(nc: usize) -> Result<Plan, Error> {
    QPLANS.get(nc).copied().ok_or(Error::VocabTooLarge)
}

/// Arena bytes of the `tiny` int8 pass with a full 16-entry vocabulary.
pub const QARENA_BYTES: usize = qplan(16).peak;

/// Arena bytes of the `tiny` f32 pass with a full 16-entry vocabulary.
pub const ARENA_BYTES: usize = plan(16).peak;

const _: () = assert!(ARENA_BYTES > 0 && ARENA_BYTES % 4 == 0);
// SPEC section 12: the int8 arena (frame and labels inside) fits one 512 KiB SRAM region at
// six vocabulary entries, and 1 MiB at sixteen.
const _: () = assert!(qplan(6).peak <= 512 * 1024 && QARENA_BYTES <= 1 << 20);
const _: () = assert!(plan(16).peak < plan(16).unshared);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn no_two_live_buffers_overlap() {
        for nc in [1, 6, 16] {
            let bufs = buffers(&TINY, nc);
            let p = plan(nc);
            for i in 0..id::COUNT {
                assert_eq!(p.offset[i] % ALIGN, 0);
                assert!(p.offset[i] + bufs[i].bytes <= p.peak);
                for j in 0..i {
                    let alive = bufs[j].first <= bufs[i].last && bufs[i].first <= bufs[j].last;
                    let overlap = p.offset[j] < p.offset[i] + bufs[i].bytes
                        && p.offset[i] < p.offset[j] + bufs[j].bytes;
                    assert!(!(alive && overlap), "buffers {j} and {i} overlap (nc {nc})");
                }
            }
        }
    }

    #[test]
    fn lifetimes_are_ordered() {
        for b in buffers(&TINY, 16) {
            assert!(b.first <= b.last);
        }
    }
}
