//! Criterion benchmark of `rmbp` with the default config on stress matches: inliers on a random
//! wavy surface (10% of N) mapped by a rigid motion, outliers uniform in each cloud's bounding box.
//! N = 1k, 5k, 50k; 500k (10 samples) with `RMBP_BENCH_LARGE=1`. Run: `cargo bench --bench rmbp`.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use rmbp_rs::rmbp::{rmbp, RmbpConfig};
use rmbp_rs::Point3;
use std::hint::black_box;
use std::time::Duration;

/// splitmix64 uniform in [0, 1).
struct Rng(u64);
impl Rng {
    fn uniform(&mut self) -> f64 {
        rmbp_rs::rng::unit(&mut self.0)
    }
}

/// `n` matches, 10% inliers, shuffled by construction (inliers at every 10th index).
fn stress_matches(n: usize, seed: u64) -> (Vec<Point3>, Vec<Point3>) {
    let mut rng = Rng(seed);
    let (c, s) = (0.6f64.cos(), 0.6f64.sin());
    let motion = |p: Point3| [c * p[0] - s * p[1] + 0.3, s * p[0] + c * p[1] - 0.2, p[2] + 0.5];
    let mut ps = Vec::with_capacity(n);
    let mut qs = Vec::with_capacity(n);
    for i in 0..n {
        if i % 10 == 0 {
            let (x, y) = (3.0 * rng.uniform(), 2.0 * rng.uniform());
            let p = [x, y, 0.3 * (3.0 * x).sin() * (2.0 * y).cos()];
            ps.push(p);
            qs.push(motion(p));
        } else {
            ps.push([3.0 * rng.uniform(), 2.0 * rng.uniform(), 1.2 * rng.uniform() - 0.6]);
            qs.push([3.6 * rng.uniform() - 1.0, 3.6 * rng.uniform() - 0.6, 1.2 * rng.uniform() - 0.1]);
        }
    }
    (ps, qs)
}

fn bench_rmbp(c: &mut Criterion) {
    let config = RmbpConfig::default();
    let mut group = c.benchmark_group("rmbp");
    group.sample_size(10).measurement_time(Duration::from_secs(5)).warm_up_time(Duration::from_secs(1));
    for n in [1_000usize, 5_000, 50_000] {
        let (ps, qs) = stress_matches(n, n as u64);
        group.bench_with_input(BenchmarkId::from_parameter(n), &n, |b, _| {
            b.iter(|| black_box(rmbp(&ps, &qs, None, &config).unwrap()))
        });
    }
    group.finish();
    // 500k: criterion needs at least 10 samples; on the 2-core machine one call takes tens of
    // seconds, so it only runs with RMBP_BENCH_LARGE=1 (keeps the default bench short).
    if std::env::var_os("RMBP_BENCH_LARGE").is_none() {
        return;
    }
    let mut group = c.benchmark_group("rmbp_large");
    group.sample_size(10).measurement_time(Duration::from_secs(20)).warm_up_time(Duration::from_secs(1));
    let n = 500_000;
    let (ps, qs) = stress_matches(n, n as u64);
    group.bench_with_input(BenchmarkId::from_parameter(n), &n, |b, _| {
        b.iter(|| black_box(rmbp(&ps, &qs, None, &config).unwrap()))
    });
    group.finish();
}

criterion_group!(benches, bench_rmbp);
criterion_main!(benches);
