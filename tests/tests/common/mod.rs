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
    let (mut flash, mut ram, mut sections) = (0, 0, Vec::new());
    for s in f.sections() {
        let SectionFlags::Elf { sh_flags } = s.flags() else { panic!("not an ELF") };
        const SHF_WRITE: u64 = 0x1;
        const SHF_ALLOC: u64 = 0x2;
        if sh_flags & SHF_ALLOC == 0 || s.size() == 0 {
            continue;
        }
        let name = s.name().unwrap_or("?").to_string();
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
    Memory { flash, ram: ram + stack_reserved, stack_reserved, sections }
}
