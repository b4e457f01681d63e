//! The command-line edge of planning: `cell bench plan [--json]`. The only place in
//! planning that prints or looks at a clock. (`cell plan` is the `cell` package's: it builds
//! its scene from a cell file and a scene file.)

use std::hint::black_box;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;

use super::bench_scenes::random_scene;
use super::plan;
use super::scene::Scene;

/// `cell bench plan [--json] [--scaling] [--svg PATH]`: time the planner on seeded random
/// scenes, single-threaded.
#[derive(clap::Args, Debug, Clone)]
pub struct BenchPlanArgs {
    /// Print `{"small_median_us", "large_median_ms"}` (plus `"scaling"` with --scaling).
    #[arg(long)]
    pub json: bool,
    /// Also measure the scaling curve: 3 to 200 objects x 24 candidates.
    #[arg(long)]
    pub scaling: bool,
    /// Write the scaling curve as an SVG chart to this file (implies --scaling).
    #[arg(long)]
    pub svg: Option<PathBuf>,
    /// Seed of the first random scene (scene i uses seed + i).
    #[arg(long, default_value_t = 2003)]
    pub seed: u64,
}

/// CPU time of the calling thread (s): unlike the wall clock, it does not count the time
/// other processes held the core.
fn thread_cpu_s() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: a valid, owned timespec; CLOCK_THREAD_CPUTIME_ID exists on every Linux.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        return f64::NAN;
    }
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

/// Median, 10th and 90th percentile of samples (seconds) and their count.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Timing {
    /// Median wall-clock time (s).
    pub median_s: f64,
    /// Median thread CPU time (s): the figure without other processes' interference.
    pub cpu_median_s: f64,
    /// 10th percentile (s).
    pub p10_s: f64,
    /// 90th percentile (s).
    pub p90_s: f64,
    /// Number of timed plans.
    pub runs: usize,
}

/// Times `plan` on `scenes`, `reps` rounds over all of them after one warm-up round.
pub fn time_plans(scenes: &[Scene], reps: usize) -> Timing {
    for s in scenes {
        let _ = black_box(plan(black_box(s)));
    }
    let mut samples = Vec::with_capacity(scenes.len() * reps);
    let mut cpu = Vec::with_capacity(scenes.len() * reps);
    for _ in 0..reps {
        for s in scenes {
            let cpu_start = thread_cpu_s();
            let start = Instant::now();
            let out = plan(black_box(s));
            let elapsed = start.elapsed().as_secs_f64();
            let cpu_elapsed = thread_cpu_s() - cpu_start;
            let _ = black_box(out);
            samples.push(elapsed);
            cpu.push(cpu_elapsed);
        }
    }
    samples.sort_unstable_by(f64::total_cmp);
    cpu.sort_unstable_by(f64::total_cmp);
    let at = |q: f64| {
        samples
            .get(((samples.len().saturating_sub(1)) as f64 * q).round() as usize)
            .copied()
            .unwrap_or(f64::NAN)
    };
    Timing {
        median_s: at(0.5),
        cpu_median_s: cpu.get(cpu.len() / 2).copied().unwrap_or(f64::NAN),
        p10_s: at(0.1),
        p90_s: at(0.9),
        runs: samples.len(),
    }
}

/// Object counts of the scaling curve (x 24 candidates).
pub const SCALING_OBJECTS: [usize; 7] = [3, 6, 12, 25, 50, 100, 200];

fn scenes(seed: u64, count: usize, objects: usize, candidates: usize) -> Vec<Scene> {
    (0..count as u64)
        .map(|i| random_scene(seed.wrapping_add(i), objects, candidates))
        .collect()
}

fn svg_chart(points: &[(usize, Timing)]) -> String {
    let (w, h, left, bottom, top, right) = (560.0, 340.0, 60.0, 40.0, 20.0, 20.0);
    let max_x = points.iter().map(|p| p.0).max().unwrap_or(1) as f64;
    let max_y = points.iter().map(|p| p.1.p90_s * 1e3).fold(22.0, f64::max) * 1.1;
    let x = |v: f64| left + (w - left - right) * v / max_x;
    let y = |v: f64| h - bottom - (h - bottom - top) * v / max_y;
    let mut s = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"12\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n"
    );
    s += &format!(
        "<line x1=\"{left}\" y1=\"{}\" x2=\"{}\" y2=\"{}\" stroke=\"black\"/>\n<line x1=\"{left}\" y1=\"{top}\" x2=\"{left}\" y2=\"{}\" stroke=\"black\"/>\n",
        h - bottom,
        w - right,
        h - bottom,
        h - bottom
    );
    for i in 0..=4 {
        let v = max_y * i as f64 / 4.0;
        s += &format!(
            "<text x=\"{}\" y=\"{:.1}\" text-anchor=\"end\">{v:.1}</text>\n",
            left - 6.0,
            y(v) + 4.0
        );
    }
    for (n, _) in points {
        s += &format!(
            "<text x=\"{:.1}\" y=\"{}\" text-anchor=\"middle\">{n}</text>\n",
            x(*n as f64),
            h - bottom + 16.0
        );
    }
    let y20 = y(20.0);
    s += &format!(
        "<line x1=\"{left}\" y1=\"{y20:.1}\" x2=\"{}\" y2=\"{y20:.1}\" stroke=\"#d62728\" stroke-dasharray=\"6 4\"/>\n<text x=\"{}\" y=\"{:.1}\" fill=\"#d62728\">target, 50 objects: 20 ms</text>\n",
        w - right,
        left + 8.0,
        y20 - 5.0,
    );
    s += &format!(
        "<text x=\"{}\" y=\"14\" text-anchor=\"middle\">markcell planner, one core: plan time vs. objects</text>\n",
        (left + w - right) / 2.0
    );
    let line: Vec<String> = points
        .iter()
        .map(|(n, t)| format!("{:.1},{:.1}", x(*n as f64), y(t.median_s * 1e3)))
        .collect();
    s += &format!(
        "<polyline fill=\"none\" stroke=\"#1f77b4\" stroke-width=\"2\" points=\"{}\"/>\n",
        line.join(" ")
    );
    let cpu_line: Vec<String> = points
        .iter()
        .map(|(n, t)| format!("{:.1},{:.1}", x(*n as f64), y(t.cpu_median_s * 1e3)))
        .collect();
    s += &format!(
        "<polyline fill=\"none\" stroke=\"#2ca02c\" stroke-width=\"2\" stroke-dasharray=\"3 3\" points=\"{}\"/>\n",
        cpu_line.join(" ")
    );
    s += &format!(
        "<text x=\"{}\" y=\"{}\" fill=\"#1f77b4\">wall clock, median (bars p10–p90)</text>\n<text x=\"{}\" y=\"{}\" fill=\"#2ca02c\">thread CPU time, median</text>\n",
        left + 8.0,
        top + 16.0,
        left + 8.0,
        top + 32.0
    );
    for (n, t) in points {
        let cx = x(*n as f64);
        s += &format!(
            "<line x1=\"{cx:.1}\" y1=\"{:.1}\" x2=\"{cx:.1}\" y2=\"{:.1}\" stroke=\"#1f77b4\"/>\n<circle cx=\"{cx:.1}\" cy=\"{:.1}\" r=\"3\" fill=\"#1f77b4\"/>\n",
            y(t.p10_s * 1e3),
            y(t.p90_s * 1e3),
            y(t.median_s * 1e3)
        );
    }
    s += &format!(
        "<text x=\"{}\" y=\"{}\" text-anchor=\"middle\">objects on the table (24 candidates each)</text>\n",
        (left + w - right) / 2.0,
        h - 6.0
    );
    s += &format!(
        "<text x=\"14\" y=\"{}\" transform=\"rotate(-90 14 {})\" text-anchor=\"middle\">plan time, ms (median, p10–p90)</text>\n</svg>\n",
        (top + h - bottom) / 2.0,
        (top + h - bottom) / 2.0
    );
    s
}

/// Runs `cell bench plan`.
///
/// # Errors
/// The SVG file cannot be written, or JSON serialisation fails.
pub fn run_bench_plan(args: &BenchPlanArgs) -> anyhow::Result<()> {
    let small = time_plans(&scenes(args.seed, 16, 3, 6), 400);
    let large = time_plans(&scenes(args.seed, 8, 50, 24), 25);
    let scaling: Vec<(usize, Timing)> = if args.scaling || args.svg.is_some() {
        SCALING_OBJECTS
            .iter()
            .map(|&n| {
                let reps = (600 / n).clamp(3, 100);
                (n, time_plans(&scenes(args.seed, 4, n, 24), reps))
            })
            .collect()
    } else {
        Vec::new()
    };
    if let Some(path) = &args.svg {
        std::fs::write(path, svg_chart(&scaling))
            .with_context(|| format!("writing {}", path.display()))?;
    }
    if args.json {
        let mut out = serde_json::json!({
            "small_median_us": small.median_s * 1e6,
            "large_median_ms": large.median_s * 1e3,
        });
        if !scaling.is_empty()
            && let Some(map) = out.as_object_mut()
        {
            map.insert(
                "scaling".to_string(),
                scaling
                    .iter()
                    .map(|(n, t)| {
                        serde_json::json!({
                            "objects": n,
                            "candidates": 24,
                            "median_ms": t.median_s * 1e3,
                            "cpu_median_ms": t.cpu_median_s * 1e3,
                            "p10_ms": t.p10_s * 1e3,
                            "p90_ms": t.p90_s * 1e3,
                            "runs": t.runs,
                        })
                    })
                    .collect(),
            );
        }
        println!("{out}");
    } else {
        println!(
            "small (3 objects x 6 candidates): median {:.1} µs (p10 {:.1}, p90 {:.1}; CPU {:.1}) over {} plans; target ≤ 100 µs",
            small.median_s * 1e6,
            small.p10_s * 1e6,
            small.p90_s * 1e6,
            small.cpu_median_s * 1e6,
            small.runs
        );
        println!(
            "large (50 objects x 24 candidates): median {:.2} ms (p10 {:.2}, p90 {:.2}; CPU {:.2}) over {} plans; target ≤ 20 ms",
            large.median_s * 1e3,
            large.p10_s * 1e3,
            large.p90_s * 1e3,
            large.cpu_median_s * 1e3,
            large.runs
        );
        for (n, t) in &scaling {
            println!(
                "scaling: {n:>3} objects x 24 candidates: median {:.3} ms (p10 {:.3}, p90 {:.3}; CPU {:.3}) over {} plans",
                t.median_s * 1e3,
                t.p10_s * 1e3,
                t.p90_s * 1e3,
                t.cpu_median_s * 1e3,
                t.runs
            );
        }
    }
    Ok(())
}
