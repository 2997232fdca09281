//! `Weights::parse` on fuzzed bytes: an error from `docs/FORMAT.md`'s list, never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use o3n_core::Weights;

fuzz_target!(|data: &[u8]| {
    o3n_fuzz::parse_both(data, |b| {
        let w = Weights::parse(b)?;
        // A parsed model's views have the preset's sizes.
        assert_eq!(w.model.enc[0][0].w.len(), 16 * 3 * 3 * 3);
        Ok(())
    });
});
