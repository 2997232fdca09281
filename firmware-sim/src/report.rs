//! What a firmware run reports, and the pieces both ends of the parity test share: the hashes
//! of the outputs (the same SHA-256 digests `tests/int8-hashes.json` pins), the line format the
//! host parses out of the decoded defmt log, and the exit codes.

use core::ops::ControlFlow;

use o3n_core::qops::QParams;
use o3n_core::Observer;
use sha2::{Digest, Sha256};

/// The block whose int8 output is hashed as it streams past (it is not kept in the arena).
pub const LOGITS_BLOCK: &str = "09_occupancy_logits";

/// The first word of the log line that carries a run's results (see [`ResultLine`]).
pub const RESULT_TAG: &str = "o3n-result";

/// The first word of the log lines that name, after the pass, the block outputs the pass
/// handed its observer, in order: `o3n-block <k> <name>` for each, then `o3n-block blocks=<n>`
/// (how many it handed over; more than were named if the firmware's record overflowed). The
/// k-th names the k-th pair of the profile's markers (`docs/FIRMWARE.md`, "Per block").
pub const BLOCK_TAG: &str = "o3n-block";

pub use crate::common::exit;

/// SHA-256 of `data`.
pub fn sha256(data: &[u8]) -> [u8; 32] {
    Sha256::digest(data).into()
}

/// Lower-case hex of a digest.
pub fn hex(d: &[u8; 32]) -> [u8; 64] {
    const DIGITS: &[u8; 16] = b"0123456789abcdef";
    let mut out = [0u8; 64];
    for (o, b) in out.chunks_exact_mut(2).zip(d) {
        o[0] = DIGITS[usize::from(b >> 4)];
        o[1] = DIGITS[usize::from(b & 15)];
    }
    out
}

/// An [`Observer`] that hashes the int8 occupancy logits as they pass.
#[derive(Default)]
pub struct LogitHash {
    /// SHA-256 of the logits' bytes (i8 as u8), once they have passed.
    pub digest: Option<[u8; 32]>,
}

impl Observer for LogitHash {
    fn qblock(
        &mut self,
        name: &'static str,
        _shape: &[usize],
        data: &[i8],
        _q: QParams,
    ) -> ControlFlow<()> {
        if name == LOGITS_BLOCK {
            self.digest = Some(sha256(bytemuck::cast_slice(data)));
        }
        ControlFlow::Continue(())
    }
}

/// The results of one run, as the firmware logs them on one line:
/// `o3n-result case=<name> labels_sha256=<hex> logits_sha256=<hex> arena_bytes=<n>
/// stack_bytes=<n>` (fields separated by single spaces, in this order).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ResultLine<'a> {
    /// The golden case's name.
    pub case: &'a str,
    /// SHA-256 of the labels, hex.
    pub labels_sha256: &'a str,
    /// SHA-256 of the int8 logits, hex.
    pub logits_sha256: &'a str,
    /// Arena bytes the plan used.
    pub arena_bytes: usize,
    /// Stack high-water mark in bytes (from the painted stack).
    pub stack_bytes: usize,
}

impl<'a> ResultLine<'a> {
    /// Parse one decoded log message; `None` if it is not a well-formed result line.
    pub fn parse(line: &'a str) -> Option<ResultLine<'a>> {
        let mut it = line.split(' ');
        if it.next()? != RESULT_TAG {
            return None;
        }
        let mut field = |key: &str| it.next()?.strip_prefix(key)?.strip_prefix('=');
        let r = ResultLine {
            case: field("case")?,
            labels_sha256: field("labels_sha256")?,
            logits_sha256: field("logits_sha256")?,
            arena_bytes: field("arena_bytes")?.parse().ok()?,
            stack_bytes: field("stack_bytes")?.parse().ok()?,
        };
        it.next().is_none().then_some(r)
    }
}

pub use crate::common::Blob;

#[cfg(test)]
mod tests {
    use std::borrow::ToOwned;

    use super::*;

    #[test]
    fn hex_of_a_known_digest() {
        let d = sha256(b"abc");
        assert_eq!(
            core::str::from_utf8(&hex(&d)).unwrap(),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }

    #[test]
    fn result_lines_parse_strictly() {
        let l = "o3n-result case=a-default labels_sha256=ab logits_sha256=cd arena_bytes=10 stack_bytes=20";
        assert_eq!(
            ResultLine::parse(l),
            Some(ResultLine {
                case: "a-default",
                labels_sha256: "ab",
                logits_sha256: "cd",
                arena_bytes: 10,
                stack_bytes: 20
            })
        );
        assert_eq!(ResultLine::parse("o3n-result case=a"), None);
        assert_eq!(ResultLine::parse(&(l.to_owned() + " extra=1")), None);
        assert_eq!(ResultLine::parse(&l.replace("arena_bytes=10", "arena_bytes=x")), None);
        assert_eq!(ResultLine::parse("hello"), None);
    }

    #[test]
    fn blobs_are_16_aligned() {
        static B: Blob<[u8; 3]> = Blob([1, 2, 3]);
        let b: &Blob<[u8]> = &B;
        assert_eq!(b.bytes().as_ptr() as usize % 16, 0);
        assert_eq!(b.bytes(), &[1, 2, 3]);
    }
}
