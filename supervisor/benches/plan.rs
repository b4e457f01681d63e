//! Criterion benchmark of the planner on seeded random scenes (the same generator as
//! `cell bench plan`): 3 objects x 6 candidates, 50 x 24, and the scaling curve.
//!
//! Run: `cargo bench -p supervisor --bench plan` (add `-- --quick` for a short run).

use std::hint::black_box;

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use supervisor::planning::bench_scenes::random_scene;
use supervisor::planning::plan;

fn small_and_large(c: &mut Criterion) {
    let small: Vec<_> = (0..16).map(|i| random_scene(2003 + i, 3, 6)).collect();
    let large: Vec<_> = (0..8).map(|i| random_scene(2003 + i, 50, 24)).collect();
    let mut i = 0usize;
    c.bench_function("plan 3 objects x 6 candidates", |b| {
        b.iter(|| {
            i = (i + 1) % small.len();
            black_box(plan(black_box(&small[i])))
        })
    });
    let mut j = 0usize;
    c.bench_function("plan 50 objects x 24 candidates", |b| {
        b.iter(|| {
            j = (j + 1) % large.len();
            black_box(plan(black_box(&large[j])))
        })
    });
}

fn scaling(c: &mut Criterion) {
    let mut group = c.benchmark_group("plan scaling (24 candidates)");
    group.sample_size(20);
    for n in [3usize, 12, 50, 100, 200] {
        let scene = random_scene(2003, n, 24);
        group.bench_with_input(BenchmarkId::from_parameter(n), &scene, |b, s| {
            b.iter(|| black_box(plan(black_box(s))))
        });
    }
    group.finish();
}

criterion_group!(benches, small_and_large, scaling);
criterion_main!(benches);
