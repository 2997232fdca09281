//! One module per `o3n` subcommand: its clap `Args` and its `run`.

pub mod calib;
pub mod compare;
pub mod convert;
pub mod demo;
pub mod eval;
pub mod footprint;
pub mod run;
pub mod trace;
pub mod vocab;
