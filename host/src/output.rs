//! What a run writes per image (`labels.npy`, `scores.npy`, `bev.png`, `overlay.png`,
//! `occupancy.ply`), and the check that an existing output folder may be replaced.

use std::path::Path;

use anyhow::{ensure, Context, Result};
use o3n_core::TINY;

use crate::model::{Engine, Frame};
use crate::npy::{write_f32, write_u8};
use crate::render;

/// The files [`write_outputs`] writes (and `o3n demo`'s blobs and ground-truth map): an
/// existing output folder holding nothing else may be replaced.
pub const OUTPUT_FILES: [&str; 8] = [
    "labels.npy",
    "scores.npy",
    "bev.png",
    "overlay.png",
    "occupancy.ply",
    "model.o3n",
    "vocab.o3v",
    "truth.png",
];

/// Write `labels.npy`, `scores.npy`, `bev.png`, `overlay.png` and `occupancy.ply` of a frame
/// into `dir` (created).
///
/// # Errors
/// A write failure, naming the file.
pub fn write_outputs(dir: &Path, image: &[u8], frame: &Frame, engine: &Engine<'_>) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let g = TINY.grid;
    write_u8(&dir.join("labels.npy"), &g, &frame.labels)?;
    write_f32(&dir.join("scores.npy"), &g, &frame.scores)?;
    render::save_png(&render::bev(&frame.labels, &engine.palette), &dir.join("bev.png"))?;
    let overlay = render::overlay(image, &frame.labels, &engine.palette, &engine.params);
    render::save_png(&overlay, &dir.join("overlay.png"))?;
    let p = dir.join("occupancy.ply");
    std::fs::write(&p, render::ply(&frame.labels, &engine.palette, &engine.params))
        .with_context(|| format!("cannot write {}", p.display()))?;
    Ok(())
}

/// Refuse to replace `out` unless it is absent, or a folder holding only o3n outputs
/// ([`OUTPUT_FILES`], directly or in subfolders one level down).
///
/// # Errors
/// `out` is a file, or a folder with anything else in it.
pub fn check_replaceable(out: &Path) -> Result<()> {
    fn ours(dir: &Path, depth: usize) -> bool {
        let Ok(entries) = std::fs::read_dir(dir) else { return false };
        entries.into_iter().all(|e| {
            let Ok(e) = e else { return false };
            let Ok(t) = e.file_type() else { return false };
            let name = e.file_name();
            if t.is_file() {
                OUTPUT_FILES.iter().any(|f| name == *f)
            } else {
                t.is_dir() && depth == 0 && ours(&e.path(), 1)
            }
        })
    }
    if !out.exists() {
        return Ok(());
    }
    ensure!(out.is_dir(), "{}: exists and is not a folder; choose another --out", out.display());
    ensure!(
        ours(out, 0),
        "{}: exists and holds files o3n did not write; choose another --out or remove it",
        out.display()
    );
    Ok(())
}
