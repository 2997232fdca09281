//! `o3n footprint`.

use anyhow::{bail, Result};

/// Report the memory and compute footprint of a preset: per block MACs, weight bytes and live
/// activation bytes, and the arena peak, for the f32 and the int8 pass, from the same shapes
/// and memory plan the core runs.
#[derive(clap::Args)]
pub struct Args {
    /// The preset: tiny (what the core runs) or paper (the paper's widths, for planning).
    #[arg(long, default_value = "tiny")]
    pub preset: String,
    /// Vocabulary entries (1 to 16) the plan is made for.
    #[arg(long, default_value_t = 16)]
    pub vocab_entries: usize,
    /// Print JSON instead of the table (keys arena_bytes, weight_bytes, macs per mode).
    #[arg(long)]
    pub json: bool,
}

/// Run `o3n footprint`.
///
/// # Errors
/// An unknown preset or a vocabulary size outside 1..=16.
pub fn run(a: Args) -> Result<()> {
    let p = match a.preset.as_str() {
        "tiny" => o3n_core::TINY,
        "paper" => o3n_core::PAPER,
        other => bail!("unknown preset {other:?}; use tiny or paper"),
    };
    if !(1..=p.max_vocab).contains(&a.vocab_entries) {
        bail!("--vocab-entries must be 1 to {}", p.max_vocab);
    }
    let r = crate::footprint::report(&p, a.vocab_entries);
    if a.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        print!("{}", crate::footprint::table(&r));
    }
    Ok(())
}
