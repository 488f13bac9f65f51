//! Loopy belief propagation on the RMBP graph (paper section 4.2, eqs. 5-8).
//!
//! The variables are binary, so every message `m_ij = [m_ij(0), m_ij(1)]` (normalised, eq. 5) is
//! one number, its log-odds `μ_ij = ln(m_ij(1) / m_ij(0))`, and the products of eq. 5 and eq. 8
//! become sums. With `h_{i\j} = u_i + Σ_{k ∈ ∂i \ j} μ_ki` (the cavity log-odds of node i without
//! j, `u_i = ln(prior_i / (1 - prior_i))` from the unary message `m_i = [1 - prior_i, prior_i]`)
//! and `s = σ(h_{i\j})` the cavity inlier probability, eq. 5 with eq. 6's matrices gives
//!
//! * `F+ = [[1, 1], [1, λ]]`: `m_ij ∝ [1, 1 + (λ - 1) s]`, so `μ_ij = ln(1 + (λ - 1) s)`;
//! * `F- = [[λ, λ], [λ, 1]]`: `m_ij ∝ [λ, λ - (λ - 1) s]`, so `μ_ij = ln(1 - (1 - 1/λ) s)`;
//!
//! bounded by `|μ| <= ln λ`, and exact for `u = ±∞` (prior 0 or 1, where `s` is exactly 0 or
//! 1). The belief (eq. 8) is `b_i(1) = σ(u_i + Σ_{k ∈ ∂i} μ_ki)`. A message is stored as
//! `v = c s` (`c = λ - 1` or `1/λ - 1`, so `μ = ln(1 + v)`), which lets a sweep run without a
//! transcendental function per edge (see [`belief_propagation`]); the products that replace
//! the sums are folded into logarithms before they can leave f64's range, so node degrees in
//! the thousands cannot under- or overflow.
//!
//! Updates are synchronous (Jacobi): sweep t + 1 reads only sweep t's messages, each node writes
//! only its own incoming slots and combines them in slot order, so the result is bit-identical for
//! any number of threads. Messages start at `[0.5, 0.5]` (μ = 0, v = 0) as in the paper. Messages
//! are stored as `f32` (4 bytes per directed edge and buffer; the belief tolerance is ~1e-3, far
//! above f32 resolution); all arithmetic is `f64`.

use crate::graph::MatchGraph;
use crate::prefetch::prefetch;
use rayon::prelude::*;

/// Options of [`belief_propagation`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BpOptions {
    /// The compatibility bias λ > 1 of eq. 6.
    pub lambda: f64,
    /// Largest number of sweeps (at least 1).
    pub max_iterations: usize,
    /// Converged when no belief moves by more than this in one sweep.
    pub tolerance: f64,
}

/// Result of [`belief_propagation`].
#[derive(Debug, Clone, PartialEq)]
pub struct BpOutput {
    /// `b_i(1)` per node, in [0, 1].
    pub belief: Vec<f64>,
    /// Sweeps run.
    pub iterations: usize,
    /// Whether the last sweep moved no belief by more than the tolerance.
    pub converged: bool,
}

/// λ from Simon's condition (eq. 7), `max_degree * ln λ = 2`, as the authors set it:
/// `exp(2 / max_degree)` (a graph without edges counts as degree 1).
pub fn simon_lambda(max_degree: usize) -> f64 {
    (2.0 / max_degree.max(1) as f64).exp()
}

/// The unary log-odds `ln(p / (1 - p))` of a prior `p` in [0, 1] (±∞ at the ends).
pub fn unary_log_odds(p: f64) -> f64 {
    if p <= 0.0 {
        f64::NEG_INFINITY
    } else if p >= 1.0 {
        f64::INFINITY
    } else {
        (p / (1.0 - p)).ln()
    }
}

/// Logistic σ(x) = 1 / (1 + e^-x), exact at ±∞.
#[inline]
pub fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// Nodes per parallel work item.
const CHUNK: usize = 512;
/// How many edge slots ahead a sweep asks for its scattered reads (see the sweep).
const PREFETCH_AHEAD: usize = 16;

/// Runs loopy BP; `unary[i]` is node i's unary log-odds (see [`unary_log_odds`]).
pub fn belief_propagation(graph: &MatchGraph, unary: &[f64], opts: &BpOptions) -> BpOutput {
    let n = graph.len();
    assert_eq!(unary.len(), n);
    let slots = graph.neighbors.len();
    // Coefficient per edge kind: μ = ln(1 + c σ(h)).
    let c_plus = opts.lambda - 1.0;
    let c_minus = 1.0 / opts.lambda - 1.0;
    // Messages are kept as `v = c σ(h)` (μ = ln(1 + v)), so that a sweep needs no
    // transcendental function per edge slot: with `E_j = exp(-field_j)` once per node, the
    // cavity's `exp(-h) = E_j (1 + v_ij)` (i's own message to j divided out), `σ(h) =
    // 1 / (1 + E_j (1 + v_ij))`, and a node's field is `u_i + ln Π (1 + v)`, one logarithm per
    // node. (An `exp` and a `ln_1p` per slot were 80% of the authors' preset's BP, 20 sweeps of
    // 495,098 slots at 38,550 matches.) Exact at the ends: E = 0 or ∞ gives σ = 1 or 0.
    let mut msg = vec![0f32; slots];
    let mut next = vec![0f32; slots];
    // Field (log-odds of the belief) with all messages at 0.
    let mut field: Vec<f64> = unary.to_vec();
    let mut next_field = vec![0f64; n];
    let mut decay: Vec<f64> = field.iter().map(|&f| (-f).exp()).collect();
    let bounds: Vec<usize> = (0..n).step_by(CHUNK).chain(std::iter::once(n)).collect();
    let mut iterations = 0;
    let mut converged = false;
    while iterations < opts.max_iterations.max(1) {
        iterations += 1;
        // Split the next-message buffer at chunk boundaries so each work item owns its slots.
        let mut parts: Vec<&mut [f32]> = Vec::with_capacity(bounds.len());
        let mut rest: &mut [f32] = &mut next;
        for w in bounds.windows(2) {
            let len = (graph.offsets[w[1]] - graph.offsets[w[0]]) as usize;
            let (head, tail) = rest.split_at_mut(len);
            parts.push(head);
            rest = tail;
        }
        let (msg_r, field_r, decay_r) = (&msg, &field, &decay);
        let delta = parts
            .into_par_iter()
            .zip(next_field.par_chunks_mut(CHUNK))
            .enumerate()
            .map(|(c, (out, fout))| {
                let first = c * CHUNK;
                let base = graph.offsets[first] as usize;
                let end = base + out.len();
                let mut delta = 0f64;
                for (di, f) in fout.iter_mut().enumerate() {
                    let i = first + di;
                    let (mut product, mut logs) = (1f64, 0f64);
                    for e in graph.slots(i) {
                        // A slot's reads (the reverse message, the neighbour's decay) are
                        // scattered: at 500k matches they were cache misses, 180 ns per slot in
                        // the first round. Asked for PREFETCH_AHEAD slots early, the misses
                        // overlap (that round's BP: 0.24-0.35 s, 0.08-0.12 s with it).
                        let ahead = e + PREFETCH_AHEAD;
                        if ahead < end {
                            prefetch(&msg_r[graph.reverse[ahead] as usize]);
                            prefetch(&decay_r[graph.neighbors[ahead] as usize]);
                        }
                        let j = graph.neighbors[e] as usize;
                        let back = 1.0 + msg_r[graph.reverse[e] as usize] as f64;
                        let cf = if graph.compatible[e] { c_plus } else { c_minus };
                        let v = (cf / (1.0 + decay_r[j] * back)) as f32;
                        out[e - base] = v;
                        product *= 1.0 + v as f64;
                        // Each factor is in [1/λ, λ]; with a large user λ and thousands of
                        // edges the product could leave f64's range, so it is folded into a sum
                        // of logarithms first.
                        if !(1e-150..=1e150).contains(&product) {
                            logs += product.ln();
                            product = 1.0;
                        }
                    }
                    *f = unary[i] + (logs + product.ln());
                    delta = delta.max((sigmoid(*f) - sigmoid(field_r[i])).abs());
                }
                delta
            })
            .reduce(|| 0.0, f64::max);
        std::mem::swap(&mut msg, &mut next);
        std::mem::swap(&mut field, &mut next_field);
        decay.par_iter_mut().zip(field.par_iter()).with_min_len(4096).for_each(|(d, &f)| *d = (-f).exp());
        if delta <= opts.tolerance {
            converged = true;
            break;
        }
    }
    BpOutput { belief: field.iter().map(|&f| sigmoid(f)).collect(), iterations, converged }
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::rng::TestRng as Rng;

    fn potential(lambda: f64, compat: bool, a: usize, b: usize) -> f64 {
        // F+ = [[1,1],[1,λ]], F- = [[λ,λ],[λ,1]] (eq. 6).
        match (compat, a, b) {
            (true, 1, 1) => lambda,
            (true, _, _) => 1.0,
            (false, 1, 1) => 1.0,
            (false, _, _) => lambda,
        }
    }

    /// Dense reference: eq. 5 literally, two-component probability vectors, products and L1
    /// normalisation, synchronous updates, `sweeps` sweeps.
    fn dense_bp(n: usize, edges: &[(u32, u32, bool)], prior: &[f64], lambda: f64, sweeps: usize) -> Vec<f64> {
        let mut adj = vec![vec![None; n]; n];
        for &(i, j, c) in edges {
            adj[i as usize][j as usize] = Some(c);
            adj[j as usize][i as usize] = Some(c);
        }
        let mut m = vec![vec![[0.5f64, 0.5f64]; n]; n]; // m[i][j]: message i -> j
        let unary = |i: usize| [1.0 - prior[i], prior[i]];
        for _ in 0..sweeps {
            let mut next = m.clone();
            for i in 0..n {
                for j in 0..n {
                    let Some(c) = adj[i][j] else { continue };
                    let mut h = unary(i);
                    for k in 0..n {
                        if k != j && adj[k][i].is_some() {
                            h[0] *= m[k][i][0];
                            h[1] *= m[k][i][1];
                        }
                    }
                    let mut out = [0.0; 2];
                    for xj in 0..2 {
                        for xi in 0..2 {
                            out[xj] += potential(lambda, c, xi, xj) * h[xi];
                        }
                    }
                    let z = out[0] + out[1];
                    next[i][j] = [out[0] / z, out[1] / z];
                }
            }
            m = next;
        }
        (0..n)
            .map(|i| {
                let mut b = unary(i);
                for k in 0..n {
                    if adj[k][i].is_some() {
                        b[0] *= m[k][i][0];
                        b[1] *= m[k][i][1];
                    }
                }
                b[1] / (b[0] + b[1])
            })
            .collect()
    }

    fn random_graph(rng: &mut Rng, n: usize, p: f64) -> Vec<(u32, u32, bool)> {
        let mut e = Vec::new();
        for i in 0..n {
            for j in i + 1..n {
                if rng.uniform() < p {
                    e.push((i as u32, j as u32, rng.below(3) > 0));
                }
            }
        }
        e
    }

    #[test]
    fn matches_dense_reference() {
        let mut rng = Rng(1);
        for trial in 0..30 {
            let n = 2 + rng.below(14);
            let edges = random_graph(&mut rng, n, 0.35);
            let g = MatchGraph::from_edges(n, &edges);
            let prior: Vec<f64> = (0..n).map(|_| 0.05 + 0.9 * rng.uniform()).collect();
            let unary: Vec<f64> = prior.iter().map(|&p| unary_log_odds(p)).collect();
            let lambda = 1.0 + 2.0 * rng.uniform();
            for sweeps in [1usize, 2, 7] {
                let out = belief_propagation(&g, &unary, &BpOptions { lambda, max_iterations: sweeps, tolerance: -1.0 });
                let want = dense_bp(n, &edges, &prior, lambda, sweeps);
                assert_eq!(out.iterations, sweeps);
                for i in 0..n {
                    assert!((out.belief[i] - want[i]).abs() < 1e-5, "trial {trial} sweeps {sweeps} node {i}: {} vs {}", out.belief[i], want[i]);
                }
            }
        }
    }

    #[test]
    fn tree_beliefs_are_exact_marginals() {
        let mut rng = Rng(2);
        for trial in 0..20 {
            let n = 2 + rng.below(11);
            // Random tree: node i > 0 attaches to a random earlier node.
            let edges: Vec<(u32, u32, bool)> =
                (1..n).map(|i| (rng.below(i) as u32, i as u32, rng.below(2) == 0)).collect();
            let g = MatchGraph::from_edges(n, &edges);
            let prior: Vec<f64> = (0..n).map(|_| 0.05 + 0.9 * rng.uniform()).collect();
            let unary: Vec<f64> = prior.iter().map(|&p| unary_log_odds(p)).collect();
            let lambda = 1.5 + 3.0 * rng.uniform();
            let out = belief_propagation(&g, &unary, &BpOptions { lambda, max_iterations: 100, tolerance: 1e-12 });
            assert!(out.converged, "trial {trial}");
            // Enumeration.
            let mut marg = vec![0.0; n];
            let mut z = 0.0;
            for x in 0..(1usize << n) {
                let bit = |i: usize| (x >> i) & 1;
                let mut w = 1.0;
                for i in 0..n {
                    w *= if bit(i) == 1 { prior[i] } else { 1.0 - prior[i] };
                }
                for &(i, j, c) in &edges {
                    w *= potential(lambda, c, bit(i as usize), bit(j as usize));
                }
                z += w;
                for i in 0..n {
                    if bit(i) == 1 {
                        marg[i] += w;
                    }
                }
            }
            for i in 0..n {
                assert!((out.belief[i] - marg[i] / z).abs() < 1e-5, "trial {trial} node {i}");
            }
        }
    }

    #[test]
    fn deterministic_across_thread_counts() {
        let mut rng = Rng(3);
        let n = 5000;
        let mut edges = Vec::new();
        for i in 0..n {
            for _ in 0..6 {
                let j = rng.below(n);
                if j != i {
                    edges.push((i.min(j) as u32, i.max(j) as u32, rng.below(4) == 0));
                }
            }
        }
        edges.sort();
        edges.dedup_by_key(|e| (e.0, e.1));
        let g = MatchGraph::from_edges(n, &edges);
        let unary: Vec<f64> = (0..n).map(|_| rng.uniform() - 0.5).collect();
        let opts = BpOptions { lambda: simon_lambda(g.max_degree), max_iterations: 50, tolerance: 1e-6 };
        let run = |t: usize| {
            rayon::ThreadPoolBuilder::new().num_threads(t).build().unwrap().install(|| belief_propagation(&g, &unary, &opts))
        };
        let a = run(1);
        let b = run(4);
        assert_eq!(a, b);
    }

    #[test]
    fn safe_with_degree_300_and_extreme_priors() {
        let n = 601;
        let mut edges = Vec::new();
        for j in 1..n {
            edges.push((0u32, j as u32, j % 3 != 0));
            if j + 1 < n {
                edges.push((j as u32, j as u32 + 1, j % 2 == 0));
            }
        }
        let g = MatchGraph::from_edges(n, &edges);
        assert!(g.max_degree >= 300);
        for lambda in [simon_lambda(g.max_degree), 50.0] {
            for prior in [0.0, 1e-300, 0.5, 1.0 - 1e-16, 1.0] {
                let unary: Vec<f64> = (0..n).map(|i| if i % 2 == 0 { unary_log_odds(prior) } else { 0.3 }).collect();
                let out = belief_propagation(&g, &unary, &BpOptions { lambda, max_iterations: 100, tolerance: 1e-3 });
                for &b in &out.belief {
                    assert!(b.is_finite() && (0.0..=1.0).contains(&b), "lambda {lambda} prior {prior}: {b}");
                }
                if prior == 0.0 {
                    assert_eq!(out.belief[0], 0.0);
                }
                if prior == 1.0 {
                    assert_eq!(out.belief[0], 1.0);
                }
            }
        }
    }

    #[test]
    fn no_edges_keeps_the_prior() {
        let g = MatchGraph::from_edges(3, &[]);
        let unary = [unary_log_odds(0.2), 0.0, unary_log_odds(0.9)];
        let out = belief_propagation(&g, &unary, &BpOptions { lambda: 2.0, max_iterations: 10, tolerance: 1e-3 });
        assert!(out.converged);
        assert_eq!(out.iterations, 1);
        assert!((out.belief[0] - 0.2).abs() < 1e-12 && out.belief[1] == 0.5 && (out.belief[2] - 0.9).abs() < 1e-12);
    }
}
