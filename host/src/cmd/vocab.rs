//! `o3n vocab`: compile text embeddings into a vocabulary blob (NMA, then folding; see
//! [`crate::vocab`]).
//!
//! ```text
//! o3n vocab --model model.o3n --texts T.npy [--names names.txt] --out vocab.o3v
//! o3n vocab --model model.o3n --texts T.safetensors [--names names.txt] --out vocab.o3v
//! ```

use std::path::PathBuf;

use anyhow::{anyhow, Result};
use o3n_core::Role;

use crate::blob::{write_atomic, Aligned};
use crate::nma::{self, Params};
use crate::texts::read_texts;
use crate::vocab::{self, VocabError};

/// Arguments of `o3n vocab`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The model blob (`o3n convert`'s output) whose prototypes and distiller the vocabulary is
    /// aligned to and folded with.
    #[arg(long)]
    pub model: PathBuf,
    /// Text embeddings: an Nc x 512 f32 `.npy` (names from `--names`), or a `.safetensors` with
    /// one 512-vector per tensor, each named after its class.
    #[arg(long)]
    pub texts: PathBuf,
    /// Class names, one per line. For a `.npy`, one per row (default: `names.txt` beside it);
    /// for a `.safetensors`, the tensors to take and their order (default: all, in file
    /// order).
    #[arg(long)]
    pub names: Option<PathBuf>,
    /// Where to write the vocabulary blob (atomically).
    #[arg(long)]
    pub out: PathBuf,
    /// NMA walk weight beta (the SPEC's value unless experimenting).
    #[arg(long, default_value_t = nma::BETA)]
    pub beta: f64,
    /// NMA affinity scale lambda (the SPEC's value unless experimenting).
    #[arg(long, default_value_t = nma::LAMBDA)]
    pub lambda: f64,
}

/// Run `o3n vocab`: read the model and the texts, compile, print each entry's role and its
/// cosine to its prototype before and after NMA, write the blob.
///
/// # Errors
/// Unreadable files, a model blob that fails its checks, and every refusal of
/// [`vocab::compile_with`] (duplicate names, a wrong dimension, NaN, more than 16 entries, a
/// divergent NMA), each as one line.
pub fn run(args: Args) -> Result<()> {
    let model = Aligned::read(&args.model)?;
    let (names, rows) = read_texts(&args.texts, args.names.as_deref())?;
    let params = Params { beta: args.beta, lambda: args.lambda };
    let compiled =
        vocab::compile_with(model.bytes(), &names, &rows, params).map_err(|e| match e {
            VocabError::Model(_) | VocabError::ModelTensor { .. } => {
                anyhow!(e).context(args.model.display().to_string())
            }
            e => anyhow!(e),
        })?;

    println!(
        "NMA (beta {}, lambda {}): spectral radius of beta^2 A {:.4}",
        params.beta, params.lambda, compiled.spectral_radius
    );
    let width = compiled.entries.iter().map(|e| e.name.len()).max().unwrap_or(0).max(4);
    println!("  {:<width$}  {:<11}  {:<20}  cos before -> after NMA", "name", "role", "prototype");
    for e in &compiled.entries {
        let role = match e.role {
            Role::Novel => "novel".to_string(),
            Role::Base(k) => format!("base {k}"),
        };
        let proto = e.prototype_name.map_or(format!("row {}", e.prototype), str::to_string);
        let proto = if e.own_class { proto } else { format!("nearest: {proto}") };
        println!(
            "  {:<width$}  {role:<11}  {proto:<20}  {:.4} -> {:.4}",
            e.name, e.cos_before, e.cos_after
        );
    }
    write_atomic(&args.out, &compiled.bytes)?;
    println!(
        "wrote {} ({} entries, {} bytes, model checksum {:08x})",
        args.out.display(),
        compiled.entries.len(),
        compiled.bytes.len(),
        compiled.model_checksum
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use super::*;

    /// A scratch folder of this test process.
    fn scratch(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("o3n-vocab-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn golden() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/golden")
    }

    /// A model blob with the host tensors of the reference checkpoint, written to `dir`.
    fn model_file(dir: &Path) -> PathBuf {
        let ckpt = std::fs::read(golden().join("checkpoints/seed-7.safetensors")).unwrap();
        let path = dir.join("model.o3n");
        std::fs::write(&path, crate::convert::convert_f32(&ckpt).unwrap()).unwrap();
        path
    }

    #[test]
    fn npy_with_names_beside_it_compiles() {
        let dir = scratch("npy");
        let args = Args {
            model: model_file(&dir),
            texts: golden().join("cases/c-human360-box/vocab/text.npy"),
            names: None,
            out: dir.join("vocab.o3v"),
            beta: nma::BETA,
            lambda: nma::LAMBDA,
        };
        run(args).unwrap();
        let blob = Aligned::read(&dir.join("vocab.o3v")).unwrap();
        let v = o3n_core::Vocab::parse(blob.bytes(), &o3n_core::TINY).unwrap();
        assert_eq!((v.len(), v.name(4), v.base_entry(2)), (5, "box", Some(1)));
        std::fs::remove_dir_all(dir).ok();
    }

    #[test]
    fn safetensors_texts_compile_in_file_order_or_names_order() {
        let dir = scratch("st");
        let (names, rows) =
            read_texts(&golden().join("cases/a-default/vocab/text.npy"), None).unwrap();
        let bytes: Vec<Vec<u8>> =
            rows.iter().map(|r| r.iter().flat_map(|x| x.to_le_bytes()).collect()).collect();
        let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = names
            .iter()
            .zip(&bytes)
            .map(|(n, b)| {
                let v = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![512], b);
                (n.clone(), v.unwrap())
            })
            .collect();
        let texts = dir.join("texts.safetensors");
        std::fs::write(&texts, safetensors::serialize(views, None).unwrap()).unwrap();
        let (got_names, got_rows) = read_texts(&texts, None).unwrap();
        let mut sorted = names.clone();
        sorted.sort();
        let mut got_sorted = got_names.clone();
        got_sorted.sort();
        assert_eq!(got_sorted, sorted);
        for (n, r) in got_names.iter().zip(&got_rows) {
            assert_eq!(r, &rows[names.iter().position(|m| m == n).unwrap()]);
        }
        let order = dir.join("order.txt");
        std::fs::write(&order, "terrain\nperson\n").unwrap();
        let (n2, r2) = read_texts(&texts, Some(&order)).unwrap();
        assert_eq!(n2, ["terrain", "person"]);
        assert_eq!(r2[1], rows[1]);
        let args = Args {
            model: model_file(&dir),
            texts,
            names: Some(order),
            out: dir.join("vocab.o3v"),
            beta: nma::BETA,
            lambda: nma::LAMBDA,
        };
        run(args).unwrap();
        std::fs::remove_dir_all(dir).ok();
    }

    #[test]
    fn refusals_are_one_line() {
        let dir = scratch("refuse");
        let names = dir.join("names.txt");
        std::fs::write(&names, "person\nroad\nperson\nbuilding\nvegetation\nterrain\n").unwrap();
        let args = Args {
            model: model_file(&dir),
            texts: golden().join("cases/a-default/vocab/text.npy"),
            names: Some(names),
            out: dir.join("vocab.o3v"),
            beta: nma::BETA,
            lambda: nma::LAMBDA,
        };
        let e = format!("{:#}", run(args).unwrap_err());
        assert_eq!(e, "duplicate vocabulary name \"person\"");
        assert!(!dir.join("vocab.o3v").exists());
        let args = Args {
            model: dir.join("model.o3n"),
            texts: golden().join("cases/a-default/vocab/text.npy"),
            names: None,
            out: dir.join("vocab.o3v"),
            beta: nma::BETA,
            lambda: 30.0,
        };
        let e = format!("{:#}", run(args).unwrap_err());
        assert!(e.ends_with("the walk diverges") && !e.contains('\n'), "{e}");
        std::fs::write(dir.join("model.o3n"), b"O3NW but not a blob").unwrap();
        let args = Args {
            model: dir.join("model.o3n"),
            texts: golden().join("cases/a-default/vocab/text.npy"),
            names: None,
            out: dir.join("vocab.o3v"),
            beta: nma::BETA,
            lambda: nma::LAMBDA,
        };
        let e = format!("{:#}", run(args).unwrap_err());
        assert!(e.contains("model.o3n: model blob:") && !e.contains('\n'), "{e}");
        std::fs::remove_dir_all(dir).ok();
    }
}
