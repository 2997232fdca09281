//! The `o3n` command: a thin front end over `o3n_host`.

use std::process::ExitCode;

use clap::{Parser, Subcommand};
use o3n_host::cmd;

/// O3N: open-vocabulary 3D occupancy from one 360-degree image.
#[derive(Parser)]
#[command(name = "o3n", version, about, propagate_version = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Convert a PyTorch checkpoint (.safetensors, BN folded) into a model blob.
    Convert(cmd::convert::Args),
    /// Compile a vocabulary: text embeddings -> NMA -> folded vocabulary blob.
    Vocab(cmd::vocab::Args),
    /// Compute the calibration tables (FLoSP, polar-to-cube) into a calibration blob.
    Calib(cmd::calib::Args),
    /// Run one image and write every block's output as .npy (the reference's names).
    Trace(cmd::trace::Args),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Convert(a) => cmd::convert::run(a),
        Command::Vocab(a) => cmd::vocab::run(a),
        Command::Calib(a) => cmd::calib::run(a),
        Command::Trace(a) => cmd::trace::run(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // One line: what failed, with the file and the cause chained by ": ".
            eprintln!("o3n: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
