//! The blocks of the SPEC section-3 table, one module each, as functions over slices: the
//! pipeline (`crate::pipeline`) hands them their buffers from the arena.

pub mod cost;
pub mod decoder;
pub mod encoder;
pub mod flosp;
pub mod head;
pub mod merge;
pub mod oca;
pub mod psm;
pub mod unet;
pub mod voxelise;
