//! The RMBP graph of compatible and incompatible matches (paper section 4.1, eqs. 1-4).
//!
//! Nodes are matches `c_i = (p_i, q_i)`; `points_source[i] = p_i`, `points_target[i] = q_i`.
//! Ranks are the site ranks of [`crate::neighbors`] (distinct positions, ties by index; matches at
//! the same position are coincident: closer than any rank, never far). Write
//! `near_C(i, j)` for "in cloud C, `j`'s point is coincident with `i`'s or `rank(i, j) < k`".
//!
//! * **Compatible** (`F+`):
//!   - authors' reading (`mutual = false`, the default): `j` is among `i`'s k nearest in *both*
//!     clouds, or `i` among `j`'s in both: `(near_S(i,j) ∧ near_T(i,j)) ∨ (near_S(j,i) ∧ near_T(j,i))`;
//!   - paper's reading (`mutual = true`, eqs. 1 ∧ 2): mutual k-NN in both clouds,
//!     `near_S(i,j) ∧ near_S(j,i) ∧ near_T(i,j) ∧ near_T(j,i)`.
//! * **Incompatible** (`F-`): close in one cloud and far in the other (eqs. 3/4):
//!   `(close_S ∧ far_T) ∨ (close_T ∧ far_S)`, where `close_C` is `near_C(i,j) ∨ near_C(j,i)` in the
//!   authors' reading and `near_C(i,j) ∧ near_C(j,i)` in the paper's, and
//!   `far_C = min(rank(i,j), rank(j,i)) > l` (never for coincident points), tested with the
//!   per-site `r_l` thresholds of [`crate::neighbors::far_thresholds`] (exact or estimated).
//!   Since `l >= k`, no pair is both compatible and incompatible.
//! * **Rigidity check** (optional, beyond the paper; [`GraphParams::rigid`]): a rank-compatible
//!   pair is compatible only if its two point distances agree, `| |p_i - p_j| - |q_i - q_j| | <=
//!   tau * max(|p_i - p_j|, |q_i - q_j|)`, as any two true matches of a rigid motion do (up to
//!   localisation noise). It is scale-free (a relative tolerance). With an absolute tolerance
//!   ([`GraphParams::rigid_distance`], in the clouds' unit) the test is
//!   `| |p_i - p_j| - |q_i - q_j| | <= eps` instead: localisation noise is a few millimetres
//!   whatever the pair's distance, so a relative bound rejects close true pairs, whose residual is
//!   a large fraction of their distance. A pair failing either gets no edge (it is close in both
//!   clouds, so it cannot be incompatible either).
//!
//! Consequences for repeated points: two matches sharing a source point are close in the source
//! cloud; they are compatible when their targets are near each other (rank < k), incompatible when
//! the targets are far apart (rank > l), and unrelated in between. A point repeated many times is
//! one site, so it occupies one slot of its neighbours' k-NN lists. And a node gets at most
//! [`MAX_INCOMPATIBLE_PER_SITE`] incompatible edges to the matches at any one site of the cloud
//! where the pair is close: m copies of a point matched to m scattered targets are mutually
//! exclusive, and they all contradict a neighbour the same way, which one or two edges say as well
//! as m. Without the cap those copies and their neighbours take the graph's largest degrees, and
//! λ from Simon's condition (`exp(2 / max degree)`) is set by the largest degree, so every other
//! match's evidence weakens. Measured (`tests/test_rmbp.py`, 60 copies of one source point among
//! 1,200 matches at ratio 1/8): inlier recall 0.45 without the cap, 0.87 with it, 0.77 with no
//! copies at all.
//!
//! **Caps.** Each node ranks its candidate edges, compatible ones by `|p_i - p_j|^2 / u_S +
//! |q_i - q_j|^2 / u_T` (u_C the mean `r_l^2` of cloud C, so that scaling one cloud changes nothing),
//! incompatible ones by the squared distance in the cloud where the pair is close, over that cloud's
//! u (ties by the other
//! node's index), and selects the first `max_compatible` / `max_incompatible`. An edge is kept when
//! *both* endpoints select it, so every degree is at most `max_compatible + max_incompatible` and the
//! result does not depend on processing order.
//!
//! **Storage.** CSR over directed edge slots: for node `i` the slots
//! `offsets[i]..offsets[i+1]` hold its neighbours (ascending), each with the kind of the edge and
//! the slot index of the opposite direction (`reverse`), 9 bytes per directed edge. Memory is
//! O(N x edges per node); the per-node candidate scan is O(Σ multiplicity of the 2(k+1) sites
//! around a node plus their reverse lists), i.e. O(k) without repeated points.

use crate::neighbors::{dist2, neighborhoods, FarMethod, FarThresholds, KnnLists, Sites};
use crate::prefetch::prefetch;
use crate::Point3;
use rayon::prelude::*;

/// Most incompatible edges from one node to the matches at one site (see the module doc).
pub const MAX_INCOMPATIBLE_PER_SITE: usize = 2;

/// Parameters of [`build_graph`], already resolved (no `None`s).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GraphParams {
    /// Neighbourhood size for "near" (rank < k), at least 1.
    pub k: usize,
    /// Rank beyond which two points are far (rank > l).
    pub l: usize,
    /// Cap on compatible edges per node.
    pub max_compatible: usize,
    /// Cap on incompatible edges per node.
    pub max_incompatible: usize,
    /// The paper's mutual reading (`true`) or the authors' code's (`false`).
    pub mutual: bool,
    /// How `r_l` is computed.
    pub far: FarMethod,
    /// Rigidity check on compatible pairs: with `Some(tau)`, a pair is compatible only if
    /// `| |p_i - p_j| - |q_i - q_j| | <= tau * max(|p_i - p_j|, |q_i - q_j|)`. `None`: ranks only
    /// (the paper).
    pub rigid: Option<f64>,
    /// Absolute rigidity check: with `Some(eps)`, a pair is compatible only if
    /// `| |p_i - p_j| - |q_i - q_j| | <= eps` (clouds' unit); takes the place of `rigid`.
    pub rigid_distance: Option<f64>,
}

/// The RMBP graph in CSR form.
#[derive(Debug, Clone, PartialEq)]
pub struct MatchGraph {
    /// Slot offsets per node (length N + 1).
    pub offsets: Vec<u32>,
    /// Neighbour of each directed slot; ascending within a node.
    pub neighbors: Vec<u32>,
    /// For slot `e` = (i, j): the slot (j, i).
    pub reverse: Vec<u32>,
    /// Whether the edge of each slot is compatible (`F+`) or incompatible (`F-`).
    pub compatible: Vec<bool>,
    /// Undirected compatible edges.
    pub num_compatible: usize,
    /// Undirected incompatible edges.
    pub num_incompatible: usize,
    /// Largest node degree.
    pub max_degree: usize,
    /// Whether the far test used exact `r_l` in both clouds.
    pub far_exact: bool,
}

impl MatchGraph {
    /// Number of nodes.
    pub fn len(&self) -> usize {
        self.offsets.len() - 1
    }

    /// Whether the graph has no nodes.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The slot range of node `i`.
    #[inline]
    pub fn slots(&self, i: usize) -> std::ops::Range<usize> {
        self.offsets[i] as usize..self.offsets[i + 1] as usize
    }

    /// The undirected edges `(i, j, compatible)` with `i < j`, sorted.
    pub fn edges(&self) -> Vec<(u32, u32, bool)> {
        let mut out = Vec::new();
        for i in 0..self.len() {
            for e in self.slots(i) {
                let j = self.neighbors[e];
                if (i as u32) < j {
                    out.push((i as u32, j, self.compatible[e]));
                }
            }
        }
        out
    }

    /// Builds the CSR form from undirected edges (each pair once, `i != j`, no duplicates).
    pub fn from_edges(n: usize, edges: &[(u32, u32, bool)]) -> MatchGraph {
        // Counting sort into CSR slots, then each row sorted (a vector per node took 70 ms of
        // the authors' preset at 38,550 matches).
        let mut offsets = vec![0u32; n + 1];
        for &(i, j, _) in edges {
            assert!(i != j && (i as usize) < n && (j as usize) < n, "bad edge ({i}, {j})");
            offsets[i as usize + 1] += 1;
            offsets[j as usize + 1] += 1;
        }
        for i in 0..n {
            offsets[i + 1] = offsets[i].checked_add(offsets[i + 1]).expect("more than 2^32 directed edges");
        }
        let mut fill = offsets.clone();
        let mut slots = vec![(0u32, false); offsets[n] as usize];
        for &(i, j, c) in edges {
            for (a, b) in [(i, j), (j, i)] {
                slots[fill[a as usize] as usize] = (b, c);
                fill[a as usize] += 1;
            }
        }
        let mut rows: Vec<&mut [(u32, bool)]> = Vec::with_capacity(n);
        let mut rest = &mut slots[..];
        for i in 0..n {
            let (row, tail) = rest.split_at_mut((offsets[i + 1] - offsets[i]) as usize);
            rows.push(row);
            rest = tail;
        }
        rows.into_par_iter().with_min_len(1024).for_each(|row| {
            row.sort_unstable();
            assert!(row.windows(2).all(|w| w[0].0 != w[1].0), "from_edges: a pair listed twice");
        });
        let (neighbors, compatible) = slots.into_iter().unzip();
        finish(offsets, neighbors, compatible, true)
    }
}

/// Reverse slots and counts.
fn finish(offsets: Vec<u32>, neighbors: Vec<u32>, compatible: Vec<bool>, far_exact: bool) -> MatchGraph {
    let n = offsets.len() - 1;
    let mut reverse = vec![0u32; neighbors.len()];
    // Per node i: for each slot (i, j), find i in j's (sorted) row. A chunk of consecutive nodes
    // owns consecutive slots, so each fills its own part of `reverse` (no vector per node).
    let mut parts: Vec<(usize, &mut [u32])> = Vec::with_capacity(n.div_ceil(NODE_CHUNK));
    let mut rest: &mut [u32] = &mut reverse;
    for a in (0..n).step_by(NODE_CHUNK) {
        let b = (a + NODE_CHUNK).min(n);
        let (head, tail) = rest.split_at_mut((offsets[b] - offsets[a]) as usize);
        parts.push((a, head));
        rest = tail;
    }
    parts.into_par_iter().for_each(|(a, out)| {
        let base = offsets[a] as usize;
        for i in a..(a + NODE_CHUNK).min(n) {
            for e in offsets[i] as usize..offsets[i + 1] as usize {
                let j = neighbors[e] as usize;
                let jr = &neighbors[offsets[j] as usize..offsets[j + 1] as usize];
                let pos = jr.binary_search(&(i as u32)).expect("graph rows must be symmetric");
                out[e - base] = offsets[j] + pos as u32;
            }
        }
    });
    let num_compatible = compatible.iter().filter(|&&c| c).count() / 2;
    let num_incompatible = (neighbors.len() / 2) - num_compatible;
    let max_degree = (0..n).map(|i| (offsets[i + 1] - offsets[i]) as usize).max().unwrap_or(0);
    MatchGraph { offsets, neighbors, reverse, compatible, num_compatible, num_incompatible, max_degree, far_exact }
}

/// One cloud's neighbourhood structure.
struct Cloud<'a> {
    /// No point repeats: site `k` is match `k` (sites are numbered by first appearance), so the
    /// site lists name the matches themselves.
    identity: bool,
    sites: &'a Sites,
    knn: KnnLists,
    far: FarThresholds,
    /// 1 / the cloud's mean finite `r_l^2`: compatible candidates are ranked by
    /// `|p_i - p_j|^2 * unit_s + |q_i - q_j|^2 * unit_t`, so that scaling one cloud (an SfM
    /// reconstruction of arbitrary scale) does not change which edges the caps keep.
    unit: f64,
}

/// 1 / the mean of the finite radii (1 when there is none: tiny clouds, where no pair is far).
fn unit_of(far: &FarThresholds) -> f64 {
    let (sum, count) = far.r2.iter().filter(|r| r.is_finite() && **r > 0.0).fold((0.0, 0usize), |(s, c), &r| (s + r, c + 1));
    if count == 0 {
        1.0
    } else {
        count as f64 / sum
    }
}

impl Cloud<'_> {
    /// `min(rank(i, j), rank(j, i)) > l`.
    #[inline]
    fn far(&self, i: usize, j: usize, d2: f64) -> bool {
        let (a, b) = (self.sites.site_of[i], self.sites.site_of[j]);
        a != b && self.far.is_far(a, b, d2) && self.far.is_far(b, a, d2)
    }

    /// Pushes every match whose site is `i`'s site, in its k-NN list or in its reverse list, as
    /// `(j << 4) | tags`: `fwd` when `near_C(i, j)` (own site or k-NN list), `back` when
    /// `near_C(j, i)` (own site or reverse list). The lists say which relation holds, so no
    /// membership test is needed later.
    fn candidates(&self, i: usize, fwd: u64, back: u64, out: &mut Vec<u64>) {
        if self.identity {
            // (Saves two scattered reads per entry.)
            out.push(((i as u64) << 4) | fwd | back);
            out.extend(self.knn.of(i as u32).iter().map(|&j| ((j as u64) << 4) | fwd));
            out.extend(self.knn.reverse_of(i as u32).iter().map(|&j| ((j as u64) << 4) | back));
            return;
        }
        let a = self.sites.site_of[i];
        out.extend(self.sites.members_of(a).iter().map(|&j| ((j as u64) << 4) | fwd | back));
        for &b in self.knn.of(a) {
            out.extend(self.sites.members_of(b).iter().map(|&j| ((j as u64) << 4) | fwd));
        }
        for &b in self.knn.reverse_of(a) {
            out.extend(self.sites.members_of(b).iter().map(|&j| ((j as u64) << 4) | back));
        }
    }
}

/// Tag bits of a candidate: near_S(i, j), near_S(j, i), near_T(i, j), near_T(j, i).
const S_IJ: u64 = 1;
const S_JI: u64 = 2;
const T_IJ: u64 = 4;
const T_JI: u64 = 8;

/// What the edge test reads of one match, in one 64-byte record: the candidates of a node are
/// scattered over the cloud (outliers' neighbours in the other cloud are anywhere), so at 500k
/// matches each separate array read was its own cache miss.
#[derive(Clone, Copy)]
#[repr(C, align(64))]
struct Record {
    source: Point3,
    target: Point3,
    /// `r_l^2` of the match's source site and target site.
    r2_source: f64,
    r2_target: f64,
}

/// Relation between two matches: `Some(true)` compatible, `Some(false)` incompatible, with the
/// selection key and (incompatible, only when `repeated`) `j`'s site in the cloud where the pair
/// is close (target sites tagged with bit 32); `None` unrelated. `records[i]` holds match `i`'s
/// points and radii, which decide the far test where the cloud's thresholds are radii only
/// ([`FarThresholds::radius_only`]); exact thresholds with their tie rule decide it otherwise.
#[inline]
#[allow(clippy::too_many_arguments)]
fn relation(
    s: &Cloud<'_>,
    t: &Cloud<'_>,
    records: &[Record],
    params: &GraphParams,
    repeated: bool,
    i: usize,
    j: usize,
    tags: u64,
) -> Option<(bool, f64, u64)> {
    let (s_ij, s_ji, t_ij, t_ji) = (tags & S_IJ != 0, tags & S_JI != 0, tags & T_IJ != 0, tags & T_JI != 0);
    let (ri, rj) = (&records[i], &records[j]);
    let ds = dist2(&ri.source, &rj.source);
    let dt = dist2(&ri.target, &rj.target);
    let (close_s, close_t, compat) = if params.mutual {
        let (cs, ct) = (s_ij && s_ji, t_ij && t_ji);
        (cs, ct, cs && ct)
    } else {
        (s_ij || s_ji, t_ij || t_ji, (s_ij && t_ij) || (s_ji && t_ji))
    };
    let compat = compat
        && match (params.rigid_distance, params.rigid) {
            (Some(eps), _) => (ds.sqrt() - dt.sqrt()).abs() <= eps,
            (None, Some(tau)) => (ds.sqrt() - dt.sqrt()).abs() <= tau * ds.max(dt).sqrt(),
            (None, None) => true,
        };
    let far_t = || if t.far.radius_only { dt > ri.r2_target && dt > rj.r2_target } else { t.far(i, j, dt) };
    let far_s = || if s.far.radius_only { ds > ri.r2_source && ds > rj.r2_source } else { s.far(i, j, ds) };
    if compat {
        Some((true, ds * s.unit + dt * t.unit, 0))
    } else if close_s && far_t() {
        Some((false, ds * s.unit, if repeated { s.sites.site_of[j] as u64 } else { 0 }))
    } else if close_t && far_s() {
        Some((false, dt * t.unit, if repeated { (1 << 32) | t.sites.site_of[j] as u64 } else { 1 << 32 }))
    } else {
        None
    }
}

/// Nodes per work item where the graph is built node by node.
const NODE_CHUNK: usize = 256;

/// Empty slot of [`merge_tags`]'s table (no candidate has all bits set: j < 2^32).
const EMPTY: u64 = u64::MAX;
/// Slots of [`merge_tags`]'s table (a power of two).
const TABLE: usize = 256;

/// One entry per distinct `j` of `cand` (entries `(j << 4) | tags`), with the tags of all its
/// entries or-ed, into `merged` (in no particular order). Short lists (the usual case: 2(k+1)
/// sites and their reverse lists) go through a small open-addressing table, which is cheaper
/// than sorting them; `table` is all [`EMPTY`] before and after, `used` is scratch. Long lists
/// (repeated points) are sorted.
fn merge_tags(cand: &mut [u64], table: &mut [u64], used: &mut Vec<u8>, merged: &mut Vec<u64>) {
    merged.clear();
    if cand.len() <= TABLE / 2 {
        for &c in cand.iter() {
            let j = c >> 4;
            let mut h = ((j as u32).wrapping_mul(0x9E37_79B1) >> 24) as usize;
            loop {
                let e = table[h];
                if e == EMPTY {
                    table[h] = c;
                    used.push(h as u8);
                    break;
                }
                if e >> 4 == j {
                    table[h] = e | (c & 15);
                    break;
                }
                h = (h + 1) & (TABLE - 1);
            }
        }
        for &h in used.iter() {
            merged.push(table[h as usize]);
            table[h as usize] = EMPTY;
        }
        used.clear();
        return;
    }
    cand.sort_unstable();
    for &c in cand.iter() {
        match merged.last_mut() {
            Some(last) if *last >> 4 == c >> 4 => *last |= c & 15,
            _ => merged.push(c),
        }
    }
}

/// Builds the graph over matches `points_source[i] <-> points_target[i]` (equal lengths, finite).
pub fn build_graph(points_source: &[Point3], points_target: &[Point3], params: &GraphParams) -> MatchGraph {
    assert_eq!(points_source.len(), points_target.len());
    let n = points_source.len();
    let prof = crate::profile::profiling();
    let t0 = std::time::Instant::now();
    let (ss, st) = rayon::join(|| Sites::new(points_source), || Sites::new(points_target));
    let t_sites = t0.elapsed();
    let make = |sites: &Sites| -> (KnnLists, FarThresholds) { neighborhoods(&sites.positions, params.k, params.l, params.far) };
    let ((knn_s, far_s), (knn_t, far_t)) = rayon::join(|| make(&ss), || make(&st));
    if crate::cancel::stop_requested() {
        // Ctrl-C: an edgeless graph of the right size, which the caller discards at its next check.
        return MatchGraph::from_edges(n, &[]);
    }
    let t_nb = t0.elapsed();
    let far_exact = far_s.exact && far_t.exact;
    let (unit_s, unit_t) = (unit_of(&far_s), unit_of(&far_t));
    let s = Cloud { identity: ss.len() == n, sites: &ss, knn: knn_s, far: far_s, unit: unit_s };
    let t = Cloud { identity: st.len() == n, sites: &st, knn: knn_t, far: far_t, unit: unit_t };
    let repeated = !(s.identity && t.identity);
    let records: Vec<Record> = (0..n)
        .into_par_iter()
        .with_min_len(4096)
        .map(|i| Record {
            source: points_source[i],
            target: points_target[i],
            r2_source: s.far.r2[ss.site_of[i] as usize],
            r2_target: t.far.r2[st.site_of[i] as usize],
        })
        .collect();

    // Pass 1: each node's selection, encoded (j << 1) | compatible, ascending.
    struct Scratch {
        cand: Vec<u64>,
        merged: Vec<u64>,
        table: Vec<u64>,
        used: Vec<u8>,
        comp: Vec<(f64, u32)>,
        inc: Vec<(f64, u32)>,
        inc_sited: Vec<(u64, f64, u32)>,
    }
    // Nodes are processed in the source kd-tree's order of their sites: consecutive nodes share
    // most of their source-side candidates, which then come from cache (at 500k matches in input
    // order, nearly every candidate was a cache miss). Each node's selection depends on nothing
    // but the node, so the order changes no result.
    let order: Vec<u32> = s.knn.order.iter().flat_map(|&a| ss.members_of(a).iter().copied()).collect();
    // Each chunk of `order` returns its nodes' selection lengths and the selections end to end
    // (a vector per node was 500k allocations and frees per round at 500k matches).
    let in_order: Vec<(Vec<u32>, Vec<u64>)> = order
        .par_chunks(NODE_CHUNK)
        .map_init(
            || Scratch {
                cand: Vec::new(),
                merged: Vec::new(),
                table: vec![EMPTY; TABLE],
                used: Vec::new(),
                comp: Vec::new(),
                inc: Vec::new(),
                inc_sited: Vec::new(),
            },
            |scr, chunk| {
                let mut lengths = Vec::with_capacity(chunk.len());
                let mut data = Vec::new();
                for &i in chunk {
                    let i = i as usize;
                    scr.cand.clear();
                    s.candidates(i, S_IJ, S_JI, &mut scr.cand);
                    t.candidates(i, T_IJ, T_JI, &mut scr.cand);
                    merge_tags(&mut scr.cand, &mut scr.table, &mut scr.used, &mut scr.merged);
                    // The target-side candidates' records are scattered over memory (an outlier's
                    // target neighbours are anywhere in input order): all of them are asked for
                    // before the first is read, so that their cache misses overlap (at 500k matches
                    // this pass took 1.27 s, 0.74 s with it).
                    for &entry in &scr.merged {
                        prefetch(&records[(entry >> 4) as usize]);
                    }
                    scr.comp.clear();
                    scr.inc.clear();
                    scr.inc_sited.clear();
                    for &entry in &scr.merged {
                        let (j, tags) = ((entry >> 4) as u32, entry & 15);
                        if j as usize == i {
                            continue;
                        }
                        match relation(&s, &t, &records, params, repeated, i, j as usize, tags) {
                            Some((true, key, _)) => scr.comp.push((key, j)),
                            Some((false, key, site)) => scr.inc_sited.push((site, key, j)),
                            None => {}
                        }
                    }
                    let by_key = |a: &(f64, u32), b: &(f64, u32)| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1));
                    let keep = |v: &mut Vec<(f64, u32)>, cap: usize| {
                        if v.len() > cap {
                            if cap > 0 {
                                v.select_nth_unstable_by(cap - 1, by_key);
                            }
                            v.truncate(cap);
                        }
                    };
                    // At most MAX_INCOMPATIBLE_PER_SITE per site (nearest, then lowest index); with
                    // one match per site (no repeated points) the cap cannot bind.
                    if repeated {
                        scr.inc_sited.sort_unstable_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)).then(a.2.cmp(&b.2)));
                    }
                    let mut run = 0;
                    for (c, &(site, key, j)) in scr.inc_sited.iter().enumerate() {
                        run = if repeated && c > 0 && scr.inc_sited[c - 1].0 == site { run + 1 } else { 0 };
                        if run < MAX_INCOMPATIBLE_PER_SITE {
                            scr.inc.push((key, j));
                        }
                    }
                    keep(&mut scr.comp, params.max_compatible);
                    keep(&mut scr.inc, params.max_incompatible);
                    let start = data.len();
                    data.extend(scr.comp.iter().map(|&(_, j)| ((j as u64) << 1) | 1));
                    data.extend(scr.inc.iter().map(|&(_, j)| (j as u64) << 1));
                    data[start..].sort_unstable();
                    lengths.push((data.len() - start) as u32);
                }
                (lengths, data)
            },
        )
        .collect();
    // The selections in match order (CSR; usize offsets: up to caps x N entries).
    let mut sel_offsets = vec![0usize; n + 1];
    for (chunk, (lengths, _)) in order.chunks(NODE_CHUNK).zip(&in_order) {
        for (&i, &len) in chunk.iter().zip(lengths) {
            sel_offsets[i as usize + 1] = len as usize;
        }
    }
    for i in 0..n {
        sel_offsets[i + 1] += sel_offsets[i];
    }
    let mut selected = vec![0u64; sel_offsets[n]];
    for (chunk, (lengths, data)) in order.chunks(NODE_CHUNK).zip(&in_order) {
        let mut from = 0usize;
        for (&i, &len) in chunk.iter().zip(lengths) {
            let (to, len) = (sel_offsets[i as usize], len as usize);
            selected[to..to + len].copy_from_slice(&data[from..from + len]);
            from += len;
        }
    }
    drop(in_order);
    let selection = |i: usize| &selected[sel_offsets[i]..sel_offsets[i + 1]];

    let t_pass1 = t0.elapsed();
    // Pass 2: keep an edge when both endpoints selected it. Chunks of consecutive nodes return
    // their rows end to end, so the CSR is their concatenation.
    let parts: Vec<(Vec<u32>, Vec<u32>, Vec<bool>)> = (0..n.div_ceil(NODE_CHUNK))
        .into_par_iter()
        .map(|c| {
            let nodes = c * NODE_CHUNK..((c + 1) * NODE_CHUNK).min(n);
            let (mut lengths, mut neighbors, mut compatible) = (Vec::with_capacity(nodes.len()), Vec::new(), Vec::new());
            for i in nodes {
                let before = neighbors.len();
                for &code in selection(i) {
                    let j = (code >> 1) as usize;
                    let back = ((i as u64) << 1) | (code & 1);
                    if selection(j).binary_search(&back).is_ok() {
                        neighbors.push(j as u32);
                        compatible.push(code & 1 == 1);
                    }
                }
                lengths.push((neighbors.len() - before) as u32);
            }
            (lengths, neighbors, compatible)
        })
        .collect();
    drop(selected);
    let total: usize = parts.iter().map(|p| p.1.len()).sum();
    assert!(u32::try_from(total).is_ok(), "more than 2^32 directed edges");
    let mut offsets = Vec::with_capacity(n + 1);
    offsets.push(0u32);
    let (mut neighbors, mut compatible) = (Vec::with_capacity(total), Vec::with_capacity(total));
    for (lengths, nb, cp) in parts {
        for len in lengths {
            offsets.push(offsets[offsets.len() - 1] + len);
        }
        neighbors.extend_from_slice(&nb);
        compatible.extend_from_slice(&cp);
    }
    let g = finish(offsets, neighbors, compatible, far_exact);
    if prof {
        let t_all = t0.elapsed();
        eprintln!(
            "  graph n={n} k={} l={}: sites {:.2} ms, tree+knn+far {:.2} ms, edges {:.2} ms (selection {:.2} ms)",
            params.k,
            params.l,
            t_sites.as_secs_f64() * 1e3,
            (t_nb - t_sites).as_secs_f64() * 1e3,
            (t_all - t_nb).as_secs_f64() * 1e3,
            (t_pass1 - t_nb).as_secs_f64() * 1e3
        );
    }
    g
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn merge_tags_matches_a_sorted_merge_on_both_paths() {
        let mut rng = crate::rng::TestRng::new(17);
        let mut table = vec![EMPTY; TABLE];
        let mut used = Vec::new();
        for trial in 0..200 {
            // Short lists (the table) and long ones (the sort), few or many distinct j.
            let len = if trial % 2 == 0 { rng.below(TABLE / 2 + 1) } else { TABLE / 2 + 1 + rng.below(200) };
            let span = 1 + rng.below(if trial % 3 == 0 { 8 } else { 1 << 20 });
            let mut cand: Vec<u64> = (0..len).map(|_| ((rng.below(span) as u64) << 4) | (1u64 << rng.below(4))).collect();
            let mut want: std::collections::BTreeMap<u64, u64> = Default::default();
            for &c in &cand {
                *want.entry(c >> 4).or_default() |= c & 15;
            }
            let mut merged = Vec::new();
            merge_tags(&mut cand, &mut table, &mut used, &mut merged);
            merged.sort_unstable();
            let want: Vec<u64> = want.into_iter().map(|(j, t)| (j << 4) | t).collect();
            assert_eq!(merged, want, "trial {trial}");
            assert!(table.iter().all(|&e| e == EMPTY) && used.is_empty());
        }
    }

    use crate::rng::TestRng as Rng;

    /// O(N^2) construction of the same definition with brute-force ranks.
    fn brute_graph(ps: &[Point3], pt: &[Point3], p: &GraphParams) -> Vec<(u32, u32, bool)> {
        let n = ps.len();
        // Site-level ranks by sorting.
        // Site ranks by sorting, and the caps' unit: 1 / mean r_l^2 (distance to the rank-l site).
        let ranks = |pts: &[Point3]| -> (Vec<u32>, Vec<Vec<usize>>, f64) {
            let sites = Sites::new(pts);
            let sn = sites.len();
            let mut rank = vec![vec![usize::MAX; sn]; sn];
            let (mut sum, mut count) = (0.0, 0usize);
            for a in 0..sn {
                let mut others: Vec<(f64, usize)> =
                    (0..sn).filter(|&b| b != a).map(|b| (dist2(&sites.positions[a], &sites.positions[b]), b)).collect();
                others.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
                for (r, &(_, b)) in others.iter().enumerate() {
                    rank[a][b] = r;
                }
                if p.l + 2 <= sn && others[p.l].0 > 0.0 {
                    sum += others[p.l].0;
                    count += 1;
                }
            }
            (sites.site_of.clone(), rank, if count == 0 { 1.0 } else { count as f64 / sum })
        };
        let (so, rs, unit_s) = ranks(ps);
        let (to, rt, unit_t) = ranks(pt);
        let near = |site: &Vec<u32>, rank: &Vec<Vec<usize>>, i: usize, j: usize| {
            let (a, b) = (site[i] as usize, site[j] as usize);
            a == b || rank[a][b] < p.k
        };
        let far = |site: &Vec<u32>, rank: &Vec<Vec<usize>>, i: usize, j: usize| {
            let (a, b) = (site[i] as usize, site[j] as usize);
            a != b && rank[a][b].min(rank[b][a]) > p.l
        };
        let mut comp: Vec<Vec<(f64, u32)>> = vec![Vec::new(); n];
        let mut inc: Vec<Vec<(f64, u32)>> = vec![Vec::new(); n];
        // Incompatible candidates by the site of j in the cloud where the pair is close.
        let mut inc_sited: Vec<std::collections::BTreeMap<(bool, u32), Vec<(f64, u32)>>> = vec![Default::default(); n];
        for i in 0..n {
            for j in 0..n {
                if i == j {
                    continue;
                }
                let (s_ij, s_ji) = (near(&so, &rs, i, j), near(&so, &rs, j, i));
                let (t_ij, t_ji) = (near(&to, &rt, i, j), near(&to, &rt, j, i));
                let (cs, ct, c) = if p.mutual {
                    (s_ij && s_ji, t_ij && t_ji, s_ij && s_ji && t_ij && t_ji)
                } else {
                    (s_ij || s_ji, t_ij || t_ji, (s_ij && t_ij) || (s_ji && t_ji))
                };
                let ds = dist2(&ps[i], &ps[j]);
                let dt = dist2(&pt[i], &pt[j]);
                if c {
                    comp[i].push((ds * unit_s + dt * unit_t, j as u32));
                } else if cs && far(&to, &rt, i, j) {
                    inc_sited[i].entry((false, so[j])).or_default().push((ds * unit_s, j as u32));
                } else if ct && far(&so, &rs, i, j) {
                    inc_sited[i].entry((true, to[j])).or_default().push((dt * unit_t, j as u32));
                }
            }
        }
        let mut sel: Vec<Vec<(u32, bool)>> = vec![Vec::new(); n];
        for i in 0..n {
            comp[i].sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            for group in inc_sited[i].values_mut() {
                group.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                inc[i].extend(group.iter().take(MAX_INCOMPATIBLE_PER_SITE));
            }
            inc[i].sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            sel[i].extend(comp[i].iter().take(p.max_compatible).map(|x| (x.1, true)));
            sel[i].extend(inc[i].iter().take(p.max_incompatible).map(|x| (x.1, false)));
        }
        let mut edges = Vec::new();
        for i in 0..n {
            for &(j, c) in &sel[i] {
                if (i as u32) < j && sel[j as usize].contains(&(i as u32, c)) {
                    edges.push((i as u32, j, c));
                }
            }
        }
        edges.sort();
        edges
    }

    fn random_matches(rng: &mut Rng, n: usize, grid: bool, dup: bool) -> (Vec<Point3>, Vec<Point3>) {
        let pt = |rng: &mut Rng| -> Point3 {
            if grid {
                [rng.below(4) as f64, rng.below(4) as f64, rng.below(3) as f64]
            } else {
                [rng.uniform(), rng.uniform(), rng.uniform()]
            }
        };
        let mut ps = Vec::new();
        let mut qs = Vec::new();
        for i in 0..n {
            // Half of the matches are "inliers" (target = shifted source), the rest random.
            let p = if dup && i > 0 && rng.below(4) == 0 { ps[rng.below(i)] } else { pt(rng) };
            let q = if rng.below(2) == 0 { [p[0] + 5.0, p[1], p[2]] } else { pt(rng) };
            ps.push(p);
            qs.push(q);
        }
        (ps, qs)
    }

    #[test]
    fn graph_matches_brute_force() {
        let mut rng = Rng(17);
        for trial in 0..40 {
            let n = 2 + rng.below(120);
            let (ps, qs) = random_matches(&mut rng, n, trial % 3 == 0, trial % 2 == 0);
            let k = 1 + rng.below(6);
            let l = (k + rng.below(40)).min(n - 1).max(k);
            for mutual in [false, true] {
                let params = GraphParams {
                    k,
                    l,
                    max_compatible: 1 + rng.below(8),
                    max_incompatible: 1 + rng.below(20),
                    mutual,
                    far: FarMethod::Exact,
                    rigid: None,
                    rigid_distance: None,
                };
                let g = build_graph(&ps, &qs, &params);
                let want = brute_graph(&ps, &qs, &params);
                assert_eq!(g.edges(), want, "trial {trial} n {n} {params:?}");
                assert!(g.far_exact);
                for e in 0..g.neighbors.len() {
                    let r = g.reverse[e] as usize;
                    assert_eq!(g.reverse[r] as usize, e);
                    assert_eq!(g.compatible[r], g.compatible[e]);
                }
            }
        }
    }

    #[test]
    fn sampled_far_with_small_cloud_is_exact() {
        let mut rng = Rng(23);
        let (ps, qs) = random_matches(&mut rng, 300, false, true);
        let exact = GraphParams { k: 5, l: 100, max_compatible: 10, max_incompatible: 50, mutual: false, far: FarMethod::Exact, rigid: None, rigid_distance: None };
        let sampled = GraphParams { far: FarMethod::Sampled { q: 16, exact_below: 1000, seed: 3 }, ..exact };
        assert_eq!(build_graph(&ps, &qs, &exact), build_graph(&ps, &qs, &sampled));
    }

    #[test]
    fn heavy_duplicates_do_not_crowd_out_neighbours() {
        // One source point repeated 50 times (different random targets) next to a line of inliers.
        let mut ps: Vec<Point3> = Vec::new();
        let mut qs: Vec<Point3> = Vec::new();
        let mut rng = Rng(5);
        for i in 0..60 {
            ps.push([i as f64 * 0.1, 0.0, 0.0]);
            qs.push([i as f64 * 0.1 + 3.0, 1.0, 0.0]);
        }
        for _ in 0..50 {
            ps.push([0.05, 0.0, 0.0]);
            qs.push([rng.uniform() * 20.0, rng.uniform() * 20.0, 0.0]);
        }
        let params = GraphParams { k: 3, l: 20, max_compatible: 10, max_incompatible: 50, mutual: false, far: FarMethod::Exact, rigid: None, rigid_distance: None };
        let g = build_graph(&ps, &qs, &params);
        assert_eq!(g.edges(), brute_graph(&ps, &qs, &params));
        // Every line match still has compatible edges to its line neighbours.
        for i in 1..59 {
            let nc = g.slots(i).filter(|&e| g.compatible[e]).count();
            assert!(nc >= 2, "match {i} has {nc} compatible edges");
        }
        assert!(g.max_degree <= 60);
    }

    #[test]
    fn caps_bound_degree() {
        let mut rng = Rng(9);
        let (ps, qs) = random_matches(&mut rng, 2000, false, true);
        let params = GraphParams { k: 5, l: 100, max_compatible: 3, max_incompatible: 4, mutual: false, far: FarMethod::Sampled { q: 16, exact_below: 0, seed: 1 }, rigid: None, rigid_distance: None };
        let g = build_graph(&ps, &qs, &params);
        assert!(g.max_degree <= 7);
        assert!(g.num_compatible > 0 && g.num_incompatible > 0);
    }
}
