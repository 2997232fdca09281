//! One module per `o3n` subcommand: its clap `Args` and its `run`.

pub mod calib;
pub mod convert;
pub mod trace;
pub mod vocab;
