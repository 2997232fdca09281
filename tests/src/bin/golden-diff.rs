//! `golden-diff TRACE_DIR CASE_DIR`: compare an `o3n trace` folder with a reference case folder
//! (`tests/reference/regen.sh case ...`) at the tolerance of the case's manifest; exit 1 on any
//! violation.

use std::path::PathBuf;
use std::process::ExitCode;

use o3n_tests::{case_roles, case_tolerance, compare_labels, read_npy, relative_diff};

fn main() -> ExitCode {
    let args: Vec<PathBuf> = std::env::args_os().skip(1).map(PathBuf::from).collect();
    let [trace, case] = args.as_slice() else {
        eprintln!("usage: golden-diff TRACE_DIR CASE_DIR");
        return ExitCode::from(2);
    };
    let tol = match case_tolerance(case) {
        Ok(t) => t,
        Err(e) => {
            eprintln!("{e}");
            return ExitCode::from(2);
        }
    };
    let mut bad = 0;
    let mut entries: Vec<PathBuf> = match std::fs::read_dir(case.join("blocks")) {
        Ok(d) => d.filter_map(|e| e.ok().map(|e| e.path())).collect(),
        Err(e) => {
            eprintln!("{}: {e}", case.join("blocks").display());
            return ExitCode::from(2);
        }
    };
    entries.sort();
    for want_path in entries {
        let name =
            want_path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let got_path = trace.join(&name);
        if !got_path.is_file() {
            println!("MISSING  {name}");
            bad += 1;
            continue;
        }
        let (want, got) = (read_npy(&want_path), read_npy(&got_path));
        if name == "13_labels.npy" {
            let labels: Vec<u8> = got.data.iter().map(|&x| x as u8).collect();
            match compare_labels(case, &case_roles(case), &labels, tol.tie) {
                Ok((d, t)) => {
                    println!(
                        "ok       {name:28} {d} labels differ, all {t} near ties (< {})",
                        tol.tie
                    )
                }
                Err(e) => {
                    println!("FAIL     {name:28} {e}");
                    bad += 1;
                }
            }
            continue;
        }
        let got32: Vec<f32> = got.data.iter().map(|&x| x as f32).collect();
        let rel =
            if want.shape == got.shape { relative_diff(&want.data, &got32) } else { f64::INFINITY };
        let verdict = if rel <= tol.rtol { "ok" } else { "FAIL" };
        println!("{verdict:8} {name:28} {rel:.3e} of max|ref| (tolerance {})", tol.rtol);
        if rel > tol.rtol {
            bad += 1;
        }
    }
    if bad > 0 {
        println!("{bad} block(s) outside tolerance");
        ExitCode::FAILURE
    } else {
        println!("all blocks within tolerance");
        ExitCode::SUCCESS
    }
}
