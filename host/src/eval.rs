//! Scoring against ground truth, as `o3n eval` and `o3n demo` count it: predictions mapped to
//! QuadOcc ids by their vocabulary names ([`quadocc_map`]), true and false positives and false
//! negatives per class ([`Confusion`]: IoU, mIoU over all, novel and base classes, geometry),
//! per 45-degree azimuth sector ([`sectors`]); the data folder's frames and their ground truth;
//! a whole folder through an [`Engine`](crate::model::Engine) ([`evaluate`]) and the paper's
//! tables ([`tables`]).

use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context, Result};
use o3n_core::merge::{EMPTY, UNNAMED};
use o3n_core::TINY;

use crate::calib::{self, CalibParams};
use crate::console::{progress, thousands};
use crate::model::{Blobs, NovelScore};
use crate::panorama;

/// The QuadOcc classes, ids 1 to 6.
pub const CLASSES: [&str; 6] = ["vehicle", "person", "road", "building", "vegetation", "terrain"];
/// Novel classes (ids), in the paper's table order.
pub const NOVEL: [usize; 3] = [1, 3, 4];
/// Base classes (ids), in the paper's table order.
pub const BASE: [usize; 3] = [2, 5, 6];
/// The id of a prediction that is occupied but no QuadOcc class.
pub const OTHER: u8 = 7;
/// Ground truth that is not scored.
pub const IGNORED: u8 = 255;

/// Prediction label -> QuadOcc id, for a vocabulary with these names.
pub fn quadocc_map<S: AsRef<str>>(names: &[S]) -> [u8; 256] {
    let mut m = [OTHER; 256];
    m[usize::from(EMPTY)] = 0;
    m[usize::from(UNNAMED)] = OTHER;
    for (i, n) in names.iter().enumerate().take(254) {
        if let Some(k) = CLASSES.iter().position(|c| *c == n.as_ref()) {
            m[i] = k as u8 + 1;
        }
    }
    m
}

/// True and false positives and false negatives per QuadOcc id (index 1 to 6), and for the
/// geometry (occupied vs empty).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Confusion {
    /// True positives per id.
    pub tp: [u64; 7],
    /// False positives per id.
    pub fp: [u64; 7],
    /// False negatives per id.
    pub fn_: [u64; 7],
    /// Geometry: true positives, false positives, false negatives (occupied is positive).
    pub geo: [u64; 3],
    /// Voxels scored.
    pub scored: u64,
}

impl Confusion {
    /// Count one voxel: ground truth `gt` (0 to 6; 255 is skipped), prediction `pred` (0 to 7).
    pub fn add(&mut self, gt: u8, pred: u8) {
        if gt == IGNORED {
            return;
        }
        self.scored += 1;
        let (g, p) = (usize::from(gt), usize::from(pred));
        if g == p && (1..=6).contains(&g) {
            self.tp[g] += 1;
        } else {
            if (1..=6).contains(&g) {
                self.fn_[g] += 1;
            }
            if (1..=6).contains(&p) {
                self.fp[p] += 1;
            }
        }
        match (gt != 0, pred != 0) {
            (true, true) => self.geo[0] += 1,
            (false, true) => self.geo[1] += 1,
            (true, false) => self.geo[2] += 1,
            (false, false) => {}
        }
    }

    /// IoU of id `c` in percent, `None` when it has no TP + FP + FN.
    pub fn iou(&self, c: usize) -> Option<f64> {
        ratio(self.tp[c], self.tp[c] + self.fp[c] + self.fn_[c])
    }

    /// Geometry IoU in percent.
    pub fn geometry_iou(&self) -> Option<f64> {
        ratio(self.geo[0], self.geo.iter().sum())
    }

    /// Mean IoU over `ids` (those with an IoU), `None` when none has one.
    pub fn miou(&self, ids: &[usize]) -> Option<f64> {
        let v: Vec<f64> = ids.iter().filter_map(|&c| self.iou(c)).collect();
        (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
    }

    /// mIoU over the six classes.
    pub fn miou_all(&self) -> Option<f64> {
        self.miou(&[1, 2, 3, 4, 5, 6])
    }

    /// Count a frame: its ground truth (QuadOcc ids, 255 ignored) against its predicted
    /// labels (vocabulary ids, 254, 255) through `map` ([`quadocc_map`]).
    ///
    /// # Shapes
    /// `gt` and `labels`: `64 x 64 x 8`.
    pub fn add_frame(&mut self, gt: &[u8], labels: &[u8], map: &[u8; 256]) {
        for (&g, &l) in gt.iter().zip(labels) {
            self.add(g, map[usize::from(l)]);
        }
    }
}

fn ratio(a: u64, b: u64) -> Option<f64> {
    (b > 0).then(|| 100.0 * a as f64 / b as f64)
}

/// A percentage with two decimals, `-` for none.
pub fn pct(x: Option<f64>) -> String {
    x.map_or_else(|| "-".to_string(), |v| format!("{v:.2}"))
}

/// The 45-degree sector (0 to 7, centred on 45k degrees, counter-clockwise from +X) of every
/// voxel of the output grid, by the azimuth of its centre.
pub fn sectors() -> Vec<u8> {
    let p = CalibParams::default();
    let [gx, gy, gz] = TINY.grid;
    let mut s = Vec::with_capacity(TINY.grid_voxels());
    for ix in 0..gx {
        for iy in 0..gy {
            let [x, y, _] = calib::grid_centre(&p, [ix, iy, 0]);
            let az = y.atan2(x).to_degrees();
            let k = ((az + 22.5) / 45.0).floor().rem_euclid(8.0) as u8;
            s.extend(std::iter::repeat_n(k, gz));
        }
    }
    s
}

/// Names of the sectors, by index.
pub const SECTOR_NAMES: [&str; 8] =
    ["front", "front-left", "left", "back-left", "back", "back-right", "right", "front-right"];

/// Read a ground-truth `labels.npy`: `64 x 64 x 8` u8, C order, ids 0 to 6 or 255.
///
/// # Errors
/// An unreadable file, another shape or dtype, Fortran order, an id outside the set.
pub fn read_ground_truth(path: &Path) -> Result<Vec<u8>> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    parse_ground_truth(&bytes, &path.display().to_string())
}

/// [`read_ground_truth`] of the bytes of a `labels.npy`; `source` names it in messages.
///
/// # Errors
/// As [`read_ground_truth`].
pub fn parse_ground_truth(bytes: &[u8], source: &str) -> Result<Vec<u8>> {
    let npy = npyz::NpyFile::new(bytes).with_context(|| format!("{source}: not an .npy file"))?;
    let shape: Vec<usize> = npy.shape().iter().map(|&d| d as usize).collect();
    ensure!(shape == TINY.grid, "{source}: shape {shape:?}; ground truth must be 64 x 64 x 8");
    let descr = npy.dtype().descr();
    ensure!(
        descr.trim_matches('\'') == "|u1",
        "{source}: dtype {descr}; ground truth must be uint8 QuadOcc ids"
    );
    ensure!(
        !matches!(npy.order(), npyz::Order::Fortran),
        "{source}: Fortran order; write it in C order"
    );
    let v = npy.into_vec::<u8>().with_context(|| format!("cannot read {source}"))?;
    if let Some(&bad) = v.iter().find(|&&x| x > 6 && x != IGNORED) {
        bail!("{source}: id {bad}; ground truth ids are 0 to 6 and 255 (ignored)");
    }
    Ok(v)
}

/// The frames of a data folder: (name, image, ground truth), sorted by name.
///
/// # Errors
/// An unreadable folder, no frame, a frame without its two files.
pub fn frames(data: &Path) -> Result<Vec<(String, PathBuf, PathBuf)>> {
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(data)
        .with_context(|| format!("cannot read data folder {}", data.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.is_dir() && !p.file_name().is_some_and(|n| n.to_string_lossy().starts_with('.'))
        })
        .collect();
    dirs.sort();
    ensure!(
        !dirs.is_empty(),
        "{}: no frame folders (expected {}/<frame>/image.png and labels.npy)",
        data.display(),
        data.display()
    );
    let mut out = Vec::new();
    for d in dirs {
        let image = ["image.png", "image.jpg", "image.jpeg"]
            .iter()
            .map(|n| d.join(n))
            .find(|p| p.is_file())
            .with_context(|| {
                format!("{}: no image.png (each frame holds image.png and labels.npy)", d.display())
            })?;
        let gt = d.join("labels.npy");
        ensure!(
            gt.is_file(),
            "{}: no labels.npy (each frame holds image.png and labels.npy)",
            d.display()
        );
        let name = d.file_name().map_or_else(String::new, |n| n.to_string_lossy().into_owned());
        out.push((name, image, gt));
    }
    Ok(out)
}

/// The scores of a whole data folder.
#[derive(Clone, Debug, Default)]
pub struct Evaluation {
    /// Frames scored.
    pub frames: usize,
    /// Every scored voxel.
    pub all: Confusion,
    /// Per sector (empty without `--sectors`).
    pub sectors: Vec<Confusion>,
    /// Ground-truth voxels left out: 255, or out of view with `--fov`.
    pub left_out: u64,
}

/// Run the model over `data` and score it (a progress bar on stderr); `fov`, when given, is
/// the field of view of `blobs`' calibration: the columns outside it are blanked and only the
/// voxels in view scored; `novel` is how unknown voxels get their novel entry.
///
/// # Errors
/// A data folder without frames, a frame without its image or ground truth, a malformed
/// ground truth, a refused image, a failing pass.
pub fn evaluate(
    blobs: &Blobs,
    data: &Path,
    fov: Option<f64>,
    with_sectors: bool,
    novel: NovelScore,
) -> Result<Evaluation> {
    let frames = frames(data)?;
    let mut engine = blobs.engine()?;
    engine.novel = novel;
    let params = *blobs.params();
    let mask = match fov {
        Some(_) => calib::in_view_mask(&params, 1)?,
        None => vec![1u8; TINY.grid_voxels()],
    };
    let blank: Vec<usize> = match fov {
        Some(_) => (0..params.width)
            .filter(|&u| !params.azimuth_in_view(params.column_azimuth(u)))
            .collect(),
        None => Vec::new(),
    };
    let map = quadocc_map(engine.names());
    let sector = sectors();
    let mut ev = Evaluation {
        sectors: if with_sectors { vec![Confusion::default(); 8] } else { Vec::new() },
        ..Evaluation::default()
    };
    let pb = progress(frames.len());
    for (name, image, gt_path) in &frames {
        pb.set_message(name.clone());
        let gt = read_ground_truth(gt_path)?;
        let mut pano = panorama::load(image, &params)?;
        let w = params.width;
        for row in pano.rgb.chunks_exact_mut(3 * w) {
            for &u in &blank {
                row[3 * u..3 * u + 3].fill(0);
            }
        }
        let frame = engine.run(&pano.rgb).with_context(|| image.display().to_string())?;
        for i in 0..gt.len() {
            if mask[i] == 0 || gt[i] == IGNORED {
                ev.left_out += 1;
                continue;
            }
            let p = map[usize::from(frame.labels[i])];
            ev.all.add(gt[i], p);
            if let Some(s) = ev.sectors.get_mut(usize::from(sector[i])) {
                s.add(gt[i], p);
            }
        }
        ev.frames += 1;
        pb.inc(1);
    }
    pb.finish_and_clear();
    Ok(ev)
}

/// The paper's table (method, input, mIoU, the novel classes and their mean, the base classes
/// and their mean), a per-class table, and the sectors, as markdown.
pub fn tables(ev: &Evaluation, method: &str) -> String {
    let c = &ev.all;
    let mut s = String::new();
    s.push_str("| method | input | mIoU | vehicle | road | building | novel mIoU | person | vegetation | terrain | base mIoU |\n");
    s.push_str("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n");
    let novel: Vec<String> = NOVEL.iter().map(|&k| pct(c.iou(k))).collect();
    let base: Vec<String> = BASE.iter().map(|&k| pct(c.iou(k))).collect();
    s.push_str(&format!(
        "| {method} | C | {} | {} | {} | {} | {} |\n\n",
        pct(c.miou_all()),
        novel.join(" | "),
        pct(c.miou(&NOVEL)),
        base.join(" | "),
        pct(c.miou(&BASE)),
    ));
    s.push_str("| class | group | IoU | TP | FP | FN |\n|---|---|---:|---:|---:|---:|\n");
    for k in 1..=6 {
        let group = if NOVEL.contains(&k) { "novel" } else { "base" };
        s.push_str(&format!(
            "| {} | {group} | {} | {} | {} | {} |\n",
            CLASSES[k - 1],
            pct(c.iou(k)),
            thousands(c.tp[k] as usize),
            thousands(c.fp[k] as usize),
            thousands(c.fn_[k] as usize)
        ));
    }
    s.push_str(&format!(
        "| geometry (occupied) | - | {} | {} | {} | {} |\n",
        pct(c.geometry_iou()),
        thousands(c.geo[0] as usize),
        thousands(c.geo[1] as usize),
        thousands(c.geo[2] as usize)
    ));
    if !ev.sectors.is_empty() {
        s.push_str(
            "\n| sector | azimuth (deg) | mIoU | novel mIoU | base mIoU | voxels scored |\n",
        );
        s.push_str("|---|---|---:|---:|---:|---:|\n");
        for (k, sc) in ev.sectors.iter().enumerate() {
            let centre = if k <= 4 { 45 * k as i64 } else { 45 * k as i64 - 360 };
            s.push_str(&format!(
                "| {k} {} | {centre} ({} .. {}) | {} | {} | {} | {} |\n",
                SECTOR_NAMES[k],
                centre as f64 - 22.5,
                centre as f64 + 22.5,
                pct(sc.miou_all()),
                pct(sc.miou(&NOVEL)),
                pct(sc.miou(&BASE)),
                thousands(sc.scored as usize)
            ));
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_map_to_quadocc_ids_and_the_rest_to_other() {
        let m = quadocc_map(&["person", "box", "road"]);
        assert_eq!((m[0], m[1], m[2], m[254], m[255], m[7]), (2, OTHER, 3, OTHER, 0, OTHER));
    }

    #[test]
    fn confusion_counts_iou_and_means() {
        let mut c = Confusion::default();
        c.add(1, 1); // vehicle hit
        c.add(1, 0); // vehicle missed
        c.add(0, 2); // person false alarm
        c.add(2, OTHER); // person seen as something else: FN, no FP
        c.add(IGNORED, 1); // not scored
        c.add(0, 0);
        assert_eq!(c.scored, 5);
        assert_eq!(c.iou(1), Some(50.0));
        assert_eq!(c.iou(2), Some(0.0));
        assert_eq!(c.iou(3), None);
        assert_eq!(c.miou(&NOVEL), Some(50.0));
        assert_eq!(c.miou_all(), Some(25.0));
        // Geometry: TP (1,1) (2,other); FP (0,2); FN (1,0).
        assert_eq!(c.geo, [2, 1, 1]);
        assert_eq!(c.geometry_iou(), Some(50.0));
    }

    #[test]
    fn sectors_are_centred_on_multiples_of_45_degrees() {
        let s = sectors();
        let at = |ix: usize, iy: usize| s[(ix * 64 + iy) * 8];
        assert_eq!(at(63, 31), 0); // ahead (x = 12.6, y = -0.2)
        assert_eq!(at(63, 63), 1); // ahead-left diagonal
        assert_eq!(at(31, 63), 2); // left
        assert_eq!(at(0, 32), 4); // behind
        assert_eq!(at(31, 0), 6); // right
        assert_eq!(at(63, 0), 7); // ahead-right diagonal
        let per: Vec<usize> = (0..8).map(|k| s.iter().filter(|&&x| x == k).count()).collect();
        // The grid's quarter turns map even sectors onto each other, and odd ones.
        assert!([2, 4, 6].iter().all(|&k| per[k] == per[0]), "{per:?}");
        assert!([3, 5, 7].iter().all(|&k| per[k] == per[1]), "{per:?}");
    }
}
