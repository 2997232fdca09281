//! `QWeights::parse` on fuzzed bytes: an error from `docs/FORMAT.md`'s list, never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use o3n_core::qweights::QWeights;

fuzz_target!(|data: &[u8]| {
    o3n_fuzz::parse_both(data, |b| {
        let w = QWeights::parse(b)?;
        // A parsed model's views have the preset's sizes and its scales are usable.
        assert_eq!(w.model.enc[0][0].w.len(), 16 * 3 * 3 * 3);
        assert_eq!(w.q.scale.len(), usize::from(o3n_core::qtensor::COUNT));
        assert!(w.q.scale.iter().all(|s| s.is_finite() && *s > 0.0));
        Ok(())
    });
});
