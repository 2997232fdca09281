//! The parts of the O3N firmware that are not tied to a board, so they build and are tested on
//! the host too: the camera's frame protocol ([`frame`]), a camera driver over any
//! `embedded_hal::spi::SpiDevice` ([`camera`]), and the result hashing, log line and exit codes
//! both ends of the parity test share ([`report`]). The firmware itself is `src/main.rs` (built
//! for `thumbv7em-none-eabihf` and `thumbv8m.main-none-eabihf` only); `docs/FIRMWARE.md` says
//! how it is built, run and measured.
#![no_std]
#![forbid(unsafe_code)]
#![deny(missing_docs)]

#[cfg(test)]
extern crate std;

pub mod camera;
pub mod common;
pub mod frame;
pub mod report;
