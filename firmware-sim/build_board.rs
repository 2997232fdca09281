//! What the two build scripts here share (`build.rs`, `malformed/build.rs`, each including this
//! file with `#[path]`): the board setup for a thumb target and the blob statics.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::{env, fs};

/// For a thumb target: copies the board's memory map `memory/<map_prefix><board>.x` to
/// `OUT_DIR/memory.x` (cortex-m-rt's `link.x` includes it) with `memory/common.x` and
/// `memory/arena.x` (the product's maps include the latter), passes the
/// linker scripts, and sets the `board_an500` / `board_an547` cfg (`thumbv7em-none-eabihf` is
/// QEMU's `mps2-an500`, Cortex-M7; `thumbv8m.main-none-eabihf` is `mps3-an547`, Cortex-M55).
/// Returns `OUT_DIR`, or `None` on any other target (the host, where the binaries are empty
/// programs).
pub fn setup(memory: &Path, map_prefix: &str) -> Option<PathBuf> {
    let target = env::var("TARGET").unwrap_or_default();
    let board = match target.as_str() {
        "thumbv7em-none-eabihf" => "an500",
        "thumbv8m.main-none-eabihf" => "an547",
        _ => return None,
    };
    let out = PathBuf::from(env::var_os("OUT_DIR").expect("OUT_DIR"));
    let maps = [
        (format!("{map_prefix}{board}.x"), "memory.x"),
        ("common.x".into(), "common.x"),
        ("arena.x".into(), "arena.x"),
    ];
    for (from, to) in maps {
        let from = memory.join(from);
        println!("cargo:rerun-if-changed={}", from.display());
        fs::copy(&from, out.join(to)).unwrap_or_else(|e| panic!("{}: {e}", from.display()));
    }
    println!("cargo:rustc-link-search={}", out.display());
    for arg in ["--nmagic", "-Tlink.x", "-Tdefmt.x"] {
        println!("cargo:rustc-link-arg-bins={arg}");
    }
    println!("cargo:rustc-cfg=board_{board}");
    println!("cargo:rustc-check-cfg=cfg(board_an500, board_an547)");
    Some(out)
}

/// Appends one static `name` holding the file at `path` (memory/common.x routes every section
/// whose name holds `O3N_BLOB` to the flash region for blobs); returns the file's length. A
/// missing file panics with its path, the error and `hint`.
pub fn blob(s: &mut String, name: &str, path: &Path, hint: &str) -> usize {
    println!("cargo:rerun-if-changed={}", path.display());
    let len = fs::metadata(path).unwrap_or_else(|e| panic!("{}: {e}{hint}", path.display())).len();
    let p = path.to_str().expect("blob paths must be UTF-8");
    writeln!(s, "static {name}: Blob<[u8; {len}]> = Blob(*include_bytes!({p:?}));").unwrap();
    len as usize
}
