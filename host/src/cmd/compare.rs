//! `o3n compare`.

use std::path::PathBuf;

use anyhow::{anyhow, Result};

use crate::blob::Aligned;
use crate::compare::{compare, Pair};

/// Compare the int8 model with the f32 one, block by block: SQNR in dB and cosine similarity of
/// every block's output, and the agreement of the final labels.
#[derive(clap::Args)]
pub struct Args {
    /// The f32 model blob (`o3n convert`).
    #[arg(long = "f32")]
    pub f32_model: PathBuf,
    /// The int8 model blob (`o3n convert --int8`).
    #[arg(long = "int8")]
    pub int8_model: PathBuf,
    /// Text embeddings of the vocabulary, as `o3n vocab --texts` takes them (an Nc x 512 .npy
    /// with names.txt beside it, or a .safetensors); compiled for each model.
    #[arg(long)]
    pub vocab: PathBuf,
    /// A names file for a .npy vocabulary (default: names.txt beside it).
    #[arg(long)]
    pub names: Option<PathBuf>,
    /// Folder of 384 x 96 panoramas to compare on.
    #[arg(long)]
    pub images: PathBuf,
    /// A calibration blob (`o3n calib`); the default calibration when absent.
    #[arg(long)]
    pub calib: Option<PathBuf>,
    /// Also compare every quantised activation the int8 pass reports (by o3n_core::qtensor
    /// id), beside the f32 tensor rounded alone with the int8 pass's quantisation: where the
    /// error enters, and how much of it is that tensor's own rounding.
    #[arg(long)]
    pub tensors: bool,
}

/// Run `o3n compare`.
///
/// # Errors
/// Unreadable or malformed inputs (each named), a failing pass.
pub fn run(a: Args) -> Result<()> {
    let f32_model = Aligned::read(&a.f32_model)?;
    let int8_model = Aligned::read(&a.int8_model)?;
    let (names, rows) = crate::texts::read_texts(&a.vocab, a.names.as_deref())?;
    let compile = |m: &Aligned, what: &str| -> Result<Aligned> {
        let c =
            crate::vocab::compile(m.bytes(), &names, &rows).map_err(|e| anyhow!("{what}: {e}"))?;
        Ok(Aligned::from_bytes(&c.bytes))
    };
    let f32_vocab = compile(&f32_model, &a.f32_model.display().to_string())?;
    let int8_vocab = compile(&int8_model, &a.int8_model.display().to_string())?;
    let calib = match &a.calib {
        Some(p) => Aligned::read(p)?,
        None => Aligned::from_bytes(&crate::calib::default_blob()?),
    };
    let mut images = Vec::new();
    for p in crate::panorama::images_in(&a.images)? {
        images.push(crate::image_io::read_rgb_exact(&p, o3n_core::TINY.image)?);
    }
    let pair = Pair {
        f32_model: &f32_model,
        f32_vocab: &f32_vocab,
        int8_model: &int8_model,
        int8_vocab: &int8_vocab,
        calib: &calib,
    };
    let report = compare(&pair, &images, a.tensors)?;
    println!("int8 against f32 on {} images ({})\n", images.len(), a.images.display());
    print!("{}", report.table());
    Ok(())
}
