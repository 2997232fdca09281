//! `o3n convert`.

use std::path::PathBuf;

use anyhow::{Context, Result};

use crate::blob::{write_atomic, Aligned};
use crate::quantize::CalibTexts;

/// Convert a PyTorch checkpoint into a model blob.
#[derive(clap::Args)]
pub struct Args {
    /// The checkpoint: safetensors, f32, batch norm folded, tensor names of docs/TENSORS.md.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The model blob to write (written whole or not at all).
    #[arg(long)]
    pub out: PathBuf,
    /// Quantise to int8 (SPEC section 10, docs/QUANTIZATION.md); needs --calib.
    #[arg(long, requires = "calib")]
    pub int8: bool,
    /// Folder of at least 32 representative 384 x 96 panoramas to calibrate activation ranges
    /// on (tests/golden/calib-scenes has 32).
    #[arg(long)]
    pub calib: Option<PathBuf>,
    /// Text embeddings to calibrate the cost volume and OCA against (a .npy with names.txt
    /// beside it, or a .safetensors, as `o3n vocab` reads them): the vocabulary the firmware
    /// will carry, or one like it. Without it the model's own prototypes stand in, and OCA's
    /// ranges come out wider than a text vocabulary needs (docs/QUANTIZATION.md).
    #[arg(long, requires = "int8")]
    pub calib_texts: Option<PathBuf>,
    /// A names file for a .npy --calib-texts (default: names.txt beside it).
    #[arg(long, requires = "calib_texts")]
    pub calib_names: Option<PathBuf>,
}

/// Run `o3n convert`.
///
/// # Errors
/// An unreadable or malformed checkpoint, a tensor missing or of the wrong shape, a write
/// failure; the message names the file.
pub fn run(a: Args) -> Result<()> {
    let bytes = std::fs::read(&a.checkpoint)
        .with_context(|| format!("cannot read checkpoint {}", a.checkpoint.display()))?;
    let (blob, kind) = match (&a.calib, a.int8) {
        (Some(dir), true) => {
            let texts = a
                .calib_texts
                .as_deref()
                .map(|t| crate::texts::read_texts(t, a.calib_names.as_deref()))
                .transpose()?;
            let calib_texts = match &texts {
                Some((names, rows)) => CalibTexts::Texts { names, rows },
                None => CalibTexts::Prototypes,
            };
            let blob = crate::quantize::convert_int8_with(&bytes, dir, calib_texts)
                .with_context(|| format!("{}: cannot quantise", a.checkpoint.display()))?;
            (blob, "int8")
        }
        (Some(_), false) => anyhow::bail!("--calib is for --int8; drop it for an f32 model"),
        _ => {
            let blob = crate::convert::convert_f32(&bytes)
                .with_context(|| format!("{}: cannot convert", a.checkpoint.display()))?;
            // Check what we wrote with the core's own parser before it reaches the disk.
            let aligned = Aligned::from_bytes(&blob);
            o3n_core::Weights::parse(aligned.bytes()).map_err(|e| {
                anyhow::anyhow!("internal error: converted blob does not parse: {e}")
            })?;
            (blob, "f32")
        }
    };
    write_atomic(&a.out, &blob)?;
    println!("wrote {} ({} bytes, {kind}, preset tiny)", a.out.display(), blob.len());
    Ok(())
}
