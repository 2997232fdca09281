//! `o3n-core`: the fixed-shape O3N forward pass, allocation-free and `no_std`.
//!
//! The pipeline follows `SPEC.md` (shared with the PyTorch reference in `tests/reference/`).
//! Weights are a zero-copy view of a blob in flash; every activation lives in one
//! caller-owned arena.
#![no_std]
#![forbid(unsafe_code)]
#![deny(missing_docs)]

#[cfg(test)]
extern crate std;

#[cfg(target_endian = "big")]
compile_error!(
    "o3n-core reads its blobs as little-endian in place: big-endian targets are not supported"
);

mod arena;
pub mod blob;
pub mod blocks;
pub mod calib;
pub mod error;
pub mod merge;
pub mod observer;
pub mod ops;
pub mod pipeline;
pub mod plan;
pub mod preset;
pub mod qblocks;
pub mod qops;
pub mod qpipeline;
pub mod qtensor;
pub mod qweights;
pub mod schedule;
mod span;
#[cfg(test)]
mod testblob;
pub mod vocab;
pub mod weights;

pub use calib::Calibration;
pub use error::Error;
pub use observer::{Observer, Summary};
pub use pipeline::{infer, infer_observed};
pub use preset::{Preset, PAPER, TINY};
pub use vocab::{Role, Vocab};
pub use weights::Weights;
