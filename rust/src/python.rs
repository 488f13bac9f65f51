//! The one binding file: converts NumPy arrays to Rust values, validates, releases the GIL, calls
//! the engine, and moves the results back into NumPy. No algorithm lives here.
//!
//! The public Python API (`rmbp_rs.putative_matches`, `rmbp_rs.rmbp`, `rmbp_rs.ransac`) is a thin
//! facade in `python/rmbp_rs/_engine.py` that normalises dtypes and wraps the tuples returned here
//! into frozen dataclasses; these functions are private (`rmbp_rs._core`).

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, Ordering};

use numpy::ndarray::{Array2, Array3, ArrayView2};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArray3, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::create_exception;
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;

use crate::authors::{self, AuthorsConfig};
use crate::matching::{self, MatchOptions};
use crate::ransac::{self, RansacConfig};
use crate::rmbp::{self, RmbpConfig};
use crate::{EngineError, Point3};

create_exception!(
    _core,
    InvalidInputError,
    PyValueError,
    "An argument has the wrong shape, dtype or value; `argument` names it."
);
create_exception!(
    _core,
    EngineFailure,
    PyRuntimeError,
    "The engine hit an internal error (a bug: please report it with the input that caused it)."
);

/// Set in the child after `fork()`: rayon's global pool does not survive a fork (its threads are
/// gone but its registry is not), so a forked child (e.g. a torch DataLoader worker) must not use
/// it. Same approach as huggingface/tokenizers (`utils/parallelism.rs`).
static FORKED: AtomicBool = AtomicBool::new(false);

extern "C" fn mark_forked() {
    FORKED.store(true, Ordering::SeqCst);
}

/// Runs `work` on rayon's global pool, or on a fresh pool in a forked child.
fn run_parallel<T: Send>(work: impl FnOnce() -> T + Send) -> T {
    if FORKED.load(Ordering::SeqCst) {
        match rayon::ThreadPoolBuilder::new().build() {
            Ok(pool) => pool.install(work),
            Err(_) => work(),
        }
    } else {
        work()
    }
}

fn to_py_err(py: Python<'_>, error: EngineError) -> PyErr {
    let err = InvalidInputError::new_err(error.to_string());
    // Best effort: the attribute is a convenience, the message already names the argument.
    let _ = err.value(py).setattr("argument", error.argument());
    err
}

/// Releases the GIL, runs `work` (catching any panic so that it never reaches Python), and maps
/// engine errors to `InvalidInputError`.
fn call_engine<T: Send>(
    py: Python<'_>,
    work: impl FnOnce() -> Result<T, EngineError> + Send,
) -> PyResult<T> {
    let outcome = py.detach(|| run_parallel(|| catch_unwind(AssertUnwindSafe(work))));
    match outcome {
        Ok(Ok(value)) => Ok(value),
        Ok(Err(error)) => Err(to_py_err(py, error)),
        Err(panic) => {
            let what = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".to_string());
            Err(EngineFailure::new_err(format!(
                "internal error in the rmbp_rs engine: {what} (please report this with the input)"
            )))
        }
    }
}

fn shape_err(py: Python<'_>, name: &'static str, expected: &str, actual: &[usize]) -> PyErr {
    to_py_err(
        py,
        EngineError::Shape { name, expected: expected.to_string(), actual: format!("{actual:?}") },
    )
}

/// Copies an (M, 3) array view (any strides) into owned points.
fn points_from(py: Python<'_>, name: &'static str, array: &PyReadonlyArray2<'_, f64>) -> PyResult<Vec<Point3>> {
    let shape = array.shape();
    if shape[1] != 3 {
        return Err(shape_err(py, name, "shape (M, 3)", shape));
    }
    let view: ArrayView2<'_, f64> = array.as_array();
    Ok(view.outer_iter().map(|row| [row[0], row[1], row[2]]).collect())
}

/// Copies an (N, D) float32 array view (any strides) into a row-major buffer.
fn rows_from(array: &PyReadonlyArray2<'_, f32>) -> Vec<f32> {
    match array.as_slice() {
        Ok(slice) => slice.to_vec(),
        Err(_) => array.as_array().iter().copied().collect(),
    }
}

/// Putative matches of `desc_source` (N, D) against `desc_target` (M, D), float32.
/// Returns `(pairs (K, 2) int64, distances (K,) float32)`.
#[pyfunction]
#[pyo3(name = "putative_matches", signature = (desc_source, desc_target, *, mutual, ratio))]
fn py_putative_matches<'py>(
    py: Python<'py>,
    desc_source: PyReadonlyArray2<'py, f32>,
    desc_target: PyReadonlyArray2<'py, f32>,
    mutual: bool,
    ratio: Option<f32>,
) -> PyResult<(Bound<'py, PyArray2<i64>>, Bound<'py, PyArray1<f32>>)> {
    let (shape_source, shape_target) = (desc_source.shape().to_vec(), desc_target.shape().to_vec());
    if shape_source[1] != shape_target[1] {
        return Err(shape_err(
            py,
            "desc_target",
            &format!("the dimension of desc_source, shape (M, {})", shape_source[1]),
            &shape_target,
        ));
    }
    for (name, shape) in [("desc_source", &shape_source), ("desc_target", &shape_target)] {
        if shape[0] == 0 || shape[1] == 0 {
            return Err(shape_err(py, name, "at least one descriptor of at least one value", shape));
        }
    }
    let dim = shape_source[1];
    let (source, target) = (rows_from(&desc_source), rows_from(&desc_target));
    let options = MatchOptions { mutual, ratio };
    let matches = call_engine(py, move || matching::putative_matches(&source, &target, dim, &options))?;
    let count = matches.pairs.len();
    let flat: Vec<i64> = matches.pairs.iter().flat_map(|p| [p[0] as i64, p[1] as i64]).collect();
    let pairs = Array2::from_shape_vec((count, 2), flat)
        .map_err(|e| EngineFailure::new_err(format!("internal error: {e}")))?
        .into_pyarray(py);
    Ok((pairs, matches.distances.into_pyarray(py)))
}

/// RMBP on matches `points_source[i] <-> points_target[i]`. Returns
/// `(belief, inliers, iterations, converged, num_compatible, num_incompatible, lambda)`.
#[pyfunction]
#[pyo3(name = "rmbp", signature = (points_source, points_target, prior, *, k, l, max_compatible, max_incompatible,
    lambda_, max_iterations, tolerance, belief_threshold, mutual_neighbors, cascade, cascade_min_matches,
    cascade_k, cascade_max_incompatible, refine_rounds, rigid_tolerance, rigid_distance, consensus_distance, far_sample_rank, far_exact_below))]
#[allow(clippy::too_many_arguments, clippy::type_complexity)]
fn py_rmbp<'py>(
    py: Python<'py>,
    points_source: PyReadonlyArray2<'py, f64>,
    points_target: PyReadonlyArray2<'py, f64>,
    prior: Option<PyReadonlyArray1<'py, f64>>,
    k: Option<usize>,
    l: Option<usize>,
    max_compatible: usize,
    max_incompatible: usize,
    lambda_: Option<f64>,
    max_iterations: usize,
    tolerance: f64,
    belief_threshold: f64,
    mutual_neighbors: bool,
    cascade: bool,
    cascade_min_matches: usize,
    cascade_k: Option<usize>,
    cascade_max_incompatible: Option<usize>,
    refine_rounds: usize,
    rigid_tolerance: Option<f64>,
    rigid_distance: Option<f64>,
    consensus_distance: Option<f64>,
    far_sample_rank: usize,
    far_exact_below: usize,
) -> PyResult<RmbpOutput<'py>> {
    let source = points_from(py, "points_source", &points_source)?;
    let target = points_from(py, "points_target", &points_target)?;
    let prior: Option<Vec<f64>> = prior.map(|p| p.as_array().iter().copied().collect());
    let config = RmbpConfig {
        k,
        l,
        max_compatible,
        max_incompatible,
        lambda: lambda_,
        max_iterations,
        tolerance,
        belief_threshold,
        mutual_neighbors,
        cascade,
        cascade_min_matches,
        cascade_k,
        cascade_max_incompatible,
        refine_rounds,
        rigid_tolerance,
        rigid_distance,
        consensus_distance,
        far_sample_rank,
        far_exact_below,
    };
    let result = call_engine(py, move || rmbp::rmbp(&source, &target, prior.as_deref(), &config))?;
    Ok(rmbp_output(py, result))
}

/// The tuple both RMBP bindings return.
type RmbpOutput<'py> = (Bound<'py, PyArray1<f64>>, Bound<'py, PyArray1<bool>>, usize, bool, usize, usize, f64);

fn rmbp_output(py: Python<'_>, result: rmbp::RmbpResult) -> RmbpOutput<'_> {
    (
        result.belief.into_pyarray(py),
        result.inliers.into_pyarray(py),
        result.iterations,
        result.converged,
        result.num_compatible,
        result.num_incompatible,
        result.lambda,
    )
}

/// The authors' RMBP ([`crate::authors`]). Returns the same tuple as `rmbp`.
#[pyfunction]
#[pyo3(name = "rmbp_authors", signature = (points_source, points_target, prior, *, k, l, max_compatible, max_incompatible, max_iterations, belief_threshold))]
#[allow(clippy::too_many_arguments, clippy::type_complexity)]
fn py_rmbp_authors<'py>(
    py: Python<'py>,
    points_source: PyReadonlyArray2<'py, f64>,
    points_target: PyReadonlyArray2<'py, f64>,
    prior: Option<PyReadonlyArray1<'py, f64>>,
    k: Option<usize>,
    l: Option<usize>,
    max_compatible: usize,
    max_incompatible: usize,
    max_iterations: usize,
    belief_threshold: f64,
) -> PyResult<RmbpOutput<'py>> {
    let source = points_from(py, "points_source", &points_source)?;
    let target = points_from(py, "points_target", &points_target)?;
    let prior: Option<Vec<f64>> = prior.map(|p| p.as_array().iter().copied().collect());
    let config = AuthorsConfig { k, l, max_compatible, max_incompatible, iterations: max_iterations, belief_threshold };
    let result = call_engine(py, move || authors::authors_rmbp(&source, &target, prior.as_deref(), &config))?;
    Ok(rmbp_output(py, result))
}

/// RANSAC for `T_target_source`. Returns `(T_target_source (4, 4), inliers, iterations, fitness,
/// inlier_rmse, hypotheses (H, 4, 4), hypothesis_inliers (H,))`.
#[pyfunction]
#[pyo3(name = "ransac", signature = (points_source, points_target, *, max_correspondence_distance, sampling_weights,
    max_iterations, confidence, seed, refit, edge_length_ratio, num_hypotheses))]
#[allow(clippy::too_many_arguments, clippy::type_complexity)]
fn py_ransac<'py>(
    py: Python<'py>,
    points_source: PyReadonlyArray2<'py, f64>,
    points_target: PyReadonlyArray2<'py, f64>,
    max_correspondence_distance: f64,
    sampling_weights: Option<PyReadonlyArray1<'py, f64>>,
    max_iterations: usize,
    confidence: f64,
    seed: u64,
    refit: bool,
    edge_length_ratio: Option<f64>,
    num_hypotheses: usize,
) -> PyResult<(
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray1<bool>>,
    usize,
    f64,
    f64,
    Bound<'py, PyArray3<f64>>,
    Bound<'py, PyArray1<i64>>,
)> {
    let source = points_from(py, "points_source", &points_source)?;
    let target = points_from(py, "points_target", &points_target)?;
    let weights: Option<Vec<f64>> = sampling_weights.map(|w| w.as_array().iter().copied().collect());
    let config = RansacConfig { max_iterations, confidence, seed, refit, edge_length_ratio, num_hypotheses };
    let result = call_engine(py, move || {
        ransac::ransac(&source, &target, max_correspondence_distance, weights.as_deref(), &config)
    })?;
    let flat: Vec<f64> = result.t_target_source.iter().flatten().copied().collect();
    let transform = Array2::from_shape_vec((4, 4), flat)
        .map_err(|e| EngineFailure::new_err(format!("internal error: {e}")))?
        .into_pyarray(py);
    let count = result.hypotheses.len();
    let flat: Vec<f64> = result.hypotheses.iter().flat_map(|(m, _)| m.iter().flatten().copied()).collect();
    let hypotheses = Array3::from_shape_vec((count, 4, 4), flat)
        .map_err(|e| EngineFailure::new_err(format!("internal error: {e}")))?
        .into_pyarray(py);
    let support: Vec<i64> = result.hypotheses.iter().map(|&(_, c)| c as i64).collect();
    Ok((
        transform,
        result.inliers.into_pyarray(py),
        result.iterations,
        result.fitness,
        result.inlier_rmse,
        hypotheses,
        support.into_pyarray(py),
    ))
}

/// Number of threads of the pool the engine runs on.
#[pyfunction]
fn num_threads() -> usize {
    run_parallel(rayon::current_num_threads)
}

#[pymodule]
#[pyo3(name = "_core")]
fn core_module(m: &Bound<'_, PyModule>) -> PyResult<()> {
    // SAFETY: registering a plain function that only stores to an atomic is async-signal-safe.
    unsafe {
        libc::pthread_atfork(None, None, Some(mark_forked));
    }
    let py = m.py();
    m.add("InvalidInputError", py.get_type::<InvalidInputError>())?;
    m.add("EngineFailure", py.get_type::<EngineFailure>())?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_function(wrap_pyfunction!(py_putative_matches, m)?)?;
    m.add_function(wrap_pyfunction!(py_rmbp, m)?)?;
    m.add_function(wrap_pyfunction!(py_rmbp_authors, m)?)?;
    m.add_function(wrap_pyfunction!(py_ransac, m)?)?;
    m.add_function(wrap_pyfunction!(num_threads, m)?)?;
    Ok(())
}
