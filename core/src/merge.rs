//! Block 13: the inference merge (SPEC section 7), shared by both passes: the f32 pass scores
//! novel entries by its `cost + p` ([`merge`]), the int8 pass by its dequantised ones
//! ([`merge_int8`]); both go through [`merge_by`].

use crate::qops::QParams;
use crate::vocab::{Role, Vocab};

/// Label of an empty voxel.
pub const EMPTY: u8 = 255;
/// Label of an occupied voxel whose class the vocabulary does not name.
pub const UNNAMED: u8 = 254;

/// `labels[i]` from the occupancy argmax `y` and, for unknown voxels, the best novel entry by
/// `cost + p` at the half-resolution cell `(x div 2, y div 2, z div 2)`.
///
/// # Shapes
/// `y`, `labels`: `X x Y x Z` (x-major, z fastest); `cost`, `p`: `Nc x (X/2 * Y/2 * Z/2)`.
pub fn merge(
    v: &Vocab<'_>,
    grid: [usize; 3],
    y: &[u8],
    cost: &[f32],
    p: &[f32],
    labels: &mut [u8],
) {
    let half = (grid[0] / 2) * (grid[1] / 2) * (grid[2] / 2);
    merge_by(v, grid, y, |l, j| cell(cost, half, l, j) + cell(p, half, l, j), labels);
}

/// [`merge`] on the int8 pass's cost and p, each dequantised with its quantisation (`qc`, `qp`).
///
/// # Shapes
/// As [`merge`].
pub fn merge_int8(
    v: &Vocab<'_>,
    grid: [usize; 3],
    y: &[u8],
    (cost, qc): (&[i8], QParams),
    (p, qp): (&[i8], QParams),
    labels: &mut [u8],
) {
    let half = (grid[0] / 2) * (grid[1] / 2) * (grid[2] / 2);
    let score = |l: usize, j: usize| {
        qc.dequantize(cell(cost, half, l, j)) + qp.dequantize(cell(p, half, l, j))
    };
    merge_by(v, grid, y, score, labels);
}

/// Entry `l`'s value at half-resolution cell `j` of an `Nc x half` tensor (the default past
/// its end, which the plan rules out: no panic on the firmware path).
fn cell<T: Copy + Default>(t: &[T], half: usize, l: usize, j: usize) -> T {
    t.get(l * half + j).copied().unwrap_or_default()
}

/// [`merge`] with the novel score of entry `l` at half-resolution cell `j` given by `score`
/// (the int8 pass dequantises its cost and p).
pub fn merge_by(
    v: &Vocab<'_>,
    grid: [usize; 3],
    y: &[u8],
    score: impl Fn(usize, usize) -> f32,
    labels: &mut [u8],
) {
    let [gx, gy, gz] = grid;
    let (hy, hz) = (gy / 2, gz / 2);
    let mut base = [UNNAMED; 4];
    for (k, b) in base.iter_mut().enumerate().skip(1) {
        if let Some(e) = v.base_entry(k as u8) {
            *b = e as u8;
        }
    }
    for ix in 0..gx {
        for iy in 0..gy {
            for iz in 0..gz {
                let i = (ix * gy + iy) * gz + iz;
                let (Some(out), Some(&yi)) = (labels.get_mut(i), y.get(i)) else { continue };
                *out = match yi {
                    0 => EMPTY,
                    k @ 1..=3 => base[usize::from(k)],
                    _ => {
                        let j = ((ix / 2) * hy + iy / 2) * hz + iz / 2;
                        let mut best = UNNAMED;
                        let mut bv = f32::NEG_INFINITY;
                        for l in 0..v.len() {
                            if v.role(l) == Role::Novel {
                                let s = score(l, j);
                                if best == UNNAMED || s > bv {
                                    best = l as u8;
                                    bv = s;
                                }
                            }
                        }
                        best
                    }
                };
            }
        }
    }
}
