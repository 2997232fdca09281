//! The committed header `include/o3n.h` is what cbindgen makes of this crate with
//! `cbindgen.toml`: a change to the API that is not in the header (or an edit of the header by
//! hand) fails here. `O3N_BLESS=1 cargo test -p o3n-capi-header` rewrites it. The
//! header compiles without a warning as C99 and as C++11, hosted and bare-metal.

use std::path::Path;

#[test]
fn the_committed_header_is_cbindgens() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("capi/");
    let config = cbindgen::Config::from_file(dir.join("cbindgen.toml")).expect("cbindgen.toml");
    let mut fresh = Vec::new();
    cbindgen::Builder::new()
        .with_crate(dir)
        .with_config(config)
        .generate()
        .expect("cbindgen")
        .write(&mut fresh);
    let path = dir.join("include/o3n.h");
    if std::env::var_os("O3N_BLESS").is_some() {
        std::fs::write(&path, &fresh).expect("write include/o3n.h");
        return;
    }
    let committed = std::fs::read(&path).expect("include/o3n.h");
    assert!(
        committed == fresh,
        "capi/include/o3n.h differs from a fresh cbindgen generation: run \
         O3N_BLESS=1 cargo test -p o3n-capi-header, and review the diff"
    );
}

/// Compiles a file that includes the header (and uses its types) with `compiler` and `args`.
fn compiles(compiler: &str, lang: &str, args: &[&str]) {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("capi-header");
    std::fs::create_dir_all(&dir).expect("tmp dir");
    let src = dir.join(format!("use.{lang}"));
    std::fs::write(
        &src,
        "#include \"o3n.h\"\n\
         static O3nModel model;\n\
         static unsigned char small_arena[O3N_ARENA_BYTES_SMALL_VOCAB];\n\
         int uses(void) {\n\
           const O3nRunOptions *o = 0;\n\
           O3nStatus s = o3n_model_open(&model, 0, 0);\n\
           (void)o;\n\
           small_arena[0] = (unsigned char)O3N_SMALL_VOCAB_ENTRIES;\n\
           return (int)s + (int)O3N_ARENA_BYTES + (int)sizeof(O3nBlock);\n\
         }\n",
    )
    .expect("write");
    let inc = Path::new(env!("CARGO_MANIFEST_DIR")).join("../include");
    let out = std::process::Command::new(compiler)
        .args(args)
        .args(["-Wall", "-Wextra", "-Werror", "-pedantic", "-fsyntax-only", "-I"])
        .arg(&inc)
        .arg(&src)
        .output()
        .unwrap_or_else(|e| panic!("{compiler}: {e}"));
    assert!(out.status.success(), "{compiler} {args:?}: {}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn the_header_compiles_as_c99_and_as_cpp() {
    for defs in [&[][..], &["-DO3N_BARE_METAL=1"][..]] {
        compiles("gcc", "c", &[&["-std=c99", "-x", "c"][..], defs].concat());
        compiles("g++", "cpp", &[&["-std=c++11", "-x", "c++"][..], defs].concat());
    }
}
