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

pub mod ops;
