//! What the product firmware and the test-only malformed-corpus runner (`malformed/`) share
//! without linking each other (that package cannot depend on this one: see its Cargo.toml):
//! the QEMU exit codes and the aligned blob wrapper. The library exports them as
//! [`crate::report::exit`] and [`crate::report::Blob`]; the runner includes this file with
//! `#[path]`. No dependencies beyond `core`.

/// QEMU exit codes (semihosting `SYS_EXIT_EXTENDED`). QEMU itself exits with 1 when it cannot
/// start, and the host runner's time-out is its own failure.
pub mod exit {
    /// The run ended as planned: the firmware's pass ran and its results were logged; the
    /// runner logged every case from the first it was given.
    pub const OK: i32 = 0;
    /// The firmware: a blob, the frame or the pass returned an error (logged). Both: the
    /// semihosting command line is malformed.
    pub const ERROR: i32 = 2;
    /// A panic (logged).
    pub const PANIC: i32 = 3;
    /// A HardFault (any fault escalated to it).
    pub const HARD_FAULT: i32 = 4;
    /// Any other unexpected exception or interrupt.
    pub const EXCEPTION: i32 = 5;
}

/// A blob in flash or RAM, 16-byte aligned as the core's parsers want it (`include_bytes!`
/// gives no alignment of its own).
#[repr(C, align(16))]
pub struct Blob<T: ?Sized>(pub T);

impl Blob<[u8]> {
    /// The blob's bytes.
    pub fn bytes(&self) -> &[u8] {
        &self.0
    }
}
