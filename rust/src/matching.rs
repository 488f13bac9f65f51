//! Putative matching of descriptors: nearest and second-nearest neighbour under squared L2.
//! INTERFACE STUB: the public items below are fixed (the bindings call them); the body is to be written.

use crate::EngineError;

/// Options of [`putative_matches`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MatchOptions {
    /// Keep a match (i, j) only when i is also the nearest source descriptor of target j.
    pub mutual: bool,
    /// Lowe's ratio test on Euclidean distances: keep when d1 < ratio * d2. `None` = off.
    pub ratio: Option<f32>,
}

impl Default for MatchOptions {
    fn default() -> Self {
        MatchOptions { mutual: true, ratio: None }
    }
}

/// Putative matches, sorted by source index.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Matches {
    /// `[source index, target index]` per match.
    pub pairs: Vec<[u32; 2]>,
    /// Squared L2 distance of each match, computed exactly on the raw vectors.
    pub distances: Vec<f32>,
}

/// Matches row-major `source` (n_source x dim) against row-major `target` (n_target x dim).
pub fn putative_matches(
    source: &[f32],
    target: &[f32],
    dim: usize,
    options: &MatchOptions,
) -> Result<Matches, EngineError> {
    let _ = (source, target, dim, options);
    unimplemented!()
}
