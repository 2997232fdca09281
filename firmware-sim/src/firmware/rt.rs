//! The runtime pieces of a thumb binary here, shared by the product firmware (`mod rt`) and the
//! malformed-corpus runner (`#[path]` include): the board's name, the fault and default
//! handlers, and the panic handler. Each ends the QEMU run at once with an exit code that
//! names it (`super::exit`, which both parents bring into scope), never loops.

use cortex_m_rt::exception;

/// The board this build is for (the build scripts set the `board_*` cfg from the target).
#[cfg(board_an500)]
pub const BOARD: &str = "mps2-an500 (Cortex-M7)";
/// The board this build is for (the build scripts set the `board_*` cfg from the target).
#[cfg(board_an547)]
pub const BOARD: &str = "mps3-an547 (Cortex-M55)";

/// The fault handler. cortex-m-rt wants a handler named `HardFault` to be an `unsafe fn`, but
/// one of the configurable `UsageFault` may be safe, so this is it and memory/common.x points
/// the HardFault vector here too. UsageFault, BusFault and MemManage are disabled after reset,
/// so each escalates to HardFault and ends here as well.
#[exception]
fn UsageFault() -> ! {
    semihosting::process::exit(super::exit::HARD_FAULT)
}

/// Any other exception or interrupt (neither binary enables any, or issues an `svc`):
/// memory/common.x makes this the default handler.
#[exception]
fn SVCall() -> ! {
    semihosting::process::exit(super::exit::EXCEPTION)
}

#[panic_handler]
fn panic(info: &core::panic::PanicInfo<'_>) -> ! {
    defmt::error!("panic: {}", defmt::Display2Format(info));
    semihosting::process::exit(super::exit::PANIC)
}
