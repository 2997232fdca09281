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

/// The merge against a naive per-voxel label rule, and the test support the block tests of both
/// passes share (the merge is the one block module both passes use): a seeded PRNG and a
/// vocabulary blob written by hand from `docs/FORMAT.md`, so that a unit test can hold a
/// [`Vocab`] (its fields are private to `vocab.rs`, whose own blob writer is private too).
#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::preset::TINY;
    pub(crate) use crate::qops::testutil::Rng;
    use std::format;
    use std::vec;
    use std::vec::Vec;

    /// The tensors of an f32 vocabulary blob for the `tiny` preset (`hid` = 32, `d_o` = 8),
    /// entry `l` named `e<l>`.
    pub(crate) struct VocabData {
        pub(crate) roles: Vec<u8>,
        pub(crate) m: Vec<f32>,
        pub(crate) t_b: Vec<f32>,
        pub(crate) t_norm: Vec<f32>,
        pub(crate) gram: Vec<f32>,
        pub(crate) g: Vec<f32>,
        pub(crate) b_sq: f32,
        pub(crate) guidance: Vec<f32>,
    }

    impl VocabData {
        /// Entries with these roles (0 novel, 1..=3 base) and all-zero matrices.
        pub(crate) fn new(roles: &[u8]) -> Self {
            let (nc, h) = (roles.len(), TINY.dist_hidden);
            Self {
                roles: roles.to_vec(),
                m: vec![0.0; nc * h],
                t_b: vec![0.0; nc],
                t_norm: vec![1.0; nc],
                gram: vec![0.0; h * h],
                g: vec![0.0; h],
                b_sq: 0.0,
                guidance: vec![0.0; nc * TINY.d_o],
            }
        }

        /// The blob, as 4-aligned words (so its f32 views are zero-copy).
        pub(crate) fn blob(&self) -> Vec<u32> {
            let nc = self.roles.len();
            let (h, d) = (TINY.dist_hidden as u32, TINY.d_o as u32);
            let f = |v: &[f32]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
            let mut names = vec![0u8; nc * 32];
            for (l, field) in names.chunks_exact_mut(32).enumerate() {
                let text = format!("e{l}");
                field[..text.len()].copy_from_slice(text.as_bytes());
            }
            let n = nc as u32;
            let t: Vec<crate::testblob::Tensor<'_>> = vec![
                ("names", 3, vec![n, 32], names),
                ("roles", 3, vec![n], self.roles.clone()),
                ("model_checksum", 2, vec![1], vec![0; 4]),
                ("m", 0, vec![n, h], f(&self.m)),
                ("t_b", 0, vec![n], f(&self.t_b)),
                ("t_norm", 0, vec![n], f(&self.t_norm)),
                ("gram", 0, vec![h, h], f(&self.gram)),
                ("g", 0, vec![h], f(&self.g)),
                ("b_sq", 0, vec![1], f(&[self.b_sq])),
                ("guidance", 0, vec![n, d], f(&self.guidance)),
            ];
            crate::testblob::words(b"O3NV", &t)
        }
    }

    /// The vocabulary of a [`VocabData::blob`].
    pub(crate) fn parse(words: &[u32]) -> Vocab<'_> {
        Vocab::parse(bytemuck::cast_slice(words), &TINY).expect("a valid vocabulary blob")
    }

    /// Random roles for `nc` entries: each base class named by at most one entry, at a random
    /// place (or by none), the rest novel.
    fn random_roles(rng: &mut Rng, nc: usize) -> Vec<u8> {
        let mut roles = vec![0u8; nc];
        for k in 1..=3u8 {
            let l = rng.range(0, nc);
            if roles[l] == 0 && rng.range(0, 3) > 0 {
                roles[l] = k;
            }
        }
        roles
    }

    /// The SPEC section-7 rule, voxel by voxel, with the half-resolution cell indexed in 3D:
    /// empty -> 255, a base class -> the entry naming it (254 if none), unknown -> the first
    /// novel entry of the highest score at `(x/2, y/2, z/2)` (254 if none).
    fn naive(
        roles: &[u8],
        grid: [usize; 3],
        y: &[u8],
        score: impl Fn(usize, [usize; 3]) -> f32,
    ) -> Vec<u8> {
        let mut out = Vec::new();
        for ix in 0..grid[0] {
            for iy in 0..grid[1] {
                for iz in 0..grid[2] {
                    let yi = y[(ix * grid[1] + iy) * grid[2] + iz];
                    out.push(match yi {
                        0 => 255,
                        1..=3 => roles.iter().position(|&r| r == yi).map_or(254, |l| l as u8),
                        _ => {
                            let cell = [ix / 2, iy / 2, iz / 2];
                            let novel = (0..roles.len()).filter(|&l| roles[l] == 0);
                            let best = novel.map(|l| (l, score(l, cell))).fold(
                                None,
                                |b: Option<(usize, f32)>, (l, s)| match b {
                                    Some((_, bs)) if bs >= s => b,
                                    _ => Some((l, s)),
                                },
                            );
                            best.map_or(254, |(l, _)| l as u8)
                        }
                    });
                }
            }
        }
        out
    }

    /// A random even grid, occupancy classes 0..=4 (4 unknown, the most frequent).
    fn random_grid(rng: &mut Rng) -> ([usize; 3], Vec<u8>) {
        let grid = [2 * rng.range(1, 4), 2 * rng.range(1, 4), 2 * rng.range(1, 3)];
        let y = (0..grid[0] * grid[1] * grid[2]).map(|_| [0, 1, 2, 3, 4, 4, 4][rng.range(0, 7)]);
        (grid, y.collect())
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn merge_matches_the_naive_rule_on_cost_plus_p() {
        let mut rng = Rng::new(1301);
        for case in 0..60 {
            let nc = rng.range(1, 17);
            let data = VocabData::new(&random_roles(&mut rng, nc));
            let words = data.blob();
            let v = parse(&words);
            let (grid, y) = random_grid(&mut rng);
            let half = [grid[0] / 2, grid[1] / 2, grid[2] / 2];
            let hn = half[0] * half[1] * half[2];
            // Small integers: ties between entries are common, and cost and p alone pick
            // other entries than their sum.
            let cost: Vec<f32> = (0..nc * hn).map(|_| rng.int(-3, 3) as f32).collect();
            let p: Vec<f32> = (0..nc * hn).map(|_| rng.int(-3, 3) as f32 * 0.5).collect();
            let mut got = vec![0x77u8; y.len()];
            merge(&v, grid, &y, &cost, &p, &mut got);
            let at = |t: &[f32], l: usize, c: [usize; 3]| {
                t[l * hn + (c[0] * half[1] + c[1]) * half[2] + c[2]]
            };
            let want = naive(&data.roles, grid, &y, |l, c| at(&cost, l, c) + at(&p, l, c));
            assert_eq!(got, want, "case {case}: roles {:?}, grid {grid:?}", data.roles);
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn merge_int8_scores_the_dequantised_cost_plus_p() {
        let mut rng = Rng::new(1302);
        for case in 0..60 {
            let nc = rng.range(1, 17);
            let data = VocabData::new(&random_roles(&mut rng, nc));
            let words = data.blob();
            let v = parse(&words);
            let (grid, y) = random_grid(&mut rng);
            let half = [grid[0] / 2, grid[1] / 2, grid[2] / 2];
            let hn = half[0] * half[1] * half[2];
            // Different scales and zero points: swapping them, or adding raw q, changes labels.
            let qc = QParams::new(rng.uniform(0.01, 0.1), rng.zero());
            let qp = QParams::new(rng.uniform(0.001, 0.01), rng.zero());
            let cost: Vec<i8> = (0..nc * hn).map(|_| rng.int(-128, 127) as i8).collect();
            let p: Vec<i8> = (0..nc * hn).map(|_| rng.int(-128, 127) as i8).collect();
            let mut got = vec![0x77u8; y.len()];
            merge_int8(&v, grid, &y, (&cost, qc), (&p, qp), &mut got);
            let deq = |t: &[i8], q: QParams, l: usize, c: [usize; 3]| {
                let qv = t[l * hn + (c[0] * half[1] + c[1]) * half[2] + c[2]];
                (i32::from(qv) - q.zero) as f32 * q.scale
            };
            let want =
                naive(&data.roles, grid, &y, |l, c| deq(&cost, qc, l, c) + deq(&p, qp, l, c));
            assert_eq!(got, want, "case {case}: roles {:?}, grid {grid:?}", data.roles);
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn merge_labels_by_hand() {
        // Entries: 0 novel, 1 names class 2 (vegetation), 2 novel; classes 1 and 3 unnamed.
        let words = VocabData::new(&[0, 2, 0]).blob();
        let v = parse(&words);
        let grid = [2, 2, 2];
        let y = [0, 1, 2, 3, 4, 4, 4, 4];
        // One half-resolution cell; entry 2 wins by cost + p (cost alone picks entry 0, p
        // alone entry 1, which is not novel).
        let (cost, p) = ([1.0, 0.0, 0.5], [0.0, 9.0, 0.75]);
        let mut labels = [0u8; 8];
        merge(&v, grid, &y, &cost, &p, &mut labels);
        assert_eq!(labels, [EMPTY, UNNAMED, 1, UNNAMED, 2, 2, 2, 2]);
        // A tie between the novel entries goes to the first.
        merge(&v, grid, &y, &[1.0, 0.0, 1.0], &[0.0; 3], &mut labels);
        assert_eq!(labels[4..], [0; 4]);
        // No novel entry: unknown voxels are unnamed.
        let words = VocabData::new(&[1, 2, 3]).blob();
        merge(&parse(&words), grid, &y, &[0.0; 3], &[0.0; 3], &mut labels);
        assert_eq!(labels, [EMPTY, 0, 1, 2, UNNAMED, UNNAMED, UNNAMED, UNNAMED]);
    }
}
