//! Criterion benchmark of [`rmbp_rs::ransac::ransac`] alone: 5000 correspondences at inlier ratios
//! 1/4 and 1/16, 10 000 and 100 000 hypotheses, `confidence = 1` so exactly that many are drawn
//! (the setting `benches/bench_ransac.py` uses against Open3D).
//!
//! Data: inliers on a wavy 4 m x 3 m surface mapped by a known rigid transform plus 1 cm Gaussian
//! noise per axis; outliers keep a surface source point and take a target uniform in the inliers'
//! bounding box. Threshold 5 cm.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use rmbp_rs::ransac::{ransac, RansacConfig};
use rmbp_rs::Point3;
use std::hint::black_box;

const N: usize = 5_000;
const THRESHOLD: f64 = 0.05;

/// xorshift64* with Box-Muller normals: the bench's own data generator.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    }
    fn normal(&mut self) -> f64 {
        let u = self.next().max(1e-300);
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * self.next()).cos()
    }
}

fn matches(inlier_every: usize) -> (Vec<Point3>, Vec<Point3>) {
    let mut rng = Rng(0x9E37_79B9_7F4A_7C15);
    // 30 degrees about (0.3, 0.5, 0.8), translation (1, -0.5, 0.3).
    let axis = nalgebra::Unit::new_normalize(nalgebra::Vector3::new(0.3, 0.5, 0.8));
    let r = nalgebra::Rotation3::from_axis_angle(&axis, 30f64.to_radians());
    let t = nalgebra::Vector3::new(1.0, -0.5, 0.3);
    let source: Vec<Point3> = (0..N)
        .map(|_| {
            let (x, y) = (4.0 * rng.next(), 3.0 * rng.next());
            [x, y, 0.5 * (1.3 * x).sin() * (0.9 * y).cos()]
        })
        .collect();
    let mut target: Vec<Point3> = source
        .iter()
        .map(|p| {
            let q = r * nalgebra::Vector3::from(*p) + t;
            [q.x + 0.01 * rng.normal(), q.y + 0.01 * rng.normal(), q.z + 0.01 * rng.normal()]
        })
        .collect();
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for q in target.iter().step_by(inlier_every) {
        for k in 0..3 {
            lo[k] = lo[k].min(q[k]);
            hi[k] = hi[k].max(q[k]);
        }
    }
    for (i, q) in target.iter_mut().enumerate() {
        if i % inlier_every != 0 {
            *q = std::array::from_fn(|k| lo[k] + (hi[k] - lo[k]) * rng.next());
        }
    }
    (source, target)
}

fn bench_ransac(c: &mut Criterion) {
    let mut group = c.benchmark_group("ransac_5000");
    group.sample_size(10);
    for inlier_every in [4, 16] {
        let (source, target) = matches(inlier_every);
        for iterations in [10_000, 100_000] {
            for (checker, edge_length_ratio) in [("no_checker", None), ("edge_0.9", Some(0.9))] {
                let config =
                    RansacConfig { max_iterations: iterations, confidence: 1.0, edge_length_ratio, ..Default::default() };
                group.throughput(Throughput::Elements(iterations as u64));
                let id = BenchmarkId::new(format!("ratio_1_{inlier_every}_{checker}"), iterations);
                group.bench_with_input(id, &config, |b, config| {
                    b.iter(|| {
                        let result = ransac(black_box(&source), black_box(&target), THRESHOLD, None, config).unwrap();
                        assert_eq!(result.iterations, iterations);
                        result
                    })
                });
            }
        }
    }
    group.finish();
}

criterion_group!(benches, bench_ransac);
criterion_main!(benches);
