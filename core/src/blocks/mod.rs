//! The f32 blocks of the SPEC section-3 table, one module each, as functions over slices: the
//! f32 schedule ([`crate::pipeline`]) hands them their buffers from the arena. The int8 layer
//! ([`crate::qblocks`]) mirrors it file for file; the merge (block 13) is
//! [`crate::merge`], shared by both.

pub mod cost;
pub mod decoder;
pub mod encoder;
pub mod flosp;
pub mod head;
pub mod oca;
pub mod psm;
pub mod unet;
pub mod voxelise;
