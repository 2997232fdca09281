//! What the fuzz targets share: 16-byte aligned copies of the input (blobs are parsed in place),
//! the checksum repair that lets mutations reach past the CRC, the errors a parser may give,
//! and the fixed blobs of the inference targets (built by `seed.sh` into `work/`).

use o3n_core::blob::checksum;
use o3n_core::Error;

/// Bytes in 16-byte aligned memory.
pub struct Aligned {
    words: Vec<u128>,
    len: usize,
}

impl Aligned {
    /// A copy of `bytes`.
    pub fn new(bytes: &[u8]) -> Self {
        let mut words = vec![0u128; bytes.len().div_ceil(16)];
        words_mut(&mut words)[..bytes.len()].copy_from_slice(bytes);
        Aligned { words, len: bytes.len() }
    }

    /// The bytes.
    pub fn bytes(&self) -> &[u8] {
        &words(&self.words)[..self.len]
    }

    /// Write the checksum the header's `total_len` bytes need, when the input holds a header
    /// and that many bytes; returns whether it did. A fuzzed blob almost never carries its
    /// own CRC, so without this every mutation would stop at `BadChecksum`.
    pub fn repair_checksum(&mut self) -> bool {
        let len = self.len;
        let b = &mut words_mut(&mut self.words)[..len];
        if b.len() < 32 {
            return false;
        }
        let total = u32::from_le_bytes([b[24], b[25], b[26], b[27]]) as usize;
        if total < 32 || total > b.len() {
            return false;
        }
        let crc = checksum(&b[..total]);
        b[28..32].copy_from_slice(&crc.to_le_bytes());
        true
    }
}

fn words(w: &[u128]) -> &[u8] {
    bytemuck::cast_slice(w)
}

fn words_mut(w: &mut [u128]) -> &mut [u8] {
    bytemuck::cast_slice_mut(w)
}

/// Panics unless `e` is an error a blob parser documents (`docs/FORMAT.md`): anything else
/// (`Internal`, an inference-time error) is a bug.
pub fn assert_parse_error(e: Error) {
    use Error::*;
    let ok = matches!(
        e,
        Truncated
            | BadMagic
            | UnsupportedVersion
            | WrongPreset
            | ShapeHashMismatch
            | BadChecksum
            | WrongPrecision
            | BadTensorEntry
            | TensorOutOfBounds
            | Misaligned
            | MissingTensor
            | WrongShape
            | WrongDtype
            | NonFiniteWeight
            | BadQuantParam
            | VocabTooLarge
            | VocabDimension
            | BadVocabEntry
            | CalibrationIndexOutOfRange
            | WrongImageSize
    );
    assert!(ok, "a parser returned {e:?}");
}

/// Run `parse` (a parser and the checks of what it accepts) on the input as given, then with
/// its checksum repaired; its error must be a parser's.
pub fn parse_both(data: &[u8], parse: impl Fn(&[u8]) -> Result<(), Error>) {
    let mut a = Aligned::new(data);
    if let Err(e) = parse(a.bytes()) {
        assert_parse_error(e);
    }
    if a.repair_checksum() {
        if let Err(e) = parse(a.bytes()) {
            assert_parse_error(e);
        }
    }
}

/// A blob of `work/` (made by `seed.sh`), aligned and leaked: the inference targets parse it
/// once and keep the views for the whole run.
pub fn work_blob(name: &str) -> &'static [u8] {
    let dir = std::env::var("O3N_FUZZ_WORK")
        .unwrap_or_else(|_| concat!(env!("CARGO_MANIFEST_DIR"), "/work").to_string());
    let path = std::path::Path::new(&dir).join(name);
    let bytes = std::fs::read(&path)
        .unwrap_or_else(|e| panic!("{}: {e} (run tests/fuzz/seed.sh first)", path.display()));
    Box::leak(Box::new(Aligned::new(&bytes))).bytes()
}

/// The input as an image of exactly `n` bytes: repeated to length (zeros for an empty input).
pub fn image_of(data: &[u8], n: usize) -> Vec<u8> {
    if data.is_empty() {
        return vec![0; n];
    }
    data.iter().copied().cycle().take(n).collect()
}

/// Panics unless every label is a vocabulary id, 254 (occupied, unnamed) or 255 (empty).
pub fn assert_labels(labels: &[u8], nc: usize) {
    if let Some(bad) = labels.iter().position(|&l| usize::from(l) >= nc && l < 254) {
        panic!("label {} at voxel {bad} with {nc} vocabulary entries", labels[bad]);
    }
}
