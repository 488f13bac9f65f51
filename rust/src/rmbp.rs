//! RMBP: robust matching by loopy belief propagation (Zhou et al. 2018, section 4).

use crate::bp::{belief_propagation, simon_lambda, unary_log_odds, BpOptions};
use crate::error::check_finite;
use crate::graph::{build_graph, GraphParams};
use crate::neighbors::FarMethod;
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
    /// The "far" test's `r_l` (distance to the l-th nearest other point) is estimated from a seeded
    /// subsample of fraction `far_sample_rank / (l + 1)` as the distance to the
    /// `far_sample_rank`-th nearest sampled point (relative rank error about
    /// `1 / sqrt(far_sample_rank)`); see [`crate::neighbors`].
    pub far_sample_rank: usize,
    /// Clouds with at most this many distinct points get the exact `r_l`.
    pub far_exact_below: usize,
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
            far_sample_rank: 16,
            far_exact_below: 0,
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
///
/// One round builds the graph of [`crate::graph`] over the current matches (k and l derived from
/// the round's size unless given; explicit values are clamped to the round's size in later cascade
/// rounds), sets λ from Simon's condition on that graph unless given, and runs
/// [`crate::bp::belief_propagation`] with the matches' own priors as unary messages (beliefs of an
/// earlier round are *not* fed back as priors: that would count the same geometric evidence twice).
///
/// With `cascade`, while more than `cascade_min_matches` matches remain, a round keeps the
/// `max(ceil(n / 2), cascade_min_matches)` matches of highest belief (ties: lower input index
/// first) and the next round rebuilds the graph on them alone, so the outliers thin out and
/// the inliers' neighbourhoods fill with inliers; the round on at most `cascade_min_matches` matches
/// decides with `belief >= belief_threshold`. A match dropped in an earlier round is an outlier and
/// reports the belief of the round that dropped it, capped just below `belief_threshold` (at 0
/// when the threshold is 0), so `inliers[i] == (belief[i] >= belief_threshold)` always holds.
pub fn rmbp(
    points_source: &[Point3],
    points_target: &[Point3],
    prior: Option<&[f64]>,
    config: &RmbpConfig,
) -> Result<RmbpResult, EngineError> {
    let n = points_source.len();
    validate(points_source, points_target, prior, config)?;
    let unary: Vec<f64> = match prior {
        Some(p) => p.iter().map(|&x| unary_log_odds(x)).collect(),
        None => vec![0.0; n],
    };
    let thr = config.belief_threshold;
    let below = if thr > 0.0 { thr.next_down().max(0.0) } else { 0.0 };
    let mut belief = vec![0.0; n];
    let mut inliers = vec![false; n];
    let mut active: Vec<u32> = (0..n as u32).collect();
    let mut first: Option<(usize, usize)> = None;
    loop {
        let m = active.len();
        let ps: Vec<Point3> = active.iter().map(|&i| points_source[i as usize]).collect();
        let pt: Vec<Point3> = active.iter().map(|&i| points_target[i as usize]).collect();
        let un: Vec<f64> = active.iter().map(|&i| unary[i as usize]).collect();
        let graph = build_graph(&ps, &pt, &graph_params(config, m));
        first.get_or_insert((graph.num_compatible, graph.num_incompatible));
        let lambda = config.lambda.unwrap_or_else(|| simon_lambda(graph.max_degree));
        let out = belief_propagation(
            &graph,
            &un,
            &BpOptions { lambda, max_iterations: config.max_iterations, tolerance: config.tolerance },
        );
        drop(graph);
        if !config.cascade || m <= config.cascade_min_matches {
            for (pos, &i) in active.iter().enumerate() {
                belief[i as usize] = out.belief[pos];
                inliers[i as usize] = out.belief[pos] >= thr;
            }
            let (num_compatible, num_incompatible) = first.unwrap_or((0, 0));
            return Ok(RmbpResult {
                belief,
                inliers,
                iterations: out.iterations,
                converged: out.converged,
                num_compatible,
                num_incompatible,
                lambda,
            });
        }
        // Upper half (at least cascade_min_matches) by belief, ties by input index.
        let keep = m.div_ceil(2).max(config.cascade_min_matches);
        let mut order: Vec<usize> = (0..m).collect();
        order.sort_by(|&a, &b| out.belief[b].total_cmp(&out.belief[a]).then(a.cmp(&b)));
        for &pos in &order[keep..] {
            belief[active[pos] as usize] = out.belief[pos].min(below);
        }
        let mut kept: Vec<u32> = order[..keep].iter().map(|&pos| active[pos]).collect();
        kept.sort_unstable();
        active = kept;
    }
}

/// Default k: min(5, 1% of n), at least 1, below n.
fn default_k(n: usize) -> usize {
    (n / 100).clamp(1, 5).min(n.saturating_sub(1)).max(1)
}

/// Default l: clamp(2% of n, 100, 500), at most n - 1, at least k.
fn default_l(n: usize, k: usize) -> usize {
    (n / 50).clamp(100, 500).min(n.saturating_sub(1)).max(k)
}

/// The graph parameters of a round on `m` matches.
fn graph_params(config: &RmbpConfig, m: usize) -> GraphParams {
    let k = config.k.map_or_else(|| default_k(m), |k| k.min(m - 1).max(1));
    let l = config.l.map_or_else(|| default_l(m, k), |l| l.min(m - 1).max(k));
    GraphParams {
        k,
        l,
        max_compatible: config.max_compatible,
        max_incompatible: config.max_incompatible,
        mutual: config.mutual_neighbors,
        far: FarMethod::Sampled { q: config.far_sample_rank, exact_below: config.far_exact_below, seed: FAR_SEED },
    }
}

/// Seed of the r_l subsample (fixed: the filter is deterministic).
const FAR_SEED: u64 = 0x5EED_0F_0DD5;

fn out_of_range(name: &'static str, value: impl std::fmt::Display, expected: &str) -> EngineError {
    EngineError::OutOfRange { name, value: value.to_string(), expected: expected.to_string() }
}

/// Checks shapes, finiteness and every option.
fn validate(
    points_source: &[Point3],
    points_target: &[Point3],
    prior: Option<&[f64]>,
    config: &RmbpConfig,
) -> Result<(), EngineError> {
    let n = points_source.len();
    if n < 2 {
        return Err(EngineError::Shape {
            name: "points_source",
            expected: "(N, 3) with N >= 2".into(),
            actual: format!("({n}, 3)"),
        });
    }
    if points_target.len() != n {
        return Err(EngineError::Shape {
            name: "points_target",
            expected: format!("({n}, 3)"),
            actual: format!("({}, 3)", points_target.len()),
        });
    }
    check_finite("points_source", points_source.iter().flatten().copied())?;
    check_finite("points_target", points_target.iter().flatten().copied())?;
    if let Some(p) = prior {
        if p.len() != n {
            return Err(EngineError::Shape { name: "prior", expected: format!("({n},)"), actual: format!("({},)", p.len()) });
        }
        for (index, &value) in p.iter().enumerate() {
            if value.is_nan() {
                return Err(EngineError::NonFinite { name: "prior", index, value });
            }
            if !(0.0..=1.0).contains(&value) {
                return Err(out_of_range("prior", value, "values in [0, 1]"));
            }
        }
    }
    if let Some(k) = config.k {
        if k == 0 || k >= n {
            return Err(out_of_range("k", k, &format!("an integer in [1, {}] (below the number of matches)", n - 1)));
        }
    }
    let k = config.k.unwrap_or_else(|| default_k(n));
    if let Some(l) = config.l {
        if l < k || l >= n {
            return Err(out_of_range("l", l, &format!("an integer in [k = {k}, {}]", n - 1)));
        }
    }
    if let Some(lambda) = config.lambda {
        if !(lambda > 1.0) || !lambda.is_finite() {
            return Err(out_of_range("lambda", lambda, "a finite number > 1"));
        }
    }
    if config.max_iterations == 0 {
        return Err(out_of_range("max_iterations", 0, "an integer >= 1"));
    }
    if !(config.tolerance > 0.0) || !config.tolerance.is_finite() {
        return Err(out_of_range("tolerance", config.tolerance, "a finite number > 0"));
    }
    if !(0.0..=1.0).contains(&config.belief_threshold) {
        return Err(out_of_range("belief_threshold", config.belief_threshold, "a number in [0, 1]"));
    }
    if config.cascade && config.cascade_min_matches < 2 {
        return Err(out_of_range("cascade_min_matches", config.cascade_min_matches, "an integer >= 2"));
    }
    if config.far_sample_rank == 0 {
        return Err(out_of_range("far_sample_rank", 0, "an integer >= 1"));
    }
    Ok(())
}
