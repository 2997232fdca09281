//! `o3n convert`: a PyTorch checkpoint (safetensors, BN folded, names of `docs/TENSORS.md`) into
//! an f32 model blob, tensors in the order the core's weight tree takes them.

use std::collections::HashMap;

use anyhow::{anyhow, bail, Context, Result};
use o3n_core::blob::{Kind, Precision};
use o3n_core::weights::tensor_list;
use o3n_core::TINY;
use safetensors::{Dtype as StDtype, SafeTensors};

use crate::blob::BlobWriter;

/// A checkpoint's tensors: name -> (shape, f32 values).
pub type Tensors = HashMap<String, (Vec<usize>, Vec<f32>)>;

/// The checkpoint's tensors as f32, by name.
pub fn read_checkpoint(bytes: &[u8]) -> Result<Tensors> {
    let st = SafeTensors::deserialize(bytes).context("not a safetensors file")?;
    let mut out = HashMap::new();
    for (name, view) in st.tensors() {
        if view.dtype() != StDtype::F32 {
            bail!("tensor {name} is {:?}; the checkpoint must be f32", view.dtype());
        }
        let data: Vec<f32> = view
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        out.insert(name, (view.shape().to_vec(), data));
    }
    Ok(out)
}

/// Convert checkpoint bytes into an f32 model blob of the `tiny` preset.
///
/// # Errors
/// A tensor the model needs is missing, has another shape, or holds NaN or infinity; or the
/// checkpoint has tensors the model does not use (a different architecture).
pub fn convert_f32(checkpoint: &[u8]) -> Result<Vec<u8>> {
    let mut tensors = read_checkpoint(checkpoint)?;
    let mut w = BlobWriter::new(Kind::Weights, Precision::F32, TINY);
    let mut failure: Option<anyhow::Error> = None;
    tensor_list(&TINY, &mut |name, shape| {
        let mut s = String::new();
        // Writing to a String cannot fail.
        let _ = name.write_to(&mut s);
        let step = (|| -> Result<()> {
            let (got, data) = tensors
                .remove(&s)
                .ok_or_else(|| anyhow!("checkpoint has no tensor {s} (shape {shape:?})"))?;
            if got != shape {
                bail!("tensor {s} has shape {got:?}, the tiny preset needs {shape:?}");
            }
            if let Some(i) = data.iter().position(|x| !x.is_finite()) {
                bail!("tensor {s} holds a non-finite value at element {i}");
            }
            w.add_f32(&s, shape, &data)
        })();
        match step {
            Ok(()) => Ok(()),
            Err(e) => {
                failure = Some(e);
                Err(o3n_core::Error::MissingTensor)
            }
        }
    })
    .map_err(|e| failure.take().unwrap_or_else(|| anyhow!("{e}")))?;
    if !tensors.is_empty() {
        let mut extra: Vec<_> = tensors.keys().cloned().collect();
        extra.sort();
        bail!(
            "checkpoint has {} tensors the tiny preset does not use: {}",
            extra.len(),
            extra.join(", ")
        );
    }
    w.finish()
}
