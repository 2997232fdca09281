//! f32 operator kernels of the forward pass, one module per operator family.
//!
//! Every kernel is allocation-free: it reads `&[f32]` inputs and weights, writes a caller-owned
//! `&mut [f32]` output and takes its geometry as a small `Copy` shape struct. Tensors are
//! channel-first and contiguous (`SPEC.md` section 1 and 3): 2D maps `C x H x W`, polar maps
//! `C x R x P`, volumes `C x X x Y x Z` with Z fastest. Weight layouts are PyTorch's.
//!
//! Slice lengths are preconditions, checked with `debug_assert!`: the pipeline derives every
//! buffer from the fixed preset, so a mismatch is a bug in the caller, not bad input. In a release
//! build a too-short slice panics on an out-of-bounds index instead (never undefined behaviour,
//! this crate has no `unsafe`), except in the kernels of the int8 firmware path whose `# Panics`
//! says they never panic: those skip what does not fit (`tests/panic-sites.sh` counts what is
//! left).
//!
//! Accumulation order is fixed and documented per kernel (bias first, then input channels, then
//! taps), so results are deterministic across targets. Each module's tests compare the kernel
//! with a naive scalar oracle written from the PyTorch definition.

pub mod activation;
pub mod conv2d;
pub mod conv3d;
pub mod conv_transpose3d;
pub mod layer_norm;
pub mod pointwise;
pub mod polar;
pub mod pool_pointwise;

mod row;
mod taps;
mod tile;

#[cfg(test)]
pub(crate) mod testutil;

pub use activation::Act;
