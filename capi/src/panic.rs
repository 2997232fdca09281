//! The panic handler of bare-metal links: a staticlib for a `none` target must bring one, and
//! a C program cannot. No panic is reachable from the C entry points: `tests/panic-sites.sh`
//! links them with the `panic-probe` handler, which calls a symbol defined nowhere, and that
//! link succeeds.

/// Feature `panic-handler`: should a panic be reached anyway (a bug), the core spins here
/// rather than return wrong results, until a watchdog resets the part.
#[cfg(not(feature = "panic-probe"))]
#[panic_handler]
fn panic(_: &core::panic::PanicInfo<'_>) -> ! {
    loop {
        core::hint::spin_loop();
    }
}

/// Feature `panic-probe` (tests/panic-probe only): the link fails while any panic is
/// reachable.
#[cfg(feature = "panic-probe")]
#[panic_handler]
fn panic(_: &core::panic::PanicInfo<'_>) -> ! {
    extern "C" {
        /// Never defined: a reachable panic makes the link fail on it.
        fn o3n_core_reached_a_panic() -> !;
    }
    // SAFETY: never runs where the probe links; the symbol is undefined on purpose.
    unsafe { o3n_core_reached_a_panic() }
}
