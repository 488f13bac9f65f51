//! RANSAC for a rigid transform from 3-D correspondences.
//! INTERFACE STUB: the public items below are fixed (the bindings call them); the body is to be written.

use crate::{EngineError, Point3};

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
}

impl Default for RansacConfig {
    fn default() -> Self {
        RansacConfig { max_iterations: 100_000, confidence: 0.999, seed: 0, refit: true }
    }
}

/// The estimated transform and its support.
#[derive(Debug, Clone, PartialEq)]
pub struct RansacResult {
    /// Row-major 4x4 rigid transform mapping source points into the target frame.
    pub t_target_source: [[f64; 4]; 4],
    /// Per correspondence: residual under `t_target_source` below `max_correspondence_distance`.
    pub inliers: Vec<bool>,
    /// Hypotheses drawn before stopping.
    pub iterations: usize,
    /// Inliers / correspondences (Open3D's `fitness` for correspondence-based RANSAC).
    pub fitness: f64,
    /// RMS residual of the inliers (0 when there are none).
    pub inlier_rmse: f64,
}

/// Estimates `T_target_source` from correspondences `points_source[i] <-> points_target[i]`.
/// `sampling_weights`, when given, draws samples proportionally to them (e.g. RMBP beliefs).
pub fn ransac(
    points_source: &[Point3],
    points_target: &[Point3],
    max_correspondence_distance: f64,
    sampling_weights: Option<&[f64]>,
    config: &RansacConfig,
) -> Result<RansacResult, EngineError> {
    let _ = (points_source, points_target, max_correspondence_distance, sampling_weights, config);
    unimplemented!()
}
