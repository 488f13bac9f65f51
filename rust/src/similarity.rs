//! The scale-free consensus step of [`crate::rmbp::RmbpConfig::similarity_consensus`]: a
//! similarity (rotation, translation, scale) from RMBP's kept matches by least median of squares
//! (LMedS, Rousseeuw 1984), and the matches it explains.
//!
//! The metric consensus step needs a distance in the clouds' unit; scale-free mode has none
//! (SfM/MVS reconstructions, the paper's section 5.3.2, have arbitrary scale). LMedS needs no
//! tolerance: among 3-match hypotheses drawn from the kept set, the one whose median residual over
//! the kept set is smallest wins (right whenever over half the kept matches are true), and that
//! median is itself the noise scale, so the tolerance follows from it. Residuals are measured
//! symmetrically, `|s R p + t - q| / sqrt(s)`: swapping the clouds, moving either rigidly or
//! scaling either leaves the chosen hypothesis and the set it explains unchanged, as the beliefs
//! are. The kept set is ordered by a key that shares those invariances (each point's distance to
//! its cloud's kept centroid, in that cloud's spread), so a permutation of the rows changes nothing
//! either.

use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

use crate::ransac::{is_degenerate, rotation_from_covariance, to_matrix4};
use crate::{rng, Point3};

/// 3-match hypotheses drawn (fixed seed). With half the kept matches true one draw in 8 is all
/// true, so 1,000 draws miss with probability about 1e-58; each costs one median over the
/// scored matches.
const HYPOTHESES: u64 = 1_000;

/// Kept matches scored per hypothesis at most (an evenly spaced subset of the canonical order
/// beyond it): the median of 4,096 residuals is as sharp as the noise allows, and the step then
/// costs a few milliseconds whatever RMBP kept.
const MAX_SCORED: usize = 4_096;

/// Fewer kept matches than this: the step leaves RMBP's kept set as it is (a median over a
/// handful of residuals, three of which the hypothesis fits exactly, measures no noise).
pub const MIN_KEPT: usize = 8;

/// The median and the 99% quantile of the chi distribution with 3 degrees of freedom: residual
/// norms of isotropic Gaussian noise of scale sigma per axis are sigma x chi(3), so the
/// tolerance is `CHI3_99 / CHI3_MEDIAN` = 2.19 times the median residual of the true matches.
const CHI3_MEDIAN: f64 = 1.538_2;
const CHI3_99: f64 = 3.368_2;

/// The step gives up (RMBP's kept set stands) when its tolerance exceeds this fraction of the
/// kept points' spread (geometric mean of the two clouds' RMS distances to the kept centroids):
/// then the kept set does not agree on a pose. Tuning data (3DMatch demo pair, 150 true matches,
/// seeds 0-2): 0.030-0.053 where the kept set was mostly true, 0.086-0.101 with 2 cm of noise per
/// axis on the true targets, 0.24-0.81 where RMBP's kept set was mostly wrong (cloud outliers at
/// 1/128 and 1/256).
pub const MAX_TOLERANCE_TO_SPREAD: f64 = 0.15;

/// Seed of the hypotheses (fixed: the filter is deterministic).
const SEED: u64 = 0x51_3A_C0_45;

/// Least-squares refits of the final set at most (each on the set of the previous fit).
const REFITS: usize = 3;

/// A similarity `q = scale * rotation * p + translation`.
#[derive(Debug, Clone, Copy)]
struct Similarity {
    scale: f64,
    rotation: Matrix3<f64>,
    translation: Vector3<f64>,
}

impl Similarity {
    /// As a 4x4 `T_target_source`: `scale x rotation` in the upper-left block.
    fn matrix(&self) -> [[f64; 4]; 4] {
        to_matrix4(&(self.rotation * self.scale), &self.translation)
    }

    /// The symmetric residual `|s R p + t - q| / sqrt(s)`: the geometric mean of the residual in
    /// the target's unit and in the source's, so the swapped problem scores alike.
    fn residual(&self, p: &Point3, q: &Point3) -> f64 {
        (self.rotation * Vector3::from(*p) * self.scale + self.translation - Vector3::from(*q)).norm() / self.scale.sqrt()
    }
}

/// Least-squares similarity of the pairs `(p, q)` (Umeyama's rotation; Horn's symmetric scale,
/// the ratio of the two RMS spreads about the centroids, so that the swapped fit is the inverse).
/// `None` when either side has no spread or the result is not finite.
fn fit_similarity<I>(pairs: I) -> Option<Similarity>
where
    I: Iterator<Item = (Point3, Point3)> + Clone,
{
    let mut count = 0.0;
    let mut mean_p = Vector3::zeros();
    let mut mean_q = Vector3::zeros();
    for (p, q) in pairs.clone() {
        count += 1.0;
        mean_p += Vector3::from(p);
        mean_q += Vector3::from(q);
    }
    if count < 3.0 {
        return None;
    }
    mean_p /= count;
    mean_q /= count;
    let mut h = Matrix3::zeros();
    let (mut spread_p, mut spread_q) = (0.0, 0.0);
    for (p, q) in pairs {
        let (dp, dq) = (Vector3::from(p) - mean_p, Vector3::from(q) - mean_q);
        h += dp * dq.transpose();
        spread_p += dp.norm_squared();
        spread_q += dq.norm_squared();
    }
    if !(spread_p > 0.0 && spread_q > 0.0) {
        return None;
    }
    let rotation = rotation_from_covariance(h)?;
    let scale = (spread_q / spread_p).sqrt();
    let translation = mean_q - rotation * mean_p * scale;
    let fit = Similarity { scale, rotation, translation };
    (scale.is_finite() && rotation.iter().chain(translation.iter()).all(|x| x.is_finite())).then_some(fit)
}

/// The kept rows in an order that a rigid motion or a uniform scale of either cloud, swapping
/// the clouds and permuting the rows all leave alone: by the sum of each point's distance to
/// its cloud's kept centroid over that cloud's RMS spread (ties, which only identical rows have,
/// by row). Also returns the kept points' spread (geometric mean of the two RMS spreads).
fn canonical_order(points_source: &[Point3], points_target: &[Point3], kept: &[usize]) -> (Vec<usize>, f64) {
    let centroid = |points: &[Point3]| -> Vector3<f64> {
        kept.iter().map(|&i| Vector3::from(points[i])).sum::<Vector3<f64>>() / kept.len() as f64
    };
    let (cp, cq) = (centroid(points_source), centroid(points_target));
    let dp: Vec<f64> = kept.iter().map(|&i| (Vector3::from(points_source[i]) - cp).norm()).collect();
    let dq: Vec<f64> = kept.iter().map(|&i| (Vector3::from(points_target[i]) - cq).norm()).collect();
    let rms = |d: &[f64]| (d.iter().map(|x| x * x).sum::<f64>() / d.len() as f64).sqrt();
    let (rp, rq) = (rms(&dp), rms(&dq));
    let key: Vec<f64> = dp.iter().zip(&dq).map(|(a, b)| a / rp + b / rq).collect();
    let mut order: Vec<usize> = (0..kept.len()).collect();
    order.sort_by(|&a, &b| key[a].total_cmp(&key[b]).then(kept[a].cmp(&kept[b])));
    (order.into_iter().map(|pos| kept[pos]).collect(), (rp * rq).sqrt())
}

/// Median of `values` (the lower one for an even count); reorders them.
fn median(values: &mut [f64]) -> f64 {
    let mid = (values.len() - 1) / 2;
    *values.select_nth_unstable_by(mid, f64::total_cmp).1
}

/// The matches the LMedS similarity of the `kept` matches explains, with that similarity as a 4x4
/// `T_target_source` (least-squares on the final set), or `None` (the caller keeps
/// RMBP's set) when fewer than [`MIN_KEPT`] are kept, no hypothesis is usable, or the tolerance
/// exceeds [`MAX_TOLERANCE_TO_SPREAD`] of the kept points' spread.
///
/// The tolerance is `CHI3_99 / CHI3_MEDIAN x (1 + 5 / (K - 3)) x` the best median residual (the
/// noise scale of the true matches; K the scored matches, and the factor a small-sample
/// correction in the manner of Rousseeuw's `1 + 5 / (n - p)`, with p = 3, the matches a
/// hypothesis fits exactly); the set is every match
/// of the whole input within it of the similarity, refitted by least squares on that set until it
/// stops changing (at most [`REFITS`] times), the tolerance held.
pub fn similarity_consensus(points_source: &[Point3], points_target: &[Point3], kept: &[bool]) -> Option<(Vec<bool>, [[f64; 4]; 4])> {
    let kept_rows: Vec<usize> = (0..kept.len()).filter(|&i| kept[i]).collect();
    let k = kept_rows.len();
    if k < MIN_KEPT {
        return None;
    }
    let (order, spread) = canonical_order(points_source, points_target, &kept_rows);
    let stride = k.div_ceil(MAX_SCORED);
    let scored: Vec<usize> = order.iter().step_by(stride).copied().collect();
    let best = (0..HYPOTHESES)
        .into_par_iter()
        .filter_map(|h| {
            let mut state = rng::mix(SEED ^ rng::mix(h.wrapping_add(rng::GAMMA)));
            let mut draw = || ((rng::splitmix64(&mut state) as u128 * k as u128) >> 64) as usize;
            let a = draw();
            let mut b = draw();
            while b == a {
                b = draw();
            }
            let mut c = draw();
            while c == a || c == b {
                c = draw();
            }
            let rows = [order[a], order[b], order[c]];
            let ps = rows.map(|i| points_source[i]);
            let qs = rows.map(|i| points_target[i]);
            if is_degenerate(&ps) || is_degenerate(&qs) {
                return None;
            }
            let fit = fit_similarity(ps.into_iter().zip(qs))?;
            let mut residuals: Vec<f64> = scored.iter().map(|&i| fit.residual(&points_source[i], &points_target[i])).collect();
            Some((median(&mut residuals), h, fit))
        })
        .min_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)))?;
    let (best_median, _, mut fit) = best;
    let samples = scored.len() as f64;
    // A floor at rounding level, so that exact data (median 0) keeps its matches.
    let tolerance = (CHI3_99 / CHI3_MEDIAN * (1.0 + 5.0 / (samples - 3.0)) * best_median).max(1e-9 * spread);
    if tolerance.is_nan() || tolerance > MAX_TOLERANCE_TO_SPREAD * spread {
        return None;
    }
    let explained = |fit: &Similarity| -> Vec<bool> {
        points_source.par_iter().zip(points_target).map(|(p, q)| fit.residual(p, q) <= tolerance).collect()
    };
    let mut set = explained(&fit);
    for _ in 0..REFITS {
        let Some(refit) = fit_similarity((0..set.len()).filter(|&i| set[i]).map(|i| (points_source[i], points_target[i]))) else {
            break;
        };
        let next = explained(&refit);
        if next.iter().filter(|&&b| b).count() < 3 {
            break;
        }
        // The refit explains `next`; when that is `set` again, it is the least-squares fit of
        // the final set.
        fit = refit;
        if next == set {
            break;
        }
        set = next;
    }
    Some((set, fit.matrix()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::TestRng as Rng;

    fn rotation(angle: f64) -> Matrix3<f64> {
        let (c, s) = (angle.cos(), angle.sin());
        Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0) * Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)
    }

    /// `n_true` matches under a similarity (scale 3.7) with 2 mm of noise, and `n_out` random pairs.
    fn matches(n_true: usize, n_out: usize, seed: u64) -> (Vec<Point3>, Vec<Point3>) {
        let mut rng = Rng(seed);
        let r = rotation(0.7);
        let (mut ps, mut qs) = (Vec::new(), Vec::new());
        for i in 0..n_true + n_out {
            let p = [rng.uniform(), rng.uniform(), 0.3 * rng.uniform()];
            let q = if i < n_true {
                let noise = Vector3::new(rng.uniform() - 0.5, rng.uniform() - 0.5, rng.uniform() - 0.5) * 0.004;
                let v = r * Vector3::from(p) * 3.7 + Vector3::new(1.0, -2.0, 0.5) + noise * 3.7;
                [v.x, v.y, v.z]
            } else {
                [4.0 * rng.uniform(), 4.0 * rng.uniform(), 4.0 * rng.uniform()]
            };
            ps.push(p);
            qs.push(q);
        }
        (ps, qs)
    }

    #[test]
    fn recovers_every_true_match_from_a_partly_wrong_kept_set() {
        let (ps, qs) = matches(100, 2000, 3);
        // Kept: 60 of the true matches and 20 outliers.
        let kept: Vec<bool> = (0..ps.len()).map(|i| i < 60 || (100..120).contains(&i)).collect();
        let (set, pose) = similarity_consensus(&ps, &qs, &kept).unwrap();
        // Scale 3.7 in the rotation block: its rows have norm 3.7.
        let row = (pose[0][0].powi(2) + pose[0][1].powi(2) + pose[0][2].powi(2)).sqrt();
        assert!((row - 3.7).abs() < 0.01, "{row}");
        assert!((pose[0][3] - 1.0).abs() < 0.01 && (pose[1][3] + 2.0).abs() < 0.01, "{pose:?}");
        let true_found = (0..100).filter(|&i| set[i]).count();
        let wrong = (100..ps.len()).filter(|&i| set[i]).count();
        assert_eq!(true_found, 100);
        assert!(wrong <= 1, "{wrong} outliers explained");
    }

    #[test]
    fn gives_up_when_the_kept_set_is_mostly_wrong() {
        let (ps, qs) = matches(100, 2000, 4);
        let kept: Vec<bool> = (0..ps.len()).map(|i| i < 5 || (100..140).contains(&i)).collect();
        assert!(similarity_consensus(&ps, &qs, &kept).is_none());
    }

    #[test]
    fn too_few_kept_leaves_the_set_alone() {
        let (ps, qs) = matches(100, 10, 5);
        let kept: Vec<bool> = (0..ps.len()).map(|i| i < MIN_KEPT - 1).collect();
        assert!(similarity_consensus(&ps, &qs, &kept).is_none());
    }

    #[test]
    fn fit_is_the_inverse_of_the_swapped_fit() {
        let (ps, qs) = matches(50, 0, 6);
        let pairs = || ps.iter().copied().zip(qs.iter().copied());
        let forward = fit_similarity(pairs()).unwrap();
        let backward = fit_similarity(pairs().map(|(p, q)| (q, p))).unwrap();
        assert!((forward.scale * backward.scale - 1.0).abs() < 1e-12);
        assert!((forward.rotation * backward.rotation - Matrix3::identity()).norm() < 1e-12);
        assert!((forward.scale - 3.7).abs() < 0.01);
    }
}
