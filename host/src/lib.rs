//! `o3n-host`: the std side of O3N: checkpoint conversion, vocabulary compilation (NMA and
//! folding), calibration tables, traces, runs with pictures and point clouds, evaluation. The
//! `o3n` binary is a thin clap front end over this.
#![deny(missing_docs)]

pub mod blob;
pub mod calib;
pub mod cmd;
pub mod compare;
pub mod console;
pub mod convert;
pub mod eval;
pub mod footprint;
pub mod image_io;
pub mod model;
pub mod nma;
pub mod npy;
pub mod output;
pub mod panorama;
pub mod quantize;
pub mod render;
pub mod summary;
pub mod texts;
pub mod vocab;
