//! What the commands print: lines on stdout that a closed pipe does not fail, progress bars on
//! stderr, counts with thousands separators.

use indicatif::{ProgressBar, ProgressStyle};

/// Print a line on stdout, ignoring a closed pipe (`o3n run ... | head` must not fail the run).
pub fn say(line: impl std::fmt::Display) {
    use std::io::Write as _;
    let _ = writeln!(std::io::stdout(), "{line}");
}

/// A progress bar for `n` items on stderr (hidden when stderr is not a terminal, and for a
/// single item).
pub fn progress(n: usize) -> ProgressBar {
    if n < 2 {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::new(n as u64);
    if let Ok(style) = ProgressStyle::with_template("{bar:40} {pos}/{len} {elapsed} {msg}") {
        pb.set_style(style);
    }
    pb
}

/// `1234567` as `1,234,567`.
pub fn thousands(n: usize) -> String {
    let s = n.to_string();
    let mut out = String::new();
    for (i, ch) in s.chars().enumerate() {
        if i > 0 && (s.len() - i) % 3 == 0 {
            out.push(',');
        }
        out.push(ch);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thousands_groups_digits() {
        assert_eq!(
            (thousands(0), thousands(999), thousands(1000)),
            ("0".into(), "999".into(), "1,000".into())
        );
        assert_eq!(thousands(1234567), "1,234,567");
    }
}
