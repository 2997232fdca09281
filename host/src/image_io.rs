//! Reading panoramas: PNG or JPEG into the core's `H x W x 3` RGB bytes.

use std::path::Path;

use anyhow::{bail, Context, Result};

/// Read an image whose size must be exactly `[h, w]`, as RGB bytes (row-major).
///
/// # Errors
/// An unreadable or undecodable file, or another size (the message gives both sizes).
pub fn read_rgb_exact(path: &Path, hw: [usize; 2]) -> Result<Vec<u8>> {
    let img = image::open(path).with_context(|| format!("cannot read image {}", path.display()))?;
    let rgb = img.to_rgb8();
    let (w, h) = (rgb.width() as usize, rgb.height() as usize);
    if [h, w] != hw {
        bail!(
            "{}: image is {w} x {h}, the tiny preset needs {} x {} (W x H)",
            path.display(),
            hw[1],
            hw[0]
        );
    }
    Ok(rgb.into_raw())
}
