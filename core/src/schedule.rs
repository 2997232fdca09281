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

/// The buffers one UNet level holds together (process, down, the skip sum): its input, the
/// ping-pong outputs, the next level's input, the voxelised skip, then the 8 bottleneck
/// temporaries.
const fn unet_level([x, ping, pong, next, phi]: [usize; 5]) -> [usize; 13] {
    let b = id::BN;
    [x, ping, pong, next, phi, b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]
}

/// The UNet's first level, on the cube.
pub const UNET_LEVEL1: [usize; 13] = unet_level([id::VC1, id::UA, id::UB, id::L2, id::PHI2]);

/// The UNet's second level, on the half cube.
pub const UNET_LEVEL2: [usize; 13] = unet_level([id::L2, id::VA, id::VB, id::L3, id::PHI3]);

/// The stage tables against the data flow they describe and the `tiny` preset, and the UNet
/// buffer lists against both memory plans.
/// Output x planes of the occupancy head's up conv computed at a time (the int8 pass streams
/// it in slabs; both passes report it in these slabs, a channel at a time).
pub const HEAD_UP_PLANES: usize = 8;

/// Voxels of the distiller's hidden layers computed at a time (the int8 pass tiles them; both
/// passes report the first two layers in these tiles, a channel at a time).
pub const DISTIL_TILE: usize = 256;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plan::{plan, qplan, Plan};
    use crate::preset::TINY;
    use std::format;

    #[test]
    fn encoder_stages_chain_from_the_input() {
        let mut src = id::X0;
        for (i, st) in ENCODER.iter().enumerate() {
            assert_eq!(st.src, src, "stage {i} reads the previous stage's output");
            assert!(st.mid != st.src && st.mid != st.dst && st.src != st.dst, "stage {i}");
            assert_eq!(st.name, format!("01_encoder_1_{}", 2 << i), "stage {i}");
            src = st.dst;
        }
    }

    #[test]
    fn decoder_steps_chain_from_the_encoder_and_skip_its_stages() {
        let mut deep = ENCODER[ENCODER.len() - 1].dst;
        for (k, st) in DECODER.iter().enumerate() {
            assert_eq!(st.deep, deep, "step {k} reads the previous step's output");
            assert_eq!(st.level, DECODER.len() - 1 - k, "step {k}: levels 2, 1, 0");
            assert_eq!(st.skip, ENCODER[st.level].dst, "step {k}: skip of encoder stage level");
            let ids = [st.deep, st.skip, st.mid, st.dst, st.head_out];
            for (a, x) in ids.iter().enumerate() {
                assert!(!ids[a + 1..].contains(x), "step {k}: buffer {x} used twice");
            }
            deep = st.dst;
        }
    }

    #[test]
    fn decoder_scales_and_channels_follow_the_preset() {
        let scales = DECODER.map(|st| st.scale());
        assert_eq!(scales, [8, 4, 2]);
        let [e2, e4, e8, e16] = TINY.enc;
        assert_eq!(DECODER.map(|st| st.channels(&TINY)), [[e16, e8], [e8, e4], [e4, e2]]);
        for st in DECODER {
            // The skip (encoder stage `level`) is at 1/2^(level+1) of the image: the scale.
            assert_eq!(st.scale(), 1 << (st.level + 1));
        }
        // A level past the encoder gives 0 channels, no panic.
        let past = DecoderStep { level: 3, ..DECODER[0] };
        assert_eq!(past.channels(&TINY), [0, e16]);
        assert_eq!(DecoderStep { level: 9, ..DECODER[0] }.channels(&TINY), [0, 0]);
    }

    #[test]
    fn decoder_outputs_name_their_heads_buffers() {
        for (name, buf, head) in DECODER_OUTPUTS {
            let st = DECODER.iter().find(|st| st.level == head).expect("a step writes the head");
            assert_eq!(buf, st.head_out, "{name}");
            assert_eq!(name, format!("02_decoder_1_{}", st.scale()), "{name}");
        }
        // SPEC order: 1/2, 1/4, 1/8, each head once.
        assert_eq!(DECODER_OUTPUTS.map(|o| o.2), [0, 1, 2]);
    }

    #[test]
    fn unet_levels_are_disjoint_in_both_plans() {
        // [input, ping, pong, next input, skip, 8 temporaries]; level 2 starts where level 1's
        // down wrote, and both use the same temporaries.
        assert_eq!(UNET_LEVEL2[0], UNET_LEVEL1[3]);
        assert_eq!(UNET_LEVEL1[5..], id::BN);
        assert_eq!(UNET_LEVEL2[5..], id::BN);
        // Packed at compile time, as the passes' plans are.
        const PLANS: [(&str, Plan); 3] =
            [("f32", plan(16)), ("int8", qplan(16)), ("f32 1", plan(1))];
        for (name, p) in PLANS {
            for (l, list) in [UNET_LEVEL1, UNET_LEVEL2].iter().enumerate() {
                for (a, &x) in list.iter().enumerate() {
                    assert!(p.bytes[x] > 0, "{name} level {}: buffer {x} empty", l + 1);
                    for &y in &list[a + 1..] {
                        assert_ne!(x, y, "{name} level {}", l + 1);
                        let (xa, ya) = (p.offset[x], p.offset[y]);
                        let apart = xa + p.bytes[x] <= ya || ya + p.bytes[y] <= xa;
                        assert!(apart, "{name} level {}: buffers {x} and {y} overlap", l + 1);
                    }
                }
            }
        }
    }

    #[test]
    fn volume_sizes() {
        let v = Volume { c: 3, size: [2, 4, 5] };
        assert_eq!((vox(v.size), v.voxels(), v.len(), v.is_empty()), (40, 40, 120, false));
        assert!(Volume { c: 0, size: [2, 4, 5] }.is_empty());
        assert!(Volume { c: 3, size: [2, 0, 5] }.is_empty());
        assert_eq!(Volume { c: 16, size: TINY.cube(2) }.len(), 16 * TINY.cube_voxels());
    }
}
