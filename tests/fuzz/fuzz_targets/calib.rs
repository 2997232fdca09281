//! `Calibration::parse` on fuzzed bytes: an error from `docs/FORMAT.md`'s list, never a panic;
//! every index of a calibration it accepts is inside its grid.
#![no_main]

use libfuzzer_sys::fuzz_target;
use o3n_core::{Calibration, TINY};

fuzz_target!(|data: &[u8]| {
    o3n_fuzz::parse_both(data, |b| {
        let c = Calibration::parse(b, &TINY)?;
        let [h, w] = TINY.image;
        assert!(c.cube_u.iter().chain(c.cyl_u).all(|&u| usize::from(u) < w));
        assert!(c.cube_v.iter().chain(c.cyl_v).all(|&v| usize::from(v) < h));
        assert!(c.cube_mask.iter().chain(c.cyl_mask).all(|&m| m <= 1));
        let cells = (TINY.cyl1[0] * TINY.cyl1[1]) as i16;
        assert!(c.p2c_l2_cell.iter().all(|&x| x == -1 || (0..cells).contains(&x)));
        Ok(())
    });
});
