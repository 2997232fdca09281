//! Panoramas: any PNG or JPEG to the model's `96 x 384` RGB band (a 4:1 band resized, a full
//! 2:1 equirectangular panorama cropped to the calibration's elevation band, then resized), and
//! the images of a folder, for a batch.

use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context, Result};
use image::{imageops, DynamicImage};
use o3n_core::TINY;

use crate::calib::CalibParams;

/// Aspect ratios are accepted within this relative tolerance (1%).
pub const ASPECT_TOLERANCE: f64 = 0.01;

/// A panorama converted to the model's input.
#[derive(Clone, Debug)]
pub struct Panorama {
    /// `96 x 384 x 3` RGB, row-major.
    pub rgb: Vec<u8>,
    /// How it was made, e.g. `2048 x 1024 equirectangular, rows 341..853 cropped, resized`.
    pub how: String,
}

/// Convert a decoded image to the model's band (the filter `o3n run --help` describes,
/// [`crate::cmd::run::AFTER_HELP`]); `source` names it in messages, `params` gives the band a
/// full 2:1 panorama is cropped to.
///
/// # Errors
/// An empty image, or one whose aspect is neither 4:1 nor 2:1 (within 1%).
pub fn from_image(img: DynamicImage, source: &str, params: &CalibParams) -> Result<Panorama> {
    let rgb = img.into_rgb8();
    let (w, h) = rgb.dimensions();
    let [th, tw] = TINY.image;
    let (tw, th) = (tw as u32, th as u32);
    ensure!(w > 0 && h > 0, "{source}: the image is empty");
    let aspect = f64::from(w) / f64::from(h);
    let near = |a: f64| (aspect / a - 1.0).abs() <= ASPECT_TOLERANCE;
    let [e_min, e_max] = params.band_deg;
    let (band, how) = if near(4.0) {
        (rgb, format!("{w} x {h} band"))
    } else if near(2.0) {
        let row =
            |e: f64| ((f64::from(h) * (90.0 - e) / 180.0).round().clamp(0.0, f64::from(h))) as u32;
        let (y0, y1) = (row(e_max), row(e_min));
        ensure!(
            y1 > y0,
            "{source}: {w} x {h} is too small to crop the band {e_min}..{e_max} degrees from; \
             give a larger panorama"
        );
        let crop = imageops::crop_imm(&rgb, 0, y0, w, y1 - y0).to_image();
        (crop, format!("{w} x {h} equirectangular, rows {y0}..{y1} ({e_min}..{e_max} deg)"))
    } else {
        bail!(
            "{source}: image is {w} x {h} (aspect {aspect:.2}:1), not a panorama band; o3n takes \
             an ERP band of aspect 4:1 (resized to {tw} x {th}) or a full 2:1 equirectangular \
             panorama (its {e_min}..{e_max} degree rows cropped, then resized)"
        )
    };
    if band.dimensions() == (tw, th) {
        let how = if how.ends_with("band") { how + ", used as is" } else { how };
        return Ok(Panorama { rgb: band.into_raw(), how });
    }
    let out = imageops::resize(&band, tw, th, imageops::FilterType::Triangle);
    Ok(Panorama { rgb: out.into_raw(), how: format!("{how}, resized to {tw} x {th}") })
}

/// Read a PNG or JPEG and convert it with [`from_image`].
///
/// # Errors
/// An unreadable or undecodable file, or a refused size.
pub fn load(path: &Path, params: &CalibParams) -> Result<Panorama> {
    // The format comes from the bytes, not the extension (a PNG named .jpg still reads).
    let what = || format!("cannot read image {} (PNG or JPEG expected)", path.display());
    let img = image::ImageReader::open(path)
        .and_then(image::ImageReader::with_guessed_format)
        .with_context(what)?
        .decode()
        .with_context(what)?;
    from_image(img, &path.display().to_string(), params)
}

/// The PNG and JPEG files of a folder, sorted by name.
///
/// # Errors
/// An unreadable folder, no image in it, or two images with the same stem (they would share
/// an output folder).
pub fn images_in(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot read folder {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.is_file()
                && p.extension().and_then(|e| e.to_str()).is_some_and(|e| {
                    ["png", "jpg", "jpeg"].contains(&e.to_ascii_lowercase().as_str())
                })
        })
        .collect();
    v.sort();
    ensure!(!v.is_empty(), "{}: holds no .png or .jpg image", dir.display());
    for (i, a) in v.iter().enumerate() {
        if let Some(b) = v[i + 1..].iter().find(|b| b.file_stem() == a.file_stem()) {
            bail!("{} and {} would both write {}; rename one", a.display(), b.display(), stem(a));
        }
    }
    Ok(v)
}

/// A file's stem as text (the output subfolder of a batch).
pub fn stem(p: &Path) -> String {
    p.file_stem().map_or_else(|| "image".to_string(), |s| s.to_string_lossy().into_owned())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn solid(w: u32, h: u32) -> DynamicImage {
        let mut img = image::RgbImage::new(w, h);
        for (x, y, p) in img.enumerate_pixels_mut() {
            // Rows carry their index so crops can be told apart.
            p.0 = [(y % 256) as u8, (x % 256) as u8, 7];
        }
        DynamicImage::ImageRgb8(img)
    }

    #[test]
    fn exact_size_passes_through_and_4_to_1_is_resized() {
        let d = CalibParams::default();
        let p = from_image(solid(384, 96), "x", &d).unwrap();
        assert_eq!(p.rgb, solid(384, 96).into_rgb8().into_raw());
        assert!(p.how.ends_with("used as is"), "{}", p.how);
        let p = from_image(solid(1536, 384), "x", &d).unwrap();
        assert_eq!(p.rgb.len(), TINY.image_bytes());
        assert!(p.how.contains("resized to 384 x 96"));
    }

    #[test]
    fn a_2_to_1_panorama_is_cropped_to_the_band() {
        let d = CalibParams::default();
        // 384 x 192: rows 192 * 60 / 180 = 64 .. 192 * 150 / 180 = 160, exactly 96 rows.
        let p = from_image(solid(384, 192), "x", &d).unwrap();
        assert!(p.how.contains("rows 64..160"), "{}", p.how);
        assert_eq!(&p.rgb[..3], &[64, 0, 7]);
        assert_eq!(p.rgb[TINY.image_bytes() - 3], 159);
    }

    #[test]
    fn other_aspects_are_refused_in_one_line() {
        let e = from_image(solid(10, 10), "pano.png", &CalibParams::default()).unwrap_err();
        let e = format!("{e:#}");
        assert!(e.starts_with("pano.png: image is 10 x 10 (aspect 1.00:1)"), "{e}");
        assert!(!e.contains('\n'));
    }
}
