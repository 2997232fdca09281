//! Pictures and point clouds of a run: the bird's-eye map (`bev.png`), the voxel centres
//! projected onto the panorama (`overlay.png`) and the coloured voxel centres (`occupancy.ply`).
//!
//! Colours are the paper's QuadOcc colours for the six QuadOcc names, a fixed palette for
//! every other vocabulary entry (in vocabulary order), grey for occupied voxels no entry names
//! (254). Text is drawn with the public-domain 8 x 8 bitmap font of the `font8x8` crate (no
//! font files, no rasteriser).
//!
//! Labels are the core's: `64 x 64 x 8` u8, flat `(ix * 64 + iy) * 8 + iz` (x forward, y left,
//! z up), vocabulary ids, 254 occupied and unnamed, 255 empty.

use std::fmt::Write as _;

use image::{imageops, Rgb, RgbImage};
use o3n_core::merge::{EMPTY, UNNAMED};
use o3n_core::TINY;

use crate::calib::{self, CalibParams};

/// The QuadOcc classes (ids 1 to 6) and the paper's colours for them.
pub const QUADOCC: [(&str, [u8; 3]); 6] = [
    ("vehicle", [100, 150, 245]),
    ("person", [255, 30, 30]),
    ("road", [255, 0, 255]),
    ("building", [255, 200, 0]),
    ("vegetation", [0, 175, 0]),
    ("terrain", [150, 240, 80]),
];

/// Colours of the vocabulary entries that are not QuadOcc names, taken in vocabulary order
/// (16: a vocabulary has at most 16 entries). Chosen to stay apart from the QuadOcc colours,
/// the unnamed grey and the dark background.
pub const NOVEL_PALETTE: [[u8; 3]; 16] = [
    [0, 230, 230],
    [255, 140, 0],
    [150, 60, 220],
    [0, 128, 128],
    [255, 120, 190],
    [140, 80, 30],
    [128, 128, 0],
    [40, 40, 170],
    [250, 150, 120],
    [255, 255, 170],
    [0, 90, 40],
    [200, 170, 255],
    [120, 0, 40],
    [80, 200, 255],
    [255, 255, 255],
    [190, 120, 0],
];

/// Colour of occupied voxels no vocabulary entry names (label 254).
pub const UNNAMED_RGB: [u8; 3] = [140, 140, 140];
/// Background of the bird's-eye map (columns with no occupied voxel).
pub const EMPTY_RGB: [u8; 3] = [24, 24, 28];

const TEXT_RGB: [u8; 3] = [235, 235, 235];
const PANEL_RGB: [u8; 3] = [12, 12, 14];

/// The colour and name of every label a run can produce.
#[derive(Clone, Debug)]
pub struct Palette {
    names: Vec<String>,
    colours: Vec<[u8; 3]>,
}

impl Palette {
    /// The palette of a vocabulary with these entry names (in vocabulary order).
    pub fn new<S: AsRef<str>>(names: &[S]) -> Self {
        let mut novel = 0;
        let colours = names
            .iter()
            .map(|n| match QUADOCC.iter().find(|(q, _)| *q == n.as_ref()) {
                Some(&(_, c)) => c,
                None => {
                    let c = NOVEL_PALETTE[novel % NOVEL_PALETTE.len()];
                    novel += 1;
                    c
                }
            })
            .collect();
        Palette { names: names.iter().map(|n| n.as_ref().to_string()).collect(), colours }
    }

    /// Number of vocabulary entries.
    pub fn len(&self) -> usize {
        self.names.len()
    }

    /// True for an empty vocabulary (never for a parsed one).
    pub fn is_empty(&self) -> bool {
        self.names.is_empty()
    }

    /// Colour of label `l` (an entry, 254 unnamed, 255 empty).
    pub fn colour(&self, l: u8) -> [u8; 3] {
        match l {
            EMPTY => EMPTY_RGB,
            _ => self.colours.get(usize::from(l)).copied().unwrap_or(UNNAMED_RGB),
        }
    }

    /// Name of label `l`: the entry's name, `unnamed` (254) or `empty` (255).
    pub fn name(&self, l: u8) -> &str {
        match l {
            EMPTY => "empty",
            _ => self.names.get(usize::from(l)).map_or("unnamed", String::as_str),
        }
    }

    /// The labels to show in a legend: every entry, then 254.
    fn legend_labels(&self) -> impl Iterator<Item = u8> + '_ {
        (0..self.names.len() as u8).chain([UNNAMED])
    }
}

/// Voxels per label (index = label value).
pub fn counts(labels: &[u8]) -> [usize; 256] {
    let mut c = [0usize; 256];
    for &l in labels {
        c[usize::from(l)] += 1;
    }
    c
}

fn put(img: &mut RgbImage, x: i64, y: i64, c: [u8; 3]) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, Rgb(c));
    }
}

fn fill(img: &mut RgbImage, x: i64, y: i64, w: i64, h: i64, c: [u8; 3]) {
    for yy in y..y + h {
        for xx in x..x + w {
            put(img, xx, yy, c);
        }
    }
}

/// Width in pixels of `s` drawn at `scale`.
fn text_width(s: &str, scale: i64) -> i64 {
    s.chars().count() as i64 * 8 * scale
}

/// Draw `s` with its top-left corner at `(x, y)`, each font pixel a `scale x scale` square.
/// Characters outside ASCII are drawn as `?`.
fn text(img: &mut RgbImage, x: i64, y: i64, s: &str, scale: i64, c: [u8; 3]) {
    for (k, ch) in s.chars().enumerate() {
        let code = if ch.is_ascii() { ch as usize } else { usize::from(b'?') };
        let glyph = font8x8::legacy::BASIC_LEGACY[code];
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..8 {
                // Bit 0 is the leftmost pixel.
                if bits & (1 << col) != 0 {
                    let px = x + (k as i64 * 8 + col) * scale;
                    fill(img, px, y + row as i64 * scale, scale, scale, c);
                }
            }
        }
    }
}

/// Pixels per voxel in the bird's-eye map.
pub const BEV_SCALE: u32 = 8;

/// The bird's-eye map: for every `(x, y)` column the colour of its highest occupied voxel,
/// forward (+X) up and left (+Y) left, `BEV_SCALE` pixels per voxel, grid lines every 8
/// voxels (3.2 m), the robot at the centre as an arrow pointing forward, and a legend with the
/// voxel count of each label.
///
/// # Shapes
/// `labels`: `64 x 64 x 8`.
pub fn bev(labels: &[u8], palette: &Palette) -> RgbImage {
    bev_titled(labels, palette, "bird's-eye view: highest occupied voxel per column")
}

/// [`bev`] with another title (the demo's ground-truth map).
///
/// # Shapes
/// `labels`: `64 x 64 x 8`.
pub fn bev_titled(labels: &[u8], palette: &Palette, title: &str) -> RgbImage {
    let [gx, gy, gz] = TINY.grid;
    let s = i64::from(BEV_SCALE);
    let map = gx as i64 * s;
    let pad = 12i64;
    let top = 28i64;
    let n = counts(labels);
    let rows: Vec<String> = palette
        .legend_labels()
        .map(|l| format!("{} {}", palette.name(l), n[usize::from(l)]))
        .chain([format!("empty {}", n[usize::from(EMPTY)])])
        .collect();
    let legend_w = rows.iter().map(|r| text_width(r, 2)).max().unwrap_or(0) + 28;
    let w = pad + map + 2 * pad + legend_w.max(text_width("voxels per class", 1)) + pad;
    let h = top + map + 36;
    let mut img = RgbImage::from_pixel(w as u32, h as u32, Rgb(PANEL_RGB));
    text(&mut img, pad, 8, title, 1, TEXT_RGB);

    for ix in 0..gx {
        for iy in 0..gy {
            let col = &labels[(ix * gy + iy) * gz..(ix * gy + iy + 1) * gz];
            let c =
                col.iter().rev().find(|&&l| l != EMPTY).map_or(EMPTY_RGB, |&l| palette.colour(l));
            // Forward (+x) up: row 0 is the largest x; left (+y) left: column 0 the largest y.
            let (px, py) = (pad + (gy - 1 - iy) as i64 * s, top + (gx - 1 - ix) as i64 * s);
            fill(&mut img, px, py, s, s, c);
        }
    }
    // Grid lines every 3.2 m, drawn only over empty columns so no class colour changes.
    let line = [60, 60, 68];
    for k in (0..=gx as i64).step_by(8) {
        for t in 0..map {
            for (x, y) in [(pad + k * s, top + t), (pad + t, top + k * s)] {
                let (x, y) = (x.min(pad + map - 1), y.min(top + map - 1));
                if img.get_pixel(x as u32, y as u32).0 == EMPTY_RGB {
                    put(&mut img, x, y, line);
                }
            }
        }
    }
    // The robot: an arrow at the grid centre pointing forward (up).
    let (cx, cy) = (pad + map / 2, top + map / 2);
    for dy in 0..14i64 {
        let half = dy / 2;
        for dx in -half..=half {
            put(&mut img, cx + dx, cy - 7 + dy, [255, 255, 255]);
        }
    }
    text(&mut img, pad, top + map + 8, "forward (+X) up, left (+Y) left", 1, TEXT_RGB);
    text(&mut img, pad, top + map + 20, "25.6 m x 25.6 m, 0.4 m voxels, grid 3.2 m", 1, TEXT_RGB);

    let lx = pad + map + 2 * pad;
    text(&mut img, lx, top, "voxels per class", 1, TEXT_RGB);
    let labels_shown: Vec<u8> = palette.legend_labels().chain([EMPTY]).collect();
    for (i, (l, row)) in labels_shown.iter().zip(&rows).enumerate() {
        let y = top + 16 + i as i64 * 22;
        fill(&mut img, lx, y, 16, 16, palette.colour(*l));
        if *l == EMPTY {
            // The background colour needs an outline to be seen.
            for t in 0..16 {
                for (x, yy) in [(lx + t, y), (lx + t, y + 15), (lx, y + t), (lx + 15, y + t)] {
                    put(&mut img, x, yy, [90, 90, 90]);
                }
            }
        }
        text(&mut img, lx + 24, y, row, 2, TEXT_RGB);
    }
    img
}

/// Pixels of the panorama per input pixel in the overlay.
pub const OVERLAY_SCALE: u32 = 3;

/// `c` over the pixel at `(x, y)` with opacity `a`.
fn blend(img: &mut RgbImage, x: i64, y: i64, c: [u8; 3], a: f32) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        let p = img.get_pixel_mut(x as u32, y as u32);
        for (d, s) in p.0.iter_mut().zip(c) {
            *d = (f32::from(*d) * (1.0 - a) + f32::from(s) * a).round() as u8;
        }
    }
}

/// The projection figure: the panorama on top, and below it the same panorama, dimmed, with
/// the occupied voxel centres projected onto it (the calibration's projection, SPEC section 2,
/// in continuous coordinates), each a translucent disc in its class colour whose radius
/// shrinks with the distance to the camera, drawn far to near so nearer voxels cover farther
/// ones; `OVERLAY_SCALE` times the input's size, with a legend. Voxels out of the
/// calibration's view are not drawn.
///
/// # Shapes
/// `image`: the model's input, `96 x 384 x 3` RGB; `labels`: `64 x 64 x 8`.
pub fn overlay(image: &[u8], labels: &[u8], palette: &Palette, params: &CalibParams) -> RgbImage {
    let [h, w] = TINY.image;
    let k = OVERLAY_SCALE;
    let src = RgbImage::from_raw(w as u32, h as u32, image.to_vec())
        .unwrap_or_else(|| RgbImage::new(w as u32, h as u32));
    let plain = imageops::resize(&src, w as u32 * k, h as u32 * k, imageops::Nearest);
    let mut pano = plain.clone();
    for p in pano.pixels_mut() {
        p.0 = p.0.map(|c| (f32::from(c) * 0.55) as u8);
    }
    let r = params.rotation();
    let [gx, gy, gz] = TINY.grid;
    let mut dots = Vec::new();
    for ix in 0..gx {
        for iy in 0..gy {
            for iz in 0..gz {
                let l = labels[(ix * gy + iy) * gz + iz];
                if l == EMPTY {
                    continue;
                }
                let p = calib::grid_centre(params, [ix, iy, iz]);
                if let Some([u, v]) = calib::project_point(params, &r, p) {
                    let q = calib::camera_point(params, &r, p);
                    let d = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt();
                    dots.push((d, u, v, palette.colour(l)));
                }
            }
        }
    }
    dots.sort_by(|a, b| b.0.total_cmp(&a.0));
    let (pw, ph, ks) = (i64::from(pano.width()), i64::from(pano.height()), f64::from(k));
    for &(d, u, v, c) in &dots {
        let rad = (10.0 / d.max(0.1)).clamp(1.0, 4.0);
        let (cx, cy) = (u * ks, v * ks);
        let ri = rad.ceil() as i64;
        for dy in -ri..=ri {
            for dx in -ri..=ri {
                let (fx, fy) = (dx as f64, dy as f64);
                let y = (cy + fy).floor() as i64;
                if fx * fx + fy * fy <= rad * rad && (0..ph).contains(&y) {
                    // The panorama wraps: a disc at the seam continues on the other side.
                    let x = ((cx + fx).floor() as i64).rem_euclid(pw);
                    blend(&mut pano, x, y, c, 0.8);
                }
            }
        }
    }

    // Layout: caption, panorama, caption, projection, legend rows.
    let pad = 10i64;
    let items: Vec<(u8, &str)> = palette.legend_labels().map(|l| (l, palette.name(l))).collect();
    let mut lines: Vec<Vec<(u8, &str)>> = vec![Vec::new()];
    let mut x = pad;
    for &(l, name) in &items {
        let iw = 22 + text_width(name, 2) + 18;
        if x + iw > pw && x > pad {
            lines.push(Vec::new());
            x = pad;
        }
        x += iw;
        if let Some(last) = lines.last_mut() {
            last.push((l, name));
        }
    }
    let cap = 18i64;
    let legend_h = 10 + lines.len() as i64 * 24;
    let total_h = 2 * (cap + ph) + legend_h;
    let mut img = RgbImage::from_pixel(pano.width(), total_h as u32, Rgb(PANEL_RGB));
    text(&mut img, pad, 5, "input panorama (the model's 384 x 96 band)", 1, TEXT_RGB);
    imageops::replace(&mut img, &plain, 0, cap);
    let [e0, e1] = params.band_deg;
    let caption = format!(
        "occupied voxel centres projected onto it (band {e0}..{e1} deg, field of view {} deg; \
         forward at the centre)",
        params.fov_deg
    );
    text(&mut img, pad, cap + ph + 5, &caption, 1, TEXT_RGB);
    imageops::replace(&mut img, &pano, 0, 2 * cap + ph);
    let mut y = 2 * (cap + ph) + 6;
    for line in &lines {
        let mut x = pad;
        for &(l, name) in line {
            fill(&mut img, x, y, 16, 16, palette.colour(l));
            text(&mut img, x + 22, y, name, 2, TEXT_RGB);
            x += 22 + text_width(name, 2) + 18;
        }
        y += 24;
    }
    img
}

/// Write `img` as a PNG, compressed hard (the pictures are small flat-coloured maps).
///
/// # Errors
/// The file cannot be created or written.
pub fn save_png(img: &RgbImage, path: &std::path::Path) -> anyhow::Result<()> {
    use anyhow::Context as _;
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    let file =
        std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    let enc = PngEncoder::new_with_quality(
        std::io::BufWriter::new(file),
        CompressionType::Best,
        FilterType::Adaptive,
    );
    img.write_with_encoder(enc).with_context(|| format!("cannot write {}", path.display()))
}

/// The occupied voxels as an ASCII PLY point cloud: one vertex per occupied voxel centre in the
/// voxel frame (metres; X forward, Y left, Z up), its class colour, and its label
/// (a `uchar label` property: vocabulary id or 254). The header's comments name every label.
/// MeshLab and CloudCompare open it as a coloured point cloud.
///
/// # Shapes
/// `labels`: `64 x 64 x 8`.
pub fn ply(labels: &[u8], palette: &Palette, params: &CalibParams) -> String {
    let [gx, gy, gz] = TINY.grid;
    let n = labels.iter().filter(|&&l| l != EMPTY).count();
    let mut s = String::with_capacity(64 + n * 32);
    s.push_str("ply\nformat ascii 1.0\n");
    s.push_str("comment o3n occupancy: occupied voxel centres, voxel frame (m): X forward, Y left, Z up; 0.4 m voxels\n");
    for l in palette.legend_labels() {
        let _ = writeln!(s, "comment label {l} {}", palette.name(l));
    }
    let _ = writeln!(s, "element vertex {n}");
    for p in ["float x", "float y", "float z", "uchar red", "uchar green", "uchar blue"] {
        let _ = writeln!(s, "property {p}");
    }
    s.push_str("property uchar label\nend_header\n");
    for ix in 0..gx {
        for iy in 0..gy {
            for iz in 0..gz {
                let l = labels[(ix * gy + iy) * gz + iz];
                if l == EMPTY {
                    continue;
                }
                let [x, y, z] = calib::grid_centre(params, [ix, iy, iz]);
                let [r, g, b] = palette.colour(l);
                let _ = writeln!(s, "{x:.3} {y:.3} {z:.3} {r} {g} {b} {l}");
            }
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names() -> Vec<&'static str> {
        vec!["vehicle", "person", "box", "road", "dog"]
    }

    /// Labels with one column of `l` (bottom to `top`) at `(ix, iy)`, the rest empty.
    fn one_column(ix: usize, iy: usize, top: usize, l: u8) -> Vec<u8> {
        let mut labels = vec![EMPTY; TINY.grid_voxels()];
        for iz in 0..=top {
            labels[(ix * 64 + iy) * 8 + iz] = if iz == top { l } else { UNNAMED };
        }
        labels
    }

    #[test]
    fn palette_uses_the_paper_colours_then_the_novel_palette() {
        let p = Palette::new(&names());
        assert_eq!(p.colour(0), [100, 150, 245]);
        assert_eq!(p.colour(1), [255, 30, 30]);
        assert_eq!(p.colour(2), NOVEL_PALETTE[0]);
        assert_eq!(p.colour(3), [255, 0, 255]);
        assert_eq!(p.colour(4), NOVEL_PALETTE[1]);
        assert_eq!((p.colour(UNNAMED), p.colour(EMPTY)), (UNNAMED_RGB, EMPTY_RGB));
        assert_eq!((p.name(2), p.name(UNNAMED), p.name(EMPTY)), ("box", "unnamed", "empty"));
        let all: Vec<[u8; 3]> = QUADOCC
            .iter()
            .map(|q| q.1)
            .chain(NOVEL_PALETTE)
            .chain([UNNAMED_RGB, EMPTY_RGB])
            .collect();
        for (i, a) in all.iter().enumerate() {
            assert!(all[i + 1..].iter().all(|b| b != a), "colour {a:?} appears twice");
        }
    }

    #[test]
    fn bev_puts_forward_up_and_left_left_with_the_top_voxel_colour() {
        let p = Palette::new(&names());
        // x = 63 (farthest forward), y = 63 (farthest left): the top-left cell of the map.
        let img = bev(&one_column(63, 63, 5, 1), &p);
        let (pad, top, s) = (12, 28, BEV_SCALE);
        assert_eq!(img.get_pixel(pad + 3, top + 3).0, [255, 30, 30]);
        // x = 0, y = 0 (behind, right): the bottom-right cell.
        let img = bev(&one_column(0, 0, 2, 3), &p);
        assert_eq!(img.get_pixel(pad + 63 * s + 3, top + 63 * s + 3).0, [255, 0, 255]);
        assert_eq!(img.get_pixel(pad + 3, top + 3).0, EMPTY_RGB);
    }

    #[test]
    fn overlay_draws_a_voxel_ahead_at_the_centre_column() {
        let p = Palette::new(&names());
        let params = CalibParams::default();
        // Voxel (40, 31/32 boundary ...): take ix = 40, iy = 31 (y = -0.2 m, just right of
        // forward), iz = 2 (z = -0.2 m): slightly right of the centre column, below the horizon.
        let labels = one_column(40, 31, 2, 0);
        let image = vec![0u8; TINY.image_bytes()];
        let img = overlay(&image, &labels, &p, &params);
        let r = params.rotation();
        let [u, v] =
            calib::project_point(&params, &r, calib::grid_centre(&params, [40, 31, 2])).unwrap();
        assert!((u - 192.0).abs() < 5.0, "u {u}");
        // The projection panel starts below the caption, the panorama and a second caption.
        let (x, y) = ((u * 3.0) as u32, (v * 3.0) as u32 + 18 + 288 + 18);
        // A disc of opacity 0.8 over black: 0.8 of the class colour.
        assert_eq!(img.get_pixel(x, y).0, [80, 120, 196]);
        assert!(img.height() > 2 * 288);
    }

    #[test]
    fn ply_lists_each_occupied_voxel_with_its_colour() {
        let p = Palette::new(&names());
        let s = ply(&one_column(0, 0, 1, 4), &p, &CalibParams::default());
        assert!(s.starts_with("ply\nformat ascii 1.0\n"));
        assert!(s.contains("element vertex 2\n"));
        let body: Vec<&str> = s.split("end_header\n").nth(1).unwrap().lines().collect();
        assert_eq!(
            body,
            ["-12.600 -12.600 -1.000 140 140 140 254", "-12.600 -12.600 -0.600 255 140 0 4"]
        );
    }
}
