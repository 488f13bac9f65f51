//! Putative matching of descriptors: nearest and second-nearest neighbour under squared L2.
//!
//! # What is computed
//! For every source descriptor `i` its nearest target `nn(i)` (and, when the ratio test is on, its
//! second-nearest), and, for the mutual filter, for every target `j` its nearest source. Distances
//! are squared L2 on the raw `f32` vectors, evaluated by one fixed formula, [`exact_sq_dist`]
//! (an `f64` sum in a fixed order). "Nearest" means smallest exact distance, ties broken by the
//! lower index. The answer is therefore a pure function of the inputs: it does not depend on the
//! thread count, the CPU's instruction set or the tile sizes.
//!
//! # How (the blocked kernel)
//! 0. Bitwise-identical rows (e.g. all-zero descriptors) are grouped first and each group matched
//!    once as its first row: exact ties between copies would otherwise defeat step 2.
//! 1. Tiles of the approximate distance `A = |s|^2 + |t|^2 - 2 s.t` come from an `f32` SGEMM
//!    (`gemm` crate, single-threaded per tile, AVX-512/AVX2 picked at run time). One pass over
//!    each tile keeps the [`ROW_CANDIDATES`] best `(A, index)` of every source row *and* the
//!    [`COL_CANDIDATES`] best of every target column, so the product is done once for both
//!    directions and the `N x M` matrix is never stored (one `TILE_ROWS x TILE_COLS` buffer per
//!    worker).
//! 2. The norms that enter `A` are shrunk by the SGEMM's worst-case rounding error (and rounded
//!    down), which makes `A` a proven *lower bound* of the exact distance `D` for every pair (see
//!    `ErrorBound`). The candidates are re-ranked with exact distances. If the largest
//!    candidate's `A` is above the exact distance we need (1st or 2nd), every non-candidate is
//!    strictly farther (`D >= A >= A_K > D_needed`), so the exact answer is among the
//!    candidates; otherwise that row or column falls back to an exact scan (rare: distinct
//!    vectors at equal distances within rounding, e.g. small-integer descriptors).
//! 3. Rayon runs the tiles in parallel. Per-thread column partials are merged as top-K sets under
//!    the total order `(A, index)`: the top-K of a union does not depend on how it was split, so
//!    the candidates, and the result, are the same for any thread count.
//!
//! # Ratio test with one target
//! With fewer than two targets the second-nearest distance is `+inf`, so Lowe's test passes (the
//! single target is not ambiguous); rows whose two nearest distances are both 0 fail it.

use crate::cancel::Stop;
use crate::EngineError;
use rayon::prelude::*;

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

/// Largest descriptor dimension accepted by [`putative_matches`].
pub const MAX_DIM: usize = 1024;

/// Approximate candidates kept per source row before exact re-ranking. Rows may need the 2nd
/// nearest (ratio test); four leave a gap between the 2nd and the 4th that the error bound can
/// certify even with a duplicated target or two, so fallbacks stay rare.
pub const ROW_CANDIDATES: usize = 4;
/// Approximate candidates kept per target column (only the nearest source is needed). Fewer than
/// for rows because a streaming top-K list takes about `K (1 + ln(n / K))` insertions, the
/// reduction's main cost after the vector filter, and every worker keeps its own column lists.
pub const COL_CANDIDATES: usize = 3;
type RowTop = TopK<ROW_CANDIDATES>;
type ColTop = TopK<COL_CANDIDATES>;

/// Source rows per tile. With `TILE_COLS` this sizes the tile buffer (256 x 512 f32 = 512 KiB) so
/// that the tile, the packed source block and the packed target block (512 x 128 f32 = 256 KiB)
/// stay in the 2 MiB L2 of one core between the SGEMM and the reduction.
const TILE_ROWS: usize = 256;
/// Target columns per tile (a multiple of `LANES`).
const TILE_COLS: usize = 512;
/// Width of the vectorised filter in the reduction (one AVX-512 register of f32).
const LANES: usize = 16;
/// Above this `max |s|^2 + max |t|^2` the f32 SGEMM could overflow; such inputs go to the exact
/// scan (correct, slower). f32::MAX is 3.4e38 and `|A| <= 2 (|s|^2 + |t|^2)`.
const APPROX_NORM_LIMIT: f64 = 1e36;

/// Matches row-major `source` (n_source x dim) against row-major `target` (n_target x dim).
///
/// Returns, sorted by source index, the pairs `(i, nn(i))` that pass the mutual filter (when
/// `options.mutual`: `nn(nn(i)) == i`) and the ratio test (when `options.ratio = Some(r)`:
/// `sqrt(d1) < r * sqrt(d2)`, exact distances; `d2 = +inf` with a single target), and their exact
/// squared distances. See the module documentation for the algorithm and its exactness proof.
///
/// # Errors
/// * [`EngineError::Shape`] (`desc_source` / `desc_target`): `dim` is 0 or above [`MAX_DIM`], a
///   length is not a multiple of `dim`, a side has no descriptor, or more than `u32::MAX` rows.
/// * [`EngineError::NonFinite`] (`desc_source` / `desc_target`): a NaN or infinity.
/// * [`EngineError::OutOfRange`] (`ratio`): the ratio is not in (0, 1].
pub fn putative_matches(
    source: &[f32],
    target: &[f32],
    dim: usize,
    options: &MatchOptions,
) -> Result<Matches, EngineError> {
    check_descriptors("desc_source", source, dim)?;
    check_descriptors("desc_target", target, dim)?;
    if let Some(r) = options.ratio {
        // `!(r > 0 && r <= 1)` also rejects NaN.
        if !(r > 0.0 && r <= 1.0) {
            return Err(EngineError::OutOfRange {
                name: "ratio",
                value: format!("{r}"),
                expected: "a number in (0, 1]".into(),
            });
        }
    }
    // Taken here, on the call's thread, for the product's parallel tiles.
    let stop = crate::cancel::Stop::current();
    let nn = nearest_neighbors(source, target, dim, options.mutual, options.ratio.is_some(), Isa::detect(), &stop);
    // A stop cuts the product short and leaves placeholder neighbours (see `nearest_distinct`);
    // the flag is never cleared during a call, so this reads what the tiles read.
    stop.check()?;
    let mut out = Matches::default();
    for (i, row) in nn.rows.iter().enumerate() {
        if options.mutual && nn.cols[row.j1 as usize] != i as u32 {
            continue;
        }
        if let Some(r) = options.ratio {
            // f64 throughout: d2 = +inf (single target) gives +inf and the test passes.
            let keep = row.d1.sqrt() < f64::from(r) * row.d2.sqrt();
            if !keep {
                continue;
            }
        }
        out.pairs.push([i as u32, row.j1]);
        out.distances.push(row.d1 as f32);
    }
    Ok(out)
}

/// Exact squared L2 distance between two descriptors: the one formula behind every distance and
/// every comparison of [`putative_matches`] (and the brute-force oracle of its tests).
///
/// Differences and squares in `f64`, accumulated in 8 interleaved partial sums combined pairwise,
/// a fixed order that the compiler vectorises but never reorders (Rust does no fast-math), so the
/// value is bit-identical on every CPU and for every caller.
///
/// # Panics
/// When the lengths differ.
pub fn exact_sq_dist(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len(), "exact_sq_dist: lengths differ");
    sq_dist_body(a, b)
}

#[inline(always)]
fn sq_dist_body(a: &[f32], b: &[f32]) -> f64 {
    let mut acc = [0.0f64; 8];
    let ca = a.chunks_exact(8);
    let cb = b.chunks_exact(8);
    let (ta, tb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        // Fixed-size arrays: LLVM then maps the 8 lanes onto one vector register (with slices it
        // split them into pairs and shuffles, ~4x slower).
        let x: &[f32; 8] = x.try_into().unwrap();
        let y: &[f32; 8] = y.try_into().unwrap();
        let d: [f64; 8] = std::array::from_fn(|k| f64::from(x[k]) - f64::from(y[k]));
        for k in 0..8 {
            acc[k] += d[k] * d[k];
        }
    }
    for k in 0..ta.len() {
        let d = f64::from(ta[k]) - f64::from(tb[k]);
        acc[k] += d * d;
    }
    ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7]))
}

/// How the exact distance is evaluated inside one instruction-set variant of the hot loops. All
/// implementations return the bit-identical value of [`sq_dist_body`].
trait SqDist {
    fn sq_dist(a: &[f32], b: &[f32]) -> f64;
}

/// The portable formula (auto-vectorised as far as the compiler manages).
struct Portable;

impl SqDist for Portable {
    #[inline(always)]
    fn sq_dist(a: &[f32], b: &[f32]) -> f64 {
        sq_dist_body(a, b)
    }
}

/// [`sq_dist_body`] with AVX-512 intrinsics: the 8 partial sums are the 8 lanes of one register
/// (LLVM only used 2-lane vectors for the portable loop). Multiplication and addition stay
/// separate instructions (no FMA) and the tail adds exact zeros in masked lanes, so every partial
/// sum, and the final pairwise sum, is the same as the portable one.
///
/// Only used by the functions `Isa::Avx512` dispatches to, which run after the CPU was checked.
#[cfg(target_arch = "x86_64")]
struct Avx512Dist;

#[cfg(target_arch = "x86_64")]
impl SqDist for Avx512Dist {
    #[inline(always)]
    fn sq_dist(a: &[f32], b: &[f32]) -> f64 {
        use std::arch::x86_64::*;
        assert_eq!(a.len(), b.len());
        let n = a.len();
        // SAFETY: reached only from `#[target_feature(enable = "avx512f,...")]` functions selected
        // by `Isa::detect`; loads stay inside `a` and `b` (full chunks, then a masked tail).
        unsafe {
            let mut acc = _mm512_setzero_pd();
            let mut k = 0;
            while k + 8 <= n {
                let x = _mm512_cvtps_pd(_mm256_loadu_ps(a.as_ptr().add(k)));
                let y = _mm512_cvtps_pd(_mm256_loadu_ps(b.as_ptr().add(k)));
                let d = _mm512_sub_pd(x, y);
                acc = _mm512_add_pd(acc, _mm512_mul_pd(d, d));
                k += 8;
            }
            if k < n {
                let m: __mmask8 = (1u8 << (n - k)) - 1;
                let x = _mm512_cvtps_pd(_mm256_maskz_loadu_ps(m, a.as_ptr().add(k)));
                let y = _mm512_cvtps_pd(_mm256_maskz_loadu_ps(m, b.as_ptr().add(k)));
                let d = _mm512_sub_pd(x, y);
                acc = _mm512_add_pd(acc, _mm512_mul_pd(d, d));
            }
            let mut l = [0.0f64; 8];
            _mm512_storeu_pd(l.as_mut_ptr(), acc);
            ((l[0] + l[1]) + (l[2] + l[3])) + ((l[4] + l[5]) + (l[6] + l[7]))
        }
    }
}

/// Validates one descriptor array; returns its row count.
fn check_descriptors(name: &'static str, values: &[f32], dim: usize) -> Result<usize, EngineError> {
    let shape_err = |expected: &str, actual: String| EngineError::Shape {
        name,
        expected: expected.to_string(),
        actual,
    };
    if dim == 0 || dim > MAX_DIM {
        return Err(shape_err(
            "(N, D) with 1 <= D <= 1024",
            format!("{} values of dimension {dim}", values.len()),
        ));
    }
    if !values.len().is_multiple_of(dim) {
        return Err(shape_err(
            "a length that is a multiple of the dimension",
            format!("{} values of dimension {dim}", values.len()),
        ));
    }
    let n = values.len() / dim;
    if n == 0 {
        return Err(shape_err("at least one descriptor", format!("(0, {dim})")));
    }
    if n > u32::MAX as usize {
        return Err(shape_err("at most 2^32 - 1 descriptors", format!("({n}, {dim})")));
    }
    // A branch-free scan first (vectorised, parallel); the first bad index only when needed.
    let any_bad = values.par_chunks(1 << 16).any(|c| c.iter().fold(false, |bad, v| bad | !v.is_finite()));
    if any_bad {
        let index = values.iter().position(|v| !v.is_finite()).unwrap_or(0);
        return Err(EngineError::NonFinite { name, index, value: f64::from(values[index]) });
    }
    Ok(n)
}

/// Exact nearest neighbours of every source row (first, and second when asked) and, when asked,
/// the nearest source of every target column.
struct NearestNeighbors {
    rows: Vec<RowNn>,
    /// Nearest source of each target (empty unless requested).
    cols: Vec<u32>,
    /// Rows and columns whose candidates the bound could not certify (exact scans); for tests.
    #[cfg_attr(not(test), allow(dead_code))]
    fallbacks: usize,
}

/// Exact nearest and second-nearest target of one source row.
#[derive(Clone, Copy, Debug, PartialEq)]
struct RowNn {
    j1: u32,
    d1: f64,
    /// Exact 2nd-nearest distance, `+inf` with a single target; only meaningful when requested
    /// (otherwise the re-ranking may stop before computing it).
    d2: f64,
}

/// Candidates of one row or column: the `K` smallest `(A, index)` pairs, sorted, under the
/// lexicographic order (smaller value first, then smaller index). Empty slots hold
/// `(+inf, u32::MAX)`, which no real pair reaches (`A` is finite).
/// Stored in 4 lanes whatever `K <= 4` (lanes `K..4` stay empty) so that the AVX-512 path can
/// insert with one 128-bit vector of values and one of indices, without branches.
#[derive(Clone, Copy, Debug)]
#[repr(C, align(16))]
struct TopK<const K: usize> {
    val: [f32; 4],
    idx: [u32; 4],
}

impl<const K: usize> TopK<K> {
    const EMPTY: Self = {
        assert!(K >= 1 && K <= 4);
        TopK { val: [f32::INFINITY; 4], idx: [u32::MAX; 4] }
    };

    /// The K-th value: anything strictly above it cannot enter.
    #[inline(always)]
    fn worst(&self) -> f32 {
        self.val[K - 1]
    }

    #[inline(always)]
    fn offer(&mut self, v: f32, i: u32) {
        if !lex_less(v, i, self.val[K - 1], self.idx[K - 1]) {
            return;
        }
        let mut p = K - 1;
        while p > 0 && lex_less(v, i, self.val[p - 1], self.idx[p - 1]) {
            self.val[p] = self.val[p - 1];
            self.idx[p] = self.idx[p - 1];
            p -= 1;
        }
        self.val[p] = v;
        self.idx[p] = i;
    }

    /// Union of two disjoint candidate sets, truncated to K: order-independent.
    #[inline]
    fn merge(&mut self, other: &Self) {
        for k in 0..K {
            if other.idx[k] == u32::MAX {
                break;
            }
            self.offer(other.val[k], other.idx[k]);
        }
    }

    fn len(&self) -> usize {
        self.idx[..K].iter().take_while(|&&i| i != u32::MAX).count()
    }

    /// [`TopK::offer`] without branches: the entries that stay in front of `(v, i)` form a
    /// prefix (a lane mask); the new entry goes where that prefix ends and the rest shift by one
    /// lane. When `(v, i)` is not better than the K-th entry the prefix is all K lanes and
    /// nothing changes, so the caller needs no test (and no mispredicted branch).
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn offer_avx512(&mut self, v: f32, i: u32) {
        use std::arch::x86_64::*;
        let vals = _mm_load_ps(self.val.as_ptr());
        let idx = _mm_load_si128(self.idx.as_ptr().cast());
        let vv = _mm_set1_ps(v);
        let vi = _mm_set1_epi32(i as i32);
        let stay = _mm_cmp_ps_mask::<_CMP_LT_OQ>(vals, vv)
            | (_mm_cmp_ps_mask::<_CMP_EQ_OQ>(vals, vv) & _mm_cmplt_epu32_mask(idx, vi))
            | ((0xF0u8 >> (4 - K)) & 0xF); // lanes K..4 are never touched
        let at_or_after_prev = (stay << 1) | 1; // lane k: entry k - 1 stays (or k = 0)
        let shifted_v = _mm_castsi128_ps(_mm_slli_si128::<4>(_mm_castps_si128(vals)));
        let shifted_i = _mm_slli_si128::<4>(idx);
        let new_v = _mm_mask_blend_ps(stay, _mm_mask_blend_ps(at_or_after_prev, shifted_v, vv), vals);
        let new_i = _mm_mask_blend_epi32(stay, _mm_mask_blend_epi32(at_or_after_prev, shifted_i, vi), idx);
        _mm_store_ps(self.val.as_mut_ptr(), new_v);
        _mm_store_si128(self.idx.as_mut_ptr().cast(), new_i);
    }
}

#[inline(always)]
fn lex_less(a: f32, ai: u32, b: f32, bi: u32) -> bool {
    a < b || (a == b && ai < bi)
}

/// The rounding-error bound that turns the SGEMM's `A` into a lower bound of the exact distance.
///
/// With `u = 2^-24`, the f32 dot product of length `k` in any summation order (FMA or not, split
/// into blocks or not: at most `2k` rounding levels) errs by at most `gamma_2k * sum|s_l t_l| <=
/// gamma_2k (|s|^2 + |t|^2) / 2`; the two f32 additions of `(ns + nt) + (-2 s.t)` add at most
/// `3u (|s|^2 + |t|^2)`; the `f64` oracle formula is within `1e-13` relative. So with
/// `c = (2k + 16) u` and norms entering as `ns' <= ns (1 - c) - 1e-30` (rounded down to f32),
/// `A <= D` for every pair. The `1e-30` absorbs underflow, even with flush-to-zero /
/// denormals-are-zero set by another library (at most ~1e-34 for `k <= 1024`).
struct ErrorBound;

impl ErrorBound {
    fn relative(dim: usize) -> f64 {
        (2.0 * dim as f64 + 16.0) * f64::from(f32::EPSILON) / 2.0
    }
    const ABSOLUTE: f64 = 1e-30;

    /// `ns' = ns (1 - c) - 1e-30`, rounded towards -inf to f32.
    fn shrunk_norm(norm: f64, c: f64) -> f32 {
        let v = norm * (1.0 - c) - Self::ABSOLUTE;
        let f = v as f32;
        if f64::from(f) > v {
            f.next_down()
        } else {
            f
        }
    }
}

/// Exact `|x|^2` of every row in `f64`.
fn sq_norms(values: &[f32], dim: usize) -> Vec<f64> {
    values
        .par_chunks(dim)
        .map(|r| r.iter().map(|&x| f64::from(x) * f64::from(x)).sum())
        .collect()
}

/// Rows grouped by bitwise-equal content (`-0.0` counted as `0.0`), groups numbered in order of
/// first occurrence.
///
/// Why: identical descriptors (all-zero FPFH of isolated points, repeated patches) tie exactly,
/// and a row whose candidates are all tied cannot be certified by the error bound: without this,
/// 20% zero rows on both sides made every row fall back to an exact scan (~100x slower). Identical
/// rows have identical exact distances to everything, so matching the distinct rows and mapping
/// each group back to its first member gives exactly the brute-force answer with lower-index ties.
struct Groups {
    /// The group of every row.
    group_of: Vec<u32>,
    /// The first row of every group.
    first: Vec<u32>,
    /// Whether the group has two or more rows.
    repeated: Vec<bool>,
}

/// A row hashed and compared by its bits, with -0.0 folded into 0.0 (same distances).
struct RowKey<'a>(&'a [f32]);

impl RowKey<'_> {
    #[inline]
    fn bits(&self) -> impl Iterator<Item = u32> + '_ {
        self.0.iter().map(|&x| (x + 0.0).to_bits())
    }
}

impl std::hash::Hash for RowKey<'_> {
    fn hash<H: std::hash::Hasher>(&self, state: &mut H) {
        // One multiply-rotate per value (FxHash style): hashing must cost far less than matching.
        let h = self.bits().fold(0u64, |h, b| (h.rotate_left(5) ^ u64::from(b)).wrapping_mul(0x517C_C1B7_2722_0A95));
        state.write_u64(h);
    }
}

impl PartialEq for RowKey<'_> {
    fn eq(&self, other: &Self) -> bool {
        self.bits().eq(other.bits())
    }
}

impl Eq for RowKey<'_> {}

/// A hasher that passes the already mixed `u64` of [`RowKey`] through.
#[derive(Default)]
struct PassThrough(u64);

impl std::hash::Hasher for PassThrough {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0.rotate_left(8) ^ u64::from(b)).wrapping_mul(0x517C_C1B7_2722_0A95);
        }
    }
    fn write_u64(&mut self, v: u64) {
        self.0 = v;
    }
}

impl Groups {
    /// `None` when every row is distinct (the common case: no copies made).
    fn of(values: &[f32], dim: usize) -> Option<Groups> {
        let n = values.len() / dim;
        let mut seen: std::collections::HashMap<RowKey, u32, std::hash::BuildHasherDefault<PassThrough>> =
            std::collections::HashMap::with_capacity_and_hasher(n, Default::default());
        let mut g = Groups { group_of: Vec::with_capacity(n), first: Vec::new(), repeated: Vec::new() };
        for (i, row) in values.chunks_exact(dim).enumerate() {
            let next = g.first.len() as u32;
            let id = *seen.entry(RowKey(row)).or_insert(next);
            if id == next {
                g.first.push(i as u32);
                g.repeated.push(false);
            } else {
                g.repeated[id as usize] = true;
            }
            g.group_of.push(id);
        }
        (g.first.len() < n).then_some(g)
    }

    /// The first row of every group, in group order.
    fn distinct_rows(&self, values: &[f32], dim: usize) -> Vec<f32> {
        self.first.iter().flat_map(|&i| &values[i as usize * dim..(i as usize + 1) * dim]).copied().collect()
    }
}

fn nearest_neighbors(
    source: &[f32],
    target: &[f32],
    dim: usize,
    want_cols: bool,
    want_second: bool,
    isa: Isa,
    stop: &Stop,
) -> NearestNeighbors {
    let (groups_s, groups_t) = (Groups::of(source, dim), Groups::of(target, dim));
    if groups_s.is_none() && groups_t.is_none() {
        return nearest_distinct(source, target, dim, want_cols, want_second, isa, stop);
    }
    let distinct_s = groups_s.as_ref().map(|g| g.distinct_rows(source, dim));
    let distinct_t = groups_t.as_ref().map(|g| g.distinct_rows(target, dim));
    let nn = nearest_distinct(
        distinct_s.as_deref().unwrap_or(source),
        distinct_t.as_deref().unwrap_or(target),
        dim,
        want_cols,
        want_second,
        isa,
        stop,
    );
    // Back to rows: a group stands for its first row (the lowest index of equal distances); a
    // repeated nearest target group also supplies the second nearest, at the same distance.
    let n_s = source.len() / dim;
    let rows = (0..n_s)
        .map(|i| {
            let r = nn.rows[groups_s.as_ref().map_or(i, |g| g.group_of[i] as usize)];
            match &groups_t {
                None => r,
                Some(g) => RowNn {
                    j1: g.first[r.j1 as usize],
                    d1: r.d1,
                    d2: if g.repeated[r.j1 as usize] { r.d1 } else { r.d2 },
                },
            }
        })
        .collect();
    let cols = if want_cols {
        (0..target.len() / dim)
            .map(|j| {
                let i = nn.cols[groups_t.as_ref().map_or(j, |g| g.group_of[j] as usize)];
                groups_s.as_ref().map_or(i, |g| g.first[i as usize])
            })
            .collect()
    } else {
        Vec::new()
    };
    NearestNeighbors { rows, cols, fallbacks: nn.fallbacks }
}

/// [`nearest_neighbors`] for inputs whose rows are distinct (or treated as such).
fn nearest_distinct(
    source: &[f32],
    target: &[f32],
    dim: usize,
    want_cols: bool,
    want_second: bool,
    isa: Isa,
    stop: &Stop,
) -> NearestNeighbors {
    let n_s = source.len() / dim;
    let n_t = target.len() / dim;
    let ns64 = sq_norms(source, dim);
    let nt64 = sq_norms(target, dim);
    let max_norms = ns64.iter().cloned().fold(0.0, f64::max) + nt64.iter().cloned().fold(0.0, f64::max);

    if max_norms > APPROX_NORM_LIMIT {
        // Too large for the f32 product: everything by exact scan.
        let rows: Vec<RowNn> = (0..n_s)
            .into_par_iter()
            .map(|i| isa.scan_row(&source[i * dim..(i + 1) * dim], target, dim))
            .collect();
        let cols = if want_cols {
            (0..n_t)
                .into_par_iter()
                .map(|j| isa.scan_col(source, &target[j * dim..(j + 1) * dim], dim))
                .collect()
        } else {
            Vec::new()
        };
        let fallbacks = rows.len() + cols.len();
        return NearestNeighbors { rows, cols, fallbacks };
    }

    let c = ErrorBound::relative(dim);
    let ns: Vec<f32> = ns64.iter().map(|&x| ErrorBound::shrunk_norm(x, c)).collect();
    let nt: Vec<f32> = nt64.iter().map(|&x| ErrorBound::shrunk_norm(x, c)).collect();

    // The SGEMM reads the target's columns as its packed operand; stored transposed (dim x n_t)
    // they are contiguous, so its packing is a vector copy instead of a strided gather (which
    // cost ~15% of the product at dim 128).
    let target_t = transpose(target, dim);
    let (row_cand, col_cand) = candidates(source, &target_t, dim, &ns, &nt, want_cols, isa, stop);
    if stop.requested() {
        // The product was cut short (Ctrl-C): placeholders of the right shape, which the caller
        // discards, instead of re-ranking (and scanning for) candidates that were never found.
        let rows = vec![RowNn { j1: 0, d1: 0.0, d2: 0.0 }; n_s];
        return NearestNeighbors { rows, cols: vec![0; if want_cols { n_t } else { 0 }], fallbacks: 0 };
    }

    // Exact re-ranking of the candidates; exact scan where the bound cannot vouch for them.
    let need_row = if want_second { 2 } else { 1 };
    let (rows, row_fallbacks): (Vec<RowNn>, Vec<bool>) = row_cand
        .par_iter()
        .enumerate()
        .map(|(i, cand)| {
            let s = &source[i * dim..(i + 1) * dim];
            let all_seen = n_t <= ROW_CANDIDATES;
            match isa.rerank_row(s, target, dim, cand, need_row, all_seen) {
                Some(nn) => (nn, false),
                None => (isa.scan_row(s, target, dim), true),
            }
        })
        .unzip();
    let (cols, col_fallbacks): (Vec<u32>, Vec<bool>) = if want_cols {
        col_cand
            .par_iter()
            .enumerate()
            .map(|(j, cand)| {
                let t = &target[j * dim..(j + 1) * dim];
                let all_seen = n_s <= COL_CANDIDATES;
                match isa.rerank_col(source, t, dim, cand, all_seen) {
                    Some(i) => (i, false),
                    None => (isa.scan_col(source, t, dim), true),
                }
            })
            .unzip()
    } else {
        Default::default()
    };
    let fallbacks = row_fallbacks.iter().chain(&col_fallbacks).filter(|&&f| f).count();
    NearestNeighbors { rows, cols, fallbacks }
}

/// A worker's private state: its tile buffer and its partial column candidates.
struct Worker {
    tile: Vec<f32>,
    /// `col_top[j].worst()`, kept contiguous so that the filter loads 16 thresholds at once.
    col_th: Vec<f32>,
    col_top: Vec<ColTop>,
}

impl Worker {
    fn new(n_t: usize, want_cols: bool) -> Self {
        let cols = if want_cols { n_t } else { 0 };
        Worker {
            tile: vec![0.0; TILE_ROWS * TILE_COLS],
            col_th: vec![f32::INFINITY; cols],
            col_top: vec![ColTop::EMPTY; cols],
        }
    }

    fn merge(mut self, other: Worker) -> Worker {
        for (a, b) in self.col_top.iter_mut().zip(&other.col_top) {
            a.merge(b);
        }
        self
    }
}

/// `values` (n x dim, row-major) as dim x n, row-major.
fn transpose(values: &[f32], dim: usize) -> Vec<f32> {
    let n = values.len() / dim;
    let mut out = vec![0.0f32; values.len()];
    // 16 output rows per task: each task reads every input row's 64-byte line once.
    const L: usize = 16;
    out.par_chunks_mut(L * n).enumerate().for_each(|(b, rows)| {
        let ls = rows.len() / n;
        for (j, v) in values.chunks_exact(dim).enumerate() {
            for q in 0..ls {
                rows[q * n + j] = v[b * L + q];
            }
        }
    });
    out
}

/// Pass 1: the approximate candidates of every source row and (when `want_cols`) target column.
/// `target_t` is the target transposed (dim x n_t).
#[allow(clippy::too_many_arguments)]
fn candidates(
    source: &[f32],
    target_t: &[f32],
    dim: usize,
    ns: &[f32],
    nt: &[f32],
    want_cols: bool,
    isa: Isa,
    stop: &Stop,
) -> (Vec<RowTop>, Vec<ColTop>) {
    let n_s = ns.len();
    let n_t = nt.len();
    let n_sb = n_s.div_ceil(TILE_ROWS);
    let n_tt = n_t.div_ceil(TILE_COLS);
    // Few source blocks (small n_source): also split the targets into chunks of whole tiles so
    // that every thread has work. Tiles are the same whatever the split, so `A` is too.
    let want_tasks = 4 * rayon::current_num_threads();
    let n_tc = want_tasks.div_ceil(n_sb).clamp(1, n_tt);
    let tiles_per_chunk = n_tt.div_ceil(n_tc);
    let n_tc = n_tt.div_ceil(tiles_per_chunk);
    let n_s_pad = n_sb * TILE_ROWS;

    // Row candidates per (target chunk, source row), padded per chunk so that every task owns
    // one `TILE_ROWS` slice.
    let mut row_part = vec![RowTop::EMPTY; n_tc * n_s_pad];
    // One worker state per pool thread (plus one spare for a caller outside the pool), not one
    // per rayon split: every fresh column list costs ~K (1 + ln(rows seen / K)) insertions, so
    // the fewer partials the better. The lock is never contended (a slot belongs to one thread,
    // and nothing inside the task can let that thread steal another task).
    let n_threads = rayon::current_num_threads();
    let slots: Vec<std::sync::Mutex<Option<Worker>>> = (0..=n_threads).map(|_| Default::default()).collect();
    row_part.par_chunks_mut(TILE_ROWS).enumerate().for_each(|(task, rows_top)| {
        if stop.requested() {
            return; // Ctrl-C: the caller discards the candidates
        }
        let slot = rayon::current_thread_index().filter(|&t| t < n_threads).unwrap_or(n_threads);
        let mut guard = slots[slot].lock().unwrap_or_else(|e| e.into_inner());
        let w = guard.get_or_insert_with(|| Worker::new(n_t, want_cols));
        let tc = task / n_sb;
        let sb = task % n_sb;
        let r0 = sb * TILE_ROWS;
        let r1 = (r0 + TILE_ROWS).min(n_s);
        let rows_top = &mut rows_top[..r1 - r0];
        let c_end = ((tc + 1) * tiles_per_chunk * TILE_COLS).min(n_t);
        let mut c0 = tc * tiles_per_chunk * TILE_COLS;
        while c0 < c_end {
            let c1 = (c0 + TILE_COLS).min(c_end);
            product_tile(&mut w.tile, source, target_t, dim, r0, r1, c0, c1);
            let (col_th, col_top) = if want_cols {
                (&mut w.col_th[c0..c1], &mut w.col_top[c0..c1])
            } else {
                (&mut [][..], &mut [][..])
            };
            let view = TileView {
                tile: &w.tile,
                ld: TILE_COLS,
                ns: &ns[r0..r1],
                nt: &nt[c0..c1],
                row0: r0 as u32,
                col0: c0 as u32,
            };
            isa.reduce_tile(want_cols, &view, rows_top, col_th, col_top);
            c0 = c1;
        }
    });
    // The union of the partials, truncated to the top K: the same whichever thread saw what.
    let merged = slots.into_iter().filter_map(|m| m.into_inner().unwrap_or_else(|e| e.into_inner())).reduce(Worker::merge);
    let col_cand = if want_cols { merged.map(|w| w.col_top).unwrap_or_default() } else { Vec::new() };

    // Merge the row candidates of the target chunks (disjoint sets: order-independent).
    let mut row_cand: Vec<RowTop> = row_part[..n_s].to_vec();
    if n_tc > 1 {
        row_cand.par_iter_mut().enumerate().for_each(|(i, top)| {
            for tc in 1..n_tc {
                top.merge(&row_part[tc * n_s_pad + i]);
            }
        });
    }
    (row_cand, col_cand)
}

/// `tile[r][c] = -2 * source[r0 + r] . target[c0 + c]`, row-major with stride `TILE_COLS`,
/// by one single-threaded SGEMM call (rayon already parallelises over tiles). `target_t` is the
/// target transposed (dim x n_t).
#[allow(clippy::too_many_arguments)]
fn product_tile(
    tile: &mut [f32],
    source: &[f32],
    target_t: &[f32],
    dim: usize,
    r0: usize,
    r1: usize,
    c0: usize,
    c1: usize,
) {
    let (m, n) = (r1 - r0, c1 - c0);
    let n_t = target_t.len() / dim;
    assert!(m <= TILE_ROWS && n <= TILE_COLS && tile.len() >= TILE_ROWS * TILE_COLS);
    assert!(r1 * dim <= source.len() && c1 <= n_t);
    // SAFETY: the asserts above keep every access in bounds: dst is m x n with row stride
    // TILE_COLS inside `tile`; lhs is rows r0..r1 of `source` (row stride dim); rhs(l, c) is
    // target_t[l * n_t + c0 + c] (row stride n_t, column stride 1), l < dim, c < n.
    // `read_dst = false` with alpha = 0 never reads the old tile.
    unsafe {
        gemm::gemm(
            m,
            n,
            dim,
            tile.as_mut_ptr(),
            1,
            TILE_COLS as isize,
            false,
            source.as_ptr().add(r0 * dim),
            1,
            dim as isize,
            target_t.as_ptr().add(c0),
            1,
            n_t as isize,
            0.0f32,
            -2.0f32,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// One product tile and the norms of its rows and columns.
struct TileView<'a> {
    tile: &'a [f32],
    ld: usize,
    ns: &'a [f32],
    nt: &'a [f32],
    row0: u32,
    col0: u32,
}

/// The fused top-K reduction of one tile: `A = (ns' + nt') + tile`, offered to its row's and (when
/// `COLS`) its column's candidates.
///
/// The hot path is a branch-free filter over 16 columns: an element can only enter a list if it
/// is `<=` that list's K-th value, which after the first few rows is rare, so the insertion code
/// runs for a small fraction of the chunks. `<=` (not `<`) lets equal values with a lower index
/// reach the exact `(value, index)` comparison in [`TopK::offer`].
#[inline(always)]
fn reduce_tile_body<const COLS: bool>(
    v: &TileView,
    row_top: &mut [RowTop],
    col_th: &mut [f32],
    col_top: &mut [ColTop],
) {
    let n = v.nt.len();
    let n_full = n / LANES * LANES;
    assert!(row_top.len() == v.ns.len());
    assert!(v.tile.len() >= (v.ns.len().max(1) - 1) * v.ld + n);
    if COLS {
        assert!(col_th.len() == n && col_top.len() == n);
    }
    for (r, (&nsr, top)) in v.ns.iter().zip(row_top.iter_mut()).enumerate() {
        let g = &v.tile[r * v.ld..r * v.ld + n];
        let i = v.row0 + r as u32;
        let mut j = 0;
        while j < n_full {
            let gc: &[f32; LANES] = g[j..j + LANES].try_into().unwrap();
            let tc: &[f32; LANES] = v.nt[j..j + LANES].try_into().unwrap();
            let rth = top.worst();
            let mut a = [0.0f32; LANES];
            // One bit per column that may enter a list; LLVM turns this into a vector compare
            // and a mask move (no branch per element).
            let mut hits: u32 = 0;
            if COLS {
                let thc: &[f32; LANES] = col_th[j..j + LANES].try_into().unwrap();
                for k in 0..LANES {
                    a[k] = (nsr + tc[k]) + gc[k];
                    hits |= u32::from((a[k] <= rth) | (a[k] <= thc[k])) << k;
                }
            } else {
                for k in 0..LANES {
                    a[k] = (nsr + tc[k]) + gc[k];
                    hits |= u32::from(a[k] <= rth) << k;
                }
            }
            while hits != 0 {
                let k = hits.trailing_zeros() as usize;
                hits &= hits - 1;
                offer_both::<COLS>(a[k], i, v.col0 + (j + k) as u32, top, col_th, col_top, j + k);
            }
            j += LANES;
        }
        for (jj, (&t, &gv)) in v.nt.iter().zip(g).enumerate().skip(n_full) {
            offer_both::<COLS>((nsr + t) + gv, i, v.col0 + jj as u32, top, col_th, col_top, jj);
        }
    }
}

#[inline(always)]
fn offer_both<const COLS: bool>(
    a: f32,
    i: u32,
    j: u32,
    row: &mut RowTop,
    col_th: &mut [f32],
    col_top: &mut [ColTop],
    local_j: usize,
) {
    if a <= row.worst() {
        row.offer(a, j);
    }
    if COLS && a <= col_th[local_j] {
        let ct = &mut col_top[local_j];
        ct.offer(a, i);
        col_th[local_j] = ct.worst();
    }
}

/// [`reduce_tile_body`] with explicit AVX-512 intrinsics: LLVM's auto-vectorisation of the
/// mask computation splits the 16 lanes into odd pieces, this keeps one compare per list and
/// 32 columns per branch. Same values, same order of additions (`(ns' + nt') + tile`), so the
/// result is bit-identical to the portable body.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx512bw,avx512dq,avx2,fma,bmi1,bmi2,lzcnt,popcnt")]
unsafe fn reduce_tile_avx512<const COLS: bool>(
    v: &TileView,
    row_top: &mut [RowTop],
    col_th: &mut [f32],
    col_top: &mut [ColTop],
) {
    use std::arch::x86_64::*;
    let n = v.nt.len();
    let n_full = n / (2 * LANES) * (2 * LANES);
    assert!(row_top.len() == v.ns.len());
    assert!(v.tile.len() >= (v.ns.len().max(1) - 1) * v.ld + n);
    if COLS {
        assert!(col_th.len() == n && col_top.len() == n);
    }
    let nt = v.nt.as_ptr();
    for (r, (&nsr, top)) in v.ns.iter().zip(row_top.iter_mut()).enumerate() {
        let g = v.tile.as_ptr().add(r * v.ld);
        let i = v.row0 + r as u32;
        let vns = _mm512_set1_ps(nsr);
        let mut vrth = _mm512_set1_ps(top.worst());
        let mut j = 0;
        while j < n_full {
            // SAFETY: j + 32 <= n_full <= n, the length of this tile row, of `nt` and of
            // `col_th` (asserted above).
            let a0 = _mm512_add_ps(_mm512_add_ps(vns, _mm512_loadu_ps(nt.add(j))), _mm512_loadu_ps(g.add(j)));
            let a1 = _mm512_add_ps(
                _mm512_add_ps(vns, _mm512_loadu_ps(nt.add(j + LANES))),
                _mm512_loadu_ps(g.add(j + LANES)),
            );
            let mut m0 = _mm512_cmp_ps_mask::<_CMP_LE_OQ>(a0, vrth);
            let mut m1 = _mm512_cmp_ps_mask::<_CMP_LE_OQ>(a1, vrth);
            if COLS {
                let th = col_th.as_ptr();
                m0 |= _mm512_cmp_ps_mask::<_CMP_LE_OQ>(a0, _mm512_loadu_ps(th.add(j)));
                m1 |= _mm512_cmp_ps_mask::<_CMP_LE_OQ>(a1, _mm512_loadu_ps(th.add(j + LANES)));
            }
            let mut hits = u32::from(m0) | (u32::from(m1) << LANES);
            if hits != 0 {
                let mut a = [0.0f32; 2 * LANES];
                _mm512_storeu_ps(a.as_mut_ptr(), a0);
                _mm512_storeu_ps(a.as_mut_ptr().add(LANES), a1);
                while hits != 0 {
                    let k = hits.trailing_zeros() as usize;
                    hits &= hits - 1;
                    top.offer_avx512(a[k], v.col0 + (j + k) as u32);
                    if COLS {
                        let ct = col_top.get_unchecked_mut(j + k);
                        ct.offer_avx512(a[k], i);
                        *col_th.get_unchecked_mut(j + k) = ct.worst();
                    }
                }
                vrth = _mm512_set1_ps(top.worst());
            }
            j += 2 * LANES;
        }
        let gs = std::slice::from_raw_parts(g, n);
        for (jj, (&t, &gv)) in v.nt.iter().zip(gs).enumerate().skip(n_full) {
            offer_both::<COLS>((nsr + t) + gv, i, v.col0 + jj as u32, top, col_th, col_top, jj);
        }
    }
}

/// Exact top-2 of a row's candidates; `None` when the bound cannot prove them complete.
#[inline(always)]
fn rerank_row_body<D: SqDist>(
    s: &[f32],
    target: &[f32],
    dim: usize,
    cand: &RowTop,
    need: usize,
    all_seen: bool,
) -> Option<RowNn> {
    let mut best = Best2::new();
    for k in 0..cand.len() {
        // Candidates come sorted by A <= D: once A exceeds the exact `need`-th distance so far,
        // this and every later candidate is strictly worse, so skip their exact distances.
        let needed = if need == 2 { best.d2 } else { best.d1 };
        if f64::from(cand.val[k]) > needed {
            break;
        }
        let j = cand.idx[k] as usize;
        best.offer(D::sq_dist(s, &target[j * dim..(j + 1) * dim]), j as u32);
    }
    let needed = if need == 2 { best.d2 } else { best.d1 };
    // Every non-candidate has D >= A >= A_K; strictly above `needed` means it cannot be 1st/2nd.
    (all_seen || f64::from(cand.worst()) > needed).then_some(RowNn { j1: best.i1, d1: best.d1, d2: best.d2 })
}

/// Exact nearest source among a column's candidates; `None` when the bound cannot vouch.
#[inline(always)]
fn rerank_col_body<D: SqDist>(source: &[f32], t: &[f32], dim: usize, cand: &ColTop, all_seen: bool) -> Option<u32> {
    let mut best = Best2::new();
    for k in 0..cand.len() {
        if f64::from(cand.val[k]) > best.d1 {
            break; // as in `rerank_row_body`: the rest cannot beat the nearest so far
        }
        let i = cand.idx[k] as usize;
        best.offer(D::sq_dist(&source[i * dim..(i + 1) * dim], t), i as u32);
    }
    (all_seen || f64::from(cand.worst()) > best.d1).then_some(best.i1)
}

#[inline(always)]
fn scan_row_body<D: SqDist>(s: &[f32], target: &[f32], dim: usize) -> RowNn {
    let mut best = Best2::new();
    for (j, t) in target.chunks_exact(dim).enumerate() {
        best.offer(D::sq_dist(s, t), j as u32);
    }
    RowNn { j1: best.i1, d1: best.d1, d2: best.d2 }
}

#[inline(always)]
fn scan_col_body<D: SqDist>(source: &[f32], t: &[f32], dim: usize) -> u32 {
    let mut best = Best2::new();
    for (i, s) in source.chunks_exact(dim).enumerate() {
        best.offer(D::sq_dist(s, t), i as u32);
    }
    best.i1
}

/// Exact best two `(distance, index)` under the lexicographic order.
struct Best2 {
    d1: f64,
    i1: u32,
    d2: f64,
    i2: u32,
}

impl Best2 {
    #[inline(always)]
    fn new() -> Self {
        Best2 { d1: f64::INFINITY, i1: u32::MAX, d2: f64::INFINITY, i2: u32::MAX }
    }
    #[inline(always)]
    fn offer(&mut self, d: f64, i: u32) {
        let lt = |d: f64, i: u32, e: f64, k: u32| d < e || (d == e && i < k);
        if lt(d, i, self.d1, self.i1) {
            (self.d2, self.i2) = (self.d1, self.i1);
            (self.d1, self.i1) = (d, i);
        } else if lt(d, i, self.d2, self.i2) {
            (self.d2, self.i2) = (d, i);
        }
    }
}

/// The instruction set the hot loops are compiled for, picked once at run time (the build stays
/// portable: no `target-cpu`). Every variant computes bit-identical results; only speed differs.
#[derive(Clone, Copy, Debug)]
enum Isa {
    #[cfg(target_arch = "x86_64")]
    Avx512,
    #[cfg(target_arch = "x86_64")]
    Avx2,
    Base,
}

/// Generates `Isa::$name`, dispatching to `$body` compiled for AVX-512, for AVX2+FMA, or for
/// the baseline (generic over the [`SqDist`] evaluation: intrinsics in the AVX-512 copy). The
/// bodies are `#[inline(always)]`, so each wrapper gets its own vectorised copy.
macro_rules! multiversion {
    ($name:ident, $body:ident, ($($arg:ident : $ty:ty),*) -> $ret:ty) => {
        impl Isa {
            #[inline]
            #[allow(clippy::too_many_arguments)]
            fn $name(self, $($arg: $ty),*) -> $ret {
                #[cfg(target_arch = "x86_64")]
                #[target_feature(enable = "avx512f,avx512vl,avx512bw,avx512dq,avx2,fma,bmi1,bmi2,lzcnt,popcnt")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn v4($($arg: $ty),*) -> $ret { $body::<Avx512Dist>($($arg),*) }
                #[cfg(target_arch = "x86_64")]
                #[target_feature(enable = "avx2,fma,bmi1,bmi2,lzcnt,popcnt")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn v3($($arg: $ty),*) -> $ret { $body::<Portable>($($arg),*) }
                match self {
                    // SAFETY: `Isa::detect` returned this variant only after checking the
                    // features these functions are compiled with.
                    #[cfg(target_arch = "x86_64")]
                    Isa::Avx512 => unsafe { v4($($arg),*) },
                    #[cfg(target_arch = "x86_64")]
                    Isa::Avx2 => unsafe { v3($($arg),*) },
                    Isa::Base => $body::<Portable>($($arg),*),
                }
            }
        }
    };
}

impl Isa {
    /// Every variant this CPU can run (for the tests: all must agree bit for bit).
    #[cfg(test)]
    fn all_supported() -> Vec<Isa> {
        let mut v = vec![Isa::Base];
        #[cfg(target_arch = "x86_64")]
        match Isa::detect() {
            Isa::Avx512 => v.extend([Isa::Avx2, Isa::Avx512]),
            Isa::Avx2 => v.push(Isa::Avx2),
            Isa::Base => {}
        }
        v
    }

    fn detect() -> Isa {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            let v3 = has!("avx2") && has!("fma") && has!("bmi1") && has!("bmi2") && has!("lzcnt") && has!("popcnt");
            if v3 && has!("avx512f") && has!("avx512vl") && has!("avx512bw") && has!("avx512dq") {
                return Isa::Avx512;
            }
            if v3 {
                return Isa::Avx2;
            }
        }
        Isa::Base
    }

    #[inline]
    fn reduce_tile(self, cols: bool, v: &TileView, row_top: &mut [RowTop], col_th: &mut [f32], col_top: &mut [ColTop]) {
        #[cfg(target_arch = "x86_64")]
        if let Isa::Avx512 = self {
            // SAFETY: `Isa::Avx512` is returned by `detect` only when these features exist.
            unsafe {
                if cols {
                    reduce_tile_avx512::<true>(v, row_top, col_th, col_top)
                } else {
                    reduce_tile_avx512::<false>(v, row_top, col_th, col_top)
                }
            }
            return;
        }
        if cols {
            self.reduce_tile_cols(v, row_top, col_th, col_top)
        } else {
            self.reduce_tile_rows(v, row_top, col_th, col_top)
        }
    }
}

#[inline(always)]
fn reduce_rows_only<D: SqDist>(v: &TileView, row_top: &mut [RowTop], col_th: &mut [f32], col_top: &mut [ColTop]) {
    reduce_tile_body::<false>(v, row_top, col_th, col_top)
}
#[inline(always)]
fn reduce_rows_cols<D: SqDist>(v: &TileView, row_top: &mut [RowTop], col_th: &mut [f32], col_top: &mut [ColTop]) {
    reduce_tile_body::<true>(v, row_top, col_th, col_top)
}

multiversion!(reduce_tile_rows, reduce_rows_only, (v: &TileView, row_top: &mut [RowTop], col_th: &mut [f32], col_top: &mut [ColTop]) -> ());
multiversion!(reduce_tile_cols, reduce_rows_cols, (v: &TileView, row_top: &mut [RowTop], col_th: &mut [f32], col_top: &mut [ColTop]) -> ());
multiversion!(rerank_row, rerank_row_body, (s: &[f32], target: &[f32], dim: usize, cand: &RowTop, need: usize, all_seen: bool) -> Option<RowNn>);
multiversion!(rerank_col, rerank_col_body, (source: &[f32], t: &[f32], dim: usize, cand: &ColTop, all_seen: bool) -> Option<u32>);
multiversion!(scan_row, scan_row_body, (s: &[f32], target: &[f32], dim: usize) -> RowNn);
multiversion!(scan_col, scan_col_body, (source: &[f32], t: &[f32], dim: usize) -> u32);

#[cfg(test)]
mod tests {
    use super::*;

    /// splitmix64: a seeded generator small enough to inline here (no dev-dependency).
    struct Rng(u64);
    impl Rng {
        fn next_u64(&mut self) -> u64 {
            crate::rng::splitmix64(&mut self.0)
        }
        /// Uniform in [-1, 1).
        fn uniform(&mut self) -> f32 {
            (self.next_u64() >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        }
        fn below(&mut self, n: u64) -> u64 {
            self.next_u64() % n
        }
    }

    fn random(rng: &mut Rng, n: usize, dim: usize) -> Vec<f32> {
        (0..n * dim).map(|_| rng.uniform()).collect()
    }

    fn normalised(rng: &mut Rng, n: usize, dim: usize) -> Vec<f32> {
        let mut v = random(rng, n, dim);
        for r in v.chunks_mut(dim) {
            let norm = r.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
            r.iter_mut().for_each(|x| *x /= norm);
        }
        v
    }

    /// Small integers in [-range, range]: many exactly equal distances.
    fn integers(rng: &mut Rng, n: usize, dim: usize, range: u64) -> Vec<f32> {
        (0..n * dim).map(|_| rng.below(2 * range + 1) as f32 - range as f32).collect()
    }

    /// Rows drawn (with repetition) from `distinct` base rows: exact duplicates.
    fn duplicated(rng: &mut Rng, n: usize, dim: usize, distinct: usize) -> Vec<f32> {
        let base = random(rng, distinct, dim);
        (0..n)
            .flat_map(|_| {
                let k = rng.below(distinct as u64) as usize;
                base[k * dim..(k + 1) * dim].to_vec()
            })
            .collect()
    }

    /// The brute-force oracle: every distance by `exact_sq_dist`, ties by the lower index.
    fn oracle(source: &[f32], target: &[f32], dim: usize, options: &MatchOptions) -> Matches {
        let n_s = source.len() / dim;
        let n_t = target.len() / dim;
        let d: Vec<Vec<f64>> = (0..n_s)
            .map(|i| {
                (0..n_t)
                    .map(|j| exact_sq_dist(&source[i * dim..(i + 1) * dim], &target[j * dim..(j + 1) * dim]))
                    .collect()
            })
            .collect();
        let mut out = Matches::default();
        for i in 0..n_s {
            let mut order: Vec<usize> = (0..n_t).collect();
            order.sort_by(|&a, &b| d[i][a].partial_cmp(&d[i][b]).unwrap().then(a.cmp(&b)));
            let j = order[0];
            let (d1, d2) = (d[i][j], order.get(1).map_or(f64::INFINITY, |&k| d[i][k]));
            let back = (0..n_s).min_by(|&a, &b| d[a][j].partial_cmp(&d[b][j]).unwrap().then(a.cmp(&b))).unwrap();
            if options.mutual && back != i {
                continue;
            }
            if let Some(r) = options.ratio {
                let keep = d1.sqrt() < f64::from(r) * d2.sqrt();
                if !keep {
                    continue;
                }
            }
            out.pairs.push([i as u32, j as u32]);
            out.distances.push(d1 as f32);
        }
        out
    }

    const OPTIONS: [MatchOptions; 5] = [
        MatchOptions { mutual: true, ratio: None },
        MatchOptions { mutual: false, ratio: None },
        MatchOptions { mutual: true, ratio: Some(0.8) },
        MatchOptions { mutual: false, ratio: Some(0.9) },
        MatchOptions { mutual: false, ratio: Some(1.0) },
    ];

    fn check(source: &[f32], target: &[f32], dim: usize, what: &str) {
        for options in &OPTIONS {
            let got = putative_matches(source, target, dim, options).unwrap();
            let want = oracle(source, target, dim, options);
            assert_eq!(got, want, "{what}, dim {dim}, {options:?}");
            assert!(got.pairs.windows(2).all(|w| w[0][0] < w[1][0]), "sorted by source index");
        }
    }

    #[test]
    fn matches_brute_force_on_random_shapes() {
        let mut rng = Rng(1);
        // (n_source, n_target, dim): tiny, odd, and not multiples of the 256 x 512 tiles.
        let shapes = [
            (1, 1, 1),
            (1, 2, 3),
            (2, 1, 3),
            (2, 2, 32),
            (7, 5, 128),
            (300, 257, 3),
            (513, 1100, 32),
            (257, 515, 33),
            (1000, 3, 1),
            (3, 1000, 128),
            (60, 530, 1000),
            (5, 4, 1024),
        ];
        for &(n_s, n_t, dim) in &shapes {
            let s = normalised(&mut rng, n_s, dim);
            let t = normalised(&mut rng, n_t, dim);
            check(&s, &t, dim, &format!("normalised {n_s} x {n_t}"));
            let s = random(&mut rng, n_s, dim);
            let t = random(&mut rng, n_t, dim);
            check(&s, &t, dim, &format!("uniform {n_s} x {n_t}"));
        }
    }

    #[test]
    fn ties_go_to_the_lower_index() {
        let mut rng = Rng(2);
        for &(n_s, n_t, dim, range) in &[(400, 600, 3, 1), (300, 700, 1, 3), (520, 530, 8, 1), (50, 40, 2, 1)] {
            let s = integers(&mut rng, n_s, dim, range);
            let t = integers(&mut rng, n_t, dim, range);
            check(&s, &t, dim, &format!("integers {n_s} x {n_t} in +-{range}"));
        }
        for &(n_s, n_t, dim, distinct) in &[(300, 600, 32, 20), (600, 300, 128, 7), (100, 100, 3, 1)] {
            let s = duplicated(&mut rng, n_s, dim, distinct);
            let mut t = duplicated(&mut rng, n_t, dim, distinct);
            // Some targets equal to some sources: zero distances, tied.
            t[..dim * 5].copy_from_slice(&s[..dim * 5]);
            check(&s, &t, dim, &format!("duplicated {n_s} x {n_t} from {distinct}"));
        }
        // All identical: everything ties; the answer is (0, 0) only with mutual.
        let s = vec![0.5f32; 10 * 4];
        let t = vec![0.25f32; 7 * 4];
        check(&s, &t, 4, "all equal");
        let got = putative_matches(&s, &t, 4, &MatchOptions::default()).unwrap();
        assert_eq!(got.pairs, vec![[0, 0]]);
    }

    #[test]
    fn extreme_magnitudes_stay_exact() {
        let mut rng = Rng(3);
        // Huge values: beyond the f32 product's range, exact path.
        let s: Vec<f32> = random(&mut rng, 40, 16).iter().map(|x| x * 1e19).collect();
        let t: Vec<f32> = random(&mut rng, 50, 16).iter().map(|x| x * 1e19).collect();
        check(&s, &t, 16, "huge");
        // Tiny values (subnormal products): the bound's absolute term forces exact scans.
        let s: Vec<f32> = random(&mut rng, 40, 16).iter().map(|x| x * 1e-22).collect();
        let t: Vec<f32> = random(&mut rng, 50, 16).iter().map(|x| x * 1e-22).collect();
        check(&s, &t, 16, "tiny");
        // Mixed scales: a few long vectors among unit ones.
        let mut s = normalised(&mut rng, 300, 32);
        let mut t = normalised(&mut rng, 600, 32);
        s[..32].iter_mut().for_each(|x| *x *= 1e6);
        t[64..96].iter_mut().for_each(|x| *x *= 1e6);
        check(&s, &t, 32, "mixed scales");
    }

    #[test]
    fn same_result_for_any_thread_count() {
        let mut rng = Rng(4);
        let cases = [
            (normalised(&mut rng, 700, 32), normalised(&mut rng, 1500, 32), 32),
            (integers(&mut rng, 800, 3, 1), integers(&mut rng, 900, 3, 1), 3),
            (normalised(&mut rng, 20, 64), normalised(&mut rng, 3000, 64), 64),
        ];
        for (s, t, dim) in &cases {
            for options in &OPTIONS {
                let run = |threads| {
                    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
                    pool.install(|| putative_matches(s, t, *dim, options).unwrap())
                };
                let one = run(1);
                assert_eq!(one, run(4), "dim {dim}, {options:?}");
                assert_eq!(one, run(3), "dim {dim}, {options:?}");
                assert_eq!(one, oracle(s, t, *dim, options), "dim {dim}, {options:?}");
            }
        }
    }

    #[test]
    fn every_instruction_set_gives_the_same_answer() {
        let mut rng = Rng(6);
        let cases = [
            (normalised(&mut rng, 600, 128), normalised(&mut rng, 1100, 128), 128),
            (integers(&mut rng, 700, 3, 1), integers(&mut rng, 530, 3, 1), 3),
            (duplicated(&mut rng, 300, 17, 9), duplicated(&mut rng, 555, 17, 9), 17),
        ];
        for (s, t, dim) in &cases {
            let runs: Vec<_> = Isa::all_supported()
                .into_iter()
                .map(|isa| {
                    let nn = nearest_neighbors(s, t, *dim, true, true, isa, &Stop::default());
                    (nn.rows, nn.cols, nn.fallbacks)
                })
                .collect();
            assert!(runs.windows(2).all(|w| w[0] == w[1]), "dim {dim}: {:?}", Isa::all_supported());
        }
    }

    #[test]
    fn every_distance_variant_is_bit_identical() {
        let mut rng = Rng(8);
        #[cfg(target_arch = "x86_64")]
        if let Isa::Avx512 = Isa::detect() {
            for len in (1..=40).chain([127, 128, 1000, 1024]) {
                for _ in 0..20 {
                    let (a, b) = (random(&mut rng, 1, len), random(&mut rng, 1, len));
                    assert_eq!(Avx512Dist::sq_dist(&a, &b).to_bits(), sq_dist_body(&a, &b).to_bits(), "len {len}");
                }
            }
        }
        let _ = &mut rng;
    }

    #[test]
    fn ratio_with_a_single_target_passes() {
        let s = [0.0f32, 1.0, 2.0, 3.0];
        let t = [1.0f32, 1.0];
        let got = putative_matches(&s, &t, 2, &MatchOptions { mutual: false, ratio: Some(0.5) }).unwrap();
        assert_eq!(got.pairs, vec![[0, 0], [1, 0]]);
        assert_eq!(got.distances, vec![1.0, 5.0]);
        // Two targets at the same distance: ambiguous, rejected (even at ratio 1).
        let t = [1.0f32, 0.0, -1.0, 0.0];
        let got = putative_matches(&[0.0, 0.0], &t, 2, &MatchOptions { mutual: false, ratio: Some(1.0) }).unwrap();
        assert!(got.pairs.is_empty());
    }

    #[test]
    fn bad_inputs_are_errors() {
        let ok = [0.0f32; 6];
        let opts = MatchOptions::default();
        let shape = |r: Result<Matches, EngineError>, name: &str| match r {
            Err(e @ EngineError::Shape { .. }) => assert_eq!(e.argument(), name, "{e}"),
            other => panic!("expected a Shape error on {name}, got {other:?}"),
        };
        shape(putative_matches(&[], &ok, 3, &opts), "desc_source");
        shape(putative_matches(&ok, &[], 3, &opts), "desc_target");
        let e = putative_matches(&[], &ok, 3, &opts).unwrap_err();
        assert!(e.to_string().contains("at least one descriptor"), "{e}");
        shape(putative_matches(&ok, &ok, 0, &opts), "desc_source");
        shape(putative_matches(&vec![0.0; 2050], &vec![0.0; 2050], 1025, &opts), "desc_source");
        shape(putative_matches(&ok, &ok, 4, &opts), "desc_source");
        shape(putative_matches(&ok, &ok[..4], 3, &opts), "desc_target");
        let mut bad = ok;
        bad[4] = f32::NAN;
        match putative_matches(&ok, &bad, 3, &opts) {
            Err(EngineError::NonFinite { name: "desc_target", index: 4, value }) => assert!(value.is_nan()),
            other => panic!("{other:?}"),
        }
        bad[4] = f32::NEG_INFINITY;
        match putative_matches(&bad, &ok, 3, &opts) {
            Err(EngineError::NonFinite { name: "desc_source", index: 4, value }) => assert_eq!(value, f64::NEG_INFINITY),
            other => panic!("{other:?}"),
        }
        for r in [0.0, -0.5, 1.5, f32::NAN, f32::INFINITY] {
            match putative_matches(&ok, &ok, 3, &MatchOptions { mutual: true, ratio: Some(r) }) {
                Err(e @ EngineError::OutOfRange { .. }) => assert_eq!(e.argument(), "ratio"),
                other => panic!("ratio {r}: {other:?}"),
            }
        }
        assert!(putative_matches(&ok, &ok, 3, &MatchOptions { mutual: true, ratio: Some(1.0) }).is_ok());
    }

    #[test]
    fn fallbacks_are_rare_on_random_data_and_happen_on_ties() {
        let mut rng = Rng(5);
        let (s, t) = (normalised(&mut rng, 600, 32), normalised(&mut rng, 1200, 32));
        assert_eq!(nearest_neighbors(&s, &t, 32, true, true, Isa::detect(), &Stop::default()).fallbacks, 0);
        let (s, t) = (normalised(&mut rng, 300, 128), normalised(&mut rng, 300, 128));
        assert_eq!(nearest_neighbors(&s, &t, 128, true, true, Isa::detect(), &Stop::default()).fallbacks, 0);
        // Five identical targets, not grouped: the 4 row candidates cannot be certified.
        let s = integers(&mut rng, 50, 4, 2);
        let t = [1.0f32, 2.0, 0.0, -1.0].repeat(5);
        assert!(nearest_distinct(&s, &t, 4, true, true, Isa::detect(), &Stop::default()).fallbacks >= 50);
        // Grouped (what `putative_matches` does), they are one target and nothing falls back.
        assert_eq!(nearest_neighbors(&s, &t, 4, true, true, Isa::detect(), &Stop::default()).fallbacks, 0);
    }

    #[test]
    fn zero_and_repeated_descriptors_are_grouped() {
        let mut rng = Rng(7);
        let (mut s, mut t) = (normalised(&mut rng, 700, 33), normalised(&mut rng, 900, 33));
        // 20% all-zero rows on both sides (FPFH of isolated points), a -0.0 among them, and a
        // few repeated rows.
        s[33 * 100..33 * 240].fill(0.0);
        t[33 * 500..33 * 680].fill(0.0);
        s[33 * 150] = -0.0;
        let row: Vec<f32> = t[..33].to_vec();
        t[33 * 700..33 * 701].copy_from_slice(&row);
        s[33 * 10..33 * 11].copy_from_slice(&row);
        s[33 * 20..33 * 21].copy_from_slice(&row);
        check(&s, &t, 33, "zeros and repeats");
        // At most the zero source row, whose distances to unit targets are all 1 within rounding
        // (a genuine near-tie: the bound rightly refuses to certify it), and likewise the zero
        // target column.
        assert!(nearest_neighbors(&s, &t, 33, true, true, Isa::detect(), &Stop::default()).fallbacks <= 2);
    }

    #[test]
    fn shrunk_norms_are_lower_bounds() {
        let c = ErrorBound::relative(128);
        for &x in &[0.0, 1e-40, 1e-30, 1.0, 3.0, 1e20, 1e35] {
            let f = ErrorBound::shrunk_norm(x, c);
            assert!(f64::from(f) <= x * (1.0 - c) - ErrorBound::ABSOLUTE, "{x} -> {f}");
        }
    }
}
