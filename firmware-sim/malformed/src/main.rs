//! Test only: the malformed-input corpus (`tests/malformed/MANIFEST.tsv`) through the core's
//! blob parsers on QEMU's `mps2-an500` (Cortex-M7) and `mps3-an547` (Cortex-M55), the
//! firmware-side runner of `tests/tests/firmware_malformed.rs`. Every case is in flash; each is
//! parsed where it lies, or edited by its recipe in a RAM copy first, and its verdict logged
//! with defmt over semihosting. `docs/FIRMWARE.md` describes it; built for the host it is an
//! empty program.
#![cfg_attr(target_os = "none", no_std, no_main)]
#![deny(missing_docs)]

#[cfg(target_os = "none")]
mod runner;

#[cfg(not(target_os = "none"))]
fn main() {
    eprintln!(
        "o3n-malformed runs on thumbv7em-none-eabihf / thumbv8m.main-none-eabihf under QEMU; \
         see docs/FIRMWARE.md"
    );
    std::process::exit(2);
}
