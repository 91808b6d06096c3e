//! Neighbour search on a real 6K-box scene (fluid + Box.obj walls): naive,
//! sequential grid and parallel grid, buffers allocated outside the timed loop.

// criterion_group! generates an undocumented public function.
#![allow(missing_docs)]

use criterion::{Criterion, criterion_group, criterion_main};
use micelle_core::neighbors::{NeighborList, NeighborSearch, SearchParams, search_naive};
use micelle_core::random_scene::{RandomSceneParams, generate};
use std::hint::black_box;
use std::time::Duration;

fn bench_neighbors(c: &mut Criterion) {
    let scene = generate(1, &RandomSceneParams::default()).expect("seed 1 makes a scene");
    let (fluid, walls) = (&scene.pos, &scene.boundary.pos);
    let params = SearchParams::new(0.1125);
    let mut group = c.benchmark_group("neighbors_6k_box");
    group
        .sample_size(20)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(3));
    let mut ws = NeighborSearch::default();
    let mut out = NeighborList::default();
    group.bench_function("fluid_fluid_parallel", |b| {
        b.iter(|| ws.search_into(black_box(fluid), fluid, params, &mut out))
    });
    group.bench_function("fluid_fluid_sequential", |b| {
        b.iter(|| ws.search_into(black_box(fluid), fluid, params.parallel(false), &mut out))
    });
    group.bench_function("walls_fluid_parallel", |b| {
        b.iter(|| ws.search_into(black_box(walls), fluid, params, &mut out))
    });
    group.sample_size(10);
    group.bench_function("fluid_fluid_naive", |b| {
        b.iter(|| search_naive(black_box(fluid), fluid, params))
    });
    group.finish();
}

criterion_group!(benches, bench_neighbors);
criterion_main!(benches);
