//! The whole f32 and int8 passes on case `a-default`, one thread, timed in turn (f32, int8,
//! f32, ...) so that a change in the machine's load falls on both alike: `--warmup` untimed
//! rounds, then `--runs` timed ones; each pass's median and minimum. The labels of every pass
//! must be those of its first (the timing is of the real computation).
//!
//! ```sh
//! cargo bench -p o3n-tests --bench passes -- --runs 21 --warmup 3
//! ```
//!
//! `tests/reference/bench.sh` runs it beside the PyTorch reference and prints the ratios
//! (`docs/PERFORMANCE.md`).

mod common;

use std::time::{Duration, Instant};

use common::{arg, median, ms, Inputs, CASE};

fn main() {
    // `cargo bench` passes `--bench` and any filter; only our two flags mean anything here.
    let args: Vec<String> = std::env::args().collect();
    let runs = arg(&args, "--runs", 21).max(1);
    let warmup = arg(&args, "--warmup", 3);

    let f32_inputs = Inputs::load();
    let int8_inputs = Inputs::load_int8();
    let mut f32_pass = f32_inputs.pass();
    let mut int8_pass = int8_inputs.int8_pass();
    let (mut f32_times, mut int8_times) = (Vec::new(), Vec::new());
    let (mut f32_labels, mut int8_labels) = (None, None);
    for i in 0..warmup + runs {
        let t0 = Instant::now();
        f32_pass.infer();
        let t1 = Instant::now();
        int8_pass.infer();
        let t2 = Instant::now();
        if i >= warmup {
            f32_times.push(t1 - t0);
            int8_times.push(t2 - t1);
        }
        let f = f32_labels.get_or_insert_with(|| f32_pass.labels().to_vec());
        assert_eq!(f.as_slice(), f32_pass.labels(), "f32 labels changed between passes");
        let q = int8_labels.get_or_insert_with(|| int8_pass.labels().to_vec());
        assert_eq!(q.as_slice(), int8_pass.labels(), "int8 labels changed between passes");
    }
    let agree = match (&f32_labels, &int8_labels) {
        (Some(f), Some(q)) => f.iter().zip(q).filter(|(a, b)| a == b).count(),
        _ => 0,
    };

    println!(
        "o3n-core passes, case {CASE}, {runs} timed rounds after {warmup} warm-up, one thread \
         (int8 labels equal to the f32 ones on {agree} of {} voxels)\n",
        int8_pass.labels().len()
    );
    println!("| pass | median ms | min ms |");
    println!("|---|---:|---:|");
    for (name, times) in [("f32 pass", &mut f32_times), ("int8 pass", &mut int8_times)] {
        let min: Duration = *times.iter().min().expect("at least one run");
        println!("| {name} | {:.2} | {:.2} |", ms(median(times)), ms(min));
    }
}
