//! RMBP: robust matching by loopy belief propagation (Zhou et al. 2018, section 4).
//!
//! [`rmbp`] builds the graph of [`crate::graph`] (ranks from [`crate::neighbors`]), runs the
//! loopy BP of [`crate::bp`] and thresholds the beliefs; by default inside a cascade of rounds
//! (beyond the paper, see [`RmbpConfig::cascade`] and [`rmbp`]). Everything is deterministic and
//! independent of the number of threads. Cost: each round is O(n log n) (kd-trees, a sort) plus
//! O(n x edges per node x sweeps); the cascade halves n each round, so the total is about twice
//! the first round.

use crate::bp::{belief_propagation, simon_lambda, unary_log_odds, BpOptions};
use crate::error::{check_coordinates, check_not_vanishing};
use crate::graph::{build_graph, GraphParams};
use crate::neighbors::FarMethod;
use crate::profile::profiling;
use crate::ransac::{ransac, RansacConfig};
use crate::similarity::similarity_consensus;
use crate::{EngineError, Point3};

/// Options of [`rmbp`]. `None` fields are derived from the number of matches N of the round
/// (see each field). Defaults that differ from the authors' implementation, and why, are noted
/// on each field; they were chosen on the stress protocol (3DMatch demo pair, 150 true matches,
/// uniform outliers, ratios 1/4 .. 1/256, several seeds).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RmbpConfig {
    /// Neighbourhood size for compatibility (rank < k). `None`: 5, below N (the authors use
    /// min(5, 1% of N); that differs only below 500 matches, where it weakened the deciding round).
    pub k: Option<usize>,
    /// Rank beyond which two points are "far" (min rank > l). `None`: clamp(2% of N, 100, 500) as
    /// the authors, but at most N / 4 (and at least k, below N).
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
    /// A match is kept when its belief is >= this. Default 0.52 (the paper: 0.5). With λ from
    /// Simon's condition beliefs stay close to 0.5, so this asks for a small net margin of
    /// compatible evidence; 0.5 kept isolated outlier groups (precision 0.8-0.9 at 1/64..1/128).
    pub belief_threshold: f64,
    /// `true`: the paper's mutual k-NN (max of both ranks < k); `false`: the authors' code, j among
    /// i's k nearest in each cloud.
    pub mutual_neighbors: bool,
    /// Cascade: re-run the filter on the upper half of the beliefs, round after round, until at most
    /// `cascade_min_matches` remain, then the final round decides (see [`rmbp`]). `false`: one
    /// round, as the paper. Default `true`: without it recall collapses below ratio 1/8.
    pub cascade: bool,
    /// Where the cascade stops halving. Default 300.
    pub cascade_min_matches: usize,
    /// The "far" test's `r_l` (distance to the l-th nearest other point) is estimated from a seeded
    /// subsample of fraction `far_sample_rank / (l + 1)` as the distance to the
    /// `far_sample_rank`-th nearest sampled point (relative rank error about
    /// `1 / sqrt(far_sample_rank)`); see [`crate::neighbors`]. Default 16 (exact whenever
    /// `l + 1 <= far_sample_rank`). The subsample is drawn over a canonical order of each cloud's
    /// points (by their nearest distances), so the beliefs do not depend on the row order.
    pub far_sample_rank: usize,
    /// Clouds with at most this many distinct points get the exact `r_l`. Default 0 (always
    /// estimated; on the stress protocol exact r_l changed IP/IR by no more than seed noise).
    pub far_exact_below: usize,
    /// With the cascade: after the deciding round, while some matches (at least 0.5% of the
    /// round) fall below the threshold, drop them and re-run the round on the rest, at most this
    /// many times (0: off). Default 5:
    /// once the outliers around an inlier group are gone, outliers left in it lose their
    /// compatible support (precision at 1/64: 0.75 -> 0.88 at threshold 0.5).
    pub refine_rounds: usize,
    /// k of the cascade's halving rounds (`None`: as `k`). Default 16: at high outlier density an
    /// inlier's 5 nearest points are nearly all outliers, so with k = 5 many inliers carry no
    /// compatible evidence and are dropped by chance; a wider net in the halving rounds (whose
    /// only job is ranking) raised recall at 1/128 from ~0.77 to ~0.9.
    pub cascade_k: Option<usize>,
    /// Cap on incompatible edges per node in the cascade's halving rounds (`None`: as
    /// `max_incompatible`). Default 2 (the nearest two): in a halving round nearly every node,
    /// inlier or outlier, has many incompatible edges to outliers, which only adds noise to the
    /// ranking; none at all was worse.
    pub cascade_max_incompatible: Option<usize>,
    /// Rigidity check on compatible pairs, beyond the paper (see
    /// [`crate::graph::GraphParams::rigid`]): pairs of matches whose point distances differ by
    /// more than this fraction between the clouds are not compatible. Valid for rigid
    /// registration of same-scale clouds (the paper's setting). Default `Some(0.2)` (0.3 gave IP 0.94 at 1/128 on the stress protocol; 0.2 gave 0.97 there and 0.976 vs 0.947 on the held-out redkitchen pair): rank-only
    /// compatibility let small groups of outliers that happen to be rank-neighbours in both
    /// sparse clouds support each other in the last rounds. `None`: ranks only, as the paper.
    pub rigid_tolerance: Option<f64>,
    /// Absolute rigidity check (see [`crate::graph::GraphParams::rigid_distance`]): pairs of
    /// matches whose point distances differ by more than this, in the clouds' unit, are not
    /// compatible; when set, `rigid_tolerance` is not used. Default `None` (the engine knows no
    /// unit); the pipeline sets it from its voxel size.
    pub rigid_distance: Option<f64>,
    /// Consensus step, beyond the paper: with `Some(d)`, the kept set becomes the matches within
    /// `d` (clouds' unit) of the rigid pose that RANSAC finds when it samples mostly from the
    /// matches RMBP kept (weight 1, the others [`CONSENSUS_UNKEPT_WEIGHT`], together at most as
    /// much as the kept ones) and counts support over all of them: RMBP ranks, rigid geometry
    /// with a metric tolerance decides. `inliers` is then that consensus set and no longer
    /// `belief >= belief_threshold`; beliefs are unchanged. Default `None`.
    pub consensus_distance: Option<f64>,
    /// Scale-free consensus step, beyond the paper (see [`crate::similarity`]): with `true`, the
    /// kept set becomes the matches within the noise-derived tolerance of the similarity
    /// (rotation, translation, scale) that least median of squares finds among RMBP's kept
    /// matches; it needs no unit, so scale-free mode can use it. RMBP's kept set stands when
    /// fewer than [`crate::similarity::MIN_KEPT`] are kept or they do not agree on a pose (the
    /// tolerance would exceed [`crate::similarity::MAX_TOLERANCE_TO_SPREAD`] of their spread).
    /// Not with `consensus_distance`. Default `false`.
    pub similarity_consensus: bool,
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
            belief_threshold: 0.52,
            mutual_neighbors: false,
            cascade: true,
            cascade_min_matches: 300,
            far_sample_rank: 16,
            far_exact_below: 0,
            refine_rounds: 5,
            cascade_k: Some(16),
            cascade_max_incompatible: Some(2),
            rigid_tolerance: Some(0.2),
            rigid_distance: None,
            consensus_distance: None,
            similarity_consensus: false,
        }
    }
}

/// What [`rmbp`] found.
#[derive(Debug, Clone, PartialEq)]
pub struct RmbpResult {
    /// Inlier marginal b_i(1) per match, in [0, 1].
    pub belief: Vec<f64>,
    /// `belief >= belief_threshold` (and, with the cascade, survived every round); with a
    /// consensus step (`consensus_distance` or `similarity_consensus`), the set that step found.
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
    /// The similarity the scale-free consensus step found, as a 4x4 `T_target_source` with
    /// `scale x rotation` in its upper-left block; `None` when that step did not run or gave up.
    pub similarity: Option<[[f64; 4]; 4]>,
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
/// With `cascade`, while more than `cascade_min_matches` matches remain, a *halving* round (with
/// `cascade_k` and `cascade_max_incompatible`) keeps the `max(ceil(n / 2), cascade_min_matches)`
/// matches of highest belief (a group of equal beliefs at the cut is kept or dropped whole,
/// whichever lands nearer that target without going below the floor, so the choice does not
/// depend on the input order) and the next round rebuilds the
/// graph on them alone, so the outliers thin out and the inliers' neighbourhoods fill with
/// inliers. If more matches than that are above the threshold (many inliers), the cascade stops
/// halving. The *deciding* round (the usual k and caps) keeps `belief >= belief_threshold`;
/// then, up to `refine_rounds` times, the matches below the threshold are dropped and the
/// deciding round is re-run on the rest, until fewer than 0.5% of the round (or none) drop.
///
/// A match dropped in an earlier round is an outlier and reports the belief of the round that
/// dropped it, capped just below `belief_threshold` (at 0 when the threshold is 0) for halving
/// rounds (below the threshold already for refinement rounds), so
/// `inliers[i] == (belief[i] >= belief_threshold)` always holds. `iterations`, `converged` and
/// `lambda` describe the last round; `num_compatible` / `num_incompatible` the first graph.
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
    let mut refine_left = if config.cascade { config.refine_rounds } else { 0 };
    // Set when a halving round would drop matches above the threshold: the cascade stops there.
    let mut deciding = false;
    loop {
        // Between rounds (each well under a second at 500k matches): Ctrl-C stops the call here.
        crate::cancel::check()?;
        let m = active.len();
        let ps: Vec<Point3> = active.iter().map(|&i| points_source[i as usize]).collect();
        let pt: Vec<Point3> = active.iter().map(|&i| points_target[i as usize]).collect();
        let un: Vec<f64> = active.iter().map(|&i| unary[i as usize]).collect();
        let halving = config.cascade && m > config.cascade_min_matches && !deciding;
        let mut gp = graph_params(config, m);
        if halving {
            if let Some(k) = config.cascade_k {
                gp.k = k.min(m - 1).max(1);
                gp.l = gp.l.max(gp.k);
            }
            if let Some(mi) = config.cascade_max_incompatible {
                gp.max_incompatible = mi;
            }
        }
        let t_round = std::time::Instant::now();
        let graph = build_graph(&ps, &pt, &gp);
        crate::cancel::check()?; // a stopped build returns an edgeless graph
        let t_graph = t_round.elapsed();
        first.get_or_insert((graph.num_compatible, graph.num_incompatible));
        let lambda = config.lambda.unwrap_or_else(|| simon_lambda(graph.max_degree));
        let out = belief_propagation(
            &graph,
            &un,
            &BpOptions { lambda, max_iterations: config.max_iterations, tolerance: config.tolerance },
        );
        if profiling() {
            eprintln!(
                " round m={m} halving={halving}: graph {:.2} ms, bp {:.2} ms ({} sweeps, {} slots)",
                t_graph.as_secs_f64() * 1e3,
                (t_round.elapsed() - t_graph).as_secs_f64() * 1e3,
                out.iterations,
                graph.neighbors.len()
            );
        }
        drop(graph);
        let last = !halving;
        if last {
            // Refinement: while some of the round's matches fall below the threshold, drop them
            // and re-run the round on the rest (at most `refine_rounds` times).
            let kept_pos: Vec<usize> = (0..m).filter(|&p| out.belief[p] >= thr).collect();
            // Stop when nothing (or under 0.5% of the round) drops: another round would not
            // change the neighbourhoods measurably.
            let dropped = m - kept_pos.len();
            let stop = refine_left == 0 || dropped == 0 || dropped * 200 < m || kept_pos.len() < 2;
            if !stop {
                refine_left -= 1;
                for (pos, &i) in active.iter().enumerate() {
                    if out.belief[pos] < thr {
                        belief[i as usize] = out.belief[pos];
                    }
                }
                active = kept_pos.iter().map(|&p| active[p]).collect();
                continue;
            }
            for (pos, &i) in active.iter().enumerate() {
                belief[i as usize] = out.belief[pos];
                inliers[i as usize] = out.belief[pos] >= thr;
            }
            let (num_compatible, num_incompatible) = first.unwrap_or((0, 0));
            if let Some(distance) = config.consensus_distance {
                inliers = consensus(points_source, points_target, &inliers, distance)?;
            }
            let mut similarity = None;
            if config.similarity_consensus {
                if let Some((explained, pose)) = similarity_consensus(points_source, points_target, &inliers) {
                    inliers = explained;
                    similarity = Some(pose);
                }
            }
            return Ok(RmbpResult {
                belief,
                inliers,
                iterations: out.iterations,
                converged: out.converged,
                num_compatible,
                num_incompatible,
                lambda,
                similarity,
            });
        }
        // Upper half (at least cascade_min_matches) by belief. When more
        // than that are above the threshold (many inliers), halving would cut true matches: the
        // cascade stops and the next round on the same matches decides.
        let above = out.belief.iter().filter(|&&b| b >= thr).count();
        if above > m.div_ceil(2).max(config.cascade_min_matches) {
            deciding = true;
            continue;
        }
        let target = m.div_ceil(2).max(config.cascade_min_matches);
        let mut order: Vec<usize> = (0..m).collect();
        order.sort_by(|&a, &b| out.belief[b].total_cmp(&out.belief[a]).then(a.cmp(&b)));
        // The cut never splits a group of equal beliefs (e.g. matches without edges, all at their
        // prior): the whole group stays, or, when keeping it would keep every match, goes. So the
        // kept set depends on the beliefs alone, never on the input order, and a permutation of
        // the matches permutes the result.
        let cut = out.belief[order[target - 1]];
        let with_ties = order.iter().take_while(|&&pos| out.belief[pos] >= cut).count();
        let without_ties = order.iter().take_while(|&&pos| out.belief[pos] > cut).count();
        // A large tie at the cut is usually the matches without evidence (no edge, belief = prior):
        // keeping them whole kept 94% of a round of 76,800 matches on ~3,500 repeated points (the
        // authors' kind of outliers, random points of each cloud), so the cascade ran 40 rounds
        // instead of 2 (51 s against 4.2 s). Dropping the group instead is taken when that lands
        // nearer the target and leaves at least the cascade's floor of matches above it. On the
        // 3DMatch demo pair's stress sets (uniform and cloud outliers, 1/64..1/512, 3 seeds) IP
        // and IR moved by at most 0.06 either way, and 1/512 with cloud outliers took 2.5-3.5 s
        // instead of 11 s.
        let keep = if without_ties >= config.cascade_min_matches.max(2) && without_ties.abs_diff(target) < with_ties.abs_diff(target) {
            without_ties
        } else if with_ties < m || without_ties < 2 {
            with_ties
        } else {
            without_ties
        };
        if keep >= m {
            // Nothing can be cut without splitting a tie: the next round decides on all of them.
            deciding = true;
            continue;
        }
        for &pos in &order[keep..] {
            belief[active[pos] as usize] = out.belief[pos].min(below);
        }
        let mut kept: Vec<u32> = order[..keep].iter().map(|&pos| active[pos]).collect();
        kept.sort_unstable();
        active = kept;
    }
}

/// Sampling weight of the matches RMBP did not keep, in the consensus step (kept ones weigh 1):
/// small, so samples come from the kept matches, but not zero, so a true match RMBP dropped can
/// still complete a sample (the pipeline's `SolveConfig.unkept_weight` reasoning).
pub const CONSENSUS_UNKEPT_WEIGHT: f64 = 0.02;

/// The consensus step of [`RmbpConfig::consensus_distance`]: RANSAC (100k hypotheses at most,
/// Open3D's edge-length check, least-squares refit, fixed seed) weighted towards `kept`, and a
/// plain RANSAC over all matches (1M at most); the inliers of the better supported pose.
fn consensus(points_source: &[Point3], points_target: &[Point3], kept: &[bool], distance: f64) -> Result<Vec<bool>, EngineError> {
    let unkept = unkept_weight(kept);
    let weights: Vec<f64> = kept.iter().map(|&k| if k { 1.0 } else { unkept }).collect();
    let config = RansacConfig { max_iterations: 100_000, seed: CONSENSUS_SEED, ..RansacConfig::default() };
    let guided = ransac(points_source, points_target, distance, Some(&weights), &config)?.inliers;
    // And a plain RANSAC over all matches: RMBP's ranks can put every true match below a group of
    // locally consistent wrong ones (a descriptor's near-misses), and samples drawn from its kept
    // set then never hold three true matches. On the harness's structured stress sets at 1/32 and
    // 1/64 (true matches a few millimetres off) RMBP kept none of them while a plain RANSAC still
    // found the pose. The better supported of the two poses decides, so the step never does worse
    // than that RANSAC; it stops early when its own sampling is confident, so it costs time only
    // where the inlier ratio is low (the outlier suite's mean time per set went from 0.5 to 1.2 s
    // on uniform sets of up to 76,800 matches; real correspondence sets: unchanged).
    let plain_config = RansacConfig { max_iterations: CONSENSUS_PLAIN_ITERATIONS, seed: CONSENSUS_SEED ^ 1, ..RansacConfig::default() };
    let plain = ransac(points_source, points_target, distance, None, &plain_config)?.inliers;
    let support = |inliers: &[bool]| inliers.iter().filter(|&&b| b).count();
    Ok(if support(&plain) > support(&guided) { plain } else { guided })
}

/// Hypotheses of the consensus step's plain (unweighted) RANSAC at most, as the harness's
/// `engine-ransac` peer.
const CONSENSUS_PLAIN_ITERATIONS: usize = 1_000_000;

/// The sampling weight of each unkept match: [`CONSENSUS_UNKEPT_WEIGHT`], but so that the unkept
/// matches together weigh no more than the kept ones. At 0.02 each, 76,778 unkept matches
/// outweighed 22 kept (all true) 70 to 1, a sample drew three kept matches once in 360,000 tries,
/// and the step lost a pose RMBP had found (a 1/512 stress set); with the cap half the draws
/// come from the kept matches whatever N. Nothing changes while there are fewer than 50 unkept
/// matches per kept one. With none kept, every match weighs the same.
fn unkept_weight(kept: &[bool]) -> f64 {
    let n_kept = kept.iter().filter(|&&k| k).count();
    let n_unkept = kept.len() - n_kept;
    if n_kept == 0 || n_unkept == 0 {
        CONSENSUS_UNKEPT_WEIGHT
    } else {
        CONSENSUS_UNKEPT_WEIGHT.min(n_kept as f64 / n_unkept as f64)
    }
}

/// Seed of the consensus step's sampler (fixed: the filter is deterministic).
const CONSENSUS_SEED: u64 = 0xC0_4E_55_05;

/// Default k: 5, below n. (The authors' min(5, 1% of n) only differs below 500 matches, where
/// k = 1..4 left the deciding round of the cascade with too few compatible edges.)
fn default_k(n: usize) -> usize {
    5.min(n.saturating_sub(1)).max(1)
}

/// Default l: the authors' clamp(2% of n, 100, 500), but at most n / 4 (so "far" keeps meaning
/// "not among the nearest quarter" on small sets; the authors' 100 is 1/3 of a 300-match round),
/// at least k, below n.
fn default_l(n: usize, k: usize) -> usize {
    (n / 50).clamp(100, 500).min(n / 4).max(k).min(n.saturating_sub(1))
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
        rigid: config.rigid_tolerance,
        rigid_distance: config.rigid_distance,
    }
}

/// Seed of the r_l subsample (fixed: the filter is deterministic).
const FAR_SEED: u64 = 0x5E_ED0F_0DD5;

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
    check_coordinates("points_source", points_source)?;
    check_coordinates("points_target", points_target)?;
    check_not_vanishing("points_source", points_source)?;
    check_not_vanishing("points_target", points_target)?;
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
        if !lambda.is_finite() || lambda <= 1.0 {
            return Err(out_of_range("lambda", lambda, "a finite number > 1"));
        }
    }
    if config.max_iterations == 0 {
        return Err(out_of_range("max_iterations", 0, "an integer >= 1"));
    }
    if !config.tolerance.is_finite() || config.tolerance <= 0.0 {
        return Err(out_of_range("tolerance", config.tolerance, "a finite number > 0"));
    }
    if !(0.0..=1.0).contains(&config.belief_threshold) {
        return Err(out_of_range("belief_threshold", config.belief_threshold, "a number in [0, 1]"));
    }
    if config.cascade && config.cascade_min_matches < 2 {
        return Err(out_of_range("cascade_min_matches", config.cascade_min_matches, "an integer >= 2"));
    }
    if let Some(tau) = config.rigid_tolerance {
        if !tau.is_finite() || tau <= 0.0 {
            return Err(out_of_range("rigid_tolerance", tau, "a finite number > 0"));
        }
    }
    if let Some(d) = config.consensus_distance {
        if !d.is_finite() || d <= 0.0 {
            return Err(out_of_range("consensus_distance", d, "a finite number > 0"));
        }
        if n < 3 {
            return Err(out_of_range("consensus_distance", d, "None below 3 matches (a rigid pose needs 3)"));
        }
    }
    if config.similarity_consensus && config.consensus_distance.is_some() {
        return Err(out_of_range(
            "consensus_distance",
            config.consensus_distance.unwrap_or_default(),
            "None when similarity_consensus is on (one consensus step at a time)",
        ));
    }
    if let Some(eps) = config.rigid_distance {
        if !eps.is_finite() || eps <= 0.0 {
            return Err(out_of_range("rigid_distance", eps, "a finite number > 0"));
        }
    }
    if config.far_sample_rank == 0 {
        return Err(out_of_range("far_sample_rank", 0, "an integer >= 1"));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::rng::TestRng as Rng;

    /// `n_in` inliers on a wavy surface (rigid motion between clouds) then `n_out` uniform outliers.
    fn stress(n_in: usize, n_out: usize, seed: u64) -> (Vec<Point3>, Vec<Point3>) {
        let mut rng = Rng(seed);
        let (c, s) = (0.5f64.cos(), 0.5f64.sin());
        let mut ps = Vec::new();
        let mut qs = Vec::new();
        for _ in 0..n_in {
            let (x, y) = (3.0 * rng.uniform(), 2.0 * rng.uniform());
            let p = [x, y, 0.3 * (3.0 * x).sin() * (2.0 * y).cos()];
            ps.push(p);
            qs.push([c * p[0] - s * p[1] + 0.2, s * p[0] + c * p[1], p[2] + 0.4]);
        }
        for _ in 0..n_out {
            ps.push([3.0 * rng.uniform(), 2.0 * rng.uniform(), 1.2 * rng.uniform() - 0.6]);
            qs.push([3.6 * rng.uniform() - 1.0, 3.6 * rng.uniform(), 1.2 * rng.uniform() - 0.2]);
        }
        (ps, qs)
    }

    fn scores(res: &RmbpResult, n_in: usize) -> (f64, f64) {
        let kept = res.inliers.iter().filter(|&&b| b).count();
        let good = res.inliers[..n_in].iter().filter(|&&b| b).count();
        (good as f64 / kept.max(1) as f64, good as f64 / n_in as f64)
    }

    #[test]
    fn separates_stress_matches_with_and_without_cascade() {
        for (cascade, ratio) in [(true, 16), (false, 4)] {
            let (ps, qs) = stress(150, 150 * (ratio - 1), 1);
            let cfg = RmbpConfig { cascade, ..RmbpConfig::default() };
            let res = rmbp(&ps, &qs, None, &cfg).unwrap();
            let (ip, ir) = scores(&res, 150);
            // One round (the paper) is precise but, at the default threshold, keeps few matches.
            let min_ir = if cascade { 0.75 } else { 0.2 };
            assert!(ip >= 0.9 && ir >= min_ir, "cascade {cascade}: IP {ip} IR {ir}");
            assert!(res.num_compatible > 0 && res.num_incompatible > 0);
            assert!(res.lambda > 1.0);
            for (b, k) in res.belief.iter().zip(&res.inliers) {
                assert!((0.0..=1.0).contains(b));
                assert_eq!(*k, *b >= cfg.belief_threshold);
            }
        }
    }

    #[test]
    fn deterministic_across_thread_counts() {
        let (ps, qs) = stress(300, 2700, 2);
        let cfg = RmbpConfig::default();
        let run = |t: usize| {
            rayon::ThreadPoolBuilder::new().num_threads(t).build().unwrap().install(|| rmbp(&ps, &qs, None, &cfg).unwrap())
        };
        assert_eq!(run(1), run(4));
    }

    #[test]
    fn small_inputs_work() {
        for n in [2usize, 3, 5, 12] {
            let (ps, qs) = stress(n, 0, 3);
            for cascade in [true, false] {
                let res = rmbp(&ps, &qs, None, &RmbpConfig { cascade, ..RmbpConfig::default() }).unwrap();
                assert_eq!(res.belief.len(), n);
                assert!(res.belief.iter().all(|b| (0.0..=1.0).contains(b)));
            }
            // Explicit k and l at the edges of their ranges.
            let cfg = RmbpConfig { k: Some(n - 1), l: Some(n - 1), ..RmbpConfig::default() };
            assert!(rmbp(&ps, &qs, None, &cfg).is_ok());
        }
    }

    #[test]
    fn heavy_duplicates_and_extreme_priors() {
        let (mut ps, mut qs) = stress(200, 600, 4);
        // One source point matched 50 times, and 30 exact copies of one whole match.
        let mut rng = Rng(40);
        for _ in 0..50 {
            ps.push(ps[0]);
            qs.push([3.6 * rng.uniform() - 1.0, 3.6 * rng.uniform(), 1.2 * rng.uniform() - 0.2]);
        }
        for _ in 0..30 {
            ps.push(ps[1]);
            qs.push(qs[1]);
        }
        let n = ps.len();
        let prior: Vec<f64> = (0..n).map(|i| [0.0, 0.5, 1.0, 0.3][i % 4]).collect();
        let res = rmbp(&ps, &qs, Some(&prior), &RmbpConfig { cascade: false, ..RmbpConfig::default() }).unwrap();
        for (i, &b) in res.belief.iter().enumerate() {
            assert!((0.0..=1.0).contains(&b));
            if prior[i] == 0.0 {
                assert_eq!(b, 0.0);
            }
            if prior[i] == 1.0 {
                assert_eq!(b, 1.0);
            }
        }
        let res = rmbp(&ps, &qs, None, &RmbpConfig::default()).unwrap();
        // The 30 copies of inlier 1 are inliers too.
        let good = |i: usize| i < 200 || i >= 850;
        let kept = res.inliers.iter().filter(|&&b| b).count();
        let kept_good = (0..n).filter(|&i| res.inliers[i] && good(i)).count();
        let (ip, ir) = (kept_good as f64 / kept.max(1) as f64, kept_good as f64 / 230.0);
        assert!(ip > 0.9 && ir > 0.7, "IP {ip} IR {ir}");
    }

    #[test]
    fn cascade_caps_dropped_beliefs_below_threshold() {
        let (ps, qs) = stress(100, 1900, 5);
        let cfg = RmbpConfig { cascade_min_matches: 200, ..RmbpConfig::default() };
        let res = rmbp(&ps, &qs, None, &cfg).unwrap();
        let kept = res.inliers.iter().filter(|&&b| b).count();
        assert!(kept <= 200);
        for (b, k) in res.belief.iter().zip(&res.inliers) {
            assert_eq!(*k, *b >= cfg.belief_threshold);
        }
    }

    #[test]
    fn errors_name_the_argument() {
        let (ps, qs) = stress(10, 10, 6);
        let d = RmbpConfig::default();
        let arg = |r: Result<RmbpResult, EngineError>| r.unwrap_err().argument();
        assert_eq!(arg(rmbp(&ps[..1], &qs[..1], None, &d)), "points_source");
        assert_eq!(arg(rmbp(&[], &[], None, &d)), "points_source");
        assert_eq!(arg(rmbp(&ps, &qs[..5], None, &d)), "points_target");
        let mut bad = ps.clone();
        bad[3][1] = f64::NAN;
        assert!(matches!(rmbp(&bad, &qs, None, &d), Err(EngineError::NonFinite { name: "points_source", index: 10, .. })));
        let mut bad = qs.clone();
        bad[2][0] = f64::INFINITY;
        assert_eq!(arg(rmbp(&ps, &bad, None, &d)), "points_target");
        assert_eq!(arg(rmbp(&ps, &qs, Some(&[0.5; 3]), &d)), "prior");
        let mut pr = vec![0.5; 20];
        pr[4] = 1.5;
        assert!(matches!(rmbp(&ps, &qs, Some(&pr), &d), Err(EngineError::OutOfRange { name: "prior", .. })));
        pr[4] = f64::NAN;
        assert!(matches!(rmbp(&ps, &qs, Some(&pr), &d), Err(EngineError::NonFinite { name: "prior", .. })));
        let cfg = |f: &dyn Fn(&mut RmbpConfig)| {
            let mut c = d;
            f(&mut c);
            c
        };
        let range = |c: RmbpConfig| match rmbp(&ps, &qs, None, &c) {
            Err(EngineError::OutOfRange { name, .. }) => name,
            other => panic!("{other:?}"),
        };
        assert_eq!(range(cfg(&|c| c.k = Some(20))), "k");
        assert_eq!(range(cfg(&|c| c.k = Some(0))), "k");
        assert_eq!(range(cfg(&|c| c.l = Some(20))), "l");
        assert_eq!(range(cfg(&|c| { c.k = Some(5); c.l = Some(4) })), "l");
        assert_eq!(range(cfg(&|c| c.lambda = Some(1.0))), "lambda");
        assert_eq!(range(cfg(&|c| c.lambda = Some(f64::NAN))), "lambda");
        assert_eq!(range(cfg(&|c| c.tolerance = 0.0)), "tolerance");
        assert_eq!(range(cfg(&|c| c.belief_threshold = 1.5)), "belief_threshold");
        assert_eq!(range(cfg(&|c| c.belief_threshold = -0.1)), "belief_threshold");
        assert_eq!(range(cfg(&|c| c.max_iterations = 0)), "max_iterations");
        assert_eq!(range(cfg(&|c| c.cascade_min_matches = 1)), "cascade_min_matches");
        assert!(rmbp(&ps, &qs, None, &cfg(&|c| c.k = Some(19))).is_ok());
    }

    #[test]
    fn consensus_finds_a_few_kept_true_matches_among_many_unkept() {
        // 12 kept matches, all true, among 100,000 unkept outliers (a set at 1/8000 after RMBP).
        // At 0.02 per unkept match a sample would draw three kept matches once in ~4.7 million
        // tries (this test fails so); with the unkept together capped at the kept weight, half
        // the draws are kept ones.
        let (ps, qs) = stress(12, 100_000, 9);
        let kept: Vec<bool> = (0..ps.len()).map(|i| i < 12).collect();
        assert!((unkept_weight(&kept) - 12.0 / 100_000.0).abs() < 1e-12);
        let found = consensus(&ps, &qs, &kept, 0.01).unwrap();
        assert!(found[..12].iter().all(|&b| b), "a true match was lost");
        assert!(found[12..].iter().filter(|&&b| b).count() < 5);
        // Few unkept matches per kept one: the weight stays 0.02.
        assert_eq!(unkept_weight(&kept[..12 + 500]), CONSENSUS_UNKEPT_WEIGHT);
        assert_eq!(unkept_weight(&vec![false; 10]), CONSENSUS_UNKEPT_WEIGHT);
    }

    #[test]
    fn consensus_falls_back_on_a_plain_ransac_when_the_kept_matches_are_a_decoy() {
        // 100 true matches among 6,000 outliers, and RMBP "kept" 60 decoys that agree on another
        // rigid motion. Samples drawn from the kept set find the decoys' pose (60 supporters) and
        // hold three true matches once in ~2 million tries; the plain RANSAC finds the true pose
        // (100), which must win. (This test fails without the plain pass.)
        let (mut ps, mut qs) = stress(100, 6_000, 5);
        // The true matches in the middle of the index range: a sample is drawn by inverting
        // cumulative weights, so at the front they would be hit by any unusually small draws.
        ps[..3_100].rotate_left(100);
        qs[..3_100].rotate_left(100);
        let truth = 3_000..3_100;
        let mut rng = Rng(77);
        for _ in 0..60 {
            let p = [3.0 * rng.uniform(), 2.0 * rng.uniform(), 0.5 * rng.uniform()];
            ps.push(p);
            qs.push([p[0] + 2.0, p[1] - 1.0, p[2] + 0.3]);
        }
        let kept: Vec<bool> = (0..ps.len()).map(|i| i >= 6_100).collect();
        let found = consensus(&ps, &qs, &kept, 0.01).unwrap();
        assert!(found[truth].iter().all(|&b| b), "the true pose was not chosen");
        assert!(found[6_100..].iter().all(|&b| !b));
    }
}
