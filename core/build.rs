//! Chooses the int8 dot-product flavour of `qops::columns` for the target: two positions packed
//! per `smlal` (`cfg(o3n_dot_packed)`) on an Arm core without the Helium vector extension,
//! i16 pair sums that LLVM makes SSE2 `pmaddwd` (`cfg(o3n_dot_pairs)`) on x86-64, plain i8 dot
//! products (which LLVM vectorises to `vmlava.s8` on Helium) elsewhere. All compute the same
//! bits; the choice is only speed.

fn main() {
    println!("cargo::rustc-check-cfg=cfg(o3n_dot_packed)");
    println!("cargo::rustc-check-cfg=cfg(o3n_dot_pairs)");
    println!("cargo::rerun-if-env-changed=CARGO_ENCODED_RUSTFLAGS");
    let arch = std::env::var("CARGO_CFG_TARGET_ARCH").unwrap_or_default();
    let flags = std::env::var("CARGO_ENCODED_RUSTFLAGS").unwrap_or_default();
    // Helium: the cores that have it, or the feature named explicitly.
    let helium = ["cortex-m55", "cortex-m85", "+mve"].iter().any(|f| flags.contains(f));
    if arch == "arm" && !helium {
        println!("cargo::rustc-cfg=o3n_dot_packed");
    }
    if arch == "x86_64" {
        println!("cargo::rustc-cfg=o3n_dot_pairs");
    }
}
