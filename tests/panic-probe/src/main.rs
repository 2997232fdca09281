//! Links the firmware's inference path (the three parsers and `infer_int8_in_arena`) with a
//! panic handler that references an undefined symbol, so the link succeeds only when no panic
//! is reachable from it. The inputs are opaque to the optimiser (`black_box`), so nothing is
//! folded away.
#![no_std]
#![no_main]

use core::hint::black_box;
use core::panic::PanicInfo;

extern "C" {
    /// Never defined: a reachable panic makes the link fail on it.
    fn o3n_core_reached_a_panic() -> !;
}

#[panic_handler]
fn panic(_: &PanicInfo) -> ! {
    // SAFETY: never runs; the symbol is undefined on purpose (see the crate's doc).
    unsafe { o3n_core_reached_a_panic() }
}

static BLOBS: [u8; 4096] = [0; 4096];

fn run(weights: &[u8], cal: &[u8], vocab: &[u8], arena: &mut [u8]) -> u8 {
    use o3n_core::qpipeline::{frame_slot, infer_int8_in_arena};
    let Ok(w) = o3n_core::qweights::QWeights::parse(weights) else { return 1 };
    let Ok(c) = o3n_core::Calibration::parse(cal, &o3n_core::TINY) else { return 2 };
    let Ok(v) = o3n_core::Vocab::parse(vocab, &o3n_core::TINY) else { return 3 };
    if let Ok(frame) = frame_slot(&v, arena) {
        frame.fill(black_box(0));
    }
    match infer_int8_in_arena(&w, &c, &v, arena, &mut ()) {
        Ok((_, labels)) => labels.first().copied().unwrap_or(0),
        Err(_) => 4,
    }
}

/// The entry point (the probe is linked, never run: the arena's size does not matter).
#[no_mangle]
pub extern "C" fn _start() -> ! {
    let blobs: &[u8] = black_box(&BLOBS[..]);
    let mut arena = [0u8; 64];
    black_box(run(blobs, blobs, blobs, black_box(&mut arena[..])));
    loop {}
}
