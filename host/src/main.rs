//! The `o3n` command: a thin front end over `o3n_host`.

use std::process::ExitCode;

use clap::error::ErrorKind;
use clap::{Parser, Subcommand};
use o3n_host::cmd;

/// O3N: open-vocabulary 3D occupancy from one 360-degree image.
#[derive(Parser)]
#[command(
    name = "o3n",
    version,
    about,
    propagate_version = true,
    after_help = "Start with `o3n demo` (no arguments: the bundled model on sample panoramas, \
                  pictures in ./o3n-demo/). Every subcommand has --help; docs/CLI.md has them \
                  all."
)]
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
    /// Run panoramas: labels, scores, bird's-eye map, projected overlay, point cloud, summary.
    #[command(after_long_help = cmd::run::AFTER_HELP)]
    Run(cmd::run::Args),
    /// Score the model against ground truth: IoU per class, mIoU (all, novel, base).
    #[command(after_long_help = cmd::eval::AFTER_HELP)]
    Eval(cmd::eval::Args),
    /// Run one image and write every block's output as .npy (the reference's names).
    Trace(cmd::trace::Args),
    /// Compare an int8 model with its f32 one: SQNR and cosine per block, label agreement.
    Compare(cmd::compare::Args),
    /// Memory and compute footprint of a preset: MACs, weights, activations, arena (f32, int8).
    Footprint(cmd::footprint::Args),
    /// Run the bundled trained model (int8) on 8 sample panoramas, score them against their
    /// ground truth; pictures in ./o3n-demo/.
    #[command(after_long_help = cmd::demo::AFTER_HELP)]
    Demo(cmd::demo::Args),
}

/// A usage error from clap as one line: its message lines (up to the usage) joined.
fn usage_error(e: &clap::Error) -> String {
    let text = e.render().to_string();
    let lines: Vec<&str> = text
        .lines()
        .map(str::trim)
        .take_while(|l| !l.starts_with("Usage:"))
        .filter(|l| !l.is_empty())
        .collect();
    let mut msg = String::new();
    let mut prev = "";
    for l in lines {
        let arg = |s: &str| s.starts_with('-') || s.starts_with('<');
        if !msg.is_empty() {
            msg.push_str(if prev.ends_with(':') {
                " "
            } else if arg(prev) && arg(l) {
                ", "
            } else {
                "; "
            });
        }
        msg.push_str(l);
        prev = l;
    }
    let msg = msg.strip_prefix("error: ").unwrap_or(&msg);
    format!("o3n: error: {msg} (see o3n --help, or o3n <command> --help)")
}

fn main() -> ExitCode {
    // A bug must not dump a backtrace on a user: one line, and a non-zero exit.
    std::panic::set_hook(Box::new(|info| {
        let p = info.payload();
        let msg = p
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| p.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "panic".to_string());
        let at =
            info.location().map(|l| format!(" at {}:{}", l.file(), l.line())).unwrap_or_default();
        eprintln!("o3n: error: internal error: {msg}{at}; please report it");
    }));
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            return match e.kind() {
                ErrorKind::DisplayHelp
                | ErrorKind::DisplayVersion
                | ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand => {
                    let _ = e.print();
                    ExitCode::from(e.exit_code() as u8)
                }
                _ => {
                    eprintln!("{}", usage_error(&e));
                    ExitCode::from(2)
                }
            };
        }
    };
    let result = match cli.command {
        Command::Convert(a) => cmd::convert::run(a),
        Command::Vocab(a) => cmd::vocab::run(a),
        Command::Calib(a) => cmd::calib::run(a),
        Command::Run(a) => cmd::run::run(a),
        Command::Eval(a) => cmd::eval::run(a),
        Command::Trace(a) => cmd::trace::run(a),
        Command::Compare(a) => cmd::compare::run(a),
        Command::Footprint(a) => cmd::footprint::run(a),
        Command::Demo(a) => cmd::demo::run(a),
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
