//! `o3n convert`.

use std::path::PathBuf;

use anyhow::{Context, Result};

use crate::blob::{write_atomic, Aligned};

/// Convert a PyTorch checkpoint into a model blob.
#[derive(clap::Args)]
pub struct Args {
    /// The checkpoint: safetensors, f32, batch norm folded, tensor names of docs/TENSORS.md.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The model blob to write (written whole or not at all).
    #[arg(long)]
    pub out: PathBuf,
}

/// Run `o3n convert`.
///
/// # Errors
/// An unreadable or malformed checkpoint, a tensor missing or of the wrong shape, a write
/// failure; the message names the file.
pub fn run(a: Args) -> Result<()> {
    let bytes = std::fs::read(&a.checkpoint)
        .with_context(|| format!("cannot read checkpoint {}", a.checkpoint.display()))?;
    let blob = crate::convert::convert_f32(&bytes)
        .with_context(|| format!("{}: cannot convert", a.checkpoint.display()))?;
    // Check what we wrote with the core's own parser before it reaches the disk.
    let aligned = Aligned::from_bytes(&blob);
    o3n_core::Weights::parse(aligned.bytes())
        .map_err(|e| anyhow::anyhow!("internal error: converted blob does not parse: {e}"))?;
    write_atomic(&a.out, &blob)?;
    println!("wrote {} ({} bytes, f32, preset tiny)", a.out.display(), blob.len());
    Ok(())
}
