//! The taps of the 3D tiled paths (`conv3d`, `conv_transpose3d_x2`): which lanes of a tile of
//! consecutive positions each tap reaches, as [`super::tile::Step`]s.
//!
//! A tile is `N` consecutive positions of a `X x Y x Z` grid (Z fastest) that a stride-1
//! gather reads from the same-sized input: lane `l` at flattened position `p0 + l` reads the
//! input at `p0 + l + off` for a tap of offset `(dx, dy, dz)`, `off = (dx Y + dy) Z + dz`, when
//! `(x + dx, y + dy, z + dz)` is inside the grid. Which lanes are inside is the AND of one test
//! per axis, made once per tile for each tap offset along that axis.

use super::tile::Step;

/// Most taps per axis, and in all (3 x 3 x 3).
pub(crate) const MAX_K: usize = 3;
/// See [`MAX_K`].
pub(crate) const MAX_TAPS: usize = MAX_K * MAX_K * MAX_K;

/// One tap: the index of its packed weights, its offset in the flattened grid, its index along
/// each axis (into [`TapList`]'s per-axis offsets).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Tap {
    /// Index of the tap's weights among a channel's.
    pub k: usize,
    /// Offset in the flattened grid.
    pub off: isize,
    /// Index along each axis.
    pub j: [usize; 3],
}

/// Taps in reduction order, with the offsets along each axis they index.
pub(crate) struct TapList {
    taps: [Tap; MAX_TAPS],
    n: usize,
    /// Per axis, the offset of its `j`-th tap.
    d: [[isize; MAX_K]; 3],
    /// The grid.
    size: [usize; 3],
}

impl TapList {
    /// An empty list on a grid of `size` whose taps along axis `a` have offsets `d[a]`.
    pub(crate) fn new(size: [usize; 3], d: [[isize; MAX_K]; 3]) -> Self {
        Self { taps: [Tap { k: 0, off: 0, j: [0; 3] }; MAX_TAPS], n: 0, d, size }
    }

    /// Appends the tap of index `j` along each axis, weights `k`, unless it reaches only
    /// padding (an offset along some axis at least that axis's length) or the list is full.
    pub(crate) fn push(&mut self, k: usize, j: [usize; 3]) {
        let [_, ny, nz] = self.size;
        let d: [isize; 3] =
            core::array::from_fn(|a| self.d[a].get(j[a]).copied().unwrap_or(isize::MAX));
        if d.iter().zip(&self.size).any(|(&d, &n)| d.unsigned_abs() >= n) {
            return;
        }
        let off = (d[0] * ny as isize + d[1]) * nz as isize + d[2];
        if let Some(t) = self.taps.get_mut(self.n) {
            *t = Tap { k, off, j };
            self.n += 1;
        }
    }

    fn iter(&self) -> impl Iterator<Item = &Tap> {
        self.taps.iter().take(self.n)
    }
}

/// The coordinates of consecutive grid positions, advanced without divisions.
pub(crate) struct Cursor {
    size: [usize; 3],
    at: [usize; 3],
}

impl Cursor {
    /// At position 0 of a grid of `size`.
    pub(crate) fn new(size: [usize; 3]) -> Self {
        Self { size, at: [0; 3] }
    }

    /// The coordinates of the next `N` positions (past the end: outside the grid along X).
    pub(crate) fn take<const N: usize>(&mut self) -> [[usize; 3]; N] {
        core::array::from_fn(|_| {
            let c = self.at;
            let [_, ny, nz] = self.size;
            self.at[2] += 1;
            if self.at[2] >= nz {
                self.at[2] = 0;
                self.at[1] += 1;
                if self.at[1] >= ny {
                    self.at[1] = 0;
                    self.at[0] += 1;
                }
            }
            c
        })
    }
}

/// The reduction steps of one tile over one input channel: the taps that reach some lane, in
/// the list's order, and the lanes each reaches.
pub(crate) struct Steps<const N: usize> {
    steps: [Step; MAX_TAPS],
    n: usize,
    /// Per step that reaches only some lanes: all ones for each lane it reaches.
    pub keep: [[u32; N]; MAX_TAPS],
}

impl<const N: usize> Steps<N> {
    /// No steps.
    pub(crate) fn new() -> Self {
        Self { steps: [Step::NONE; MAX_TAPS], n: 0, keep: [[0; N]; MAX_TAPS] }
    }

    /// The steps of the tile at position `p0`, its lanes at `coords`.
    pub(crate) fn set(&mut self, taps: &TapList, p0: usize, coords: &[[usize; 3]; N]) {
        // Per axis and tap along it, the lanes inside the grid.
        let mut inside = [[[0u32; N]; MAX_K]; 3];
        for (a, (ins, da)) in inside.iter_mut().zip(&taps.d).enumerate() {
            let n = taps.size.get(a).copied().unwrap_or(0);
            for (lanes, &d) in ins.iter_mut().zip(da) {
                for (v, c) in lanes.iter_mut().zip(coords) {
                    let i = c.get(a).and_then(|c| c.checked_add_signed(d));
                    *v = if i.is_some_and(|i| i < n) { u32::MAX } else { 0 };
                }
            }
        }
        let [ix, iy, iz] = &inside;
        self.n = 0;
        let mut masks = 0;
        for t in taps.iter() {
            let (Some(vx), Some(vy), Some(vz), Some(keep)) =
                (ix.get(t.j[0]), iy.get(t.j[1]), iz.get(t.j[2]), self.keep.get_mut(masks))
            else {
                continue;
            };
            let mut n = 0u32;
            for (((k, &x), &y), &z) in keep.iter_mut().zip(vx).zip(vy).zip(vz) {
                *k = x & y & z;
                n += *k & 1;
            }
            let mask = match n as usize {
                0 => continue,
                n if n == N => usize::MAX,
                _ => {
                    masks += 1;
                    masks - 1
                }
            };
            if let Some(st) = self.steps.get_mut(self.n) {
                *st = Step { k: t.k, start: p0 as isize + t.off, mask };
                self.n += 1;
            }
        }
    }

    /// The steps, in order.
    pub(crate) fn steps(&self) -> &[Step] {
        self.steps.get(..self.n).unwrap_or(&[])
    }
}
