//! Criterion benchmark of [`rmbp_rs::matching::putative_matches`] on the two shapes the issue
//! sets targets for: 5000 x 5000 descriptors of dimension 128 and 20 000 x 20 000 of dimension 32,
//! random unit vectors (seeded), mutual filter on (both directions' work included), plus the same
//! with the ratio test (0.9) and without the mutual filter. `benches/bench_matching.py` compares
//! the same shapes with NumPy's matrix product, faiss and Open3D.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use rmbp_rs::matching::{putative_matches, MatchOptions};
use std::hint::black_box;
use std::time::Duration;

/// splitmix64 + Box-Muller: the bench's own seeded generator of unit descriptors.
fn unit_descriptors(n: usize, dim: usize, seed: u64) -> Vec<f32> {
    let mut state = seed;
    let mut next = move || rmbp_rs::rng::unit(&mut state);
    let mut v: Vec<f32> = (0..n * dim)
        .map(|_| {
            let u = next().max(1e-300);
            ((-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * next()).cos()) as f32
        })
        .collect();
    for row in v.chunks_mut(dim) {
        let norm = row.iter().map(|x| x * x).sum::<f32>().sqrt();
        row.iter_mut().for_each(|x| *x /= norm);
    }
    v
}

fn bench_matching(c: &mut Criterion) {
    let mut group = c.benchmark_group("putative_matches");
    group.sample_size(10).warm_up_time(Duration::from_secs(1)).measurement_time(Duration::from_secs(4));
    for (n, dim) in [(5_000usize, 128usize), (20_000, 32)] {
        let source = unit_descriptors(n, dim, 1);
        let target = unit_descriptors(n, dim, 2);
        // One "element" = one source-target pair scored.
        group.throughput(Throughput::Elements((n * n) as u64));
        let variants = [
            ("mutual", MatchOptions { mutual: true, ratio: None }),
            ("mutual_ratio_0.9", MatchOptions { mutual: true, ratio: Some(0.9) }),
            ("one_way", MatchOptions { mutual: false, ratio: None }),
        ];
        for (name, options) in variants {
            let id = BenchmarkId::new(name, format!("{n}x{n}x{dim}"));
            group.bench_with_input(id, &options, |b, options| {
                b.iter(|| putative_matches(black_box(&source), black_box(&target), dim, options).unwrap())
            });
        }
    }
    group.finish();
}

criterion_group!(benches, bench_matching);
criterion_main!(benches);
