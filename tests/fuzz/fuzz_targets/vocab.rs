//! `Vocab::parse` on fuzzed bytes: an error from `docs/FORMAT.md`'s list, never a panic; a
//! vocabulary it accepts keeps the documented invariants.
#![no_main]

use libfuzzer_sys::fuzz_target;
use o3n_core::{Role, Vocab, TINY};

fuzz_target!(|data: &[u8]| {
    o3n_fuzz::parse_both(data, |b| {
        let v = Vocab::parse(b, &TINY)?;
        let nc = v.len();
        assert!((1..=TINY.max_vocab).contains(&nc));
        assert_eq!(v.m.len(), nc * TINY.dist_hidden);
        assert_eq!(v.guidance.len(), nc * TINY.d_o);
        assert!(v.m.iter().chain(v.guidance).all(|x| x.is_finite()));
        let mut seen = [false; 4];
        for i in 0..nc {
            let name = v.name(i);
            assert!(!name.is_empty() && name.len() < 32, "entry {i}: {name:?}");
            if let Role::Base(k) = v.role(i) {
                assert!((1..=3).contains(&k) && !seen[usize::from(k)]);
                seen[usize::from(k)] = true;
                assert_eq!(v.base_entry(k), Some(i));
            }
        }
        Ok(())
    });
});
