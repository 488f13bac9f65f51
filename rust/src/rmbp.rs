//! RMBP: robust matching by loopy belief propagation (Zhou et al. 2018, section 4).
//! INTERFACE STUB: the public items below are fixed (the bindings call them); the body is to be written.

use crate::{EngineError, Point3};

/// Options of [`rmbp`]. `None` fields are derived from the number of matches N as the authors'
/// implementation does (see each field).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RmbpConfig {
    /// Neighbourhood size for compatibility (rank < k). `None`: min(5, 1% of N), at least 1.
    pub k: Option<usize>,
    /// Rank beyond which two points are "far" (min rank > l). `None`: clamp(2% of N, 100, 500), below N.
    pub l: Option<usize>,
    /// Cap on compatible edges per node.
    pub max_compatible: usize,
    /// Cap on incompatible edges per node.
    pub max_incompatible: usize,
    /// The compatibility bias λ > 1. `None`: from Simon's condition, exp(2 / max degree).
    pub lambda: Option<f64>,
    /// Largest number of message-passing sweeps.
    pub max_iterations: usize,
    /// Converged when no belief moves by more than this between sweeps.
    pub tolerance: f64,
    /// A match is kept when its belief is >= this.
    pub belief_threshold: f64,
    /// `true`: the paper's mutual k-NN (max of both ranks < k); `false`: the authors' code, j among
    /// i's k nearest in each cloud.
    pub mutual_neighbors: bool,
    /// Cascade: re-run the filter on the upper half of the beliefs, round after round, until at most
    /// `cascade_min_matches` remain, then the final round decides. `false`: one round, as the paper.
    pub cascade: bool,
    /// Where the cascade stops halving.
    pub cascade_min_matches: usize,
}

impl Default for RmbpConfig {
    fn default() -> Self {
        RmbpConfig {
            k: None,
            l: None,
            max_compatible: 10,
            max_incompatible: 50,
            lambda: None,
            max_iterations: 100,
            tolerance: 1e-3,
            belief_threshold: 0.5,
            mutual_neighbors: false,
            cascade: true,
            cascade_min_matches: 300,
        }
    }
}

/// What [`rmbp`] found.
#[derive(Debug, Clone, PartialEq)]
pub struct RmbpResult {
    /// Inlier marginal b_i(1) per match, in [0, 1].
    pub belief: Vec<f64>,
    /// `belief >= belief_threshold` (and, with the cascade, survived every round).
    pub inliers: Vec<bool>,
    /// Message-passing sweeps of the (last) round.
    pub iterations: usize,
    /// Whether the (last) round met the tolerance before `max_iterations`.
    pub converged: bool,
    /// Compatible edges in the (first) graph.
    pub num_compatible: usize,
    /// Incompatible edges in the (first) graph.
    pub num_incompatible: usize,
    /// The λ used (of the last round).
    pub lambda: f64,
}

/// Filters matches `points_source[i] <-> points_target[i]`; `prior[i]` is the unary inlier
/// likelihood from the match's own evidence (uniform 0.5 when `None`).
pub fn rmbp(
    points_source: &[Point3],
    points_target: &[Point3],
    prior: Option<&[f64]>,
    config: &RmbpConfig,
) -> Result<RmbpResult, EngineError> {
    let _ = (points_source, points_target, prior, config);
    unimplemented!()
}
