//! Per-block times of the f32 pass on case `a-default`: an [`Observer`] timestamps every block
//! output as the pass hands it over, so the gap between two callbacks is the time of the block
//! that ends at the second (row 13, merge, ends when `infer_observed` returns). The pass runs
//! `--warmup` times untimed, then `--runs` times; the table gives each block's median, its
//! minimum and its median throughput.
//!
//! ```sh
//! cargo bench -p o3n-tests --bench f32_blocks -- --runs 21 --warmup 3
//! ```
//!
//! Two rows hold a little of the next SPEC row's work, as the pipeline schedules it: the
//! occupancy head's argmax (one byte per voxel of the 64 x 64 x 8 grid) runs after the
//! `09_occupancy_logits` callback and is timed with `10_distiller`.

mod common;

use std::ops::ControlFlow;
use std::time::{Duration, Instant};

use common::{arg, median, ms, Inputs, BLOCK_MACS, CASE, PASS_MACS};
use o3n_core::Observer;

/// Timestamps of one pass's block callbacks, in order.
struct Stamps(Vec<(&'static str, Instant)>);

impl Observer for Stamps {
    fn block(&mut self, name: &'static str, _shape: &[usize], _data: &[f32]) -> ControlFlow<()> {
        self.0.push((name, Instant::now()));
        ControlFlow::Continue(())
    }
}

/// The SPEC row (`BLOCK_MACS` index) of a callback name: its two-digit prefix.
fn row_of(name: &str) -> usize {
    name.get(..2).and_then(|p| p.parse().ok()).unwrap_or_else(|| panic!("block name {name}"))
}

fn gmacs(macs: u64, d: Duration) -> String {
    if macs == 0 {
        "-".into()
    } else {
        format!("{:.2}", macs as f64 / d.as_secs_f64() / 1e9)
    }
}

fn main() {
    // `cargo bench` passes `--bench` and any filter; only our two flags mean anything here.
    let args: Vec<String> = std::env::args().collect();
    let runs = arg(&args, "--runs", 21).max(1);
    let warmup = arg(&args, "--warmup", 3);

    let inputs = Inputs::load();
    let mut pass = inputs.pass();
    let rows = BLOCK_MACS.len();
    let mut per_row: Vec<Vec<Duration>> = vec![Vec::with_capacity(runs); rows];
    let mut whole = Vec::with_capacity(runs);
    let mut stamps = Stamps(Vec::with_capacity(32));
    for i in 0..warmup + runs {
        stamps.0.clear();
        let t0 = Instant::now();
        pass.infer_observed(&mut stamps);
        let end = Instant::now();
        if i < warmup {
            continue;
        }
        // The end of each row: its last callback (merge has none: the pass's end).
        let mut ends = vec![None; rows];
        for &(name, t) in &stamps.0 {
            ends[row_of(name)] = Some(t);
        }
        ends[rows - 1] = Some(end);
        let mut prev = t0;
        for (r, e) in ends.iter().enumerate() {
            let e = e.unwrap_or_else(|| panic!("no callback for row {}", BLOCK_MACS[r].0));
            per_row[r].push(e - prev);
            prev = e;
        }
        whole.push(end - t0);
    }

    let mins: Vec<Duration> = per_row.iter().map(|v| *v.iter().min().unwrap()).collect();
    let meds: Vec<Duration> = per_row.iter_mut().map(|v| median(v)).collect();
    let whole_min = *whole.iter().min().unwrap();
    let whole_med = median(&mut whole);
    let sum_med: Duration = meds.iter().sum();

    println!(
        "o3n-core f32 pass, case {CASE}, {runs} timed runs after {warmup} warm-up, one thread\n"
    );
    println!("| block | median ms | min ms | share | MACs | GMAC/s (median) |");
    println!("|---|---:|---:|---:|---:|---:|");
    for (r, &(name, macs)) in BLOCK_MACS.iter().enumerate() {
        println!(
            "| {name} | {:.2} | {:.2} | {:.1} % | {} | {} |",
            ms(meds[r]),
            ms(mins[r]),
            100.0 * meds[r].as_secs_f64() / sum_med.as_secs_f64(),
            thousands(macs),
            gmacs(macs, meds[r]),
        );
    }
    println!(
        "| whole pass | {:.2} | {:.2} | | {} | {} |",
        ms(whole_med),
        ms(whole_min),
        thousands(PASS_MACS),
        gmacs(PASS_MACS, whole_med),
    );
    println!("\n(sum of the block medians: {:.2} ms)", ms(sum_med));
}

fn thousands(n: u64) -> String {
    let s = n.to_string();
    let mut out = String::new();
    for (i, c) in s.chars().enumerate() {
        if i > 0 && (s.len() - i) % 3 == 0 {
            out.push(',');
        }
        out.push(c);
    }
    out
}
