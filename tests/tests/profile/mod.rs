//! The firmware suite's per-block profile and its instruction gate (`firmware.rs` includes it
//! with `mod profile;`).
//!
//! - [`Counts`]: what the QEMU plugin (`firmware-sim/plugin/icount.c`) wrote: the counter at
//!   every entry of a marker of `firmware-sim/src/firmware/profile.rs`, in order.
//! - [`Profile`]: those entries and the block names the firmware logs after the pass
//!   ([`block_names`]) as instructions per block output, the observer's apart.
//! - [`Schedule`]: the same names from the host's int8 pass, and where OCA's guidance runs in
//!   it (its MACs are counted where its instructions are).
//! - [`block_table`]: per block as `o3n footprint` names them, both boards side by side.
//! - The committed figures: the section of `docs/FIRMWARE.md` between [`SECTION_BEGIN`] and
//!   [`SECTION_END`], written by the suite when `O3N_BLESS` is set ([`replace_section`]), and
//!   read back for the gate ([`committed_pass`], [`gate`]).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::ops::ControlFlow;

use o3n_core::qops::QParams;
use o3n_core::{qtensor as qt, Observer, Preset};
use o3n_host::console::thousands;

/// The plugin's markers: the names the suite gives their addresses on the plugin's command line
/// (and the plugin writes back), and the firmware functions they are the entries of.
pub const MARKERS: [(&str, &str); 4] = [
    ("begin", "o3n_mark_inference_begin"),
    ("end", "o3n_mark_inference_end"),
    ("block", "o3n_mark_block_done"),
    ("observed", "o3n_mark_observer_done"),
];

/// The name of the stretch after the last block output: the merge into the labels (the SPEC
/// table's `13_labels`, the footprint's `13_merge`).
pub const TAIL: &str = "13_labels";

/// A whole-pass count may exceed the committed one by this many percent.
pub const TOLERANCE_PERCENT: u64 = 3;

/// The case the gate and the per-block table are measured on.
pub const GATE_CASE: &str = "a-default";

/// The first line of the figures section of `docs/FIRMWARE.md`.
pub const SECTION_BEGIN: &str = "<!-- figures: begin. Written by tests/tests/firmware.rs when \
     O3N_BLESS is set; its gate reads the a-default pass counts here. Do not edit by hand. -->";
/// The last line of the figures section.
pub const SECTION_END: &str = "<!-- figures: end -->";

/// The command that measures and, with `O3N_BLESS=1`, rewrites the committed figures.
pub const BLESS: &str =
    "O3N_BLESS=1 cargo test --release --locked -p o3n-tests --test firmware -- --ignored --nocapture";

/// The plugin's output file.
#[derive(Debug, PartialEq, Eq)]
pub struct Counts {
    /// Instructions from reset to exit.
    pub total: u64,
    /// Every entry of a marker: its name and the counter then, in order.
    pub hits: Vec<(String, u64)>,
}

impl Counts {
    /// Parse the plugin's `total=N` and `NAME=N` lines; an `error=` line (hits lost) is an
    /// error.
    pub fn parse(text: &str) -> Result<Counts, String> {
        let (mut total, mut hits) = (None, Vec::new());
        for line in text.lines() {
            let (k, v) = line.split_once('=').ok_or_else(|| format!("plugin line {line:?}"))?;
            if k == "error" {
                return Err(format!("the plugin lost marker entries: {v}"));
            }
            let v: u64 = v.parse().map_err(|_| format!("plugin line {line:?}"))?;
            if k == "total" {
                total = Some(v);
            } else {
                hits.push((k.to_string(), v));
            }
        }
        Ok(Counts { total: total.ok_or("the plugin wrote no total")?, hits })
    }

    /// The counter at the one entry of marker `name`; `None` if it was entered never or more
    /// than once.
    pub fn once(&self, name: &str) -> Option<u64> {
        let mut it = self.hits.iter().filter(|(k, _)| k == name);
        match (it.next(), it.next()) {
            (Some(&(_, v)), None) => Some(v),
            _ => None,
        }
    }
}

/// The block names of a firmware log: the `o3n-block <k> <name>` lines in order, checked
/// against the `o3n-block blocks=<n>` line after them.
pub fn block_names(log: &[String]) -> Result<Vec<String>, String> {
    use o3n_firmware_sim::report::BLOCK_TAG;
    let mut names = Vec::new();
    let mut count = None;
    for l in log {
        let Some(rest) = l.strip_prefix(BLOCK_TAG).and_then(|r| r.strip_prefix(' ')) else {
            continue;
        };
        if let Some(n) = rest.strip_prefix("blocks=") {
            count = Some(n.parse::<usize>().map_err(|_| format!("log line {l:?}"))?);
        } else {
            let (k, name) = rest.split_once(' ').ok_or_else(|| format!("log line {l:?}"))?;
            if k.parse::<usize>().ok() != Some(names.len()) || count.is_some() {
                return Err(format!("log line {l:?} out of order"));
            }
            names.push(name.to_string());
        }
    }
    match count {
        Some(n) if n == names.len() => Ok(names),
        Some(n) => Err(format!("the pass handed over {n} blocks, {} named", names.len())),
        None => Err("no block count in the log".into()),
    }
}

/// One run's instructions per block output.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Profile {
    /// The whole pass, marker to marker.
    pub pass: u64,
    /// Per block output in the pass's order, then [`TAIL`]: the instructions from the previous
    /// output's observer (or the pass's start) to this output (or the pass's end).
    pub segments: Vec<(String, u64)>,
    /// The instructions inside the observer, all outputs together (the firmware's logit hash
    /// and the profile's own records).
    pub observer: u64,
}

impl Profile {
    /// The markers' entries as the blocks `names`: `begin`, then a `block` and an `observed`
    /// entry per name, then `end`, and nothing else.
    pub fn new(counts: &Counts, names: &[String]) -> Result<Profile, String> {
        let hits = &counts.hits;
        let want = 2 * names.len() + 2;
        let order = || {
            let seq: Vec<&str> = hits.iter().map(|(k, _)| k.as_str()).collect();
            format!("{} marker entries for {} blocks: {seq:?}", hits.len(), names.len())
        };
        if hits.len() != want
            || hits[0].0 != "begin"
            || hits[want - 1].0 != "end"
            || hits[1..want - 1].chunks(2).any(|p| p[0].0 != "block" || p[1].0 != "observed")
        {
            return Err(order());
        }
        if hits.windows(2).any(|w| w[1].1 < w[0].1) {
            return Err(format!("the counter went back: {}", order()));
        }
        let (mut segments, mut observer, mut from) = (Vec::new(), 0, hits[0].1);
        for (name, p) in names.iter().zip(hits[1..want - 1].chunks(2)) {
            segments.push((name.clone(), p[0].1 - from));
            observer += p[1].1 - p[0].1;
            from = p[1].1;
        }
        segments.push((TAIL.to_string(), hits[want - 1].1 - from));
        Ok(Profile { pass: hits[want - 1].1 - hits[0].1, segments, observer })
    }
}

/// An observer that records the block names of the host's int8 pass, and before which of them
/// OCA's guidance (`gs`) is reported, around `inner`.
#[derive(Default)]
pub struct Schedule<O> {
    /// The observer that sees the pass.
    pub inner: O,
    /// The block outputs in order.
    pub names: Vec<&'static str>,
    /// The index in `names` of the output whose stretch computes the guidance.
    pub guidance_in: Option<usize>,
}

impl<O: Observer> Observer for Schedule<O> {
    fn qtensor(&mut self, id: u16, data: &[i8], q: QParams) {
        if id == qt::OCA + qt::oca::GS {
            self.guidance_in.get_or_insert(self.names.len());
        }
        self.inner.qtensor(id, data, q);
    }

    fn qblock(
        &mut self,
        name: &'static str,
        shape: &[usize],
        data: &[i8],
        q: QParams,
    ) -> ControlFlow<()> {
        self.names.push(name);
        self.inner.qblock(name, shape, data, q)
    }
}

/// The two-digit SPEC row of a block or block output name (`07_voxelise_l2` -> `07`).
fn row(name: &str) -> &str {
    name.get(..2).unwrap_or(name)
}

/// MACs per block as `o3n footprint` counts them (`footprint::block_macs`), with OCA's
/// guidance 1x1 (`gs`, which the footprint counts in `12_oca`) moved to the block in whose
/// stretch the int8 pass computes it (`guidance_in`, a block output name).
pub fn block_macs(p: &Preset, nc: usize, guidance_in: &str) -> Vec<(&'static str, u64)> {
    let mut macs = o3n_host::footprint::block_macs(p, nc);
    let oca = p.cube(p.oca_scale);
    let gs = (o3n_core::blocks::oca::GUIDE * p.f3d * oca[0] * oca[1] * oca[2]) as u64;
    let from = macs.iter().position(|(n, _)| row(n) == "12").expect("12_oca");
    let to = macs.iter().position(|(n, _)| row(n) == row(guidance_in)).expect("guidance block");
    assert!(macs[from].1 >= gs, "12_oca counts fewer MACs than its guidance");
    macs[from].1 -= gs;
    macs[to].1 += gs;
    macs
}

fn percent(part: u64, whole: u64) -> String {
    format!("{:.1} %", 100.0 * part as f64 / whole.max(1) as f64)
}

fn per_mac(instructions: u64, macs: u64) -> String {
    if macs == 0 {
        "–".into()
    } else {
        format!("{:.2}", instructions as f64 / macs as f64)
    }
}

/// The per-block table: one row per block of `macs` (the footprint's names, each the sum of
/// its outputs' stretches), the observer, and the whole pass; per board (`(label, profile)`)
/// its instructions, their share of the pass, and instructions per MAC.
pub fn block_table(macs: &[(&'static str, u64)], boards: &[(&str, &Profile)]) -> String {
    // Rows: name, MACs (none for the observer), instructions per board.
    let mut rows: Vec<(String, Option<u64>, Vec<u64>)> =
        macs.iter().map(|(n, m)| (format!("`{n}`"), Some(*m), vec![0; boards.len()])).collect();
    for (b, (label, p)) in boards.iter().enumerate() {
        let mut last = 0;
        for (name, n) in &p.segments {
            let i = macs
                .iter()
                .position(|(m, _)| row(m) == row(name))
                .unwrap_or_else(|| panic!("{label}: block output {name} has no footprint block"));
            assert!(i >= last, "{label}: block output {name} out of the footprint's order");
            rows[i].2[b] += n;
            last = i;
        }
    }
    let observer = boards.iter().map(|(_, p)| p.observer).collect();
    rows.push(("the firmware's observer".into(), None, observer));
    let total = macs.iter().map(|(_, m)| m).sum();
    rows.push(("**whole pass**".into(), Some(total), boards.iter().map(|(_, p)| p.pass).collect()));

    let mut md = String::from("| block | MACs |");
    for (label, _) in boards {
        write!(md, " {label} instructions | share | per MAC |").unwrap();
    }
    md += "\n|---|---:|";
    md += &"---:|---:|---:|".repeat(boards.len());
    md += "\n";
    for (name, m, counts) in rows {
        write!(md, "| {name} | {} |", m.map_or("–".into(), |m| thousands(m as usize))).unwrap();
        for (n, (_, p)) in counts.into_iter().zip(boards) {
            let pm = m.map_or("–".into(), |m| per_mac(n, m));
            write!(md, " {} | {} | {pm} |", thousands(n as usize), percent(n, p.pass)).unwrap();
        }
        md += "\n";
    }
    md
}

/// Where the figures section's lines start and end in `doc`.
fn bounds(doc: &str) -> Result<(usize, usize), String> {
    let start = doc.find(SECTION_BEGIN).ok_or("no figures section (its begin comment)")?;
    let start = start + SECTION_BEGIN.len();
    let len = doc[start..].find(SECTION_END).ok_or("the figures section has no end comment")?;
    Ok((start, start + len))
}

/// The lines between [`SECTION_BEGIN`] and [`SECTION_END`] in `doc`.
pub fn section(doc: &str) -> Result<&str, String> {
    let (start, end) = bounds(doc)?;
    Ok(doc[start..end].trim_matches('\n'))
}

/// `doc` with its figures section's lines replaced by `body`.
pub fn replace_section(doc: &str, body: &str) -> Result<String, String> {
    let (start, end) = bounds(doc)?;
    Ok(format!("{}\n{}\n{}", &doc[..start], body.trim_matches('\n'), &doc[end..]))
}

/// The pass's instructions on `case` per board (the `board` column) in the section's table
/// whose header has `board`, `case` and `instructions (pass)` columns.
pub fn committed_pass(section: &str, case: &str) -> Result<BTreeMap<String, u64>, String> {
    let cells = |l: &str| -> Vec<String> {
        l.trim().trim_matches('|').split('|').map(|c| c.trim().to_string()).collect()
    };
    let mut lines = section.lines();
    let cols = loop {
        let l = lines.next().ok_or("no table with board, case and instructions (pass)")?;
        let c = cells(l);
        let at = |h: &str| c.iter().position(|x| x == h);
        if let (Some(b), Some(k), Some(n)) = (at("board"), at("case"), at("instructions (pass)")) {
            break (b, k, n);
        }
    };
    let mut out = BTreeMap::new();
    for l in lines.skip(1).take_while(|l| l.trim_start().starts_with('|')) {
        let c = cells(l);
        if c.get(cols.1).map(String::as_str) != Some(case) {
            continue;
        }
        let (Some(board), Some(n)) = (c.get(cols.0), c.get(cols.2)) else {
            return Err(format!("table row {l:?}"));
        };
        let n = n.replace(',', "").parse().map_err(|_| format!("table row {l:?}"))?;
        out.insert(board.clone(), n);
    }
    Ok(out)
}

/// Whether `measured` instructions pass against the `committed` ones: at most
/// [`TOLERANCE_PERCENT`] more (fewer always pass); the error names both and how to re-bless.
pub fn gate(board: &str, measured: u64, committed: u64) -> Result<(), String> {
    if u128::from(measured) * 100 <= u128::from(committed) * u128::from(100 + TOLERANCE_PERCENT) {
        return Ok(());
    }
    Err(format!(
        "{board}: the int8 pass on {GATE_CASE} ran {} instructions, {:+.2} % against the {} \
         committed in docs/FIRMWARE.md (at most +{TOLERANCE_PERCENT} % passes). Find the \
         block in the per-block table of results.md; if the cost is intended, rerun with \
         `{BLESS}` and commit docs/FIRMWARE.md",
        thousands(measured as usize),
        100.0 * (measured as f64 / committed as f64 - 1.0),
        thousands(committed as usize),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn counts(text: &str) -> Counts {
        Counts::parse(text).unwrap()
    }

    #[test]
    fn plugin_output_parses_in_order() {
        let c = counts("total=100\nbegin=10\nblock=15\nobserved=17\nend=30\n");
        assert_eq!(c.total, 100);
        assert_eq!(c.once("begin"), Some(10));
        assert_eq!(c.once("end"), Some(30));
        assert_eq!(c.hits[1], ("block".to_string(), 15));
        assert!(Counts::parse("begin=1\n").is_err());
        assert!(Counts::parse("total=1\nerror=out of memory\n").is_err());
        assert!(Counts::parse("total=x\n").is_err());
    }

    #[test]
    fn a_profile_splits_the_pass_at_the_markers() {
        let c =
            counts("total=200\nbegin=10\nblock=15\nobserved=17\nblock=40\nobserved=50\nend=60\n");
        let names = ["00_a".to_string(), "01_b".to_string()];
        let p = Profile::new(&c, &names).unwrap();
        assert_eq!(p.pass, 50);
        assert_eq!(p.observer, 12);
        let want = [("00_a", 5), ("01_b", 23), (TAIL, 10)];
        assert_eq!(p.segments, want.map(|(n, v)| (n.to_string(), v)));
        assert_eq!(p.segments.iter().map(|s| s.1).sum::<u64>() + p.observer, p.pass);
        // A name more or less than the pairs, a pair out of order, a counter going back.
        assert!(Profile::new(&c, &names[..1]).is_err());
        let c = counts("total=9\nbegin=1\nobserved=2\nblock=3\nend=4\n");
        assert!(Profile::new(&c, &names[..1]).is_err());
        let c = counts("total=9\nbegin=5\nblock=3\nobserved=4\nend=6\n");
        assert!(Profile::new(&c, &names[..1]).is_err());
    }

    #[test]
    fn block_names_need_their_count() {
        let log = |ls: &[&str]| ls.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        let ok = log(&["x", "o3n-block 0 00_input", "o3n-block 1 01_e", "o3n-block blocks=2"]);
        assert_eq!(block_names(&ok).unwrap(), ["00_input", "01_e"]);
        assert!(block_names(&log(&["o3n-block 0 00_input", "o3n-block blocks=3"])).is_err());
        assert!(block_names(&log(&["o3n-block 1 00_input", "o3n-block blocks=1"])).is_err());
        assert!(block_names(&log(&["o3n-block 0 00_input"])).is_err());
    }

    #[test]
    fn the_gate_allows_three_percent_more_and_any_fewer() {
        assert!(gate("M7", 103, 100).is_ok());
        assert!(gate("M7", 1_030_000_000, 1_000_000_000).is_ok());
        assert!(gate("M7", 1_030_000_001, 1_000_000_000).is_err());
        assert!(gate("M7", 1, 1_000_000_000).is_ok());
        let e = gate("M7", 8_600_000_000, 8_285_014_529).unwrap_err();
        assert!(e.contains("8,600,000,000") && e.contains("8,285,014,529"), "{e}");
        assert!(e.contains("O3N_BLESS=1"), "{e}");
    }

    #[test]
    fn a_section_is_replaced_between_its_comments() {
        let doc = format!("head\n{SECTION_BEGIN}\nold\n{SECTION_END}\ntail\n");
        assert_eq!(section(&doc).unwrap(), "old");
        let new = replace_section(&doc, "new\nlines\n").unwrap();
        assert_eq!(new, format!("head\n{SECTION_BEGIN}\nnew\nlines\n{SECTION_END}\ntail\n"));
        assert_eq!(replace_section(&new, "old").unwrap(), doc);
        assert!(section("no section").is_err());
    }

    /// The committed docs/FIRMWARE.md carries a figure for each board for the gate (a hand edit
    /// that breaks the table fails here, in the plain test run, not only in the QEMU suite).
    #[test]
    fn the_committed_figures_name_both_boards() {
        let path = o3n_tests::repo_dir().join("docs/FIRMWARE.md");
        let doc = std::fs::read_to_string(&path).expect("docs/FIRMWARE.md");
        let committed = committed_pass(section(&doc).unwrap(), GATE_CASE).unwrap();
        for b in &o3n_tests::BOARDS {
            assert!(committed.get(b.name).is_some_and(|&n| n > 0), "{}: {committed:?}", b.name);
        }
    }

    #[test]
    fn guidance_macs_move_with_the_guidance() {
        let p = &o3n_core::TINY;
        let plain = o3n_host::footprint::block_macs(p, 6);
        let moved = block_macs(p, 6, "11_cost");
        let total = |m: &[(&str, u64)]| m.iter().map(|x| x.1).sum::<u64>();
        assert_eq!(total(&plain), total(&moved));
        assert_eq!(moved[11].1 - plain[11].1, 8 * 16 * 4096);
        assert_eq!(block_macs(p, 6, "12_oca"), plain);
    }
}
