//! The O3N int8 pass as firmware for QEMU's `mps2-an500` (Cortex-M7, `thumbv7em-none-eabihf`)
//! and `mps3-an547` (Cortex-M55, `thumbv8m.main-none-eabihf`): weights, vocabularies and
//! calibrations in flash, the frame read from a camera over SPI into the arena, the results
//! logged with defmt over semihosting. `docs/FIRMWARE.md` describes it; built for the host it is
//! an empty program.
#![cfg_attr(target_os = "none", no_std, no_main)]
#![deny(missing_docs)]

#[cfg(target_os = "none")]
mod firmware;

#[cfg(not(target_os = "none"))]
fn main() {
    eprintln!(
        "o3n-firmware runs on thumbv7em-none-eabihf / thumbv8m.main-none-eabihf under QEMU; \
         see docs/FIRMWARE.md"
    );
    std::process::exit(2);
}
