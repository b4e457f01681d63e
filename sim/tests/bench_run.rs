//! Runs the perception benchmark (ignored by default: it is a benchmark, not a test).
//! `BENCH_FRAMES=600 BENCH_CYL=150 cargo test --release -p sim --test bench_run -- --ignored --nocapture`

#[test]
#[ignore]
fn bench_perception_run() {
    let frames = std::env::var("BENCH_FRAMES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(60);
    let cyl = std::env::var("BENCH_CYL")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(20);
    sim::bench_perception::run_bench_perception(sim::bench_perception::BenchPerceptionArgs {
        json: false,
        frames,
        cylinder_frames: cyl,
        seed: std::env::var("BENCH_SEED")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(2003),
    })
    .expect("bench");
}
