//! `imitdiff bench --profile` and `bench --kernels`: where one control step's time goes on each backend. With
//! --profile, device time per kernel and stage; with --kernels, per kernel and input shapes, with the achieved
//! GFLOP/s and GB/s and their fractions of the device's own peaks as its probes measure them (the roofline).
//! Each figure is the median over three profiled control steps after one warm-up step.

use imitdiff::backend::{cpu, gpu, DispatchTime, Peaks};
use imitdiff::{BackendChoice, Observation, Policy, Result};
use serde_json::{json, Value};
use std::path::Path;

const STAGES: [&str; 3] = ["inputs", "perception", "action_head"];
const RUNS: usize = 3;
/// Rows of the printed roofline table per stage (the JSON has them all).
const SHOWN: usize = 20;

pub fn run(
    dir: &Path,
    observation_for: &dyn Fn(&Policy) -> Result<Observation>,
    backends: Vec<BackendChoice>,
    roofline: bool,
    as_json: bool,
) -> Result<()> {
    let mut reports = Vec::new();
    for backend in backends {
        eprintln!("loading {} on {backend:?} ...", dir.display());
        let mut policy = Policy::load(dir, backend)?;
        let name = policy.backend_name();
        let obs = observation_for(&policy)?;
        // With a segmenter, the step from first-step boxes, so that its stage is profiled too.
        let obs = match policy.has_segmenter().then(|| super::bench::boxes_then_tracking(&obs)).flatten() {
            Some((first, _)) => first,
            None => obs,
        };
        policy.act(&obs)?; // first-use costs stay out of the profile
        eprintln!("  [{name}] profiling {RUNS} control steps ...");
        let runs = (0..RUNS).map(|_| policy.profile(&obs)).collect::<Result<Vec<_>>>()?;
        let peaks = match (roofline, policy.gpu()) {
            (false, _) => None,
            (true, Some(g)) => Some(gpu::probe::peaks(g)?),
            (true, None) => Some(cpu::probe::peaks()),
        };
        if let Some(p) = peaks {
            eprintln!("  [{name}] probed peaks: {:.1} GFLOP/s f32 FMA, {:.1} GB/s streaming", p.gflops, p.gbps);
        }
        let mut rows = Vec::new();
        for (s, stage) in STAGES.iter().enumerate() {
            let times = medians(runs.iter().map(|r| r[s].as_slice()));
            rows.extend(grouped(stage, &times, peaks));
        }
        let (square, convs) = match (peaks, policy.gpu()) {
            (Some(p), Some(g)) => (square_matmuls(g, p)?, reference_convs(g, p)?),
            _ => (Vec::new(), Vec::new()),
        };
        let peaks = peaks.map(|p| json!({"gflops": p.gflops, "gbps": p.gbps}));
        reports.push(json!({"backend": name, "peaks": peaks, "rows": rows, "square_matmuls": square,
                            "conv3x3": convs}));
    }
    if as_json {
        let key = if roofline { "kernels" } else { "profile" };
        println!("{}", serde_json::to_string_pretty(&json!({ key: reports })).expect("a JSON value serialises"));
        return Ok(());
    }
    for r in &reports {
        println!("{}", r["backend"].as_str().unwrap_or(""));
        print_table(r["rows"].as_array().map_or(&[][..], |v| v), roofline);
        print_tile_rows("square f32 matmul", r["square_matmuls"].as_array().map_or(&[][..], |v| v));
        print_tile_rows("f32 conv 3x3", r["conv3x3"].as_array().map_or(&[][..], |v| v));
    }
    Ok(())
}

/// The GPU's square f32 matmuls (`gpu::probe::square_matmul_sides`) on each of its kernels, against its FMA peak.
fn square_matmuls(g: &imitdiff::Gpu, peaks: Peaks) -> Result<Vec<Value>> {
    let mut rows = Vec::new();
    for &n in gpu::probe::square_matmul_sides(g) {
        for (tiles, kernel) in kernels(g) {
            eprintln!("  [{}] square matmul {n}, {kernel} ...", g.info().name);
            let seconds = gpu::probe::square_matmul_seconds(g, n, tiles)?;
            let flops = 2.0 * (n as f64).powi(3);
            let mut row = tile_row(format!("{n} x {n} x {n}"), kernel, seconds, flops, peaks);
            row["n"] = json!(n);
            rows.push(row);
        }
    }
    Ok(rows)
}

/// The GPU's reference 3x3 convolution (`gpu::probe::reference_conv`) on each of its kernels, against its FMA peak.
fn reference_convs(g: &imitdiff::Gpu, peaks: Peaks) -> Result<Vec<Value>> {
    let (channels, map) = gpu::probe::reference_conv(g);
    let mut rows = Vec::new();
    for (tiles, kernel) in kernels(g) {
        eprintln!("  [{}] 3x3 conv of {channels} channels at {map} x {map}, {kernel} ...", g.info().name);
        let seconds = gpu::probe::conv3x3_seconds(g, channels, map, tiles)?;
        let flops = 2.0 * (channels * channels * 9 * map * map) as f64;
        rows.push(tile_row(format!("{channels} ch, {map} x {map}"), kernel, seconds, flops, peaks));
    }
    Ok(rows)
}

/// The kernels of the GPU's matmuls and dense convolutions: the two tile sizes, and the subgroup kernels where the
/// device runs them.
fn kernels(g: &imitdiff::Gpu) -> Vec<(gpu::MatmulTiles, &'static str)> {
    let mut kernels = vec![(gpu::MatmulTiles::Small, "64 x 64"), (gpu::MatmulTiles::Large, "128 x 128")];
    if g.subgroup_kernel_sizes().is_some() {
        kernels.push((gpu::MatmulTiles::BarrierFree, "subgroup"));
    }
    kernels
}

fn tile_row(shape: String, tile: &str, seconds: f64, flops: f64, peaks: Peaks) -> Value {
    let gflops = flops / seconds * 1e-9;
    json!({"shape": shape, "tile": tile, "ms": seconds * 1e3, "gflops": gflops, "of_peak_flops": gflops / peaks.gflops})
}

fn print_tile_rows(title: &str, rows: &[Value]) {
    if rows.is_empty() {
        return;
    }
    println!("{title:<20} {:>10} {:>10} {:>9} {:>7}", "kernel", "ms", "GFLOP/s", "%FMA");
    for r in rows {
        let f = |k: &str| r[k].as_f64().unwrap_or(f64::NAN);
        println!(
            "{:<20} {:>10} {:>10.3} {:>9.2} {:>6.1}%",
            r["shape"].as_str().unwrap_or(""),
            r["tile"].as_str().unwrap_or(""),
            f("ms"),
            f("gflops"),
            100.0 * f("of_peak_flops")
        );
    }
}

/// Each dispatch's median time over the runs (a run's dispatches come in the same order every time).
fn medians<'a>(runs: impl Iterator<Item = &'a [DispatchTime]>) -> Vec<DispatchTime> {
    let runs: Vec<&[DispatchTime]> = runs.collect();
    let mut out = runs[0].to_vec();
    for (i, t) in out.iter_mut().enumerate() {
        let mut v: Vec<f64> = runs.iter().map(|r| r[i].seconds).collect();
        v.sort_by(f64::total_cmp);
        t.seconds = v[v.len() / 2];
    }
    out
}

/// Rows per kernel (profile) or per kernel and shapes (roofline), slowest first.
fn grouped(stage: &str, times: &[DispatchTime], peaks: Option<Peaks>) -> Vec<Value> {
    let mut groups: Vec<(String, &'static str, String, usize, f64, u64, u64)> = Vec::new();
    for t in times {
        let shapes = if peaks.is_some() { t.shapes.clone() } else { String::new() };
        match groups.iter_mut().find(|g| g.1 == t.kernel && g.2 == shapes) {
            Some(g) => {
                g.3 += 1;
                g.4 += t.seconds;
                g.5 += t.cost.flops;
                g.6 += t.cost.bytes;
            }
            None => groups.push((stage.to_string(), t.kernel, shapes, 1, t.seconds, t.cost.flops, t.cost.bytes)),
        }
    }
    groups.sort_by(|a, b| b.4.total_cmp(&a.4));
    let total: f64 = groups.iter().map(|g| g.4).sum();
    groups
        .into_iter()
        .map(|(stage, kernel, shapes, count, seconds, flops, bytes)| {
            let mut row = json!({
                "stage": stage, "kernel": kernel, "dispatches": count, "ms": seconds * 1e3,
                "share": seconds / total.max(f64::MIN_POSITIVE),
            });
            if let Some(p) = peaks {
                let (gflops, gbps) = (flops as f64 / seconds * 1e-9, bytes as f64 / seconds * 1e-9);
                row["shapes"] = json!(shapes);
                row["gflops"] = json!(gflops);
                row["gbps"] = json!(gbps);
                row["of_peak_flops"] = json!(gflops / p.gflops);
                row["of_peak_bandwidth"] = json!(gbps / p.gbps);
            }
            row
        })
        .collect()
}

fn print_table(rows: &[Value], roofline: bool) {
    let f = |r: &Value, k: &str| r[k].as_f64().unwrap_or(f64::NAN);
    let s = |r: &Value, k: &str| r[k].as_str().unwrap_or("").to_string();
    if !roofline {
        println!("{:<12} {:<24} {:>10} {:>12} {:>7}", "stage", "kernel", "dispatches", "ms", "share");
        for r in rows {
            println!(
                "{:<12} {:<24} {:>10} {:>12.3} {:>6.1}%",
                s(r, "stage"),
                s(r, "kernel"),
                r["dispatches"].as_u64().unwrap_or(0),
                f(r, "ms"),
                100.0 * f(r, "share")
            );
        }
        return;
    }
    println!(
        "{:<12} {:<20} {:<40} {:>4} {:>10} {:>9} {:>8} {:>7} {:>7}",
        "stage", "kernel", "input shapes", "n", "ms", "GFLOP/s", "GB/s", "%FMA", "%BW"
    );
    for stage in STAGES {
        let of_stage: Vec<&Value> = rows.iter().filter(|r| r["stage"] == stage).collect();
        for r in of_stage.iter().take(SHOWN) {
            println!(
                "{:<12} {:<20} {:<40} {:>4} {:>10.3} {:>9.2} {:>8.2} {:>6.1}% {:>6.1}%",
                stage,
                s(r, "kernel"),
                s(r, "shapes"),
                r["dispatches"].as_u64().unwrap_or(0),
                f(r, "ms"),
                f(r, "gflops"),
                f(r, "gbps"),
                100.0 * f(r, "of_peak_flops"),
                100.0 * f(r, "of_peak_bandwidth")
            );
        }
        if of_stage.len() > SHOWN {
            println!("{stage:<12} ... {} more (--json lists them all)", of_stage.len() - SHOWN);
        }
    }
}
