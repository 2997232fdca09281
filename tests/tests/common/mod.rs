//! Helpers of the two QEMU suites (`firmware.rs`, `firmware_malformed.rs`), included by both
//! with `mod common;`. They stay out of the `o3n_tests` library because `defmt-decoder` and
//! `object` are dev-dependencies.

// Each suite compiles its own copy and uses a part of it.
#![allow(dead_code)]

use std::collections::BTreeSet;
use std::fs;
use std::path::Path;

use object::{Object as _, ObjectSection as _, ObjectSymbol as _, SectionFlags, SectionKind};

/// Writes `bytes` unless the file already holds them (the firmware's build scripts rerun when
/// a blob's time stamp changes).
pub fn write_if_changed(path: &Path, bytes: &[u8]) {
    if fs::read(path).ok().as_deref() != Some(bytes) {
        fs::write(path, bytes).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    }
}

/// The firmware's defmt log frames, as text.
pub fn decode_defmt(elf: &[u8], bytes: &[u8]) -> Vec<String> {
    let table = defmt_decoder::Table::parse(elf).expect("defmt table").expect("no .defmt section");
    let mut dec = table.new_stream_decoder();
    dec.received(bytes);
    let mut out = Vec::new();
    loop {
        match dec.decode() {
            Ok(frame) => out.push(frame.display_message().to_string()),
            Err(defmt_decoder::DecodeError::UnexpectedEof) => break,
            Err(defmt_decoder::DecodeError::Malformed) => panic!("malformed defmt frame"),
        }
    }
    out
}

/// An ELF's memory: allocated sections, where each goes, and the reserved stack.
pub struct Memory {
    /// Flash bytes: code, constants, blobs, and the load image of initialised data.
    pub flash: u64,
    /// RAM bytes: writable sections and the reserved stack.
    pub ram: u64,
    /// The stack the linker script reserves (`_stack_start - _stack_end`).
    pub stack_reserved: u64,
    /// Bytes of the arena's own section (`.o3n_arena`, the product firmware's arena region);
    /// 0 where there is none. Counted in `ram` too.
    pub arena: u64,
    /// Each allocated section: name, size, and "flash", "RAM" or "RAM + flash".
    pub sections: Vec<(String, u64, &'static str)>,
}

/// The one address of the symbols whose name satisfies `pred` (panics on none or several).
pub fn symbol(f: &object::File<'_>, pred: &dyn Fn(&str) -> bool, what: &str) -> u64 {
    let found: Vec<u64> = f
        .symbols()
        .filter(|s| s.name().is_ok_and(pred))
        .map(|s| s.address())
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect();
    assert_eq!(found.len(), 1, "symbol {what}: {found:x?}");
    found[0]
}

/// Flash and RAM of a parsed ELF.
pub fn memory(f: &object::File<'_>) -> Memory {
    let (mut flash, mut ram, mut arena, mut sections) = (0, 0, 0, Vec::new());
    for s in f.sections() {
        let SectionFlags::Elf { sh_flags } = s.flags() else { panic!("not an ELF") };
        const SHF_WRITE: u64 = 0x1;
        const SHF_ALLOC: u64 = 0x2;
        if sh_flags & SHF_ALLOC == 0 || s.size() == 0 {
            continue;
        }
        let name = s.name().unwrap_or("?").to_string();
        if name == ".o3n_arena" {
            arena += s.size();
        }
        // Zero-initialised or uninitialised statics take RAM only; initialised data takes RAM
        // and its load image in flash; everything else (vectors, code, constants, blobs) flash.
        let place = if s.kind() == SectionKind::UninitializedData {
            ram += s.size();
            "RAM"
        } else if sh_flags & SHF_WRITE != 0 {
            ram += s.size();
            flash += s.size();
            "RAM + flash"
        } else {
            flash += s.size();
            "flash"
        };
        sections.push((name, s.size(), place));
    }
    let stack_reserved = symbol(f, &|n| n == "_stack_start", "_stack_start")
        - symbol(f, &|n| n == "_stack_end", "_stack_end");
    Memory { flash, ram: ram + stack_reserved, stack_reserved, arena, sections }
}

/// A golden case's blobs and image, as the firmware suites carry them.
pub struct CaseBlobs {
    /// The case's name (its folder's).
    pub name: String,
    /// Vocabulary entries.
    pub entries: usize,
    /// The calibration blob.
    pub calibration: Vec<u8>,
    /// The int8 vocabulary blob (compiled against the int8 model).
    pub vocab: Vec<u8>,
    /// The case's image, `96 x 384 x 3` RGB.
    pub image: Vec<u8>,
}

/// The int8 model of the reference checkpoint (calibrated on the committed scenes) and each
/// golden case's blobs: what the Rust firmware and the C example carry.
pub fn golden_blobs() -> (Vec<u8>, Vec<CaseBlobs>) {
    use o3n_tests::{case_calibration, case_dirs, case_vocab, checkpoint_bytes, golden_dir};
    let model =
        o3n_host::quantize::convert_int8(&checkpoint_bytes(), &golden_dir().join("calib-scenes"))
            .expect("int8 conversion");
    let cases = case_dirs()
        .into_iter()
        .map(|dir| {
            let name = dir.file_name().and_then(|n| n.to_str()).expect("case name").to_string();
            let (names, text) = case_vocab(&dir);
            CaseBlobs {
                name,
                entries: names.len(),
                calibration: o3n_host::calib::to_blob(&case_calibration(&dir))
                    .expect("calibration"),
                vocab: o3n_host::vocab::compile(&model, &names, &text).expect("vocab").bytes,
                image: o3n_host::image_io::read_rgb_exact(
                    &dir.join("image.png"),
                    o3n_core::TINY.image,
                )
                .expect("image"),
            }
        })
        .collect();
    (model, cases)
}

/// Writes `model` and the cases' blobs where the firmware build scripts read them:
/// `dir/model.o3n`, `dir/cases/<name>/{calibration,vocab}.o3n` (files already holding the same
/// bytes are left alone); a case folder of a case since removed is deleted (it would be
/// compiled in too).
pub fn write_blobs(dir: &Path, model: &[u8], cases: &[CaseBlobs]) {
    fs::create_dir_all(dir.join("cases")).expect("blob folder");
    write_if_changed(&dir.join("model.o3n"), model);
    for c in cases {
        let out = dir.join("cases").join(&c.name);
        fs::create_dir_all(&out).expect("case folder");
        write_if_changed(&out.join("calibration.o3n"), &c.calibration);
        write_if_changed(&out.join("vocab.o3n"), &c.vocab);
    }
    for e in fs::read_dir(dir.join("cases")).expect("cases folder") {
        let path = e.expect("entry").path();
        if !cases.iter().any(|c| path.file_name() == Some(c.name.as_ref())) {
            fs::remove_dir_all(&path).expect("remove a stale case folder");
        }
    }
}

/// Runs `cmd`, failing the test if it does not succeed.
pub fn run_ok(cmd: &mut std::process::Command, what: &str) -> std::process::Output {
    let out = cmd.output().unwrap_or_else(|e| panic!("{what}: cannot start: {e}"));
    assert!(
        out.status.success(),
        "{what} failed ({}):\n{}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Builds the Rust firmware (`firmware-sim/`) for `board` with the blobs of folder `blobs`;
/// returns the ELF's path.
pub fn build_firmware(board: &o3n_tests::Board, blobs: &Path) -> std::path::PathBuf {
    let fw = o3n_tests::repo_dir().join("firmware-sim");
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
    let out = run_ok(
        std::process::Command::new(cargo)
            .current_dir(&fw)
            .args(["build", "--release", "--locked", "--bin", "o3n-firmware"])
            .args(["--message-format", "json-render-diagnostics", "--target", board.target])
            .arg("--target-dir")
            .arg(fw.join("target"))
            .env("O3N_FW_BLOBS", blobs)
            .env("DEFMT_LOG", "info")
            .stderr(std::process::Stdio::inherit()),
        &format!("cargo build of the firmware for {}", board.target),
    );
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|m| m["reason"] == "compiler-artifact" && m["target"]["name"] == "o3n-firmware")
        .find_map(|m| m["executable"].as_str().map(std::path::PathBuf::from))
        .expect("cargo reported no firmware executable")
}

/// The time-out of one QEMU run: `O3N_QEMU_TIMEOUT_S` seconds, else `default_s`.
pub fn qemu_timeout(default_s: u64) -> std::time::Duration {
    let s = std::env::var("O3N_QEMU_TIMEOUT_S").ok().and_then(|s| s.parse().ok());
    std::time::Duration::from_secs(s.unwrap_or(default_s))
}

/// Waits for `child`; past `timeout` kills it and returns `None` (a hang).
pub fn wait_timeout(
    child: &mut std::process::Child,
    timeout: std::time::Duration,
) -> Option<std::process::ExitStatus> {
    let start = std::time::Instant::now();
    loop {
        if let Some(s) = child.try_wait().expect("wait for a child process") {
            return Some(s);
        }
        if start.elapsed() > timeout {
            let _ = child.kill();
            let _ = child.wait();
            return None;
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
}
