//! What the two passes' schedules share as data: the stage tables of the 2D encoder and
//! decoder, the arena buffers each UNet phase holds together, and the block geometries the
//! f32 ([`crate::blocks`]) and int8 ([`crate::qblocks`]) layers take.

use crate::plan::id;
use crate::preset::Preset;

/// Voxels of a `size` volume.
pub const fn vox(size: [usize; 3]) -> usize {
    size[0] * size[1] * size[2]
}

/// A `c`-channel volume over `size` voxels (channel-major, x-major, z fastest).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Volume {
    /// Channels.
    pub c: usize,
    /// `[X, Y, Z]`.
    pub size: [usize; 3],
}

impl Volume {
    /// Voxels per channel.
    pub const fn voxels(&self) -> usize {
        vox(self.size)
    }
    /// Elements, `c * voxels`.
    pub const fn len(&self) -> usize {
        self.c * self.voxels()
    }
    /// Whether the volume has no elements.
    pub const fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// One stage of the 2D encoder: two conv3x3 R, the first of stride 2, `src -> mid -> dst`
/// (arena buffer ids).
#[derive(Clone, Copy, Debug)]
pub struct EncoderStage {
    /// Input buffer.
    pub src: usize,
    /// The first conv's output.
    pub mid: usize,
    /// The stage's output.
    pub dst: usize,
    /// Block name of the output.
    pub name: &'static str,
}

/// The encoder stages, to 1/2, 1/4, 1/8 and 1/16 of the image.
pub const ENCODER: [EncoderStage; 4] = [
    EncoderStage { src: id::X0, mid: id::E2A, dst: id::E2, name: "01_encoder_1_2" },
    EncoderStage { src: id::E2, mid: id::E4A, dst: id::E4, name: "01_encoder_1_4" },
    EncoderStage { src: id::E4, mid: id::E8A, dst: id::E8, name: "01_encoder_1_8" },
    EncoderStage { src: id::E8, mid: id::E16A, dst: id::E16, name: "01_encoder_1_16" },
];

/// One step of the 2D decoder: `mid = R(conv([up2(deep); skip]))`, `dst = R(conv(mid))`, and
/// the linear head `head_out = 1x1(dst)`; the skip is the output of encoder stage `level`.
#[derive(Clone, Copy, Debug)]
pub struct DecoderStep {
    /// The deeper map (the previous step's `dst`, or the encoder's last output).
    pub deep: usize,
    /// The encoder map at this step's resolution.
    pub skip: usize,
    /// The first conv's output.
    pub mid: usize,
    /// The second conv's output.
    pub dst: usize,
    /// The head's output.
    pub head_out: usize,
    /// Encoder stage of the skip (2, 1, 0): the step runs at `1 / 2^(level + 1)`, with
    /// `enc[level]` channels, reads `enc[level + 1]` from the deeper map, and writes head
    /// `level`.
    pub level: usize,
}

impl DecoderStep {
    /// Downscale of this step's maps (8, 4, 2).
    pub const fn scale(&self) -> usize {
        2 << self.level
    }
    /// `[channels of deep, channels of skip and of the outputs]` (0 for a level past the
    /// preset's encoder, which the table rules out: no panic on the firmware path).
    pub fn channels(&self, p: &Preset) -> [usize; 2] {
        let enc = |i: usize| p.enc.get(i).copied().unwrap_or(0);
        [enc(self.level + 1), enc(self.level)]
    }
}

/// The decoder steps, to 1/8, 1/4 and 1/2.
pub const DECODER: [DecoderStep; 3] = [
    DecoderStep {
        deep: id::E16,
        skip: id::E8,
        mid: id::D8A,
        dst: id::D8,
        head_out: id::F8,
        level: 2,
    },
    DecoderStep {
        deep: id::D8,
        skip: id::E4,
        mid: id::D4A,
        dst: id::D4,
        head_out: id::F4,
        level: 1,
    },
    DecoderStep {
        deep: id::D4,
        skip: id::E2,
        mid: id::D2A,
        dst: id::D2,
        head_out: id::F2,
        level: 0,
    },
];

/// The decoder's block outputs in the SPEC table's order: name, buffer, head (= level).
pub const DECODER_OUTPUTS: [(&str, usize, usize); 3] =
    [("02_decoder_1_2", id::F2, 0), ("02_decoder_1_4", id::F4, 1), ("02_decoder_1_8", id::F8, 2)];

/// The UNet's first level (process 1, down 1, the skip sum): its input, ping-pong outputs, the
/// next level's input, the voxelised skip, and the 8 bottleneck temporaries.
pub const UNET_LEVEL1: [usize; 13] = [
    id::VC1,
    id::UA,
    id::UB,
    id::L2,
    id::PHI2,
    id::BN[0],
    id::BN[1],
    id::BN[2],
    id::BN[3],
    id::BN[4],
    id::BN[5],
    id::BN[6],
    id::BN[7],
];

/// [`UNET_LEVEL1`] for the second level.
pub const UNET_LEVEL2: [usize; 13] = [
    id::L2,
    id::VA,
    id::VB,
    id::L3,
    id::PHI3,
    id::BN[0],
    id::BN[1],
    id::BN[2],
    id::BN[3],
    id::BN[4],
    id::BN[5],
    id::BN[6],
    id::BN[7],
];
