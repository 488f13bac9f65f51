//! RANSAC for a rigid transform from 3-D correspondences.
//!
//! Each hypothesis is a 3-point sample `points_source[i] <-> points_target[i]`, screened by two
//! cheap checks (edge lengths agree between the clouds, as Open3D's
//! `CorrespondenceCheckerBasedOnEdgeLength`; the triangle is not a sliver), fitted by
//! Kabsch/Umeyama (SVD, reflection-safe) and scored by its inlier count: correspondences with
//! `|T p - q| < max_correspondence_distance`. The best hypothesis is refitted by least squares on
//! its inliers until the inlier set stops changing; on request the best few distinct ones are
//! kept and refitted too ([`RansacConfig::num_hypotheses`]), for a caller that verifies them by
//! another criterion.
//!
//! Determinism: hypothesis `h` draws its sample from a generator seeded by `(seed, h)` alone;
//! hypotheses run in fixed-size batches in parallel, the best is the one with most inliers (ties:
//! lowest `h`), and the confidence-based stop is tested only between batches. The result is
//! therefore the same for any number of threads.
//!
//! Numerics: both clouds are centred on their own centroid before anything else, so clouds far
//! from the origin (shifted copies, georeferenced scans) lose no precision, and measured in units
//! of the power of two nearest `max_correspondence_distance`, so that any scale the engine takes
//! (coordinates up to 1e150, or far below 1) scores alike; a power of two changes no rounding
//! (short of overflow: coordinates 1e150 with a distance of 1e-200 are beyond any unit).
//! Hypotheses are scored in `f32` on those coordinates (twice the SIMD width of `f64`; the
//! rounding, about 1e-7 of the cloud's extent, only matters for residuals within that distance of
//! the threshold); the refit, the reported inliers and `inlier_rmse` are computed in `f64`.

use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

use crate::{rng, EngineError, Point3};

/// Options of [`ransac`]; the defaults are documented on `rmbp_rs.RansacConfig` in Python too.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RansacConfig {
    /// Largest number of 3-point hypotheses drawn.
    pub max_iterations: usize,
    /// Stop early once the chance of having missed a better all-inlier sample is below 1 - confidence.
    pub confidence: f64,
    /// Seed of the sampler; the same seed gives the same result for any thread count.
    pub seed: u64,
    /// Refit the best hypothesis by least squares on all its inliers (repeated until stable).
    pub refit: bool,
    /// Pre-check of each sample, as Open3D's `CorrespondenceCheckerBasedOnEdgeLength`: for each of
    /// the sample's three edges, the shorter of its source and target lengths must be at least this
    /// fraction of the longer, otherwise the sample is discarded before any fitting (it still
    /// counts as an iteration). A rigid motion keeps lengths, so this only drops samples that hold
    /// an outlier. In (0, 1]; `None` turns the check off. Default `Some(0.9)` (Open3D's usual value).
    pub edge_length_ratio: Option<f64>,
    /// How many distinct hypotheses to report ([`RansacResult::hypotheses`]), best first, each
    /// refitted like the winner. Two hypotheses are the same when they move no point of the
    /// (centred) source cloud's bounding sphere apart by more than `max_correspondence_distance`
    /// (bounded by `|R1 - R2|_F * radius + |t1 - t2|`); only the one with more inliers is kept. A
    /// caller that verifies the candidates by another criterion (the pipeline's geometric fitness)
    /// asks for several: at 2-6% true matches the most supported hypothesis is often wrong while
    /// the right one is among the next few. Default 1 (only the winner; scoring then prunes
    /// hardest). Larger values weaken the early cut-off of scoring (a hypothesis must beat the
    /// H-th best, not the best), so RANSAC gets slower.
    pub num_hypotheses: usize,
}

impl Default for RansacConfig {
    fn default() -> Self {
        RansacConfig { max_iterations: 100_000, confidence: 0.999, seed: 0, refit: true, edge_length_ratio: Some(0.9), num_hypotheses: 1 }
    }
}

/// The estimated transform and its support.
///
/// Failure is a value, not an error: when no hypothesis had at least 3 inliers (for instance when
/// every sample was degenerate or rejected by the edge-length check), `t_target_source` is the
/// identity, every entry of `inliers` is `false`, and `fitness` and `inlier_rmse` are 0. The Python
/// layer reports that as a failed registration.
#[derive(Debug, Clone, PartialEq)]
pub struct RansacResult {
    /// Row-major 4x4 rigid transform mapping source points into the target frame.
    pub t_target_source: [[f64; 4]; 4],
    /// Per correspondence: residual under `t_target_source` below `max_correspondence_distance`.
    pub inliers: Vec<bool>,
    /// Hypotheses drawn before stopping (samples rejected by the pre-checks included).
    pub iterations: usize,
    /// Inliers / correspondences (Open3D's `fitness` for correspondence-based RANSAC).
    pub fitness: f64,
    /// RMS residual of the inliers (0 when there are none).
    pub inlier_rmse: f64,
    /// The best distinct hypotheses (at most `num_hypotheses`), best first, refitted, as
    /// (row-major `T_target_source`, inlier count). The first is `t_target_source`. Empty on
    /// failure.
    pub hypotheses: Vec<([[f64; 4]; 4], usize)>,
}

/// Hypotheses evaluated between two tests of the stopping rule. Fixed (not derived from the thread
/// count) so that `iterations` and the result do not depend on the thread count.
const BATCH: usize = 256;

/// A sample whose triangle height is below this fraction of its longest edge (in either cloud) is
/// degenerate: the rotation about that edge would be fixed by a sliver, i.e. by noise.
const MIN_HEIGHT_RATIO: f64 = 1e-2;

/// Most refit rounds (refit on inliers, recompute inliers); usually 2-4 reach a fixed point.
const MAX_REFIT_ROUNDS: usize = 10;

/// Points scored between two tests of the "cannot beat the best of the previous batches" cut-off.
const SCORE_CHUNK: usize = 512;

/// Estimates `T_target_source` from correspondences `points_source[i] <-> points_target[i]`.
/// `sampling_weights`, when given, draws samples proportionally to them (e.g. RMBP beliefs).
pub fn ransac(
    points_source: &[Point3],
    points_target: &[Point3],
    max_correspondence_distance: f64,
    sampling_weights: Option<&[f64]>,
    config: &RansacConfig,
) -> Result<RansacResult, EngineError> {
    let n = points_source.len();
    validate(points_source, points_target, max_correspondence_distance, config)?;
    let sampler = Sampler::new(n, sampling_weights)?;

    // Step 1: centre both clouds (precision far from the origin) and measure them in units of the
    // power of two nearest `max_correspondence_distance` (f32 scoring at any scale: squared
    // residuals of clouds at 1e40, or at 1e-40, would overflow or vanish in f32), or nearest the
    // clouds' reach from their centroids where that is smaller: a distance of 1e100 on clouds a
    // metre across would otherwise leave coordinates of 1e-100, zero in f32 (and no inlier). A
    // power of two scales every f64 and f32 operation exactly, so the result at ordinary scales
    // is unchanged bit for bit, whichever of the two is chosen.
    let centroid_source = centroid(points_source);
    let centroid_target = centroid(points_target);
    let reach = |points: &[Point3], c: &Point3| {
        points.iter().flat_map(|p| (0..3).map(move |k| (p[k] - c[k]).abs())).fold(0.0f64, f64::max)
    };
    let extent = reach(points_source, &centroid_source).max(reach(points_target, &centroid_target));
    let unit = power_of_two_near(if extent > 0.0 { max_correspondence_distance.min(extent) } else { max_correspondence_distance });
    let source = centred_in_units(points_source, &centroid_source, unit);
    let target = centred_in_units(points_target, &centroid_target, unit);
    let soa = Soa::new(&source, &target);
    let max_correspondence_distance = max_correspondence_distance / unit;
    let threshold2 = max_correspondence_distance * max_correspondence_distance;
    let edge_ratio2 = config.edge_length_ratio.map(|r| r * r);
    let isa = Isa::detect();

    // Step 2: hypotheses in batches; the H-th best so far bounds the next batch's scoring.
    let wanted = config.num_hypotheses.max(1);
    let radius = source.iter().map(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt()).fold(0.0, f64::max);
    let same = |a: &Candidate, b: &Candidate| {
        same_pose(&a.rotation, &a.translation, &b.rotation, &b.translation, radius, max_correspondence_distance)
    };
    let mut top: Vec<Candidate> = Vec::new();
    let mut drawn = 0usize;
    while drawn < config.max_iterations {
        crate::cancel::check()?; // between batches of BATCH hypotheses (Ctrl-C)
        let end = (drawn + BATCH).min(config.max_iterations);
        // A hypothesis of this batch must beat `bound` strictly to enter (earlier indices win ties).
        let bound = if top.len() < wanted { 2 } else { top[wanted - 1].count.max(2) };
        if wanted == 1 {
            let batch_best = (drawn..end)
                .into_par_iter()
                .with_min_len(8)
                .map(|h| {
                    let sample = sampler.draw(&mut SplitMix64::for_hypothesis(config.seed, h as u64));
                    evaluate(h, sample, &source, &target, &soa, threshold2 as f32, edge_ratio2, bound, isa)
                })
                .reduce(|| Candidate::NONE, Candidate::better);
            if batch_best.count > top.first().map_or(0, |c| c.count) {
                top = vec![batch_best];
            }
        } else {
            // Every hypothesis of the batch that beats the bound, in index order (deterministic for
            // any thread count), merged greedily: best first, dropping any the same as a kept one.
            let entered: Vec<Candidate> = (drawn..end)
                .into_par_iter()
                .with_min_len(8)
                .map(|h| {
                    let sample = sampler.draw(&mut SplitMix64::for_hypothesis(config.seed, h as u64));
                    evaluate(h, sample, &source, &target, &soa, threshold2 as f32, edge_ratio2, bound, isa)
                })
                .filter(|c| c.count > 0)
                .collect();
            if !entered.is_empty() {
                let mut all = std::mem::take(&mut top);
                all.extend(entered);
                all.sort_by(|a, b| b.count.cmp(&a.count).then(a.index.cmp(&b.index)));
                for c in all {
                    if top.len() == wanted {
                        break;
                    }
                    if !top.iter().any(|k| same(k, &c)) {
                        top.push(c);
                    }
                }
            }
        }
        drawn = end;
        let best_count = top.first().map_or(0, |c| c.count);
        if best_count >= 3 && enough_iterations(best_count as f64 / n as f64, config.confidence, drawn) {
            break;
        }
    }

    // Step 3: exact (f64) inliers of each kept hypothesis, then least-squares refit until stable.
    let failure = || RansacResult {
        t_target_source: identity4(),
        inliers: vec![false; n],
        iterations: drawn,
        fitness: 0.0,
        inlier_rmse: 0.0,
        hypotheses: Vec::new(),
    };
    let c_s = Vector3::from(centroid_source);
    let c_t = Vector3::from(centroid_target);
    let mut refitted: Vec<(Matrix3<f64>, Vector3<f64>, Vec<bool>)> = top
        .iter()
        .filter(|c| c.count >= 3)
        .filter_map(|c| refine(c, &source, &target, threshold2, config.refit))
        .collect();
    // Refits can reorder the hypotheses (best first again; stable, so ties keep RANSAC's order)
    // and can pull two of them onto the same pose: keep the first of such.
    refitted.sort_by_key(|h| std::cmp::Reverse(count_true(&h.2)));
    let mut distinct: Vec<(Matrix3<f64>, Vector3<f64>, Vec<bool>)> = Vec::with_capacity(refitted.len());
    for h in refitted {
        if !distinct.iter().any(|k| same_pose(&k.0, &k.1, &h.0, &h.1, radius, max_correspondence_distance)) {
            distinct.push(h);
        }
    }
    let refitted = distinct;
    let Some((rotation, translation, inliers)) = refitted.first().cloned() else {
        return Ok(failure());
    };
    let num_inliers = count_true(&inliers);
    let sum_squares: f64 = (0..n)
        .filter(|&i| inliers[i])
        .map(|i| residual2(&rotation, &translation, &source[i], &target[i]))
        .sum();
    // Back to the input frames and unit: q = R (p - c_s) + unit t + c_t.
    let world = |r: &Matrix3<f64>, t: &Vector3<f64>| to_matrix4(r, &(t * unit + c_t - r * c_s));
    let hypotheses = refitted.iter().map(|(r, t, mask)| (world(r, t), count_true(mask))).collect();

    Ok(RansacResult {
        t_target_source: world(&rotation, &translation),
        inliers,
        iterations: drawn,
        fitness: num_inliers as f64 / n as f64,
        inlier_rmse: (sum_squares / num_inliers as f64).sqrt() * unit,
        hypotheses,
    })
}

/// Whether two poses (on the centred source) move no point within `radius` of the centroid apart
/// by more than `distance`: `|R1 - R2|_F * radius + |t1 - t2|` bounds that displacement.
fn same_pose(r1: &Matrix3<f64>, t1: &Vector3<f64>, r2: &Matrix3<f64>, t2: &Vector3<f64>, radius: f64, distance: f64) -> bool {
    (r1 - r2).norm() * radius + (t1 - t2).norm() <= distance
}

/// A hypothesis's exact (f64) inliers, then (with `refit`) least squares on them until the inlier
/// set is stable; `None` when fewer than 3 inliers remain.
fn refine(
    c: &Candidate,
    source: &[Point3],
    target: &[Point3],
    threshold2: f64,
    refit: bool,
) -> Option<(Matrix3<f64>, Vector3<f64>, Vec<bool>)> {
    let (mut rotation, mut translation) = (c.rotation, c.translation);
    let mut inliers = inlier_mask(&rotation, &translation, source, target, threshold2);
    if refit {
        for _ in 0..MAX_REFIT_ROUNDS {
            let Some((r, t)) = fit_rigid(
                inliers.iter().enumerate().filter(|(_, &keep)| keep).map(|(i, _)| (source[i], target[i], 1.0)),
            ) else {
                break;
            };
            let refit_inliers = inlier_mask(&r, &t, source, target, threshold2);
            if count_true(&refit_inliers) < 3 {
                break;
            }
            let stable = refit_inliers == inliers;
            (rotation, translation, inliers) = (r, t, refit_inliers);
            if stable {
                break;
            }
        }
    }
    (count_true(&inliers) >= 3).then_some((rotation, translation, inliers))
}

/// Least-squares rigid transform (Kabsch/Umeyama, no scale) with `T p_i ≈ q_i`, minimising
/// `sum_i w_i |R p_i + t - q_i|^2`; the result is row-major `T_target_source`.
///
/// Always a proper rotation: when the SVD's nearest orthogonal matrix is a reflection (det = -1,
/// e.g. planar or mirrored data) the axis of the smallest singular value is flipped, which is the
/// optimal rotation (Umeyama 1991). `weights` (default all 1) must be finite and >= 0.
///
/// `None` when the lengths differ, there are fewer than 3 points, a weight is negative or not
/// finite, the total weight is 0, or the result is not finite. For collinear points the rotation
/// about the line is not determined and one of the minimisers is returned.
pub fn kabsch(points_source: &[Point3], points_target: &[Point3], weights: Option<&[f64]>) -> Option<[[f64; 4]; 4]> {
    let n = points_source.len();
    if n < 3 || points_target.len() != n {
        return None;
    }
    if let Some(w) = weights {
        if w.len() != n || w.iter().any(|&x| !(x.is_finite() && x >= 0.0)) {
            return None;
        }
    }
    let weight = |i: usize| weights.map_or(1.0, |w| w[i]);
    let (rotation, translation) = fit_rigid((0..n).map(|i| (points_source[i], points_target[i], weight(i))))?;
    let m = to_matrix4(&rotation, &translation);
    m.iter().flatten().all(|x| x.is_finite()).then_some(m)
}

fn validate(
    points_source: &[Point3],
    points_target: &[Point3],
    max_correspondence_distance: f64,
    config: &RansacConfig,
) -> Result<(), EngineError> {
    let n = points_source.len();
    if n < 3 {
        return Err(EngineError::Shape {
            name: "points_source",
            expected: "at least 3 correspondences".into(),
            actual: format!("{n} correspondences"),
        });
    }
    if points_target.len() != n {
        return Err(EngineError::Shape {
            name: "points_target",
            expected: format!("{n} points (as many as points_source)"),
            actual: format!("{} points", points_target.len()),
        });
    }
    crate::error::check_coordinates("points_source", points_source)?;
    crate::error::check_coordinates("points_target", points_target)?;
    if !(max_correspondence_distance.is_finite() && max_correspondence_distance > 0.0) {
        return Err(out_of_range("max_correspondence_distance", max_correspondence_distance, "a finite number > 0"));
    }
    if config.max_iterations == 0 {
        return Err(out_of_range("max_iterations", config.max_iterations, "an integer >= 1"));
    }
    if !(config.confidence > 0.0 && config.confidence <= 1.0) {
        return Err(out_of_range("confidence", config.confidence, "a number in (0, 1]"));
    }
    if let Some(r) = config.edge_length_ratio {
        if !(r > 0.0 && r <= 1.0) {
            return Err(out_of_range("edge_length_ratio", r, "a number in (0, 1], or None"));
        }
    }
    if config.num_hypotheses == 0 {
        return Err(out_of_range("num_hypotheses", 0, "an integer >= 1"));
    }
    Ok(())
}

fn out_of_range(name: &'static str, value: impl std::fmt::Display, expected: &str) -> EngineError {
    EngineError::OutOfRange { name, value: value.to_string(), expected: expected.into() }
}

/// The standard RANSAC stopping rule: with inlier ratio `w`, `log(1 - confidence) / log(1 - w^3)`
/// samples hold an all-inlier one with probability `confidence`. `confidence == 1` never stops.
fn enough_iterations(inlier_ratio: f64, confidence: f64, drawn: usize) -> bool {
    if confidence >= 1.0 {
        return false;
    }
    let p_good = inlier_ratio.powi(3);
    if p_good >= 1.0 {
        return true;
    }
    // ln_1p keeps log(1 - p) accurate for the tiny p of low inlier ratios.
    let needed = (1.0 - confidence).ln() / (-p_good).ln_1p();
    drawn as f64 >= needed
}

/// One scored hypothesis; `count == 0` means "rejected, or cannot beat the previous batches".
#[derive(Debug, Clone, Copy)]
struct Candidate {
    count: u32,
    index: usize,
    rotation: Matrix3<f64>,
    translation: Vector3<f64>,
}

impl Candidate {
    const NONE: Candidate =
        Candidate { count: 0, index: usize::MAX, rotation: Matrix3::new(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0), translation: Vector3::new(0.0, 0.0, 0.0) };

    /// Most inliers, ties to the lower hypothesis index: associative and commutative, so rayon's
    /// reduction tree (which depends on the thread count) cannot change the winner.
    fn better(a: Candidate, b: Candidate) -> Candidate {
        if a.count > b.count || (a.count == b.count && a.index <= b.index) {
            a
        } else {
            b
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn evaluate(
    index: usize,
    sample: [usize; 3],
    source: &[Point3],
    target: &[Point3],
    soa: &Soa,
    threshold2: f32,
    edge_ratio2: Option<f64>,
    bound: u32,
    isa: Isa,
) -> Candidate {
    let ps = sample.map(|i| source[i]);
    let qs = sample.map(|i| target[i]);
    if let Some(r2) = edge_ratio2 {
        if !edge_lengths_agree(&ps, &qs, r2) {
            return Candidate::NONE;
        }
    }
    if is_degenerate(&ps) || is_degenerate(&qs) {
        return Candidate::NONE;
    }
    let Some((rotation, translation)) = fit_rigid((0..3).map(|k| (ps[k], qs[k], 1.0))) else {
        return Candidate::NONE;
    };
    let m: [f32; 12] = std::array::from_fn(|k| {
        let (row, col) = (k / 4, k % 4);
        (if col < 3 { rotation[(row, col)] } else { translation[row] }) as f32
    });
    match soa.count_inliers(&m, threshold2, bound, isa) {
        Some(count) => Candidate { count, index, rotation, translation },
        None => Candidate::NONE,
    }
}

/// Open3D's edge-length check: `|p_i - p_j|` and `|q_i - q_j|` within a factor `ratio` of each other.
fn edge_lengths_agree(ps: &[Point3; 3], qs: &[Point3; 3], ratio2: f64) -> bool {
    [(0, 1), (0, 2), (1, 2)].iter().all(|&(i, j)| {
        let ds = dist2(&ps[i], &ps[j]);
        let dt = dist2(&qs[i], &qs[j]);
        ds >= ratio2 * dt && dt >= ratio2 * ds
    })
}

/// Collinear, coincident or sliver triangle: `|ab x ac|` = longest edge x height onto it.
pub(crate) fn is_degenerate(p: &[Point3; 3]) -> bool {
    let a = Vector3::from(p[0]);
    let ab = Vector3::from(p[1]) - a;
    let ac = Vector3::from(p[2]) - a;
    let bc = ac - ab;
    let longest2 = ab.norm_squared().max(ac.norm_squared()).max(bc.norm_squared());
    let cross2 = ab.cross(&ac).norm_squared();
    cross2 <= MIN_HEIGHT_RATIO * MIN_HEIGHT_RATIO * longest2 * longest2
}

fn dist2(a: &Point3, b: &Point3) -> f64 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)
}

/// Weighted Kabsch/Umeyama on `(p, q, w)` triples: R, t minimising `sum w |R p + t - q|^2`.
/// Centres on the weighted centroids first, so large coordinates cost no precision in H.
fn fit_rigid<I>(pairs: I) -> Option<(Matrix3<f64>, Vector3<f64>)>
where
    I: Iterator<Item = (Point3, Point3, f64)> + Clone,
{
    let mut total = 0.0;
    let mut mean_p = Vector3::zeros();
    let mut mean_q = Vector3::zeros();
    for (p, q, w) in pairs.clone() {
        total += w;
        mean_p += Vector3::from(p) * w;
        mean_q += Vector3::from(q) * w;
    }
    if total.is_nan() || total <= 0.0 {
        return None;
    }
    mean_p /= total;
    mean_q /= total;
    // H = sum w (p - mean_p)(q - mean_q)^T; H = U S V^T gives R = V diag(1, 1, d) U^T.
    let mut h = Matrix3::zeros();
    for (p, q, w) in pairs {
        h += (Vector3::from(p) - mean_p) * ((Vector3::from(q) - mean_q) * w).transpose();
    }
    let rotation = rotation_from_covariance(h)?;
    let translation = mean_q - rotation * mean_p;
    Some((rotation, translation))
}

/// The rotation R maximising `trace(R H)` for the cross-covariance `H = sum (p - mean_p)(q -
/// mean_q)^T`: with `H = U S V^T`, `R = V diag(1, 1, d) U^T`, d flipping the axis of the
/// smallest singular value when `V U^T` is a reflection (Umeyama 1991). `None` when the SVD
/// does not converge.
pub(crate) fn rotation_from_covariance(h: Matrix3<f64>) -> Option<Matrix3<f64>> {
    let svd = nalgebra::SVD::try_new_unordered(h, true, true, f64::EPSILON, 200)?;
    let u = svd.u?;
    let mut v = svd.v_t?.transpose();
    if (v * u.transpose()).determinant() < 0.0 {
        // The reflection case: flip the axis of the smallest singular value.
        let smallest = svd.singular_values.imin();
        v.column_mut(smallest).neg_mut();
    }
    Some(v * u.transpose())
}

fn residual2(rotation: &Matrix3<f64>, translation: &Vector3<f64>, p: &Point3, q: &Point3) -> f64 {
    (rotation * Vector3::from(*p) + translation - Vector3::from(*q)).norm_squared()
}

fn inlier_mask(
    rotation: &Matrix3<f64>,
    translation: &Vector3<f64>,
    source: &[Point3],
    target: &[Point3],
    threshold2: f64,
) -> Vec<bool> {
    source.iter().zip(target).map(|(p, q)| residual2(rotation, translation, p, q) < threshold2).collect()
}

fn count_true(mask: &[bool]) -> usize {
    mask.iter().filter(|&&b| b).count()
}

fn centroid(points: &[Point3]) -> Point3 {
    let mut sum = [0.0; 3];
    for p in points {
        for k in 0..3 {
            sum[k] += p[k];
        }
    }
    sum.map(|s| s / points.len() as f64)
}

/// `(p - c) / unit` for each point; `unit` is a power of two, so the division is exact.
fn centred_in_units(points: &[Point3], c: &Point3, unit: f64) -> Vec<Point3> {
    let scale = 1.0 / unit;
    points.iter().map(|p| [(p[0] - c[0]) * scale, (p[1] - c[1]) * scale, (p[2] - c[2]) * scale]).collect()
}

/// The power of two nearest `value` (finite, > 0) on a log scale, kept within the range where it
/// and its reciprocal are normal doubles (2^-1022 ... 2^1022).
fn power_of_two_near(value: f64) -> f64 {
    let exponent = value.log2().round().clamp(-1022.0, 1022.0) as i64;
    // Built from its bits: exactly 2^exponent.
    f64::from_bits(((exponent + 1023) as u64) << 52)
}

fn identity4() -> [[f64; 4]; 4] {
    std::array::from_fn(|i| std::array::from_fn(|j| if i == j { 1.0 } else { 0.0 }))
}

pub(crate) fn to_matrix4(rotation: &Matrix3<f64>, translation: &Vector3<f64>) -> [[f64; 4]; 4] {
    let mut m = identity4();
    for i in 0..3 {
        for j in 0..3 {
            m[i][j] = rotation[(i, j)];
        }
        m[i][3] = translation[i];
    }
    m
}

/// SplitMix64 (Steele, Lea, Flood 2014): tiny, fast, and good enough to pick sample indices.
struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    /// The stream of hypothesis `h` depends on `(seed, h)` only, never on which thread runs it.
    fn for_hypothesis(seed: u64, h: u64) -> Self {
        SplitMix64 { state: rng::mix(seed ^ rng::mix(h.wrapping_add(rng::GAMMA))) }
    }

    fn next_u64(&mut self) -> u64 {
        rng::splitmix64(&mut self.state)
    }

    /// Uniform in `0..n` by Lemire's multiply-shift (bias below n / 2^64, irrelevant here).
    fn below(&mut self, n: usize) -> usize {
        ((self.next_u64() as u128 * n as u128) >> 64) as usize
    }

    /// Uniform in [0, 1).
    fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
}

/// Draws 3 distinct correspondence indices, uniformly or proportionally to weights.
enum Sampler {
    Uniform { n: usize },
    /// Inclusive prefix sums of the weights; sampling without replacement removes the drawn
    /// intervals from the mass and skips over them, so no rejection loop is needed.
    Weighted { cumulative: Vec<f64>, positive: Vec<usize> },
}

impl Sampler {
    fn new(n: usize, weights: Option<&[f64]>) -> Result<Self, EngineError> {
        let Some(weights) = weights else {
            return Ok(Sampler::Uniform { n });
        };
        if weights.len() != n {
            return Err(EngineError::Shape {
                name: "sampling_weights",
                expected: format!("{n} weights (one per correspondence)"),
                actual: format!("{} weights", weights.len()),
            });
        }
        if let Some((i, w)) = weights.iter().enumerate().find(|(_, w)| !(w.is_finite() && **w >= 0.0)) {
            return Err(out_of_range("sampling_weights", format!("{w} at index {i}"), "finite weights >= 0"));
        }
        let positive: Vec<usize> = (0..n).filter(|&i| weights[i] > 0.0).collect();
        if positive.len() < 3 {
            let value = if positive.is_empty() {
                "all zero".to_string()
            } else {
                format!("{} positive weights", positive.len())
            };
            return Err(out_of_range("sampling_weights", value, "at least 3 positive weights"));
        }
        // Summed in units of a power of two near the largest weight: exact (ordinary weights
        // sample as before, bit for bit), and weights near 1e305 no longer sum to infinity.
        let largest = weights.iter().copied().fold(0.0f64, f64::max);
        let unit = power_of_two_near(largest);
        let mut sum = 0.0;
        let cumulative = weights
            .iter()
            .map(|w| {
                sum += w / unit;
                sum
            })
            .collect();
        Ok(Sampler::Weighted { cumulative, positive })
    }

    fn draw(&self, rng: &mut SplitMix64) -> [usize; 3] {
        match self {
            Sampler::Uniform { n } => {
                // Draw from n, n-1, n-2 remaining indices and skip over the ones already taken.
                let i = rng.below(*n);
                let mut j = rng.below(n - 1);
                if j >= i {
                    j += 1;
                }
                let (lo, hi) = (i.min(j), i.max(j));
                let mut k = rng.below(n - 2);
                if k >= lo {
                    k += 1;
                }
                if k >= hi {
                    k += 1;
                }
                [i, j, k]
            }
            Sampler::Weighted { cumulative, positive } => {
                let i = self.weighted_excluding(cumulative, positive, &[], rng);
                let j = self.weighted_excluding(cumulative, positive, &[i], rng);
                let k = self.weighted_excluding(cumulative, positive, &[i.min(j), i.max(j)], rng);
                [i, j, k]
            }
        }
    }

    /// One index drawn with probability proportional to its weight among those not in `taken`
    /// (sorted ascending).
    fn weighted_excluding(&self, cumulative: &[f64], positive: &[usize], taken: &[usize], rng: &mut SplitMix64) -> usize {
        let start = |i: usize| if i == 0 { 0.0 } else { cumulative[i - 1] };
        let weight = |i: usize| cumulative[i] - start(i);
        let total = cumulative[cumulative.len() - 1];
        let remaining = total - taken.iter().map(|&t| weight(t)).sum::<f64>();
        // Rounding can land on a taken interval's edge; redrawing is then cheap and rare.
        for _ in 0..8 {
            let mut u = rng.unit() * remaining;
            for &t in taken {
                if u >= start(t) {
                    u += weight(t);
                }
            }
            // First index whose interval [start, cumulative) holds u; zero weights have empty ones.
            let k = cumulative.partition_point(|&c| c <= u).min(cumulative.len() - 1);
            if cumulative[k] > start(k) && !taken.contains(&k) {
                return k;
            }
        }
        // Extreme weight ranges only: the first positive index not taken (at least 3 exist).
        *positive.iter().find(|k| !taken.contains(k)).expect("validated: at least 3 positive weights")
    }
}

/// The centred coordinates, in units of the power of two nearest the inlier distance, in `f32`;
/// one array per axis so the scoring loop vectorises.
struct Soa {
    source: [Vec<f32>; 3],
    target: [Vec<f32>; 3],
}

impl Soa {
    fn new(source: &[Point3], target: &[Point3]) -> Self {
        let axis = |points: &[Point3], k: usize| points.iter().map(|p| p[k] as f32).collect::<Vec<f32>>();
        Soa {
            source: [axis(source, 0), axis(source, 1), axis(source, 2)],
            target: [axis(target, 0), axis(target, 1), axis(target, 2)],
        }
    }

    /// Inliers of the row-major 3x4 transform `m`, or `None` as soon as the count can no longer
    /// exceed `bound` (such a hypothesis can never be chosen, so the cut-off changes nothing).
    fn count_inliers(&self, m: &[f32; 12], threshold2: f32, bound: u32, isa: Isa) -> Option<u32> {
        let n = self.source[0].len();
        let mut count = 0u32;
        let mut begin = 0;
        while begin < n {
            let end = (begin + SCORE_CHUNK).min(n);
            let s = [&self.source[0][begin..end], &self.source[1][begin..end], &self.source[2][begin..end]];
            let t = [&self.target[0][begin..end], &self.target[1][begin..end], &self.target[2][begin..end]];
            count += isa.count_chunk(m, threshold2, s, t);
            if count as usize + (n - end) <= bound as usize {
                return None;
            }
            begin = end;
        }
        Some(count)
    }
}

/// Instruction set for the scoring kernel, detected once per call. The kernels compute the same
/// IEEE operations (Rust never fuses a*b+c on its own), so they agree bit for bit.
#[derive(Debug, Clone, Copy)]
enum Isa {
    Generic,
    #[cfg(target_arch = "x86_64")]
    Avx2,
    #[cfg(target_arch = "x86_64")]
    Avx512,
}

impl Isa {
    fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            if is_x86_feature_detected!("avx512f") {
                return Isa::Avx512;
            }
            if is_x86_feature_detected!("avx2") {
                return Isa::Avx2;
            }
        }
        Isa::Generic
    }

    fn count_chunk(self, m: &[f32; 12], threshold2: f32, s: [&[f32]; 3], t: [&[f32]; 3]) -> u32 {
        match self {
            Isa::Generic => count_chunk_generic(m, threshold2, s, t),
            // SAFETY: `detect` returned this variant only after confirming the CPU feature.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => unsafe { count_chunk_avx2(m, threshold2, s, t) },
            // SAFETY: as above.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => unsafe { count_chunk_avx512(m, threshold2, s, t) },
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn count_chunk_avx2(m: &[f32; 12], threshold2: f32, s: [&[f32]; 3], t: [&[f32]; 3]) -> u32 {
    count_chunk_generic(m, threshold2, s, t)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn count_chunk_avx512(m: &[f32; 12], threshold2: f32, s: [&[f32]; 3], t: [&[f32]; 3]) -> u32 {
    count_chunk_generic(m, threshold2, s, t)
}

/// `#{i : |R p_i + t - q_i|^2 < threshold2}`; inlined into each `target_feature` wrapper so LLVM
/// vectorises it for that instruction set.
#[inline(always)]
fn count_chunk_generic(m: &[f32; 12], threshold2: f32, s: [&[f32]; 3], t: [&[f32]; 3]) -> u32 {
    let n = s[0].len();
    // Re-slicing to a common length lets LLVM drop the bounds checks inside the loop.
    let (sx, sy, sz) = (&s[0][..n], &s[1][..n], &s[2][..n]);
    let (tx, ty, tz) = (&t[0][..n], &t[1][..n], &t[2][..n]);
    let mut count = 0u32;
    for i in 0..n {
        let (x, y, z) = (sx[i], sy[i], sz[i]);
        let dx = m[0] * x + m[1] * y + m[2] * z + m[3] - tx[i];
        let dy = m[4] * x + m[5] * y + m[6] * z + m[7] - ty[i];
        let dz = m[8] * x + m[9] * y + m[10] * z + m[11] - tz[i];
        count += (dx * dx + dy * dy + dz * dz < threshold2) as u32;
    }
    count
}

#[cfg(test)]
mod tests {
    use super::*;

    /// xorshift64*: the tests' own generator, independent of the sampler's.
    struct TestRng(u64);

    impl TestRng {
        fn new(seed: u64) -> Self {
            TestRng(seed.wrapping_mul(0x2545_F491_4F6C_DD1D) | 1)
        }
        fn next(&mut self) -> f64 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
        }
        fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
            lo + (hi - lo) * self.next()
        }
        /// Standard normal by Box-Muller.
        fn normal(&mut self) -> f64 {
            let u = self.next().max(1e-300);
            (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * self.next()).cos()
        }
    }

    /// Rodrigues' formula; `axis` need not be unit length.
    fn rotation(axis: [f64; 3], degrees: f64) -> Matrix3<f64> {
        nalgebra::Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(Vector3::from(axis)), degrees.to_radians())
            .into_inner()
    }

    fn transform(r: &Matrix3<f64>, t: &Vector3<f64>) -> [[f64; 4]; 4] {
        to_matrix4(r, t)
    }

    fn apply(m: &[[f64; 4]; 4], p: &Point3) -> Point3 {
        std::array::from_fn(|i| m[i][0] * p[0] + m[i][1] * p[1] + m[i][2] * p[2] + m[i][3])
    }

    fn inverse(m: &[[f64; 4]; 4]) -> [[f64; 4]; 4] {
        let r = Matrix3::from_fn(|i, j| m[i][j]);
        let t = Vector3::new(m[0][3], m[1][3], m[2][3]);
        to_matrix4(&r.transpose(), &(-(r.transpose() * t)))
    }

    /// (rotation error in degrees, translation error in metres) of `estimate` against `truth`.
    fn errors(estimate: &[[f64; 4]; 4], truth: &[[f64; 4]; 4]) -> (f64, f64) {
        let re = Matrix3::from_fn(|i, j| estimate[i][j]);
        let rt = Matrix3::from_fn(|i, j| truth[i][j]);
        // |R_e - R_t|_F = 2 sqrt(2) sin(angle / 2): accurate for tiny angles, unlike acos(trace).
        let angle = 2.0 * ((re - rt).norm() / (2.0 * std::f64::consts::SQRT_2)).min(1.0).asin();
        let dt = (0..3).map(|i| (estimate[i][3] - truth[i][3]).powi(2)).sum::<f64>().sqrt();
        (angle.to_degrees(), dt)
    }

    /// A wavy surface patch of about 4 m x 3 m x 1 m.
    fn surface_cloud(n: usize, rng: &mut TestRng) -> Vec<Point3> {
        (0..n)
            .map(|_| {
                let (x, y) = (rng.uniform(0.0, 4.0), rng.uniform(0.0, 3.0));
                [x, y, 0.5 * (1.3 * x).sin() * (0.9 * y).cos() + 0.1 * x]
            })
            .collect()
    }

    struct Problem {
        source: Vec<Point3>,
        target: Vec<Point3>,
        is_inlier: Vec<bool>,
        truth: [[f64; 4]; 4],
    }

    /// `n_inliers` true matches with Gaussian noise `sigma` (per axis) and `n_outliers` whose
    /// target is uniform in the inliers' bounding box, interleaved.
    fn problem(n_inliers: usize, n_outliers: usize, sigma: f64, truth: [[f64; 4]; 4], seed: u64) -> Problem {
        let mut rng = TestRng::new(seed);
        let n = n_inliers + n_outliers;
        let source = surface_cloud(n, &mut rng);
        // Spread the inliers over the sequence instead of putting them first.
        let is_inlier: Vec<bool> = (0..n).map(|i| i * n_inliers / n != (i + 1) * n_inliers / n).collect();
        let mut target: Vec<Point3> = source
            .iter()
            .map(|p| {
                let q = apply(&truth, p);
                [q[0] + sigma * rng.normal(), q[1] + sigma * rng.normal(), q[2] + sigma * rng.normal()]
            })
            .collect();
        let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for q in target.iter().zip(&is_inlier).filter(|(_, &b)| b).map(|(q, _)| q) {
            for k in 0..3 {
                lo[k] = lo[k].min(q[k]);
                hi[k] = hi[k].max(q[k]);
            }
        }
        for (q, _) in target.iter_mut().zip(&is_inlier).filter(|(_, &b)| !b) {
            *q = std::array::from_fn(|k| rng.uniform(lo[k], hi[k]));
        }
        Problem { source, target, is_inlier, truth }
    }

    fn shift(points: &[Point3], offset: [f64; 3]) -> Vec<Point3> {
        points.iter().map(|p| [p[0] + offset[0], p[1] + offset[1], p[2] + offset[2]]).collect()
    }

    fn config(max_iterations: usize) -> RansacConfig {
        RansacConfig { max_iterations, ..RansacConfig::default() }
    }

    /// Checks the estimate and that (nearly) all true inliers and few outliers are kept.
    fn check(result: &RansacResult, truth: &[[f64; 4]; 4], is_inlier: &[bool], rot_deg: f64, trans_m: f64, what: &str) {
        let (dr, dt) = errors(&result.t_target_source, truth);
        assert!(dr < rot_deg && dt < trans_m, "{what}: rotation error {dr} deg, translation error {dt} m");
        let found = result.inliers.iter().zip(is_inlier).filter(|(&a, &b)| a && b).count();
        let true_count = is_inlier.iter().filter(|&&b| b).count();
        let kept = result.inliers.iter().filter(|&&b| b).count();
        assert!(found as f64 >= 0.95 * true_count as f64, "{what}: recall {found}/{true_count}");
        assert!(kept - found <= true_count / 20 + 1, "{what}: {} outliers kept", kept - found);
        assert!((result.fitness - kept as f64 / is_inlier.len() as f64).abs() < 1e-15);
    }

    #[test]
    fn forward_inverse_and_shifted_at_50_and_90_percent_outliers() {
        let offset = [1000.0, -1000.0, 1000.0];
        for (case, &degrees) in [30.0, 90.0, 170.0].iter().enumerate() {
            let truth = transform(&rotation([0.3, -0.5, 0.8], degrees), &Vector3::new(1.5, -0.7, 0.4));
            for &(n_in, n_out, iterations) in &[(300, 300, 2_000), (100, 900, 30_000)] {
                let p = problem(n_in, n_out, 0.005, truth, 11 + case as u64);
                let threshold = 0.03;
                let what = format!("{degrees} deg, {n_out} outliers");

                let forward = ransac(&p.source, &p.target, threshold, None, &config(iterations)).unwrap();
                check(&forward, &p.truth, &p.is_inlier, 0.5, 0.02, &format!("forward, {what}"));
                assert!(forward.inlier_rmse > 0.0 && forward.inlier_rmse < threshold);

                let backward = ransac(&p.target, &p.source, threshold, None, &config(iterations)).unwrap();
                check(&backward, &inverse(&p.truth), &p.is_inlier, 0.5, 0.02, &format!("inverse, {what}"));

                // Both clouds 1.7 km from the origin. The estimate T' relates the shifted copies, so
                // compare S(-o) T' S(o) with T: at 1.7 km, T' itself would turn any rotation error
                // into metres of translation, which says nothing about numerical robustness.
                let (src, tgt) = (shift(&p.source, offset), shift(&p.target, offset));
                let shifted = ransac(&src, &tgt, threshold, None, &config(iterations)).unwrap();
                let mut unshifted = shifted.clone();
                let m = &mut unshifted.t_target_source;
                let r = Matrix3::from_fn(|i, j| m[i][j]);
                let o = Vector3::from(offset);
                let t = Vector3::new(m[0][3], m[1][3], m[2][3]) + r * o - o;
                *m = transform(&r, &t);
                check(&unshifted, &p.truth, &p.is_inlier, 0.5, 0.02, &format!("shifted, {what}"));
                // Centring makes the shifted problem the same problem: same sample choice.
                assert_eq!(shifted.inliers, forward.inliers, "shifted vs forward inliers, {what}");
            }
        }
    }

    #[test]
    fn every_scale_the_engine_takes_scores_alike() {
        // Clouds and threshold scaled together: the same problem. In f32, squared residuals of
        // clouds at 1e40 overflow and at 1e-40 vanish; before the unit rescaling both returned the
        // identity with no inlier. A power of two changes no rounding: the same result bit for bit.
        let truth = transform(&rotation([0.3, -0.5, 0.8], 60.0), &Vector3::new(1.5, -0.7, 0.4));
        let p = problem(200, 300, 0.005, truth, 21);
        let threshold = 0.03;
        let reference = ransac(&p.source, &p.target, threshold, None, &config(5_000)).unwrap();
        check(&reference, &p.truth, &p.is_inlier, 0.5, 0.02, "scale 1");
        let scaled = |points: &[Point3], s: f64| points.iter().map(|q| q.map(|v| v * s)).collect::<Vec<Point3>>();
        // The estimate at scale s, its translation brought back to scale 1.
        let unscaled = |m: &[[f64; 4]; 4], s: f64| -> [[f64; 4]; 4] {
            std::array::from_fn(|i| std::array::from_fn(|j| if j == 3 && i < 3 { m[i][3] / s } else { m[i][j] }))
        };
        for exponent in [-1010, -130, -60, 60, 130, 480] {
            let s = 2f64.powi(exponent);
            let r = ransac(&scaled(&p.source, s), &scaled(&p.target, s), threshold * s, None, &config(5_000)).unwrap();
            assert_eq!(r.inliers, reference.inliers, "scale 2^{exponent}");
            assert_eq!(r.inlier_rmse, reference.inlier_rmse * s, "scale 2^{exponent}");
            assert_eq!(unscaled(&r.t_target_source, s), reference.t_target_source, "scale 2^{exponent}");
        }
        for s in [1e-200, 1e-40, 1e40, 1e100, 1e140] {
            let r = ransac(&scaled(&p.source, s), &scaled(&p.target, s), threshold * s, None, &config(5_000)).unwrap();
            let mut in_units = r.clone();
            in_units.t_target_source = unscaled(&r.t_target_source, s);
            check(&in_units, &p.truth, &p.is_inlier, 0.5, 0.02, &format!("scale {s:e}"));
        }
    }

    #[test]
    fn a_distance_far_beyond_the_clouds_counts_every_match() {
        // Clouds a few units across, distances up to 1e300: every match is an inlier. Measured in
        // units of the distance, the coordinates were zero in f32 (no inlier above about 6.7e80).
        let truth = transform(&rotation([0.2, 0.9, -0.3], 30.0), &Vector3::new(0.1, 0.2, -0.4));
        let p = problem(40, 0, 0.0, truth, 8);
        for distance in [1e3, 1e30, 1e81, 1e100, 1e300] {
            let r = ransac(&p.source, &p.target, distance, None, &config(200)).unwrap();
            assert_eq!(r.inliers.iter().filter(|&&b| b).count(), 40, "distance {distance:e}");
        }
    }

    #[test]
    fn weights_sample_alike_at_any_scale() {
        // Weights are summed in units of a power of two near the largest: 1e305 each no longer
        // sums to infinity (where every sample fell on the first rows), and any power of two
        // draws exactly the samples that weights of 1 draw.
        let truth = transform(&rotation([0.4, 0.1, 0.7], 50.0), &Vector3::new(0.5, 0.0, 0.3));
        let p = problem(100, 900, 0.002, truth, 4);
        let ones = vec![1.0; 1000];
        let reference = ransac(&p.source, &p.target, 0.02, Some(&ones), &config(2_000)).unwrap();
        check(&reference, &p.truth, &p.is_inlier, 0.5, 0.02, "weights 1");
        for scale in [2f64.powi(-1000), 2f64.powi(1000)] {
            let weights = vec![scale; 1000];
            let r = ransac(&p.source, &p.target, 0.02, Some(&weights), &config(2_000)).unwrap();
            assert_eq!(r.t_target_source, reference.t_target_source, "weights {scale:e}");
            assert_eq!(r.iterations, reference.iterations);
        }
        let huge = vec![1e305; 1000];
        let r = ransac(&p.source, &p.target, 0.02, Some(&huge), &config(2_000)).unwrap();
        check(&r, &p.truth, &p.is_inlier, 0.5, 0.02, "weights 1e305");
    }

    #[test]
    fn noise_free_recovers_exact_transform() {
        let truth = transform(&rotation([1.0, 2.0, -0.5], 123.0), &Vector3::new(-3.0, 0.25, 10.0));
        let p = problem(200, 200, 0.0, truth, 5);
        let result = ransac(&p.source, &p.target, 0.01, None, &config(1_000)).unwrap();
        let (dr, dt) = errors(&result.t_target_source, &truth);
        assert!(dr < 1e-6 && dt < 1e-9, "{dr} deg, {dt} m");
        assert!(result.inlier_rmse < 1e-9);
        assert!(p.is_inlier.iter().zip(&result.inliers).all(|(&a, &b)| !a || b));
    }

    #[test]
    fn kabsch_exact_weighted_and_reflection_safe() {
        let mut rng = TestRng::new(3);
        let truth = transform(&rotation([0.2, 0.9, 0.1], 75.0), &Vector3::new(0.5, -2.0, 3.0));
        let source = surface_cloud(50, &mut rng);
        let target: Vec<Point3> = source.iter().map(|p| apply(&truth, p)).collect();
        let (dr, dt) = errors(&kabsch(&source, &target, None).unwrap(), &truth);
        assert!(dr < 1e-6 && dt < 1e-10, "{dr} deg {dt} m");

        // Zero weights switch corrupted pairs off entirely.
        let mut corrupted = target.clone();
        let mut weights = vec![1.0; 50];
        for i in (0..50).step_by(3) {
            corrupted[i] = [rng.uniform(-5.0, 5.0), rng.uniform(-5.0, 5.0), rng.uniform(-5.0, 5.0)];
            weights[i] = 0.0;
        }
        let (dr, dt) = errors(&kabsch(&source, &corrupted, Some(&weights)).unwrap(), &truth);
        assert!(dr < 1e-6 && dt < 1e-10, "weighted: {dr} deg {dt} m");

        // Planar (z = 0) configurations and bare triangles: H has rank 2, so the sign of the third
        // singular vectors is arbitrary and the naive V U^T is a reflection about half the time.
        let mut naive_reflections = 0;
        for trial in 0..40 {
            let truth = transform(&rotation([rng.normal(), rng.normal(), rng.normal()], rng.uniform(5.0, 175.0)), &Vector3::new(1.0, 2.0, 3.0));
            let count = if trial % 2 == 0 { 3 } else { 10 };
            let source: Vec<Point3> = (0..count).map(|_| [rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0), 0.0]).collect();
            let target: Vec<Point3> = source.iter().map(|p| apply(&truth, p)).collect();
            let estimate = kabsch(&source, &target, None).unwrap();
            let r = Matrix3::from_fn(|i, j| estimate[i][j]);
            assert!((r.determinant() - 1.0).abs() < 1e-9, "det {}", r.determinant());
            let (dr, dt) = errors(&estimate, &truth);
            assert!(dr < 1e-5 && dt < 1e-8, "planar trial {trial}: {dr} deg {dt} m");
            naive_reflections += usize::from(naive_rotation(&source, &target).determinant() < 0.0);
        }
        assert!(naive_reflections > 0, "the planar cases never exercised the reflection branch");

        // Mirrored data (truly det = -1): the result is still a proper rotation.
        let mirrored: Vec<Point3> = source.iter().map(|p| [p[0], p[1], -p[2]]).collect();
        let r = Matrix3::from_fn(|i, j| kabsch(&source, &mirrored, None).unwrap()[i][j]);
        assert!((r.determinant() - 1.0).abs() < 1e-9 && (r.transpose() * r - Matrix3::identity()).norm() < 1e-9);

        assert_eq!(kabsch(&source[..2], &target[..2], None), None);
        assert_eq!(kabsch(&source, &target[..49], None), None);
        assert_eq!(kabsch(&source, &target, Some(&[0.0; 50])), None);
        assert_eq!(kabsch(&source, &target, Some(&[-1.0; 50])), None);
    }

    /// Kabsch without the reflection fix, with the same SVD: the oracle for the test above.
    fn naive_rotation(source: &[Point3], target: &[Point3]) -> Matrix3<f64> {
        let cs = Vector3::from(centroid(source));
        let ct = Vector3::from(centroid(target));
        let mut h = Matrix3::zeros();
        for (p, q) in source.iter().zip(target) {
            h += (Vector3::from(*p) - cs) * (Vector3::from(*q) - ct).transpose();
        }
        let svd = nalgebra::SVD::try_new_unordered(h, true, true, f64::EPSILON, 200).unwrap();
        svd.v_t.unwrap().transpose() * svd.u.unwrap().transpose()
    }

    #[test]
    fn weighted_sampling_ignores_zero_weights() {
        let truth = transform(&rotation([0.0, 0.0, 1.0], 40.0), &Vector3::new(0.3, 0.3, 0.0));
        let p = problem(50, 950, 0.005, truth, 21);
        let weights: Vec<f64> = p.is_inlier.iter().map(|&b| if b { 1.0 } else { 0.0 }).collect();
        // 5% inliers: 20 uniform samples almost surely hold no all-inlier one; weighted ones all do.
        let cfg = RansacConfig { max_iterations: 20, confidence: 1.0, edge_length_ratio: None, ..Default::default() };
        let weighted = ransac(&p.source, &p.target, 0.03, Some(&weights), &cfg).unwrap();
        check(&weighted, &truth, &p.is_inlier, 0.5, 0.02, "weighted");
        assert_eq!(weighted.iterations, 20);

        // The sampler itself: distinct indices, never a zero weight, frequencies follow weights.
        let w: Vec<f64> = (0..20).map(|i| if i % 4 == 0 { 0.0 } else { (i % 3 + 1) as f64 }).collect();
        let sampler = Sampler::new(20, Some(&w)).unwrap();
        let mut hits = [0usize; 20];
        for h in 0..20_000u64 {
            let s = sampler.draw(&mut SplitMix64::for_hypothesis(7, h));
            assert!(s[0] != s[1] && s[0] != s[2] && s[1] != s[2], "{s:?}");
            for i in s {
                assert!(w[i] > 0.0, "{s:?}");
                hits[i] += 1;
            }
        }
        // Without replacement the frequencies are flattened a little, but keep the weights' order.
        let mean = |k: f64| {
            let idx: Vec<usize> = (0..20).filter(|&i| w[i] == k).collect();
            idx.iter().map(|&i| hits[i]).sum::<usize>() as f64 / idx.len() as f64
        };
        assert!(mean(1.0) < mean(2.0) && mean(2.0) < mean(3.0), "{hits:?}");

        let uniform = Sampler::new(5, None).unwrap();
        for h in 0..2_000u64 {
            let s = uniform.draw(&mut SplitMix64::for_hypothesis(1, h));
            assert!(s.iter().all(|&i| i < 5) && s[0] != s[1] && s[0] != s[2] && s[1] != s[2], "{s:?}");
        }
    }

    #[test]
    fn serial_and_parallel_agree() {
        let truth = transform(&rotation([1.0, 1.0, 0.0], 60.0), &Vector3::new(0.0, 1.0, 2.0));
        let p = problem(150, 850, 0.01, truth, 8);
        let beliefs: Vec<f64> = p.is_inlier.iter().enumerate().map(|(i, &b)| if b { 0.8 } else { (i % 7) as f64 / 10.0 }).collect();
        for weights in [None, Some(beliefs.as_slice())] {
            for cfg in [config(3_000), RansacConfig { confidence: 0.99, ..config(50_000) }] {
                let run = |threads: usize| {
                    rayon::ThreadPoolBuilder::new()
                        .num_threads(threads)
                        .build()
                        .unwrap()
                        .install(|| ransac(&p.source, &p.target, 0.04, weights, &cfg).unwrap())
                };
                let serial = run(1);
                assert_eq!(serial, run(4));
                assert_eq!(serial, run(3));
                assert!(serial.fitness > 0.1);
            }
        }
    }

    #[test]
    fn reports_distinct_hypotheses_with_a_weaker_true_motion_among_them() {
        // 60 matches of a decoy motion, 40 of the true one, 900 outliers: the decoy wins on
        // support, the truth must still be among the reported hypotheses.
        let truth = transform(&rotation([0.2, 1.0, 0.1], 40.0), &Vector3::new(0.3, -0.2, 0.5));
        let decoy = transform(&rotation([1.0, -0.3, 0.4], 75.0), &Vector3::new(-0.6, 0.4, 0.1));
        let mut p = problem(100, 900, 0.003, truth, 21);
        let inlier_rows: Vec<usize> = (0..p.source.len()).filter(|&i| p.is_inlier[i]).collect();
        for &i in &inlier_rows[..60] {
            p.target[i] = apply(&decoy, &p.source[i]);
        }
        let single = ransac(&p.source, &p.target, 0.02, None, &RansacConfig { confidence: 1.0, ..config(200_000) }).unwrap();
        assert_eq!(single.hypotheses.len(), 1);
        assert_eq!(single.hypotheses[0], (single.t_target_source, single.inliers.iter().filter(|&&b| b).count()));
        let (dr, dt) = errors(&single.t_target_source, &decoy);
        assert!(dr < 1.0 && dt < 0.02, "the decoy should win on support: {dr} deg, {dt} m");

        let cfg = RansacConfig { confidence: 1.0, num_hypotheses: 8, ..config(200_000) };
        let run = |threads: usize| {
            rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap().install(|| ransac(&p.source, &p.target, 0.02, None, &cfg).unwrap())
        };
        let many = run(1);
        assert_eq!(many, run(3), "thread count changed the hypotheses");
        assert!(many.hypotheses.len() >= 2 && many.hypotheses.len() <= 8);
        assert_eq!(many.hypotheses[0].0, many.t_target_source);
        assert!(many.hypotheses.windows(2).all(|w| w[0].1 >= w[1].1), "not best first");
        // Distinct, after the refit too: rotations or translations differ clearly.
        for (a, (ma, _)) in many.hypotheses.iter().enumerate() {
            for (mb, _) in &many.hypotheses[a + 1..] {
                let (dr, dt) = errors(ma, mb);
                assert!(dr > 0.05 || dt > 0.005, "two hypotheses are the same pose: {dr} deg, {dt} m");
            }
        }
        let found = many.hypotheses.iter().any(|(m, count)| {
            let (dr, dt) = errors(m, &truth);
            dr < 1.0 && dt < 0.02 && *count >= 38
        });
        assert!(found, "the true motion is missing: {:?}", many.hypotheses.iter().map(|h| h.1).collect::<Vec<_>>());
    }

    #[test]
    fn early_stop_at_high_inlier_ratio() {
        let truth = transform(&rotation([0.0, 1.0, 0.0], 20.0), &Vector3::new(1.0, 0.0, 0.0));
        let p = problem(900, 100, 0.005, truth, 4);
        let stopped = ransac(&p.source, &p.target, 0.03, None, &config(100_000)).unwrap();
        // w = 0.9 needs ~6 samples at 0.999: the first batch boundary ends it.
        assert_eq!(stopped.iterations, BATCH);
        check(&stopped, &truth, &p.is_inlier, 0.5, 0.02, "early stop");
        let full = ransac(&p.source, &p.target, 0.03, None, &RansacConfig { confidence: 1.0, ..config(1_000) }).unwrap();
        assert_eq!(full.iterations, 1_000);
        // 10% inliers needs ~6900 samples: no early stop before that.
        let q = problem(100, 900, 0.005, truth, 4);
        let low = ransac(&q.source, &q.target, 0.03, None, &config(100_000)).unwrap();
        assert!(low.iterations > 5_000 && low.iterations < 10_000, "{}", low.iterations);
    }

    #[test]
    fn degenerate_input_is_a_failed_result_not_an_error() {
        // Collinear source: every sample is degenerate.
        let source: Vec<Point3> = (0..50).map(|i| [i as f64 * 0.1, 0.0, 0.0]).collect();
        let target = source.clone();
        let result = ransac(&source, &target, 0.05, None, &config(500)).unwrap();
        assert_eq!(result.t_target_source, identity4());
        assert!(result.inliers.iter().all(|&b| !b));
        assert_eq!((result.fitness, result.inlier_rmse, result.iterations), (0.0, 0.0, 500));
    }

    #[test]
    fn invalid_arguments() {
        let p = problem(10, 0, 0.0, identity4(), 1);
        let (s, t) = (&p.source[..], &p.target[..]);
        let cfg = RansacConfig::default();
        let arg = |r: Result<RansacResult, EngineError>| r.unwrap_err();

        let e = arg(ransac(&s[..2], &t[..2], 0.1, None, &cfg));
        assert!(matches!(e, EngineError::Shape { name: "points_source", .. }), "{e}");
        assert!(e.to_string().contains("at least 3 correspondences"), "{e}");
        let e = arg(ransac(s, &t[..9], 0.1, None, &cfg));
        assert!(matches!(e, EngineError::Shape { name: "points_target", .. }), "{e}");
        let e = arg(ransac(s, t, 0.1, None, &RansacConfig { num_hypotheses: 0, ..cfg }));
        assert!(matches!(e, EngineError::OutOfRange { name: "num_hypotheses", .. }), "{e}");

        let mut bad = p.target.clone();
        bad[4][1] = f64::NAN;
        let e = arg(ransac(s, &bad, 0.1, None, &cfg));
        assert!(matches!(e, EngineError::NonFinite { name: "points_target", index: 13, value } if value.is_nan()), "{e}");
        let mut bad = p.source.clone();
        bad[0][0] = f64::INFINITY;
        assert!(matches!(arg(ransac(&bad, t, 0.1, None, &cfg)), EngineError::NonFinite { name: "points_source", index: 0, .. }));

        for d in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert_eq!(arg(ransac(s, t, d, None, &cfg)).argument(), "max_correspondence_distance");
        }
        assert_eq!(arg(ransac(s, t, 0.1, None, &config(0))).argument(), "max_iterations");
        for c in [0.0, -0.5, 1.5, f64::NAN] {
            let e = arg(ransac(s, t, 0.1, None, &RansacConfig { confidence: c, ..cfg }));
            assert!(matches!(e, EngineError::OutOfRange { name: "confidence", .. }), "{e}");
        }
        for r in [0.0, 1.1, f64::NAN] {
            let e = arg(ransac(s, t, 0.1, None, &RansacConfig { edge_length_ratio: Some(r), ..cfg }));
            assert_eq!(e.argument(), "edge_length_ratio");
        }

        let e = arg(ransac(s, t, 0.1, Some(&[1.0; 9]), &cfg));
        assert!(matches!(e, EngineError::Shape { name: "sampling_weights", .. }), "{e}");
        for w in [-1.0, f64::NAN, f64::INFINITY] {
            let mut weights = vec![1.0; 10];
            weights[3] = w;
            let e = arg(ransac(s, t, 0.1, Some(&weights), &cfg));
            assert!(matches!(e, EngineError::OutOfRange { name: "sampling_weights", .. }), "{e}");
            assert!(e.to_string().contains("index 3"), "{e}");
        }
        let e = arg(ransac(s, t, 0.1, Some(&[0.0; 10]), &cfg));
        assert!(matches!(e, EngineError::OutOfRange { name: "sampling_weights", .. }) && e.to_string().contains("all zero"), "{e}");
        let mut two = [0.0; 10];
        two[1] = 1.0;
        two[7] = 1.0;
        assert_eq!(arg(ransac(s, t, 0.1, Some(&two), &cfg)).argument(), "sampling_weights");
    }
}
