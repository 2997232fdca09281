//! The summary a run prints: per image one line (how the image was made, occupied voxels,
//! time, where it went), then voxels per class beside the time per block, and the arena.

use std::path::Path;
use std::time::Duration;

use o3n_core::blob::Precision;
use o3n_core::merge::{EMPTY, UNNAMED};

use crate::console::thousands;
use crate::model::{arena_bytes, Engine, Frame, BLOCKS};
use crate::panorama::Panorama;
use crate::render::{self, Palette};

/// Accumulates the summary of one or more frames.
pub struct Report {
    palette: Palette,
    precision: Precision,
    counts: [usize; 256],
    blocks: [Duration; 14],
    total: Duration,
    frames: usize,
    arena_bytes: usize,
}

impl Report {
    /// An empty report for an engine's vocabulary and pass.
    pub fn new(engine: &Engine<'_>) -> Self {
        Report {
            palette: engine.palette.clone(),
            precision: engine.precision(),
            counts: [0; 256],
            blocks: [Duration::ZERO; 14],
            total: Duration::ZERO,
            frames: 0,
            arena_bytes: 0,
        }
    }

    /// Add a frame; returns its one-line account (`name`, how the image was made, occupied
    /// voxels, time, where it went).
    pub fn add(&mut self, name: &str, pano: &Panorama, frame: &Frame, dest: &Path) -> String {
        let c = render::counts(&frame.labels);
        for (a, b) in self.counts.iter_mut().zip(c) {
            *a += b;
        }
        for (a, b) in self.blocks.iter_mut().zip(frame.blocks) {
            *a += b;
        }
        self.total += frame.total;
        self.frames += 1;
        self.arena_bytes = frame.arena_bytes;
        let occupied = frame.labels.len() - c[usize::from(EMPTY)];
        format!(
            "{name}: {}; {} occupied voxels of {}; {:.0} ms -> {}",
            pano.how,
            thousands(occupied),
            thousands(frame.labels.len()),
            frame.total.as_secs_f64() * 1e3,
            dest.display()
        )
    }

    /// The summary: voxels per class beside the time per block, then the arena.
    pub fn summary(&self) -> String {
        let n = self.frames.max(1);
        let all: usize = self.counts.iter().sum();
        let mut left = Vec::new();
        let labels: Vec<u8> = (0..self.palette.len() as u8).chain([UNNAMED, EMPTY]).collect();
        let width = labels.iter().map(|&l| self.palette.name(l).len()).max().unwrap_or(5).max(7);
        let head = if self.frames > 1 { "voxels (all images)" } else { "voxels" };
        let cw = head.len().max(10);
        left.push(format!("{:<width$}  {head:>cw$}  {:>6}", "class", "share"));
        for &l in &labels {
            let c = self.counts[usize::from(l)];
            let share = 100.0 * c as f64 / all.max(1) as f64;
            let name = match l {
                UNNAMED => "unnamed",
                _ => self.palette.name(l),
            };
            left.push(format!("{name:<width$}  {:>cw$}  {share:>5.1}%", thousands(c)));
        }
        let mut right = Vec::new();
        let head = if self.frames > 1 { "ms (mean)" } else { "ms" };
        right.push(format!("{:<18} {head:>10}", "block"));
        for (name, d) in BLOCKS.iter().zip(self.blocks) {
            right.push(format!("{name:<18} {:>10.1}", d.as_secs_f64() * 1e3 / n as f64));
        }
        right.push(format!("{:<18} {:>10.1}", "total", self.total.as_secs_f64() * 1e3 / n as f64));
        let lw = left.iter().map(String::len).max().unwrap_or(0);
        let mut s = String::new();
        for i in 0..left.len().max(right.len()) {
            let l = left.get(i).map_or("", String::as_str);
            let r = right.get(i).map_or("", String::as_str);
            s.push_str(format!("  {l:<lw$}    {r}").trim_end());
            s.push('\n');
        }
        let (core, arena) = match self.precision {
            Precision::F32 => ("f32", "ARENA_BYTES"),
            Precision::Int8 => ("int8", "QARENA_BYTES"),
        };
        s.push_str(&format!(
            "  arena: {} bytes used by the plan for {} vocabulary entries (the {core} core's \
             {arena}, for 16: {})\n",
            thousands(self.arena_bytes),
            self.palette.len(),
            thousands(arena_bytes(self.precision))
        ));
        s
    }
}
