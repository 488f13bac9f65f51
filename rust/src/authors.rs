//! The authors' RMBP (zlthinker/RMBP, the program the paper's figures come from), as
//! `DESIGN.md` describes its graph and belief propagation step by step, for users who need the
//! published method rather than this library's defaults ([`crate::rmbp`]).
//!
//! 1. Per cloud, every match's point gets its `l` nearest points among the matched points of that
//!    cloud (a k-d tree query of `l`, the point itself removed, so `l - 1` remain), in (distance,
//!    index) order; a point absent from that list is "far".
//! 2. Compatible candidates of match i: the matches among i's first `k` in the source list AND
//!    among i's first `k` in the target list (one-directional lists), in index order, the first
//!    `max_compatible` kept.
//! 3. Incompatible candidates of i: the union of those two first-k sets; j is incompatible when it
//!    is among i's first `k` in one cloud and absent from i's l-list in the other; in index
//!    order, the first `max_incompatible` kept.
//! 4. Edges are undirected and added once: every compatible edge first, then the incompatible
//!    ones for pairs not already joined. A node's degree counts edges from both ends.
//! 5. λ = exp(2 / largest degree); `F+` on compatible, `F-` on incompatible edges; unary
//!    `(1 - p, p)`; messages start at (0.5, 0.5) and are updated synchronously
//!    ([`crate::bp::belief_propagation`]); all `iterations` sweeps run (the program's stop test
//!    never fires), and a match is kept when its belief is `>= belief_threshold`.
//!
//! Defaults as the authors' command line: k = min(5, 1% of N) (at least 1), l = clamp(2% of N,
//! 100, 500), caps 10 and 50, 20 iterations, threshold 0.45. Like their program it refuses 100
//! matches or fewer. Matches that repeat a point are nodes like any other: on the authors'
//! published stress file at 1/4 (750 rows, 82 of them repeating a point) this keeps their
//! program's 149 matches only so. Unlike their program (whose parallel message loop races) it is
//! exactly repeatable.

use crate::bp::{belief_propagation, simon_lambda, unary_log_odds, BpOptions};
use crate::error::{check_coordinates, check_not_vanishing};
use crate::graph::MatchGraph;
use crate::neighbors::{dist2, key, SiteTree};
use crate::rmbp::RmbpResult;
use crate::{EngineError, Point3};
use rayon::prelude::*;

/// Options of [`authors_rmbp`]; `None` k and l are derived from N as the authors do.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AuthorsConfig {
    /// Neighbourhood size of the compatible test. `None`: min(5, N / 100), at least 1.
    pub k: Option<usize>,
    /// Length of the neighbour lists (the far test). `None`: clamp(N / 50, 100, 500).
    pub l: Option<usize>,
    /// Most compatible candidates per match.
    pub max_compatible: usize,
    /// Most incompatible candidates per match.
    pub max_incompatible: usize,
    /// Message-passing sweeps (all of them run).
    pub iterations: usize,
    /// A match is kept when its belief is >= this.
    pub belief_threshold: f64,
}

impl Default for AuthorsConfig {
    fn default() -> Self {
        AuthorsConfig { k: None, l: None, max_compatible: 10, max_incompatible: 50, iterations: 20, belief_threshold: 0.45 }
    }
}

/// The authors' program refuses this many matches or fewer.
pub const MIN_MATCHES: usize = 101;

fn invalid(name: &'static str, value: impl std::fmt::Display, expected: &str) -> EngineError {
    EngineError::OutOfRange { name, value: value.to_string(), expected: expected.to_string() }
}

/// Per point, its `k` nearest other points in (distance, index) order.
fn nearest_lists(tree: &SiteTree<'_>, points: &[Point3], k: usize) -> Vec<Vec<u32>> {
    points
        .par_iter()
        .enumerate()
        .with_min_len(256)
        .map_init(Vec::new, |keys, (i, p)| {
            tree.nearest_keys(p, i as u32, k, keys);
            keys.iter().map(|&key| key as u32).collect()
        })
        .collect()
}

/// Whether `j` is in `i`'s l-list of its cloud (among its `l - 1` nearest others, ties by
/// index): fewer than `l - 1` others are nearer than `j` by (distance, index). A rank count
/// instead of the lists themselves (storing them took 38 MB per cloud at 19,350 matches; the
/// l = 500 queries, even unsorted, were 80% of the preset's time at 38,550), asked only for the
/// at most `2 k` pairs a node's incompatible test needs.
struct ListTest<'a> {
    tree: SiteTree<'a>,
    points: &'a [Point3],
    position: Vec<u32>,
    l: usize,
}

impl<'a> ListTest<'a> {
    fn new(points: &'a [Point3], l: usize) -> ListTest<'a> {
        let tree = SiteTree::new(points);
        let position = tree.position_of_ids();
        ListTest { tree, points, position, l }
    }

    #[cfg(test)]
    fn contains(&self, i: usize, j: u32) -> bool {
        let (q, limit) = (&self.points[i], self.l - 1);
        let bound = key(dist2(q, &self.points[j as usize]), j);
        self.tree.count_below(q, self.position[i] as usize, bound, limit) < limit
    }

    /// The matches of `others` that are not in `i`'s l-list. They are tested nearest first: the
    /// list is a prefix of the (distance, index) order, so once one is outside, every farther
    /// one is too (an outlier's candidates usually need one count, not five).
    fn outside(&self, i: usize, others: &[u32]) -> Vec<u32> {
        let (q, limit) = (&self.points[i], self.l - 1);
        let mut keyed: Vec<(u128, u32)> = others.iter().map(|&j| (key(dist2(q, &self.points[j as usize]), j), j)).collect();
        keyed.sort_unstable();
        let first_out = keyed.iter().position(|&(bound, _)| self.tree.count_below(q, self.position[i] as usize, bound, limit) >= limit).unwrap_or(keyed.len());
        keyed[first_out..].iter().map(|&(_, j)| j).collect()
    }
}

/// The authors' RMBP graph (steps 1-4 of the module doc) over all matches.
pub fn authors_graph(points_source: &[Point3], points_target: &[Point3], k: usize, l: usize, max_compatible: usize, max_incompatible: usize) -> MatchGraph {
    assert!(0 < k && k < l, "authors_graph: needs 1 <= k < l, got k = {k}, l = {l}");
    let n = points_source.len();
    let t0 = std::time::Instant::now();
    let (test_s, test_t) = rayon::join(|| ListTest::new(points_source, l), || ListTest::new(points_target, l));
    let (near_s, near_t) = rayon::join(|| nearest_lists(&test_s.tree, points_source, k), || nearest_lists(&test_t.tree, points_target, k));
    let t_lists = t0.elapsed();
    // Each node's candidates (steps 2 and 3), in parallel; the edges are then joined in node order.
    let candidates: Vec<(Vec<u32>, Vec<u32>)> = (0..n)
        .into_par_iter()
        .with_min_len(256)
        .map(|i| {
            let (first_s, first_t) = (&near_s[i][..], &near_t[i][..]);
            let mut both: Vec<u32> = first_s.iter().copied().filter(|j| first_t.contains(j)).collect();
            both.sort_unstable();
            both.truncate(max_compatible);
            let mut union: Vec<u32> = first_s.iter().chain(first_t).copied().collect();
            union.sort_unstable();
            union.dedup();
            // Among i's first k in one cloud and absent from its l-list in the other (a match in
            // both first-k lists is in both l-lists, as k < l).
            let only_s: Vec<u32> = first_s.iter().copied().filter(|j| !first_t.contains(j)).collect();
            let only_t: Vec<u32> = first_t.iter().copied().filter(|j| !first_s.contains(j)).collect();
            let far_t = test_t.outside(i, &only_s);
            let far_s = test_s.outside(i, &only_t);
            let contradicted: Vec<u32> = union
                .into_iter()
                .filter(|j| far_t.contains(j) || far_s.contains(j))
                .take(max_incompatible)
                .collect();
            (both, contradicted)
        })
        .collect();
    let t_candidates = t0.elapsed();
    // Step 4: one undirected edge per pair; a pair that is compatible from either end is
    // compatible (every compatible edge is added before the incompatible ones). Sorting by
    // (pair, incompatible) and keeping each pair's first does that without a hash set.
    let undirected = |i: usize, j: u32, compatible: bool| {
        let (a, b) = if (i as u32) < j { (i as u32, j) } else { (j, i as u32) };
        (a, b, compatible)
    };
    let mut edges: Vec<(u32, u32, bool)> = candidates
        .iter()
        .enumerate()
        .flat_map(|(i, (both, contradicted))| both.iter().map(move |&j| undirected(i, j, true)).chain(contradicted.iter().map(move |&j| undirected(i, j, false))))
        .collect();
    edges.par_sort_unstable_by_key(|&(a, b, compatible)| (a, b, !compatible));
    edges.dedup_by_key(|e| (e.0, e.1));
    if crate::profile::profiling() {
        eprintln!(
            "authors graph n={n} k={k} l={l}: trees and k-NN {:.2} ms, candidates and l-list tests {:.2} ms, edges joined {:.2} ms",
            t_lists.as_secs_f64() * 1e3,
            (t_candidates - t_lists).as_secs_f64() * 1e3,
            (t0.elapsed() - t_candidates).as_secs_f64() * 1e3
        );
    }
    let mut graph = MatchGraph::from_edges(n, &edges);
    graph.num_compatible = edges.iter().filter(|e| e.2).count();
    graph.num_incompatible = edges.len() - graph.num_compatible;
    graph
}

/// Runs the authors' RMBP on matches `points_source[i] <-> points_target[i]` with priors
/// `prior[i]` (0.5 when `None`).
pub fn authors_rmbp(
    points_source: &[Point3],
    points_target: &[Point3],
    prior: Option<&[f64]>,
    config: &AuthorsConfig,
) -> Result<RmbpResult, EngineError> {
    let n = points_source.len();
    if points_target.len() != n {
        return Err(EngineError::Shape { name: "points_target", expected: format!("({n}, 3)"), actual: format!("({}, 3)", points_target.len()) });
    }
    check_coordinates("points_source", points_source)?;
    check_coordinates("points_target", points_target)?;
    check_not_vanishing("points_source", points_source)?;
    check_not_vanishing("points_target", points_target)?;
    if let Some(p) = prior {
        if p.len() != n {
            return Err(EngineError::Shape { name: "prior", expected: format!("({n},)"), actual: format!("({},)", p.len()) });
        }
        if let Some(bad) = p.iter().find(|v| !(0.0..=1.0).contains(*v)) {
            return Err(invalid("prior", bad, "values in [0, 1]"));
        }
    }
    if config.iterations == 0 {
        return Err(invalid("max_iterations", 0, "an integer >= 1"));
    }
    if !(0.0..=1.0).contains(&config.belief_threshold) {
        return Err(invalid("belief_threshold", config.belief_threshold, "a number in [0, 1]"));
    }
    if n < MIN_MATCHES {
        return Err(EngineError::Shape {
            name: "points_source",
            expected: format!("more than {} matches (the authors' program refuses fewer)", MIN_MATCHES - 1),
            actual: format!("({n}, 3)"),
        });
    }
    let k = config.k.unwrap_or((n / 100).clamp(1, 5));
    let l = config.l.unwrap_or((n / 50).clamp(100, 500));
    if k == 0 || k >= l || l > n {
        return Err(invalid("k", format!("{k} (l = {l})"), &format!("1 <= k < l <= {n}")));
    }
    // Every row is its own node, repeated points included (they are each other's nearest, at
    // distance 0, ties by index). Dropping the matches that repeat a point, as an earlier reading
    // did, left 668 of the 750 rows of the authors' published 1/4 file and kept 89 where their
    // program keeps 149; on all rows this graph keeps those 149 (146 true).
    let t0 = std::time::Instant::now();
    let graph = authors_graph(points_source, points_target, k, l, config.max_compatible, config.max_incompatible);
    let t_graph = t0.elapsed();
    crate::cancel::check()?; // the graph is most of the time
    let lambda = simon_lambda(graph.max_degree);
    let unary: Vec<f64> = (0..n).map(|i| unary_log_odds(prior.map_or(0.5, |p| p[i]))).collect();
    // tolerance 0: every sweep runs, as in the authors' program.
    let out = belief_propagation(&graph, &unary, &BpOptions { lambda, max_iterations: config.iterations, tolerance: 0.0 });
    if crate::profile::profiling() {
        eprintln!(
            "authors n={n}: graph {:.2} ms, bp {:.2} ms ({} sweeps, {} slots, max degree {})",
            t_graph.as_secs_f64() * 1e3,
            (t0.elapsed() - t_graph).as_secs_f64() * 1e3,
            out.iterations,
            graph.neighbors.len(),
            graph.max_degree
        );
    }
    let belief = out.belief;
    let inliers = belief.iter().map(|&b| b >= config.belief_threshold).collect();
    Ok(RmbpResult {
        belief,
        inliers,
        iterations: out.iterations,
        converged: out.converged,
        num_compatible: graph.num_compatible,
        num_incompatible: graph.num_incompatible,
        lambda,
        similarity: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::TestRng as Rng;

    fn brute_lists(points: &[Point3], l: usize) -> Vec<Vec<u32>> {
        (0..points.len())
            .map(|i| {
                let mut others: Vec<(f64, u32)> = (0..points.len())
                    .filter(|&j| j != i)
                    .map(|j| (crate::neighbors::dist2(&points[i], &points[j]), j as u32))
                    .collect();
                others.sort_by(|a, b| a.partial_cmp(b).unwrap());
                others.into_iter().take(l - 1).map(|(_, j)| j).collect()
            })
            .collect()
    }

    #[test]
    fn first_k_and_l_list_tests_match_brute_force() {
        let mut rng = Rng::new(7);
        let mut pts: Vec<Point3> = (0..400).map(|_| [rng.uniform(), rng.uniform(), rng.uniform()]).collect();
        // Repeated points and a grid of exact distance ties, as the authors' files have.
        for i in 0..40 {
            pts[300 + i] = pts[i];
        }
        for i in 0..27 {
            pts[350 + i] = [(i % 3) as f64 * 0.01, (i / 3 % 3) as f64 * 0.01, (i / 9) as f64 * 0.01];
        }
        for &(k, l) in &[(5usize, 100usize), (1, 2), (5, 400), (3, 399)] {
            let brute = brute_lists(&pts, l);
            let test = ListTest::new(&pts, l);
            let near = nearest_lists(&test.tree, &pts, k);
            for i in 0..pts.len() {
                assert_eq!(near[i], brute[i][..k]);
                for j in 0..pts.len() as u32 {
                    if j as usize != i {
                        assert_eq!(test.contains(i, j), brute[i].contains(&j), "point {i}, other {j}, l {l}");
                    }
                }
                // Nearest-first with the early stop gives the same answer as testing each.
                let others: Vec<u32> = (0..8).map(|_| rng.below(pts.len()) as u32).filter(|&j| j as usize != i).collect();
                let mut outside = test.outside(i, &others);
                let mut want: Vec<u32> = others.iter().copied().filter(|j| !brute[i].contains(j)).collect();
                outside.sort_unstable();
                want.sort_unstable();
                assert_eq!(outside, want, "point {i}, l {l}");
            }
        }
    }

    #[test]
    fn refuses_small_inputs_and_keeps_repeats_as_nodes() {
        let mut rng = Rng::new(3);
        let ps: Vec<Point3> = (0..100).map(|_| [rng.uniform(), rng.uniform(), rng.uniform()]).collect();
        let err = authors_rmbp(&ps, &ps, None, &AuthorsConfig::default()).unwrap_err();
        assert_eq!(err.argument(), "points_source");
        let mut ps: Vec<Point3> = (0..300).map(|_| [rng.uniform(), rng.uniform(), rng.uniform()]).collect();
        ps[5] = ps[4];
        // Repeated rows are each other's nearest (distance 0), so a repeated true match supports
        // itself, as in the authors' program.
        let near = nearest_lists(&SiteTree::new(&ps), &ps, 5);
        assert_eq!(near[4][0], 5);
        assert_eq!(near[5][0], 4);
        let out = authors_rmbp(&ps, &ps, None, &AuthorsConfig::default()).unwrap();
        assert!(out.belief[4] > 0.5 && out.belief[5] > 0.5 && out.inliers[5]);
    }
}
