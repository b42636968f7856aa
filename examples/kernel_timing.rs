//! Median time of one case of the kernel table (benches/cases) on the CPU backend, printed as one JSON line.
//! tools/bench/compare_kernels.py runs it alternately with PyTorch, so that both are measured side by side in one
//! run. Usage: cargo run --release --example kernel_timing -- FAMILY/ID [seconds] (`--list` prints the cases).

#[path = "../benches/cases/mod.rs"]
#[allow(dead_code)] // the cases' GPU graphs are the criterion bench's
mod cases;

use cases::Work;
use std::time::Instant;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut all = cases::cases();
    if args.first().map(String::as_str) == Some("--list") {
        for case in &all {
            println!("{}/{}", case.family, case.id);
        }
        return;
    }
    let Some(name) = args.first() else {
        eprintln!("usage: kernel_timing FAMILY/ID [seconds] | --list");
        std::process::exit(2);
    };
    let seconds: f64 = args.get(1).map_or(2.0, |s| s.parse().expect("seconds"));
    let Some(case) = all.iter_mut().find(|c| format!("{}/{}", c.family, c.id) == *name) else {
        eprintln!("no case {name} (see --list)");
        std::process::exit(2);
    };
    for _ in 0..3 {
        (case.run)();
    }
    let mut times = Vec::new();
    let start = Instant::now();
    while start.elapsed().as_secs_f64() < seconds || times.len() < 10 {
        let t = Instant::now();
        (case.run)();
        times.push(t.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    let median = times[times.len() / 2];
    let (rate, unit) = match case.work {
        Work::Flops(n) => (n as f64 / median / 1e9, "GFLOP/s"),
        Work::Bytes(n) => (n as f64 / median / 1e9, "GB/s"),
    };
    println!(
        "{{\"case\": \"{name}\", \"median_ms\": {:.4}, \"rate\": {rate:.2}, \"unit\": \"{unit}\", \"threads\": {}}}",
        median * 1e3,
        rayon::current_num_threads()
    );
}
