//! Fixed shapes: the `tiny` preset the core runs and the `paper` preset's shapes for
//! footprint planning (SPEC sections 1, 3, 9). Every tensor size, the memory plan and the
//! blob shape hash derive from these `const` items.

/// The shapes of one preset.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Preset {
    /// Id stored in every blob header.
    pub id: u32,
    /// Name, as on the command line.
    pub name: &'static str,
    /// Input image height and width (the ERP band).
    pub image: [usize; 2],
    /// 2D encoder widths at 1/2, 1/4, 1/8, 1/16 (0 for external 2D features).
    pub enc: [usize; 4],
    /// FLoSP feature width F (decoder heads).
    pub f2d: usize,
    /// Output grid X x Y x Z.
    pub grid: [usize; 3],
    /// 3D width at the FLoSP cube (level 1).
    pub f3d: usize,
    /// Stage-1 polar grid R x P.
    pub cyl1: [usize; 2],
    /// Stage-2 polar grid R x P.
    pub cyl2: [usize; 2],
    /// Heights of the cylinder.
    pub cyl_z: usize,
    /// P-SMamba widths of stage 1 and 2.
    pub psm: [usize; 2],
    /// P-SMamba depths of stage 1 and 2.
    pub depth: [usize; 2],
    /// OCA width d_o.
    pub d_o: usize,
    /// Distiller hidden width.
    pub dist_hidden: usize,
    /// Text / CLIP embedding width.
    pub emb: usize,
    /// Occupancy head classes (empty, 3 base, unknown).
    pub occ_classes: usize,
    /// Most vocabulary entries.
    pub max_vocab: usize,
    /// OCA grid divisor relative to the output grid (2: OCA at 32 x 32 x 4).
    pub oca_scale: usize,
}

/// The preset the core runs (SPEC section 3).
pub const TINY: Preset = Preset {
    id: 1,
    name: "tiny",
    image: [96, 384],
    enc: [16, 24, 32, 48],
    f2d: 16,
    grid: [64, 64, 8],
    f3d: 16,
    cyl1: [32, 90],
    cyl2: [16, 45],
    cyl_z: 8,
    psm: [16, 32],
    depth: [2, 4],
    d_o: 8,
    dist_hidden: 32,
    emb: 512,
    occ_classes: 5,
    max_vocab: 16,
    oca_scale: 2,
};

/// The paper-scale shapes (SPEC section 9): F = 64, PsM 64 / 128, d_o = 128, OCA on the full
/// grid, external 2D features. For footprint planning and host runs.
pub const PAPER: Preset = Preset {
    id: 2,
    name: "paper",
    image: [96, 384],
    enc: [0, 0, 0, 0],
    f2d: 64,
    grid: [64, 64, 8],
    f3d: 64,
    cyl1: [32, 90],
    cyl2: [16, 45],
    cyl_z: 8,
    psm: [64, 128],
    depth: [2, 4],
    d_o: 128,
    dist_hidden: 32,
    emb: 512,
    occ_classes: 5,
    max_vocab: 16,
    oca_scale: 1,
};

impl Preset {
    /// The cube grid at 1/`s` of the output grid.
    pub const fn cube(&self, s: usize) -> [usize; 3] {
        [self.grid[0] / s, self.grid[1] / s, self.grid[2] / s]
    }
    /// Voxels of the FLoSP cube (scale 2).
    pub const fn cube_voxels(&self) -> usize {
        let c = self.cube(2);
        c[0] * c[1] * c[2]
    }
    /// Voxels of the output grid.
    pub const fn grid_voxels(&self) -> usize {
        self.grid[0] * self.grid[1] * self.grid[2]
    }
    /// Cells of the stage-1 cylinder with its heights.
    pub const fn cyl_cells(&self) -> usize {
        self.cyl1[0] * self.cyl1[1] * self.cyl_z
    }
    /// Pixels of the input image.
    pub const fn image_pixels(&self) -> usize {
        self.image[0] * self.image[1]
    }
    /// Bytes of the input image (RGB u8, row-major, H x W x 3).
    pub const fn image_bytes(&self) -> usize {
        self.image_pixels() * 3
    }

    /// FNV-1a over every shape field: a blob made for other shapes of the same preset id is
    /// refused.
    pub const fn shape_hash(&self) -> u32 {
        let fields = [
            self.image[0],
            self.image[1],
            self.enc[0],
            self.enc[1],
            self.enc[2],
            self.enc[3],
            self.f2d,
            self.grid[0],
            self.grid[1],
            self.grid[2],
            self.f3d,
            self.cyl1[0],
            self.cyl1[1],
            self.cyl2[0],
            self.cyl2[1],
            self.cyl_z,
            self.psm[0],
            self.psm[1],
            self.depth[0],
            self.depth[1],
            self.d_o,
            self.dist_hidden,
            self.emb,
            self.occ_classes,
            self.max_vocab,
            self.oca_scale,
        ];
        let mut h: u32 = 0x811c_9dc5;
        let mut i = 0;
        while i < fields.len() {
            let b = (fields[i] as u32).to_le_bytes();
            let mut k = 0;
            while k < 4 {
                h ^= b[k] as u32;
                h = h.wrapping_mul(0x0100_0193);
                k += 1;
            }
            i += 1;
        }
        h
    }
}

const _: () = assert!(TINY.cube_voxels() == 4096 && TINY.grid_voxels() == 32768);
const _: () = assert!(TINY.shape_hash() != PAPER.shape_hash());
