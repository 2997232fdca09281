//! `o3n trace`: run one image and write every block's output as `.npy`, named as the PyTorch
//! reference's fixtures (`00_input.npy` .. `13_labels.npy`). An int8 model runs the int8 pass
//! (the firmware's) and its outputs are written dequantised, `s (q - z)` in f32.

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, Context, Result};
use o3n_core::qops::QParams;
use o3n_core::{Calibration, Observer, Vocab, TINY};

use crate::blob::Aligned;
use crate::model::{arena_bytes, precision_name, Model};
use crate::npy::{write_f32, write_u8, StagedDir};

/// Run one image and write every block's output as `.npy`.
#[derive(clap::Args)]
pub struct Args {
    /// The model blob (from `o3n convert`; an int8 one runs the int8 pass).
    #[arg(long)]
    pub model: PathBuf,
    /// The vocabulary blob (from `o3n vocab`, compiled against this model).
    #[arg(long)]
    pub vocab: PathBuf,
    /// The panorama: PNG or JPEG of exactly 384 x 96 (W x H).
    #[arg(long)]
    pub image: PathBuf,
    /// A calibration blob (from `o3n calib`); the default calibration when absent.
    #[arg(long)]
    pub calib: Option<PathBuf>,
    /// Output folder (written whole, or not at all).
    #[arg(long)]
    pub out: PathBuf,
}

struct Writer<'p> {
    dir: &'p Path,
    failure: Option<anyhow::Error>,
    count: usize,
}

impl Writer<'_> {
    fn write(&mut self, name: &str, shape: &[usize], data: &[f32]) -> ControlFlow<()> {
        match write_f32(&self.dir.join(format!("{name}.npy")), shape, data) {
            Ok(()) => {
                self.count += 1;
                ControlFlow::Continue(())
            }
            Err(e) => {
                self.failure = Some(e);
                ControlFlow::Break(())
            }
        }
    }
}

impl Observer for Writer<'_> {
    fn block(&mut self, name: &'static str, shape: &[usize], data: &[f32]) -> ControlFlow<()> {
        self.write(name, shape, data)
    }

    fn qblock(
        &mut self,
        name: &'static str,
        shape: &[usize],
        data: &[i8],
        q: QParams,
    ) -> ControlFlow<()> {
        let real: Vec<f32> = data.iter().map(|&v| q.dequantize(v)).collect();
        self.write(name, shape, &real)
    }
}

/// The parsed inputs of a run, kept in aligned memory.
pub struct Inputs {
    /// Model blob.
    pub model: Aligned,
    /// Vocabulary blob.
    pub vocab: Aligned,
    /// Calibration blob.
    pub calib: Aligned,
}

impl Inputs {
    /// Read the blobs (the default calibration when `calib` is `None`) and validate each once.
    ///
    /// # Errors
    /// An unreadable file, or the core's error for a malformed blob, naming the file.
    pub fn read(model: &Path, vocab: &Path, calib: Option<&Path>) -> Result<Self> {
        let m = Aligned::read(model)?;
        Model::parse(m.bytes()).map_err(|e| anyhow!("{}: {e}", model.display()))?;
        let v = Aligned::read(vocab)?;
        Vocab::parse(v.bytes(), &TINY).map_err(|e| anyhow!("{}: {e}", vocab.display()))?;
        let c = match calib {
            Some(p) => {
                let c = Aligned::read(p)?;
                Calibration::parse(c.bytes(), &TINY)
                    .map_err(|e| anyhow!("{}: {e}", p.display()))?;
                c
            }
            None => Aligned::from_bytes(&crate::calib::default_blob()?),
        };
        Ok(Inputs { model: m, vocab: v, calib: c })
    }
}

/// Run `o3n trace`.
///
/// # Errors
/// Bad inputs (each named), an image of another size, a write failure.
pub fn run(a: Args) -> Result<()> {
    let inputs = Inputs::read(&a.model, &a.vocab, a.calib.as_deref())?;
    let model = Model::parse(inputs.model.bytes()).map_err(|e| anyhow!("{e}"))?;
    let vocab = Vocab::parse(inputs.vocab.bytes(), &TINY).map_err(|e| anyhow!("{e}"))?;
    let cal = Calibration::parse(inputs.calib.bytes(), &TINY).map_err(|e| anyhow!("{e}"))?;
    let image = crate::image_io::read_rgb_exact(&a.image, TINY.image)?;
    let stage = StagedDir::new(&a.out)?;
    let mut arena = vec![0u128; arena_bytes(model.precision()).div_ceil(16)];
    let arena: &mut [u8] = bytemuck::cast_slice_mut(&mut arena);
    let mut labels = vec![0u8; TINY.grid_voxels()];
    let mut w = Writer { dir: stage.path(), failure: None, count: 0 };
    let result = model.infer_observed(&image, &cal, &vocab, arena, &mut labels, &mut w);
    if let Some(e) = w.failure.take() {
        return Err(e);
    }
    result.map_err(|e| anyhow!("{}: {e}", a.vocab.display())).context("inference failed")?;
    let g = TINY.grid;
    write_u8(&stage.path().join("13_labels.npy"), &g, &labels)?;
    let count = w.count + 1;
    stage.commit()?;
    let pass = precision_name(model.precision());
    println!("wrote {count} block outputs of the {pass} pass to {}", a.out.display());
    Ok(())
}
