//! 3-D neighbour ranks among the matched points of one cloud (paper section 4.1).
//!
//! # Ranks, sites and duplicates
//! The RMBP graph compares matches by `rank(x, y)`, the position of `y` in `x`'s distance-sorted
//! list of neighbours (paper eqs. 1-4). Putative matches may share a point (one keypoint matched
//! twice), so ranks are taken over **sites**, the distinct positions of a cloud (bit-exact
//! equality; `-0.0` equals `0.0`), not over matches:
//!
//! * `rank(a, b)` for two different sites is the 0-based position of `b` in `a`'s list of the
//!   *other* sites sorted by (squared distance, site index). Exact distance ties are therefore broken
//!   by site index, and sites are numbered in order of first appearance, so ties go to the match
//!   that comes first in the input.
//! * Matches at the same site are *coincident*: closer to each other than to anything else (rank
//!   "below 0"), never far. A point repeated 50 times is one site, so its copies cannot crowd the
//!   other points out of anyone's k-nearest list, and they do not inflate ranks either.
//!
//! # The "far" test (`min rank > l`, paper eqs. 3-4)
//! `rank(a, b) > l` holds exactly when `b` is not among the `l + 1` nearest other sites of `a`, i.e.
//! when `b` comes after `a`'s rank-`l` neighbour `z` in (distance, index) order. [`FarThresholds`]
//! stores, per site, that neighbour's squared distance `r_l(a)^2` (and `z` for the tie rule), so the
//! test is O(1) per pair. Computing it exactly needs an (l+1)-NN query per site, l = 100..500 — far
//! too slow for large N — so [`far_thresholds`] offers two methods:
//!
//! * **exact** ([`FarMethod::Exact`], or automatically when the cloud is small): (l+1)-NN per site
//!   with exact tie handling;
//! * **subsample estimate** ([`FarMethod::Sampled`]): a seeded uniform subsample of
//!   `m = round(f * S)` sites, `f = q / (l + 1)`, is put in a kd-tree, and `r_l(a)` is estimated as
//!   the distance from `a` to its `q`-th nearest *other* sampled site. If the sample were Bernoulli
//!   with rate `f`, the number of other sites inside the estimated radius, i.e. the true rank the
//!   estimate stands for, would be negative-binomial with mean `q / f = l + 1` and relative
//!   standard deviation `sqrt((1 - f) / q)` (about `1/sqrt(q)`, 25% for q = 16); sampling without
//!   replacement only makes it tighter. The test then reads "far ⇔ distance > estimated r_l"
//!   (strict). The tests check the mean and spread statistically.
//!
//!   Which sites are sampled must not depend on the input's row order, or a permutation of the
//!   matches would move beliefs (by up to 0.29 on 2,000 matches, measured for issue 10), nor on
//!   coordinates as such, or a rigid motion or (scale-free mode) a uniform scale would. So the
//!   seeded draw picks *positions in a canonical order* of the sites: by the distance to their
//!   nearest other site, then to their second nearest, then by index (the index only decides
//!   exact ties of both distances, as everywhere in ranks). Those distances and their order are
//!   unchanged by a permutation, a rigid motion and a uniform scale (up to rounding, which can
//!   only swap sites whose distances agree to about 1e-15).

use crate::prefetch::prefetch;
use crate::Point3;
use rayon::prelude::*;

/// The distinct positions of one cloud and which match sits where.
#[derive(Debug, Clone)]
pub struct Sites {
    /// Distinct positions, numbered in order of first appearance in the input.
    pub positions: Vec<Point3>,
    /// `site_of[i]`: the site of match `i`.
    pub site_of: Vec<u32>,
    /// CSR offsets into `members` (length `positions.len() + 1`).
    pub member_offsets: Vec<u32>,
    /// The matches at each site, ascending, concatenated.
    pub members: Vec<u32>,
}

impl Sites {
    /// Groups `points` by exact position. O(N log N).
    pub fn new(points: &[Point3]) -> Sites {
        let n = points.len();
        // Key: the bit patterns with -0.0 folded into 0.0 (x + 0.0 does that), so equal positions
        // (as `==` sees them) get equal keys. NaN is rejected before this is called.
        let key = |p: &Point3| [(p[0] + 0.0).to_bits(), (p[1] + 0.0).to_bits(), (p[2] + 0.0).to_bits()];
        if !has_repeats(points, key) {
            // Every point its own site, numbered as the input (what the grouping below gives
            // then), without the sort.
            let ids: Vec<u32> = (0..n as u32).collect();
            return Sites { positions: points.to_vec(), site_of: ids.clone(), member_offsets: (0..=n as u32).collect(), members: ids };
        }
        // Keys computed once; (key, index) pairs are distinct, so an unstable sort gives the
        // same order as a stable sort by key: each group's first member is its smallest index.
        let mut keyed: Vec<([u64; 3], u32)> = points.iter().enumerate().map(|(i, p)| (key(p), i as u32)).collect();
        keyed.par_sort_unstable();
        let order: Vec<u32> = keyed.iter().map(|&(_, i)| i).collect();
        // Group starts; each group is one site, first named by its smallest member.
        let mut groups: Vec<(u32, u32)> = Vec::new(); // (start in `order`, first member)
        for (pos, &(k, i)) in keyed.iter().enumerate() {
            if pos == 0 || keyed[pos - 1].0 != k {
                groups.push((pos as u32, i));
            }
        }
        let mut by_first: Vec<usize> = (0..groups.len()).collect();
        by_first.sort_unstable_by_key(|&g| groups[g].1);
        let mut site_of = vec![0u32; n];
        let mut positions = Vec::with_capacity(groups.len());
        let mut member_offsets = Vec::with_capacity(groups.len() + 1);
        let mut members = Vec::with_capacity(n);
        member_offsets.push(0u32);
        for (site, &g) in by_first.iter().enumerate() {
            let start = groups[g].0 as usize;
            let end = if g + 1 < groups.len() { groups[g + 1].0 as usize } else { n };
            positions.push(points[groups[g].1 as usize]);
            for &i in &order[start..end] {
                site_of[i as usize] = site as u32;
                members.push(i);
            }
            member_offsets.push(members.len() as u32);
        }
        Sites { positions, site_of, member_offsets, members }
    }

    /// Number of distinct positions.
    pub fn len(&self) -> usize {
        self.positions.len()
    }

    /// Whether there are no sites.
    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    /// The matches at site `s`, ascending.
    pub fn members_of(&self, s: u32) -> &[u32] {
        &self.members[self.member_offsets[s as usize] as usize..self.member_offsets[s as usize + 1] as usize]
    }
}

/// Whether two of `points` have equal `key`s: one pass over an open-addressing table of indices
/// (the site grouping of a 500k-point cloud went from about 0.2 s to 0.03 s without the sort).
fn has_repeats(points: &[Point3], key: impl Fn(&Point3) -> [u64; 3]) -> bool {
    let slots = (2 * points.len()).next_power_of_two().max(2);
    let shift = 64 - slots.trailing_zeros();
    let mut table = vec![u32::MAX; slots];
    for (i, p) in points.iter().enumerate() {
        let k = key(p);
        let h = (k[0].wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ k[1].rotate_left(21).wrapping_mul(0xC2B2_AE3D_27D4_EB4F) ^ k[2].rotate_left(42))
            .wrapping_mul(0x1656_67B1_9E37_79F9);
        let mut slot = (h >> shift) as usize;
        loop {
            let at = table[slot];
            if at == u32::MAX {
                table[slot] = i as u32;
                break;
            }
            if key(&points[at as usize]) == k {
                return true;
            }
            slot = (slot + 1) & (slots - 1);
        }
    }
    false
}

/// Squared Euclidean distance, summed in x, y, z order (the kd-tree sums in the same order).
#[inline]
pub fn dist2(a: &Point3, b: &Point3) -> f64 {
    let dx = a[0] - b[0];
    let dy = a[1] - b[1];
    let dz = a[2] - b[2];
    dx * dx + dy * dy + dz * dz
}

/// Leaf size of [`SiteTree`] (at most 32: a leaf scan keeps its lanes in a `u32` mask). 24 was
/// the fastest of 12, 16, 24 and 32 on the stress matches of `benches/bench_rmbp.py`.
const LEAF: usize = 24;
const _: () = assert!(LEAF <= 32);

/// One kd-tree node: a leaf (`left == u32::MAX`) over `pts[lo..hi]`, or a split (its plane in
/// [`Cut`]) with children `left` (coordinates <= split) and `right` (coordinates >= split).
#[derive(Debug, Clone, Copy)]
#[repr(C, align(64))]
struct Node {
    bmin: [f64; 3],
    bmax: [f64; 3],
    lo: u32,
    hi: u32,
    left: u32,
    right: u32,
}

/// A split node's plane (`SiteTree::cuts`), kept apart from [`Node`] so that a node is one cache
/// line: searches of the tree's own points read boxes, not planes.
#[derive(Debug, Clone, Copy, Default)]
struct Cut {
    split: f64,
    dim: u8,
}

/// One leaf's coordinates by axis, lanes past the leaf's points holding copies of its last one, so
/// that a scan can always read `LEAF` lanes (branch-free distance loop). A leaf's points are then
/// nine whole cache lines in a row, not three runs in three arrays, and a node one line: `rmbp`
/// on 5k stress matches took 0.955-0.968 of the time in alternating A/B runs (no change at 500k).
/// Same lists, bit for bit.
#[derive(Debug, Clone, Copy)]
#[repr(C, align(64))]
struct Block {
    x: [f64; LEAF],
    y: [f64; LEAF],
    z: [f64; LEAF],
}

/// A kd-tree over a set of distinct positions, answering "the m nearest *other* positions, in
/// (squared distance, index) order" exactly, ties included.
///
/// A small purpose-built tree (splits on the widest axis near the median, leaves of `LEAF`
/// points stored contiguously): unlike a general-purpose kd-tree it orders candidates by (distance, index)
/// while searching, so exact distance ties are broken by index without a second query, and it
/// answers a query into a caller-owned buffer without allocating. A query first scans the leaf
/// it falls in, then climbs towards the root and, at each ancestor, visits the other child's
/// nodes whose bounding box is not farther than the current m-th candidate (`<=`, so tied points
/// are still seen), nearer child first.
pub struct SiteTree<'a> {
    positions: &'a [Point3],
    /// Points in tree (leaf) order.
    pts: Vec<Point3>,
    /// `ids[t]`: the index (into `positions`) of `pts[t]`.
    ids: Vec<u32>,
    /// `blocks[t / LEAF]`: the coordinates of the leaf starting at tree position `t` (every leaf
    /// starts at a multiple of `LEAF`).
    blocks: Vec<Block>,
    nodes: Vec<Node>,
    /// `cuts[node]`: a split node's plane.
    cuts: Vec<Cut>,
    /// `parent[node]` (`u32::MAX` for the root).
    parent: Vec<u32>,
    /// `leaf_of[t]`: the leaf holding tree position `t`.
    leaf_of: Vec<u32>,
}

impl<'a> SiteTree<'a> {
    /// Builds the tree. `positions` must be finite; they should be distinct (as [`Sites`] makes
    /// them), though repeats only cost time.
    pub fn new(positions: &'a [Point3]) -> SiteTree<'a> {
        let n = positions.len();
        // The build partitions (point, id) pairs in place: contiguous moves, not lookups of
        // positions by id (at 500k those were cache misses).
        let mut work: Vec<(Point3, u32)> = positions.iter().zip(0u32..).map(|(&p, i)| (p, i)).collect();
        let mut nodes = Vec::with_capacity(2 * n / LEAF + 2);
        let mut cuts = Vec::with_capacity(2 * n / LEAF + 2);
        if n > 0 {
            build(&mut work, 0, &mut nodes, &mut cuts);
        }
        let (pts, ids): (Vec<Point3>, Vec<u32>) = work.into_iter().unzip();
        let blocks = pts
            .chunks(LEAF)
            .map(|chunk| {
                let lane = |l: usize, d: usize| chunk[l.min(chunk.len() - 1)][d];
                Block { x: std::array::from_fn(|l| lane(l, 0)), y: std::array::from_fn(|l| lane(l, 1)), z: std::array::from_fn(|l| lane(l, 2)) }
            })
            .collect();
        let mut parent = vec![u32::MAX; nodes.len()];
        let mut leaf_of = vec![0u32; n];
        for (node, nd) in nodes.iter().enumerate() {
            if nd.left == u32::MAX {
                leaf_of[nd.lo as usize..nd.hi as usize].fill(node as u32);
            } else {
                parent[nd.left as usize] = node as u32;
                parent[nd.right as usize] = node as u32;
            }
        }
        SiteTree { positions, pts, ids, blocks, nodes, cuts, parent, leaf_of }
    }

    /// Number of positions in the tree.
    pub fn len(&self) -> usize {
        self.positions.len()
    }

    /// Whether the tree is empty.
    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    /// The `m` nearest positions to `query` other than index `exclude` (pass `u32::MAX` to exclude
    /// nothing), as (squared distance, index), sorted by that pair. Fewer when the tree is smaller.
    pub fn nearest_other(&self, query: &Point3, exclude: u32, m: usize, out: &mut Vec<(f64, u32)>) {
        let mut keys = Vec::with_capacity(m);
        self.nearest_keys(query, exclude, m, &mut keys);
        out.clear();
        out.extend(keys.iter().map(|&k| unkey(k)));
    }

    /// [`SiteTree::nearest_other`] with the answer as [`key`]s (one integer per (d2, index)
    /// pair, compared in one instruction pair while searching).
    pub(crate) fn nearest_keys(&self, query: &Point3, exclude: u32, m: usize, out: &mut Vec<u128>) {
        out.clear();
        if m == 0 || self.nodes.is_empty() {
            return;
        }
        self.climb(self.leaf_at(query), query, exclude, &mut Sorted { best: out, m });
    }

    /// The leaf `query` falls in, where a search starts (a tight first radius).
    fn leaf_at(&self, query: &Point3) -> usize {
        let mut node = 0usize;
        while self.nodes[node].left != u32::MAX {
            let (nd, cut) = (&self.nodes[node], &self.cuts[node]);
            node = if query[cut.dim as usize] < cut.split { nd.left } else { nd.right } as usize;
        }
        node
    }

    /// The `m` nearest positions to `query` other than index `exclude`, as [`key`]s in no
    /// particular order: the same set as [`SiteTree::nearest_keys`], for large `m` (an l-list
    /// of l = 100..500), where keeping the list sorted while searching costs O(m) per
    /// insertion; for all of a tree's own points at once, [`SiteTree::map_nearest_unsorted`]
    /// is faster. Candidates go into a buffer that is cut back to the best `m` by one selection
    /// whenever it holds `2 m` (amortised O(1) per candidate); until the first cut nothing is
    /// pruned, and after it the bound is the m-th key of the last cut (never below the true one).
    pub fn nearest_keys_unsorted(&self, query: &Point3, exclude: u32, m: usize, out: &mut Vec<u128>) {
        out.clear();
        if m == 0 || self.nodes.is_empty() {
            return;
        }
        let mut lazy = Lazy { buf: out, m, bound: u128::MAX };
        self.climb(self.leaf_at(query), query, exclude, &mut lazy);
        lazy.cut();
    }

    /// For every tree point, its `m` nearest other points as [`key`]s in no particular order
    /// (the answer of [`SiteTree::nearest_keys_unsorted`]), handed to `f(index, keys)`; the
    /// results in index order. Points go in tree order, and each search starts from a bound
    /// instead of none: the previous point `p`'s m-th distance `r_p` plus `|p - q|` (triangle
    /// inequality: `p` and its m nearest lie within it of `q`, so at least m others of `q` do).
    /// Unbounded, a large-m search collects and cuts every candidate of whole subtrees until its
    /// buffer first fills; with the bound it scans little more than the ball. Same sets exactly:
    /// the bound is inflated far beyond rounding error, and a search that still finds fewer than
    /// m runs again unbounded.
    pub fn map_nearest_unsorted<T: Send>(&self, m: usize, f: impl Fn(u32, &mut Vec<u128>) -> T + Sync) -> Vec<T> {
        let n = self.pts.len();
        let want = m.min(n.saturating_sub(1));
        let mut done: Vec<(u32, T)> = (0..n)
            .into_par_iter()
            .step_by(MAP_CHUNK)
            .flat_map_iter(|start| {
                let mut keys = Vec::with_capacity(2 * m);
                let mut previous: Option<(Point3, f64)> = None;
                let mut out = Vec::with_capacity(MAP_CHUNK);
                for t in start..(start + MAP_CHUNK).min(n) {
                    let (q, id) = (&self.pts[t], self.ids[t]);
                    keys.clear();
                    if want > 0 {
                        let bound = previous.map_or(u128::MAX, |(p, r)| {
                            let reach = dist2(&p, q).sqrt() + r;
                            key(reach * reach * (1.0 + 1e-9) + f64::MIN_POSITIVE, u32::MAX)
                        });
                        let mut lazy = Lazy { buf: &mut keys, m: want, bound };
                        self.climb(self.leaf_of[t] as usize, q, id, &mut lazy);
                        lazy.cut();
                        if keys.len() < want {
                            let mut lazy = Lazy { buf: &mut keys, m: want, bound: u128::MAX };
                            lazy.buf.clear();
                            self.climb(self.leaf_of[t] as usize, q, id, &mut lazy);
                            lazy.cut();
                        }
                        let last = keys.iter().copied().max().unwrap_or(0);
                        previous = Some((*q, unkey(last).0.sqrt()));
                    }
                    out.push((id, f(id, &mut keys)));
                }
                out
            })
            .collect();
        done.sort_unstable_by_key(|&(id, _)| id);
        done.into_iter().map(|(_, value)| value).collect()
    }

    /// Tree position of every index: `position_of_ids()[i]` holds `i`'s point (for
    /// [`SiteTree::count_below`]).
    pub(crate) fn position_of_ids(&self) -> Vec<u32> {
        let mut position = vec![0u32; self.ids.len()];
        for (t, &id) in self.ids.iter().enumerate() {
            position[id as usize] = t as u32;
        }
        position
    }

    /// How many points other than the one at tree position `exclude_t` have a [`key`] (squared
    /// distance to `query`, index) below `bound`, counted up to `limit` (the count stops there).
    /// `j` is among `i`'s `m` nearest others exactly when fewer than `m` others are below `j`'s
    /// key, which this answers without listing the m: a subtree whose box lies wholly closer
    /// than the bound counts whole, one wholly farther is skipped, and only leaves across the
    /// bound's sphere are scanned; a far `j` reaches `limit` after a few subtrees.
    pub(crate) fn count_below(&self, query: &Point3, exclude_t: usize, bound: u128, limit: usize) -> usize {
        if self.nodes.is_empty() || limit == 0 {
            return 0;
        }
        let d_bound = unkey(bound).0;
        let leaf = self.leaf_at(query);
        let mut count = 0;
        self.count_node(leaf, query, exclude_t, bound, d_bound, limit, &mut count);
        let mut node = leaf;
        while count < limit && self.parent[node] != u32::MAX {
            let up = &self.nodes[self.parent[node] as usize];
            let other = if up.left as usize == node { up.right } else { up.left } as usize;
            self.count_node(other, query, exclude_t, bound, d_bound, limit, &mut count);
            node = self.parent[node] as usize;
        }
        count.min(limit)
    }

    #[allow(clippy::too_many_arguments)]
    fn count_node(&self, node: usize, q: &Point3, exclude_t: usize, bound: u128, d_bound: f64, limit: usize, count: &mut usize) {
        if *count >= limit || self.box_dist2(node, q) > d_bound {
            return;
        }
        let nd = &self.nodes[node];
        let (lo, hi) = (nd.lo as usize, nd.hi as usize);
        // Rounding is monotone, so no point's computed distance exceeds its box's computed
        // farthest distance: a box wholly below the bound's distance holds only points below it.
        if self.box_far_dist2(node, q) < d_bound {
            *count += hi - lo - (lo..hi).contains(&exclude_t) as usize;
            return;
        }
        if nd.left == u32::MAX {
            let (xs, ys, zs) = self.leaf_axes(lo);
            let mut c = 0;
            for l in 0..hi - lo {
                let (dx, dy, dz) = (q[0] - xs[l], q[1] - ys[l], q[2] - zs[l]);
                let below = key(dx * dx + dy * dy + dz * dz, self.ids[lo + l]) < bound;
                c += (below && lo + l != exclude_t) as usize;
            }
            *count += c;
            return;
        }
        let (a, b) = (nd.left as usize, nd.right as usize);
        let (first, second) = if self.box_dist2(a, q) <= self.box_dist2(b, q) { (a, b) } else { (b, a) };
        self.count_node(first, q, exclude_t, bound, d_bound, limit, count);
        self.count_node(second, q, exclude_t, bound, d_bound, limit, count);
    }

    /// Squared distance from `q` to the farthest corner of node's bounding box.
    #[inline]
    fn box_far_dist2(&self, node: usize, q: &Point3) -> f64 {
        let nd = &self.nodes[node];
        let mut d2 = 0.0;
        for d in 0..3 {
            let e = (q[d] - nd.bmin[d]).abs().max((nd.bmax[d] - q[d]).abs());
            d2 += e * e;
        }
        d2
    }

    /// [`SiteTree::nearest_keys`] for the tree's own point at tree position `t`, excluding it
    /// (its leaf is known: no descent).
    fn nearest_keys_of(&self, t: usize, m: usize, out: &mut Vec<u128>) {
        out.clear();
        if m > 0 {
            self.climb(self.leaf_of[t] as usize, &self.pts[t], self.ids[t], &mut Sorted { best: out, m });
        }
    }

    /// Scans `leaf`, then climbs to the root, searching each ancestor's other child: every node
    /// off that path is in one of those subtrees, and the nearest ones come first.
    fn climb<C: Candidates>(&self, leaf: usize, q: &Point3, exclude: u32, out: &mut C) {
        out.start(self, leaf, q, exclude);
        let mut node = leaf;
        while self.parent[node] != u32::MAX {
            let up = &self.nodes[self.parent[node] as usize];
            let other = if up.left as usize == node { up.right } else { up.left } as usize;
            // `<=`: a box exactly as far as the current m-th candidate may hold a tie with a
            // smaller index.
            if self.box_dist2(other, q) <= out.worst_d2() {
                self.search(other, q, exclude, out);
            }
            node = self.parent[node] as usize;
        }
    }

    /// [`SiteTree::scan_leaf`] into an empty list: every lane enters, so the lanes' keys are
    /// selected and sorted at once instead of inserted one by one (the insertions' shifting is
    /// the hottest part of the leaf scans; this took 2-4% off `rmbp` on 5k stress matches). Same
    /// list, exactly. (The leaf and its sibling in one batch saved nothing: the sibling is often
    /// pruned; merging each later leaf's candidates in one pass was slower than inserting them.)
    fn scan_first_leaf(&self, node: usize, q: &Point3, exclude: u32, m: usize, best: &mut Vec<u128>) {
        debug_assert!(best.is_empty());
        let nd = &self.nodes[node];
        let (lo, len) = (nd.lo as usize, (nd.hi - nd.lo) as usize);
        let (xs, ys, zs) = self.leaf_axes(lo);
        let mut keys = [0u128; LEAF];
        let mut count = 0;
        for l in 0..len {
            let (dx, dy, dz) = (q[0] - xs[l], q[1] - ys[l], q[2] - zs[l]);
            let id = self.ids[lo + l];
            // Written always, counted only when not excluded (the next lane overwrites it).
            keys[count] = key(dx * dx + dy * dy + dz * dz, id);
            count += (id != exclude) as usize;
        }
        let keys = &mut keys[..count];
        if count > m {
            keys.select_nth_unstable(m - 1);
        }
        let kept = &mut keys[..count.min(m)];
        kept.sort_unstable();
        best.extend_from_slice(kept);
    }

    #[inline]
    fn scan_leaf<C: Candidates>(&self, node: usize, q: &Point3, exclude: u32, best: &mut C) {
        let nd = &self.nodes[node];
        let (lo, len) = (nd.lo as usize, (nd.hi - nd.lo) as usize);
        // All LEAF lanes at once (the padding makes that safe), in dist2's x, y, z order so the
        // values are bit-identical; then only the leaf's own lanes are offered.
        let (xs, ys, zs) = self.leaf_axes(lo);
        let mut d2 = [0f64; LEAF];
        for l in 0..LEAF {
            let (dx, dy, dz) = (q[0] - xs[l], q[1] - ys[l], q[2] - zs[l]);
            d2[l] = dx * dx + dy * dy + dz * dz;
        }
        let worst = best.worst_d2();
        // The lanes that can enter the list, as a bit mask (branch-free); offer() rejects the ones
        // that a closer point offered before them has pushed out.
        let mut mask = 0u32;
        for (l, &d) in d2.iter().enumerate().take(len) {
            mask |= ((d <= worst) as u32) << l;
        }
        while mask != 0 {
            let l = mask.trailing_zeros() as usize;
            mask &= mask - 1;
            let id = self.ids[lo + l];
            if id != exclude {
                best.offer(key(d2[l], id));
            }
        }
    }

    /// The `LEAF` lanes of x, y and z of the leaf starting at tree position `lo`.
    #[inline]
    fn leaf_axes(&self, lo: usize) -> (&[f64; LEAF], &[f64; LEAF], &[f64; LEAF]) {
        debug_assert_eq!(lo % LEAF, 0);
        let block = &self.blocks[lo / LEAF];
        (&block.x, &block.y, &block.z)
    }

    /// Squared distance from `q` to node's bounding box.
    #[inline]
    fn box_dist2(&self, node: usize, q: &Point3) -> f64 {
        let nd = &self.nodes[node];
        let mut d2 = 0.0;
        for d in 0..3 {
            let e = (nd.bmin[d] - q[d]).max(q[d] - nd.bmax[d]).max(0.0);
            d2 += e * e;
        }
        d2
    }

    fn search<C: Candidates>(&self, node: usize, q: &Point3, exclude: u32, best: &mut C) {
        let nd = &self.nodes[node];
        if nd.left == u32::MAX {
            self.scan_leaf(node, q, exclude, best);
            return;
        }
        let (a, b) = (nd.left as usize, nd.right as usize);
        let (da, db) = (self.box_dist2(a, q), self.box_dist2(b, q));
        let (first, d1, second, d2) = if da <= db { (a, da, b, db) } else { (b, db, a, da) };
        // `<=`: a box exactly as far as the current m-th candidate may hold a tie with a
        // smaller index.
        if d1 <= best.worst_d2() {
            self.search(first, q, exclude, best);
        }
        if d2 <= best.worst_d2() {
            self.search(second, q, exclude, best);
        }
    }
}

/// The candidate list a search fills: the bound a point must not exceed to enter, and entry.
trait Candidates {
    /// Squared distance beyond which nothing can enter (`+inf` while the list is not full).
    fn worst_d2(&self) -> f64;
    /// Offers one candidate.
    fn offer(&mut self, k: u128);
    /// The first leaf of a search.
    fn start(&mut self, tree: &SiteTree<'_>, leaf: usize, q: &Point3, exclude: u32);
}

/// The ascending list of at most `m` keys ([`SiteTree::nearest_keys`]).
struct Sorted<'b> {
    best: &'b mut Vec<u128>,
    m: usize,
}

impl Candidates for Sorted<'_> {
    #[inline]
    fn worst_d2(&self) -> f64 {
        if self.best.len() < self.m {
            f64::INFINITY
        } else {
            unkey(self.best[self.m - 1]).0
        }
    }

    #[inline]
    fn offer(&mut self, k: u128) {
        offer(self.best, self.m, k)
    }

    #[inline]
    fn start(&mut self, tree: &SiteTree<'_>, leaf: usize, q: &Point3, exclude: u32) {
        tree.scan_first_leaf(leaf, q, exclude, self.m, self.best);
    }
}

/// Tree positions per task of [`SiteTree::map_nearest_unsorted`] (each chunk's first search is
/// unbounded).
const MAP_CHUNK: usize = 256;

/// The unsorted buffer of [`SiteTree::nearest_keys_unsorted`].
struct Lazy<'b> {
    buf: &'b mut Vec<u128>,
    m: usize,
    /// The m-th key at the last cut (`u128::MAX` before the first).
    bound: u128,
}

impl Lazy<'_> {
    /// Keeps the best `m` of the buffer and takes the bound from them.
    fn cut(&mut self) {
        if self.buf.len() > self.m {
            self.buf.select_nth_unstable(self.m - 1);
            self.buf.truncate(self.m);
            self.bound = self.buf[self.m - 1];
        }
    }
}

impl Candidates for Lazy<'_> {
    #[inline]
    fn worst_d2(&self) -> f64 {
        if self.bound == u128::MAX {
            f64::INFINITY
        } else {
            unkey(self.bound).0
        }
    }

    #[inline]
    fn offer(&mut self, k: u128) {
        if k < self.bound {
            self.buf.push(k);
            if self.buf.len() >= 2 * self.m {
                self.cut();
            }
        }
    }

    #[inline]
    fn start(&mut self, tree: &SiteTree<'_>, leaf: usize, q: &Point3, exclude: u32) {
        tree.scan_leaf(leaf, q, exclude, self);
    }
}

/// `(d2, id)` as one integer ordered like the pair (`d2 >= 0`, whose bits order like its value).
#[inline]
pub(crate) fn key(d2: f64, id: u32) -> u128 {
    ((d2.to_bits() as u128) << 32) | id as u128
}

/// The pair back from [`key`].
#[inline]
fn unkey(k: u128) -> (f64, u32) {
    (f64::from_bits((k >> 32) as u64), k as u32)
}

/// Inserts `k` into the ascending list `best` of at most `m` keys.
#[inline]
fn offer(best: &mut Vec<u128>, m: usize, k: u128) {
    if best.len() == m {
        if k >= best[m - 1] {
            return;
        }
        best.pop();
    }
    let mut pos = best.len();
    best.push(k);
    while pos > 0 && k < best[pos - 1] {
        best[pos] = best[pos - 1];
        pos -= 1;
    }
    best[pos] = k;
}

/// Builds the subtree over `work` (a window of the full (point, id) array starting at `base`);
/// returns its node index.
fn build(work: &mut [(Point3, u32)], base: usize, nodes: &mut Vec<Node>, cuts: &mut Vec<Cut>) -> u32 {
    let me = nodes.len() as u32;
    let n = work.len();
    // Bounding box.
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for (p, _) in work.iter() {
        for d in 0..3 {
            lo[d] = lo[d].min(p[d]);
            hi[d] = hi[d].max(p[d]);
        }
    }
    nodes.push(Node { bmin: lo, bmax: hi, lo: base as u32, hi: (base + n) as u32, left: u32::MAX, right: u32::MAX });
    cuts.push(Cut::default());
    if n <= LEAF {
        return me;
    }
    // Split the widest axis near the median, at a multiple of LEAF: leaves come out full (a
    // median split would stop at LEAF/2..LEAF points, scanning padding lanes and visiting more
    // nodes), and every leaf starts at a multiple of LEAF (`SiteTree::blocks`). For n > LEAF,
    // mid < n: below 2 LEAF it is LEAF, above it at most n/2 + LEAF - 1.
    let dim = (0..3).max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b]))).unwrap();
    let mid = (n / 2).div_ceil(LEAF) * LEAF;
    debug_assert!(mid < n && base % LEAF == 0);
    work.select_nth_unstable_by(mid, |a, b| a.0[dim].total_cmp(&b.0[dim]));
    let split = work[mid].0[dim];
    let (l, r) = work.split_at_mut(mid);
    let left = build(l, base, nodes, cuts);
    let right = build(r, base + mid, nodes, cuts);
    let nd = &mut nodes[me as usize];
    nd.left = left;
    nd.right = right;
    cuts[me as usize] = Cut { split, dim: dim as u8 };
    me
}

/// The k nearest other sites of every site, fixed stride.
#[derive(Debug, Clone)]
pub struct KnnLists {
    /// Entries per site: `min(k, S - 1)`.
    pub stride: usize,
    /// `neighbors[s * stride .. (s + 1) * stride]`: site `s`'s nearest other sites, by rank.
    pub neighbors: Vec<u32>,
    /// Every site once, in the kd-tree's leaf order: a spatially coherent order in which to visit
    /// sites (neighbouring sites come close together).
    pub order: Vec<u32>,
    /// `position[s]`: where site `s` is in `order`.
    position: Vec<u32>,
    /// Reverse lists, CSR over positions in `order` (so that building them writes near where it
    /// reads): offsets.
    reverse_offsets: Vec<u32>,
    /// Reverse lists (CSR data): for each position, the sites that have that site in their list,
    /// in `order`.
    reverse: Vec<u32>,
}

impl KnnLists {
    /// Site `s`'s k nearest other sites, nearest first (ties by index).
    #[inline]
    pub fn of(&self, s: u32) -> &[u32] {
        &self.neighbors[s as usize * self.stride..(s as usize + 1) * self.stride]
    }

    /// The sites that have `s` among their k nearest (in [`KnnLists::order`]).
    #[inline]
    pub fn reverse_of(&self, s: u32) -> &[u32] {
        let t = self.position[s as usize] as usize;
        &self.reverse[self.reverse_offsets[t] as usize..self.reverse_offsets[t + 1] as usize]
    }

    /// Whether `rank(a, b) < k`.
    #[inline]
    pub fn contains(&self, a: u32, b: u32) -> bool {
        self.of(a).contains(&b)
    }
}

/// The k nearest other sites of every site (ranks 0..k), exact with ties broken by index.
///
/// Queries run in tree order (neighbouring queries touch the same leaves); the rows are then
/// scattered to site order, and the reverse lists are built in tree order too: a site's
/// neighbours sit near it in tree order, so the counting sort's writes stay local (at 500k sites,
/// building them in site order cost as much as a third of the queries, in cache misses).
pub fn knn_lists(tree: &SiteTree<'_>, k: usize) -> KnnLists {
    let s = tree.len();
    let m = k.min(s.saturating_sub(1));
    let mut by_tree = vec![0u32; s * m];
    if m > 0 {
        by_tree.par_chunks_mut(m).enumerate().with_min_len(64).for_each_init(Vec::new, |buf, (t, row)| {
            tree.nearest_keys_of(t, m, buf);
            for (slot, &key) in row.iter_mut().zip(buf.iter()) {
                *slot = key as u32;
            }
        });
    }
    let position = tree.position_of_ids();
    let mut neighbors = vec![0u32; s * m];
    if m > 0 {
        neighbors.par_chunks_mut(m).enumerate().with_min_len(256).for_each(|(a, row)| {
            let t = position[a] as usize;
            row.copy_from_slice(&by_tree[t * m..(t + 1) * m]);
        });
    }
    // Reverse lists by counting sort over tree positions.
    let mut reverse_offsets = vec![0u32; s + 1];
    for &b in &by_tree {
        reverse_offsets[position[b as usize] as usize + 1] += 1;
    }
    for t in 0..s {
        reverse_offsets[t + 1] += reverse_offsets[t];
    }
    let mut fill = reverse_offsets.clone();
    let mut reverse = vec![0u32; by_tree.len()];
    for (t, &a) in tree.ids.iter().enumerate() {
        for &b in &by_tree[t * m..(t + 1) * m] {
            let p = position[b as usize] as usize;
            reverse[fill[p] as usize] = a;
            fill[p] += 1;
        }
    }
    KnnLists { stride: m, neighbors, order: tree.ids.clone(), position, reverse_offsets, reverse }
}

/// Sites of [`far_thresholds_near`] borrow the estimate of a querying (not only a sampled)
/// neighbour only where more than this many of them would otherwise query the sample, expected
/// `S (1 - q / (l + 1))^k`: 320 at 5k matches (l = 100, q = k = 16), 300,000 at 500k (l = 500).
/// Below it the far step takes a few milliseconds, each such site's own query is the better
/// estimate, and the estimate is the one of the engine before borrowing, bit for bit. Prompted by
/// the generated-scene test `test_keeps_true_matches_on_generated_scene` (2,400 matches), whose
/// inlier recall fell from 0.807 to 0.753 when every round borrowed.
const BORROW_ABOVE_QUERIES: f64 = 10_000.0;

/// How [`far_thresholds`] computes `r_l`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FarMethod {
    /// Exact (l+1)-NN per site.
    Exact,
    /// Estimate from a seeded subsample: `q` is the sample rank used (the subsample fraction is
    /// `q / (l + 1)`); exact whenever `q >= l + 1` or the cloud has at most `exact_below` sites.
    Sampled {
        /// The sample rank `q` (relative spread of the estimated rank is about `1/sqrt(q)`).
        q: usize,
        /// Clouds with at most this many sites are done exactly.
        exact_below: usize,
        /// Seed of the subsample.
        seed: u64,
    },
}

/// Per-site thresholds for `rank(a, b) > l`.
#[derive(Debug, Clone)]
pub struct FarThresholds {
    /// Squared distance of the rank-`l` neighbour (`+inf` when no site has rank > l).
    pub r2: Vec<f64>,
    /// Index of the rank-`l` neighbour (exact mode) for the tie rule; `u32::MAX` when estimated.
    pub tie: Vec<u32>,
    /// Whether the thresholds are exact.
    pub exact: bool,
    /// Whether `tie` is all `u32::MAX` (estimated thresholds, or nothing is ever far): then
    /// `rank(a, b) > l` and `rank(b, a) > l` together read `d2 > r2[a] && d2 > r2[b]`, which
    /// needs neither site index (coincident points have `d2 = 0`, never above a radius).
    pub radius_only: bool,
}

impl FarThresholds {
    /// Whether `rank(a, b) > l`, given `d2 = dist2(a, b)` and `a != b`.
    #[inline]
    pub fn is_far(&self, a: u32, b: u32, d2: f64) -> bool {
        let r2 = self.r2[a as usize];
        d2 > r2 || (d2 == r2 && b > self.tie[a as usize])
    }
}

use crate::rng::splitmix64;

/// `r_l` for every site of `tree` (see the module doc for what exactly is computed).
pub fn far_thresholds(tree: &SiteTree<'_>, l: usize, method: FarMethod) -> FarThresholds {
    far_thresholds_near(tree, l, method, None)
}

/// [`far_thresholds`], where an estimated site with a sampled site among its `knn` lists takes
/// the estimate of the nearest such: `r_l` is 1-Lipschitz (moving a point by `d` moves its
/// rank-`l` distance by at most `d`), and that neighbour is within the k-NN distance, a small
/// fraction of `r_l`. At l = 100 (up to 5k matches) nearly every site has one (6% of them do
/// not, for q = 16 and k = 16), and those query the sample; at l = 500, only 40% of them do. Where
/// more than [`BORROW_ABOVE_QUERIES`] would query, a few of the others query (chosen in the canonical
/// order so that each of the rest has one among its k nearest) and the rest borrow from the nearest
/// of those: at 500k matches 11% of the sites query, not about 60%. The estimate keeps its mean
/// (the tests check it) and is exact where claimed.
pub fn far_thresholds_near(tree: &SiteTree<'_>, l: usize, method: FarMethod, knn: Option<&KnnLists>) -> FarThresholds {
    far_thresholds_borrowing(tree, l, method, knn, BORROW_ABOVE_QUERIES)
}

/// [`far_thresholds_near`] with the count above which sites borrow from querying neighbours as an
/// argument (the tests force borrowing on clouds too small for the default).
fn far_thresholds_borrowing(tree: &SiteTree<'_>, l: usize, method: FarMethod, knn: Option<&KnnLists>, borrow_above: f64) -> FarThresholds {
    let s = tree.len();
    if l + 2 > s {
        // rank(a, b) <= S - 2 always, so nothing is ever farther than rank l.
        return FarThresholds { r2: vec![f64::INFINITY; s], tie: vec![u32::MAX; s], exact: true, radius_only: true };
    }
    let (q, exact_below, seed) = match method {
        FarMethod::Exact => (usize::MAX, usize::MAX, 0),
        FarMethod::Sampled { q, exact_below, seed } => (q.max(1), exact_below, seed),
    };
    if q > l || s <= exact_below {
        // The (l + 1)-th nearest other site's key: the largest of the l + 1 nearest, from the
        // bounded unsorted queries (a sorted list of l + 1 costs O(l) per insertion).
        let (r2, tie) = tree.map_nearest_unsorted(l + 1, |_, keys| unkey(keys.iter().copied().max().unwrap_or(0))).into_iter().unzip();
        return FarThresholds { r2, tie, exact: true, radius_only: false };
    }
    let canonical = canonical_order(tree, knn);
    let (in_sample, sample_pos) = far_sample(tree.positions, &canonical, l, q, seed);
    let sample_tree = SiteTree::new(&sample_pos);
    // Which sites query the sample themselves. Without k-NN lists, all of them. With lists, the
    // sampled sites, and then, walking the canonical order, each site that has neither a sampled
    // site nor (where borrowing from querying sites pays, `BORROW_ABOVE_QUERIES`) an earlier querying
    // site among its k nearest. Every other site borrows the estimate of such a neighbour: one hop,
    // so the same 1-Lipschitz bound as borrowing from a sampled site, but at l = 500 the queries
    // fall from about 60% of the sites to 11% (borrowing a *borrowed* estimate instead, two hops,
    // failed the accuracy test below). The walk is sequential, O(S k); the canonical order keeps it
    // free of row order and coordinates.
    let queries: Vec<bool> = match knn {
        None => vec![true; s],
        Some(lists) => {
            let unsampled_share = (1.0 - q as f64 / (l + 1) as f64).powi(lists.stride as i32);
            let borrow_from_querying = s as f64 * unsampled_share > borrow_above;
            let mut queries: Vec<bool> = in_sample.iter().map(|&pos| pos != u32::MAX).collect();
            for (i, &a) in canonical.iter().enumerate() {
                // The canonical order is scattered in space: fetch a later site's list early.
                if let Some(&ahead) = canonical.get(i + 8) {
                    if let Some(first) = lists.neighbors.get(ahead as usize * lists.stride) {
                        prefetch(first);
                    }
                }
                let covered = |b: u32| if borrow_from_querying { queries[b as usize] } else { in_sample[b as usize] != u32::MAX };
                if !queries[a as usize] && !lists.of(a).iter().any(|&b| covered(b)) {
                    queries[a as usize] = true;
                }
            }
            if crate::profile::profiling() {
                let n = queries.iter().filter(|&&x| x).count();
                eprintln!("   far radii: {} of {} sites query the sample ({} sampled)", n, s, sample_pos.len());
            }
            queries
        }
    };
    // Queries in the cloud tree's order (consecutive queries touch the same sample leaves), the
    // answers scattered back to site order.
    let mut by_tree = vec![0.0; s];
    by_tree.par_iter_mut().enumerate().with_min_len(64).for_each_init(Vec::new, |buf, (t, r)| {
        let a = tree.ids[t];
        if queries[a as usize] {
            sample_tree.nearest_keys(&tree.pts[t], in_sample[a as usize], q, buf);
            *r = unkey(buf[q - 1]).0;
        }
    });
    let mut own = vec![0.0; s];
    for (&id, &r) in tree.ids.iter().zip(&by_tree) {
        own[id as usize] = r;
    }
    let r2 = match knn {
        None => own,
        // The nearest sampled neighbour where there is one (as before the querying sites were
        // added), else the nearest querying one; the walk above guarantees one of the two.
        Some(lists) => (0..s)
            .into_par_iter()
            .with_min_len(1024)
            .map(|a| {
                if queries[a] {
                    return own[a];
                }
                let row = lists.of(a as u32);
                let b = row.iter().find(|&&b| in_sample[b as usize] != u32::MAX).or_else(|| row.iter().find(|&&b| queries[b as usize]));
                own[*b.expect("the walk leaves every site a querying neighbour") as usize]
            })
            .collect(),
    };
    FarThresholds { r2, tie: vec![u32::MAX; s], exact: false, radius_only: true }
}

/// The sites in the canonical order of the module doc: by (squared distance to the nearest
/// other site, to the second nearest, index), from the k-NN lists when they hold two entries
/// (the graph's case), else from a query (the same two distances).
fn canonical_order(tree: &SiteTree<'_>, knn: Option<&KnnLists>) -> Vec<u32> {
    let positions = tree.positions;
    let s = positions.len();
    let mut keys: Vec<(u64, u64, u32)> = match knn {
        Some(lists) if lists.stride >= 2 => (0..s)
            .into_par_iter()
            .with_min_len(4096)
            .map(|a| {
                let row = lists.of(a as u32);
                let d = |r: usize| dist2(&positions[a], &positions[row[r] as usize]).to_bits();
                (d(0), d(1), a as u32)
            })
            .collect(),
        _ => (0..s)
            .into_par_iter()
            .with_min_len(256)
            .map_init(Vec::new, |buf, a| {
                tree.nearest_keys(&positions[a], a as u32, 2, buf);
                let d = |r: usize| buf.get(r).map_or(0, |&k| unkey(k).0.to_bits());
                (d(0), d(1), a as u32)
            })
            .collect(),
    };
    // (The bits of a non-negative f64 order like its value.)
    keys.par_sort_unstable();
    keys.into_iter().map(|k| k.2).collect()
}

/// The seeded subsample of [`far_thresholds`]: `in_sample[a]` (position of site `a` in the sample,
/// or `u32::MAX`) and the sampled positions. The draw picks positions in `canonical` (every site
/// once), so the sampled set does not depend on how the sites are numbered.
fn far_sample(positions: &[Point3], canonical: &[u32], l: usize, q: usize, seed: u64) -> (Vec<u32>, Vec<Point3>) {
    let s = positions.len();
    debug_assert_eq!(canonical.len(), s);
    // Seeded sample without replacement: partial Fisher-Yates over the canonical order.
    let f = q as f64 / (l + 1) as f64;
    let m = ((f * s as f64).round() as usize).clamp(q + 1, s);
    let mut idx: Vec<u32> = canonical.to_vec();
    let mut state = seed ^ (s as u64).wrapping_mul(0x2545_F491_4F6C_DD1D);
    for i in 0..m {
        let j = i + (splitmix64(&mut state) % (s - i) as u64) as usize;
        idx.swap(i, j);
    }
    idx.truncate(m);
    // in_sample[a] = position of site a in the sample, or u32::MAX.
    let mut in_sample = vec![u32::MAX; s];
    for (pos, &a) in idx.iter().enumerate() {
        in_sample[a as usize] = pos as u32;
    }
    let sample_pos: Vec<Point3> = idx.iter().map(|&a| positions[a as usize]).collect();
    (in_sample, sample_pos)
}

/// The k-NN lists and far thresholds of one cloud's sites: `knn_lists` and `far_thresholds` on one
/// [`SiteTree`]. (A voxel-grid search with the same exact answers was 20-30% faster than the
/// tree with 8-point leaves; with full leaves of `LEAF` points and a branch-free leaf scan the tree is as fast
/// or faster on every input measured, so the grid was removed.)
pub fn neighborhoods(positions: &[Point3], k: usize, l: usize, method: FarMethod) -> (KnnLists, FarThresholds) {
    let t0 = std::time::Instant::now();
    let tree = SiteTree::new(positions);
    let t_tree = t0.elapsed();
    let knn = knn_lists(&tree, k);
    let t_knn = t0.elapsed();
    let far = far_thresholds_near(&tree, l, method, Some(&knn));
    if crate::profile::profiling() {
        eprintln!(
            "   neighborhoods n={}: tree {:.2} ms, knn {:.2} ms, far {:.2} ms",
            positions.len(),
            t_tree.as_secs_f64() * 1e3,
            (t_knn - t_tree).as_secs_f64() * 1e3,
            (t0.elapsed() - t_knn).as_secs_f64() * 1e3
        );
    }
    (knn, far)
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::rng::TestRng as Rng;

    /// Brute force: all other sites sorted by (d2, index).
    fn brute_sorted(pos: &[Point3], a: usize) -> Vec<(f64, u32)> {
        let mut v: Vec<(f64, u32)> =
            (0..pos.len()).filter(|&b| b != a).map(|b| (dist2(&pos[a], &pos[b]), b as u32)).collect();
        v.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
        v
    }

    /// Points on a small integer grid (many exact ties) with repeats.
    fn grid_points(rng: &mut Rng, n: usize, side: usize) -> Vec<Point3> {
        (0..n)
            .map(|_| [rng.below(side) as f64, rng.below(side) as f64, rng.below(side) as f64 * 0.5])
            .collect()
    }

    #[test]
    fn deep_tree_queries_are_exact_with_ties_on_box_faces() {
        // A lattice deep enough for many levels, where countless points lie exactly on split
        // planes and node boxes at the query's m-th distance: every one of them must be seen
        // (ties by index), for the tree's own points and for points off it.
        let mut rng = Rng::new(23);
        let pts = grid_points(&mut rng, 6000, 24);
        let sites = Sites::new(&pts);
        let tree = SiteTree::new(&sites.positions);
        let mut got = Vec::new();
        for trial in 0..300 {
            let (query, exclude) = if trial % 2 == 0 {
                let a = rng.below(sites.len());
                (sites.positions[a], a as u32)
            } else {
                // Half-lattice offsets put the query on split planes and box faces.
                let mut c = |side: usize, step: f64| rng.below(2 * side) as f64 * 0.5 * step - 0.5;
                ([c(24, 1.0), c(24, 1.0), c(24, 0.5)], u32::MAX)
            };
            let mut want: Vec<(f64, u32)> = (0..sites.len() as u32)
                .filter(|&b| b != exclude)
                .map(|b| (dist2(&query, &sites.positions[b as usize]), b))
                .collect();
            want.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
            for m in [1usize, 7, 16, 40] {
                tree.nearest_other(&query, exclude, m, &mut got);
                assert_eq!(got, want[..m], "trial {trial} m {m}");
            }
        }
    }

    #[test]
    fn sites_group_duplicates_in_first_appearance_order() {
        let pts = vec![[1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [-0.0, 0.0, 0.0], [2.0, 0.0, 0.0]];
        let s = Sites::new(&pts);
        assert_eq!(s.len(), 3);
        assert_eq!(s.site_of, vec![0, 1, 0, 1, 2]);
        assert_eq!(s.members_of(0), &[0, 2]);
        assert_eq!(s.members_of(1), &[1, 3]);
        assert_eq!(s.members_of(2), &[4]);
        assert_eq!(s.positions[1], [0.0, 0.0, 0.0]);
    }

    #[test]
    fn sites_without_repeats_are_the_input_and_signed_zeros_repeat() {
        let mut rng = Rng::new(13);
        let pts: Vec<Point3> = (0..5000).map(|_| [rng.uniform(), rng.uniform(), rng.uniform()]).collect();
        let s = Sites::new(&pts);
        assert_eq!(s.positions, pts);
        assert!(s.site_of.iter().copied().eq(0..5000u32));
        assert!((0..5000u32).all(|a| s.members_of(a) == [a]));
        // A repeat found only through -0.0 == 0.0, late in the input: grouped.
        let mut pts = pts;
        pts.push([-0.0, 0.5, 0.25]);
        pts.push([0.0, 0.5, 0.25]);
        let s = Sites::new(&pts);
        assert_eq!(s.len(), 5001);
        assert_eq!(s.members_of(5000), &[5000, 5001]);
        assert_eq!(s.site_of[5001], 5000);
    }

    #[test]
    fn knn_matches_brute_force_with_ties_and_duplicates() {
        let mut rng = Rng::new(7);
        for trial in 0..30 {
            let n = 2 + rng.below(300);
            let side = 2 + trial % 7;
            let pts = grid_points(&mut rng, n, side);
            let sites = Sites::new(&pts);
            let tree = SiteTree::new(&sites.positions);
            for k in [1usize, 2, 5, 9] {
                let lists = knn_lists(&tree, k);
                assert_eq!(lists.stride, k.min(sites.len() - 1));
                for a in 0..sites.len() {
                    let want: Vec<u32> = brute_sorted(&sites.positions, a).iter().take(lists.stride).map(|x| x.1).collect();
                    assert_eq!(lists.of(a as u32), &want[..], "trial {trial} k {k} site {a}");
                    for &b in lists.of(a as u32) {
                        assert!(lists.reverse_of(b).contains(&(a as u32)));
                    }
                }
                assert_eq!(lists.reverse.len(), lists.neighbors.len());
                // Each reverse list is exactly the sites that list it.
                let mut want_rev = vec![Vec::new(); sites.len()];
                for a in 0..sites.len() {
                    for &b in lists.of(a as u32) {
                        want_rev[b as usize].push(a as u32);
                    }
                }
                for (b, want) in want_rev.iter().enumerate() {
                    let mut got = lists.reverse_of(b as u32).to_vec();
                    got.sort_unstable();
                    assert_eq!(&got, want, "trial {trial} k {k} reverse of {b}");
                }
                let mut order = lists.order.clone();
                order.sort_unstable();
                assert!(order.iter().copied().eq(0..sites.len() as u32));
            }
        }
    }

    #[test]
    fn unsorted_queries_hold_the_sorted_answer() {
        let mut rng = Rng::new(13);
        for trial in 0..12 {
            let n = 2 + rng.below(900);
            let pts = if trial % 2 == 0 { grid_points(&mut rng, n, 2 + trial % 5) } else { (0..n).map(|_| [rng.uniform(), rng.uniform(), rng.uniform()]).collect() };
            let tree = SiteTree::new(&pts);
            let (mut sorted, mut unsorted) = (Vec::new(), Vec::new());
            for m in [1usize, 3, 50, 299, 1000] {
                for a in (0..n).step_by(7) {
                    tree.nearest_keys(&pts[a], a as u32, m, &mut sorted);
                    tree.nearest_keys_unsorted(&pts[a], a as u32, m, &mut unsorted);
                    unsorted.sort_unstable();
                    assert_eq!(sorted, unsorted, "trial {trial} m {m} point {a}");
                }
            }
        }
    }

    #[test]
    fn bounded_tree_order_queries_hold_the_unbounded_answer() {
        let mut rng = Rng::new(29);
        for trial in 0..10 {
            let n = 2 + rng.below(1500);
            let mut pts = if trial % 2 == 0 { grid_points(&mut rng, n, 2 + trial % 5) } else { (0..n).map(|_| [rng.uniform(), rng.uniform(), rng.uniform()]).collect() };
            // Repeated points (distance-0 ties) as in the authors' files.
            for i in 0..n / 10 {
                pts[n - 1 - i] = pts[i];
            }
            let tree = SiteTree::new(&pts);
            for m in [1usize, 4, 99, 499, 2000] {
                let mapped = tree.map_nearest_unsorted(m, |id, keys| {
                    keys.sort_unstable();
                    (id, keys.clone())
                });
                let mut plain = Vec::new();
                for (a, (id, keys)) in mapped.iter().enumerate() {
                    assert_eq!(*id as usize, a);
                    tree.nearest_keys_unsorted(&pts[a], a as u32, m, &mut plain);
                    plain.sort_unstable();
                    assert_eq!(keys, &plain, "trial {trial} m {m} point {a}");
                }
            }
        }
    }

    #[test]
    fn knn_on_continuous_points() {
        let mut rng = Rng::new(11);
        let pts: Vec<Point3> = (0..2000).map(|_| [rng.uniform(), rng.uniform(), rng.uniform()]).collect();
        let sites = Sites::new(&pts);
        let tree = SiteTree::new(&sites.positions);
        let lists = knn_lists(&tree, 6);
        for a in (0..sites.len()).step_by(37) {
            let want: Vec<u32> = brute_sorted(&sites.positions, a).iter().take(6).map(|x| x.1).collect();
            assert_eq!(lists.of(a as u32), &want[..]);
        }
    }

    #[test]
    fn exact_far_thresholds_match_brute_force_ranks() {
        let mut rng = Rng::new(3);
        for trial in 0..12 {
            let n = 3 + rng.below(200);
            let pts = grid_points(&mut rng, n, 3 + trial % 5);
            let sites = Sites::new(&pts);
            let tree = SiteTree::new(&sites.positions);
            let s = sites.len();
            for l in [0usize, 1, 4, 20, 150] {
                let far = far_thresholds(&tree, l, FarMethod::Exact);
                for a in 0..s {
                    let sorted = brute_sorted(&sites.positions, a);
                    for (rank, &(d2, b)) in sorted.iter().enumerate() {
                        assert_eq!(far.is_far(a as u32, b, d2), rank > l, "trial {trial} l {l} a {a} b {b}");
                    }
                }
            }
        }
    }

    #[test]
    fn sampled_far_thresholds_do_not_depend_on_how_sites_are_numbered() {
        // The same cloud with its sites renumbered gets the same estimate at every site, with
        // and without k-NN lists to borrow from (sampled set, borrowing and queries alike).
        let mut rng = Rng::new(11);
        let pts: Vec<Point3> = (0..3000).map(|_| [rng.uniform(), rng.uniform(), 0.3 * rng.uniform()]).collect();
        let mut order: Vec<usize> = (0..pts.len()).collect();
        for i in (1..order.len()).rev() {
            order.swap(i, rng.below(i + 1));
        }
        let renumbered: Vec<Point3> = order.iter().map(|&i| pts[i]).collect();
        let method = FarMethod::Sampled { q: 16, exact_below: 0, seed: 3 };
        for k in [0usize, 5, 16] {
            let (a, b) = (SiteTree::new(&pts), SiteTree::new(&renumbered));
            let (ka, kb) = (knn_lists(&a, k), knn_lists(&b, k));
            let (fa, fb) = if k == 0 {
                (far_thresholds(&a, 100, method), far_thresholds(&b, 100, method))
            } else {
                (far_thresholds_near(&a, 100, method, Some(&ka)), far_thresholds_near(&b, 100, method, Some(&kb)))
            };
            assert!(!fa.exact);
            for (new, &old) in order.iter().enumerate() {
                assert_eq!(fa.r2[old], fb.r2[new], "k {k}: site {old} (now {new})");
            }
        }
    }

    #[test]
    fn sampled_far_thresholds_are_exact_where_claimed_and_unbiased_otherwise() {
        let mut rng = Rng::new(5);
        let pts: Vec<Point3> = (0..6000).map(|_| [rng.uniform(), rng.uniform(), 0.3 * rng.uniform()]).collect();
        let sites = Sites::new(&pts);
        let tree = SiteTree::new(&sites.positions);
        let l = 199;
        // Claimed exact: small cloud or q >= l + 1.
        let exact = far_thresholds(&tree, l, FarMethod::Exact);
        let claimed = far_thresholds(&tree, l, FarMethod::Sampled { q: 16, exact_below: 10_000, seed: 1 });
        assert!(claimed.exact);
        assert_eq!(claimed.r2, exact.r2);
        let claimed = far_thresholds(&tree, l, FarMethod::Sampled { q: 200, exact_below: 0, seed: 1 });
        assert!(claimed.exact);
        assert_eq!(claimed.r2, exact.r2);
        // Estimated: the true rank the estimated radius stands for (count of other sites within
        // it) should be l + 1 on average with relative spread about 1/sqrt(q), whether each
        // site queries the sample or borrows the estimate of a sampled or querying k-NN
        // neighbour. At l = 499 about 60% of the sites have no sampled neighbour, so most of
        // those borrow from a querying one: borrowing is forced (`borrow_above` 0), since 6,000
        // sites are below the default's count. With the default, a site either queries or takes a
        // sampled neighbour's estimate.
        let knn = knn_lists(&tree, 16);
        let cases = [(l, 16usize, false, 0.0), (l, 32, false, 0.0), (l, 16, true, 0.0), (l, 32, true, 0.0), (499, 16, true, 0.0), (499, 32, true, 0.0), (499, 16, true, BORROW_ABOVE_QUERIES)];
        for (l, q, near, borrow_above) in cases {
            let method = FarMethod::Sampled { q, exact_below: 0, seed: 9 };
            let est = far_thresholds_borrowing(&tree, l, method, near.then_some(&knn), borrow_above);
            assert!(!est.exact);
            if near {
                // Sampled sites keep their own estimate; the others borrow or query.
                let plain = far_thresholds(&tree, l, method);
                let same = (0..sites.len()).filter(|&a| est.r2[a] == plain.r2[a]).count();
                assert!(same >= sites.len() * q / (l + 1) - sites.len() / 100, "q {q}: {same} unchanged");
                if borrow_above > 0.0 {
                    for a in 0..sites.len() {
                        let own_or_neighbour = est.r2[a] == plain.r2[a] || knn.of(a as u32).iter().any(|&b| est.r2[a] == plain.r2[b as usize]);
                        assert!(own_or_neighbour, "site {a}: neither its own query nor a neighbour's");
                    }
                }
            }
            let mut ratios = Vec::new();
            for a in (0..sites.len()).step_by(7) {
                let r2 = est.r2[a];
                let count = (0..sites.len()).filter(|&b| b != a && dist2(&sites.positions[a], &sites.positions[b]) <= r2).count();
                ratios.push(count as f64 / (l + 1) as f64);
            }
            let mean = ratios.iter().sum::<f64>() / ratios.len() as f64;
            let var = ratios.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / ratios.len() as f64;
            let sd = var.sqrt();
            assert!((mean - 1.0).abs() < 0.06, "l {l} q {q}: mean rank ratio {mean}");
            assert!(sd < 1.3 / (q as f64).sqrt(), "l {l} q {q}: spread {sd}");
            // Nearly all estimates within 4 standard deviations.
            let bad = ratios.iter().filter(|&&r| (r - 1.0).abs() > 4.0 / (q as f64).sqrt()).count();
            assert!(bad * 200 <= ratios.len(), "l {l} q {q}: {bad} outliers");
        }
    }

    #[test]
    fn neighborhoods_match_brute_force_on_larger_clouds() {
        // Clouds of many leaves, in the shapes that stress a kd-tree.
        let mut rng = Rng::new(21);
        for trial in 0..8 {
            let n = 1000 + rng.below(3000);
            let pts: Vec<Point3> = match trial % 4 {
                // Integer lattice: many exact distance ties.
                0 => grid_points(&mut rng, n, 10 + trial),
                // Uniform in a box, offset far from the origin.
                1 => (0..n).map(|_| [1e3 + rng.uniform(), 2e3 + 2.0 * rng.uniform(), rng.uniform() - 5.0]).collect(),
                // Mostly uniform plus a dense cluster.
                2 => (0..n)
                    .map(|i| if i % 5 == 0 { [0.5 + 1e-3 * rng.uniform(), 0.5, 0.5 + 1e-3 * rng.uniform()] } else { [rng.uniform(), rng.uniform(), rng.uniform()] })
                    .collect(),
                // Flat.
                _ => (0..n).map(|_| [rng.uniform(), rng.uniform(), 0.0]).collect(),
            };
            let sites = Sites::new(&pts);
            for k in [16usize, 5, 1] {
                let (knn, far) = neighborhoods(&sites.positions, k, 120, FarMethod::Exact);
                for a in (0..sites.len()).step_by(17) {
                    let sorted = brute_sorted(&sites.positions, a);
                    let want: Vec<u32> = sorted.iter().take(knn.stride).map(|x| x.1).collect();
                    assert_eq!(knn.of(a as u32), &want[..], "trial {trial} k {k} site {a}");
                    assert_eq!((far.r2[a], far.tie[a]), sorted[120], "trial {trial} site {a}");
                }
            }
        }
    }

    #[test]
    fn tiny_clouds() {
        for n in [1usize, 2, 3] {
            let pts: Vec<Point3> = (0..n).map(|i| [i as f64, 0.0, 0.0]).collect();
            let sites = Sites::new(&pts);
            let tree = SiteTree::new(&sites.positions);
            let lists = knn_lists(&tree, 5);
            assert_eq!(lists.stride, n - 1);
            let far = far_thresholds(&tree, 0, FarMethod::Exact);
            assert_eq!(far.r2.len(), n);
        }
    }
}
