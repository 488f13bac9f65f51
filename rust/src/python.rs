//! The one binding file: converts NumPy arrays to Rust values, validates, releases the GIL, calls
//! the engine, and moves the results back into NumPy. No algorithm lives here.
//!
//! The public Python API (`rmbp_rs.putative_matches`, `rmbp_rs.rmbp`, `rmbp_rs.ransac`) is a thin
//! facade in `python/rmbp_rs/_engine.py` that normalises dtypes and wraps the tuples returned here
//! into frozen dataclasses; these functions are private (`rmbp_rs._core`).

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, RecvTimeoutError};
use std::sync::Arc;
use std::time::Duration;

use numpy::ndarray::{Array2, Array3, ArrayView2};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArray3, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::create_exception;
use pyo3::exceptions::{PyKeyboardInterrupt, PyRuntimeError, PyValueError};
use pyo3::prelude::*;

use crate::authors::{self, AuthorsConfig};
use crate::cancel;
use crate::match_file;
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

/// How often a call waiting for the engine looks for a pending signal: a short call returns
/// before the first look; an interrupted one stops within this plus the engine's next check.
const SIGNAL_POLL: Duration = Duration::from_millis(50);

/// Stack of the engine's thread: the 8 MiB a Python thread has by default, doubled (the engine
/// ran on the caller's thread before, and nothing in it recurses deeply; room to spare).
const ENGINE_STACK: usize = 16 << 20;

/// Releases the GIL, runs `work` (catching any panic so that it never reaches Python), and maps
/// engine errors to `InvalidInputError`.
///
/// With `interruptible`, `work` runs on a thread of its own, with a stop flag of its own
/// ([`cancel::with_stop_flag`]), while this thread waits and, every [`SIGNAL_POLL`], lets Python
/// run its signal handlers: on Ctrl-C (`KeyboardInterrupt`, main thread only) it sets the flag,
/// waits for the engine to stop at its next check, and raises the interrupt. Before, the GIL-free
/// call ran to its end first (a minute for a 10M-hypothesis RANSAC on noise). The flag is this
/// call's alone: calls in other threads run on. The thread costs about 65 us a call here (a
/// 50-match RANSAC took 33 us, then 100), so calls whose size bounds their time to a few
/// milliseconds ([`interruptible`] says no) run on this thread as before, without a flag.
fn call_engine<T: Send>(
    py: Python<'_>,
    interruptible: bool,
    work: impl FnOnce() -> Result<T, EngineError> + Send,
) -> PyResult<T> {
    let mut interrupt: Option<PyErr> = None;
    let outcome = if interruptible {
        py.detach(|| run_watched(work, &mut interrupt))
    } else {
        Ok(py.detach(|| run_parallel(|| catch_unwind(AssertUnwindSafe(work)))))
    };
    // The signal was taken from Python's queue: it must be raised, whatever the engine returned.
    if let Some(error) = interrupt {
        return Err(error);
    }
    match outcome {
        Ok(Ok(Ok(value))) => Ok(value),
        // Only a flag this call set stops it, and then `interrupt` holds the signal's error.
        Ok(Ok(Err(EngineError::Interrupted))) => Err(PyKeyboardInterrupt::new_err("interrupted")),
        Ok(Ok(Err(error))) => Err(to_py_err(py, error)),
        Ok(Err(panic)) => Err(internal_error(&panic_text(&*panic))),
        Err(what) => Err(internal_error(&what)),
    }
}

type Caught<T> = std::thread::Result<Result<T, EngineError>>;

/// `work` on a thread of its own with a stop flag, this thread polling for signals (GIL released
/// by the caller). `interrupt` receives the signal's error, if one came.
fn run_watched<T: Send>(work: impl FnOnce() -> Result<T, EngineError> + Send, interrupt: &mut Option<PyErr>) -> Result<Caught<T>, String> {
    let flag = Arc::new(AtomicBool::new(false));
    std::thread::scope(|scope| {
        let (done, finished) = mpsc::channel::<()>();
        let worker_flag = flag.clone();
        let worker = std::thread::Builder::new().name("rmbp_rs engine".into()).stack_size(ENGINE_STACK).spawn_scoped(scope, move || {
            let outcome = run_parallel(|| cancel::with_stop_flag(worker_flag, || catch_unwind(AssertUnwindSafe(work))));
            let _ = done.send(());
            outcome
        });
        let worker = match worker {
            Ok(worker) => worker,
            Err(error) => return Err(format!("could not start the engine's thread: {error}")),
        };
        loop {
            match finished.recv_timeout(SIGNAL_POLL) {
                Ok(()) | Err(RecvTimeoutError::Disconnected) => break,
                Err(RecvTimeoutError::Timeout) if interrupt.is_none() => {
                    if let Err(error) = Python::attach(|py| py.check_signals()) {
                        *interrupt = Some(error);
                        flag.store(true, Ordering::SeqCst);
                    }
                }
                Err(RecvTimeoutError::Timeout) => {}
            }
        }
        worker.join().map_err(|panic| panic_text(&*panic))
    })
}

/// Whether a call is worth an interruptible run: `work` counts its elementary steps (point
/// evaluations, descriptor pairs, matches in a graph); below a million they take milliseconds.
fn interruptible(work: f64) -> bool {
    work >= 1e6
}

fn panic_text(panic: &(dyn std::any::Any + Send)) -> String {
    panic
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| panic.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".to_string())
}

fn internal_error(what: &str) -> PyErr {
    EngineFailure::new_err(format!("internal error in the rmbp_rs engine: {what} (please report this with the input)"))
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
    // Descriptor pairs: 1e6 of them at dimension 32 take a few milliseconds.
    let pairs = (source.len() / dim.max(1)) as f64 * (target.len() / dim.max(1)) as f64;
    let matches = call_engine(py, interruptible(pairs), move || matching::putative_matches(&source, &target, dim, &options))?;
    let count = matches.pairs.len();
    let flat: Vec<i64> = matches.pairs.iter().flat_map(|p| [p[0] as i64, p[1] as i64]).collect();
    let pairs = Array2::from_shape_vec((count, 2), flat)
        .map_err(|e| EngineFailure::new_err(format!("internal error: {e}")))?
        .into_pyarray(py);
    Ok((pairs, matches.distances.into_pyarray(py)))
}

/// Every option of `RMBPConfig`, read from the dict `RMBPConfig._engine_options()` gives (one
/// place that knows the field names on each side, for both the array and the match-file entry).
#[derive(FromPyObject)]
#[pyo3(from_item_all)]
struct RmbpOptions {
    algorithm: String,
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
    similarity_consensus: bool,
    far_sample_rank: usize,
    far_exact_below: usize,
}

/// The filter the options ask for, ready to run without the GIL.
enum Filter {
    Ours(RmbpConfig),
    Authors(AuthorsConfig),
}

impl Filter {
    fn from_options(o: RmbpOptions) -> PyResult<Filter> {
        match o.algorithm.as_str() {
            "authors" => Ok(Filter::Authors(AuthorsConfig {
                k: o.k,
                l: o.l,
                max_compatible: o.max_compatible,
                max_incompatible: o.max_incompatible,
                iterations: o.max_iterations,
                belief_threshold: o.belief_threshold,
            })),
            "rmbp_rs" => Ok(Filter::Ours(RmbpConfig {
                k: o.k,
                l: o.l,
                max_compatible: o.max_compatible,
                max_incompatible: o.max_incompatible,
                lambda: o.lambda_,
                max_iterations: o.max_iterations,
                tolerance: o.tolerance,
                belief_threshold: o.belief_threshold,
                mutual_neighbors: o.mutual_neighbors,
                cascade: o.cascade,
                cascade_min_matches: o.cascade_min_matches,
                cascade_k: o.cascade_k,
                cascade_max_incompatible: o.cascade_max_incompatible,
                refine_rounds: o.refine_rounds,
                rigid_tolerance: o.rigid_tolerance,
                rigid_distance: o.rigid_distance,
                consensus_distance: o.consensus_distance,
                similarity_consensus: o.similarity_consensus,
                far_sample_rank: o.far_sample_rank,
                far_exact_below: o.far_exact_below,
            })),
            other => Err(InvalidInputError::new_err(format!(
                "RMBPConfig.algorithm: expected 'rmbp_rs' or 'authors', got {other:?}"
            ))),
        }
    }

    fn run(&self, source: &[Point3], target: &[Point3], prior: Option<&[f64]>) -> Result<rmbp::RmbpResult, EngineError> {
        match self {
            Filter::Ours(config) => rmbp::rmbp(source, target, prior, config),
            Filter::Authors(config) => authors::authors_rmbp(source, target, prior, config),
        }
    }
}

/// RMBP on matches `points_source[i] <-> points_target[i]` (this library's filter or the
/// authors', as `options["algorithm"]` says). Returns
/// `(belief, inliers, iterations, converged, num_compatible, num_incompatible, lambda,
/// similarity)`, the last a 4x4 nested list or `None` (see `RmbpResult::similarity`).
#[pyfunction]
#[pyo3(name = "rmbp", signature = (points_source, points_target, prior, options))]
fn py_rmbp<'py>(
    py: Python<'py>,
    points_source: PyReadonlyArray2<'py, f64>,
    points_target: PyReadonlyArray2<'py, f64>,
    prior: Option<PyReadonlyArray1<'py, f64>>,
    options: RmbpOptions,
) -> PyResult<RmbpOutput<'py>> {
    let filter = Filter::from_options(options)?;
    let source = points_from(py, "points_source", &points_source)?;
    let target = points_from(py, "points_target", &points_target)?;
    let prior: Option<Vec<f64>> = prior.map(|p| p.as_array().iter().copied().collect());
    // About 5 us a match (the 5k speed case): a 2,000-match call is 10 ms.
    let result = call_engine(py, interruptible(500.0 * source.len() as f64), move || filter.run(&source, &target, prior.as_deref()))?;
    Ok((
        result.belief.into_pyarray(py),
        result.inliers.into_pyarray(py),
        result.iterations,
        result.converged,
        result.num_compatible,
        result.num_incompatible,
        result.lambda,
        result.similarity,
    ))
}

/// The engine's defaults (`RmbpConfig::default()`) as the options dict that
/// `RMBPConfig()._engine_options()` gives: `rmbp filter` starts from it without importing the
/// config dataclasses (`dataclasses` and its `inspect` were a third of the command's start-up),
/// and a test checks that the two agree key for key.
#[pyfunction]
#[pyo3(name = "default_rmbp_options")]
fn py_default_rmbp_options(py: Python<'_>) -> PyResult<Bound<'_, pyo3::types::PyDict>> {
    let c = RmbpConfig::default();
    let options = pyo3::types::PyDict::new(py);
    options.set_item("algorithm", "rmbp_rs")?;
    options.set_item("k", c.k)?;
    options.set_item("l", c.l)?;
    options.set_item("max_compatible", c.max_compatible)?;
    options.set_item("max_incompatible", c.max_incompatible)?;
    options.set_item("lambda_", c.lambda)?;
    options.set_item("max_iterations", c.max_iterations)?;
    options.set_item("tolerance", c.tolerance)?;
    options.set_item("belief_threshold", c.belief_threshold)?;
    options.set_item("mutual_neighbors", c.mutual_neighbors)?;
    options.set_item("cascade", c.cascade)?;
    options.set_item("cascade_min_matches", c.cascade_min_matches)?;
    options.set_item("cascade_k", c.cascade_k)?;
    options.set_item("cascade_max_incompatible", c.cascade_max_incompatible)?;
    options.set_item("refine_rounds", c.refine_rounds)?;
    options.set_item("rigid_tolerance", c.rigid_tolerance)?;
    options.set_item("rigid_distance", c.rigid_distance)?;
    options.set_item("consensus_distance", c.consensus_distance)?;
    options.set_item("similarity_consensus", c.similarity_consensus)?;
    options.set_item("far_sample_rank", c.far_sample_rank)?;
    options.set_item("far_exact_below", c.far_exact_below)?;
    Ok(options)
}

/// The tuple `rmbp` returns.
type RmbpOutput<'py> = (Bound<'py, PyArray1<f64>>, Bound<'py, PyArray1<bool>>, usize, bool, usize, usize, f64, Option<[[f64; 4]; 4]>);

/// `rmbp filter` without NumPy: reads and parses the match file at `path` (values are the
/// priors), runs the filter and formats the kept matches with their beliefs as a match file.
/// `label` names the file in error messages. Returns `(kept_text, num_matches, num_kept,
/// iterations, converged, num_compatible, num_incompatible, lambda, similarity)`.
#[pyfunction]
#[pyo3(name = "filter_match_file", signature = (path, label, options))]
#[allow(clippy::type_complexity)]
fn py_filter_match_file(
    py: Python<'_>,
    path: std::path::PathBuf,
    label: String,
    options: RmbpOptions,
) -> PyResult<(String, usize, usize, usize, bool, usize, usize, f64, Option<[[f64; 4]; 4]>)> {
    let filter = Filter::from_options(options)?;
    let text = std::fs::read_to_string(&path).map_err(|error| {
        InvalidInputError::new_err(match error.kind() {
            std::io::ErrorKind::NotFound => format!("match_file: no such file {label}"),
            std::io::ErrorKind::InvalidData => format!("match_file: cannot read {label} (not UTF-8 text)"),
            _ => format!("match_file: cannot read {label} ({error})"),
        })
    })?;
    let rows = py
        .detach(|| run_parallel(|| match_file::parse_match_text(&text)))
        .map_err(|error| InvalidInputError::new_err(format!("match_file: {label}: {error}")))?;
    if rows.values.len() < 2 {
        return Err(InvalidInputError::new_err(format!(
            "match_file: {label}: holds {} match(es), RMBP needs at least 2",
            rows.values.len()
        )));
    }
    // The engine names the column at fault (`prior`, `points_source`); say which file it is in.
    let in_file = |error: PyErr| match error.is_instance_of::<InvalidInputError>(py) {
        true => InvalidInputError::new_err(format!("match_file: {label}: {}", error.value(py))),
        false => error,
    };
    let (result, kept_text) = call_engine(py, interruptible(500.0 * rows.values.len() as f64), move || {
        let result = filter.run(&rows.points_source, &rows.points_target, Some(&rows.values))?;
        let kept: Vec<usize> = (0..rows.values.len()).filter(|&i| result.inliers[i]).collect();
        let pick = |points: &[Point3]| kept.iter().map(|&i| points[i]).collect::<Vec<_>>();
        let beliefs: Vec<f64> = kept.iter().map(|&i| result.belief[i]).collect();
        let kept_text = match_file::format_match_text(&pick(&rows.points_source), &pick(&rows.points_target), &beliefs);
        Ok((result, kept_text))
    })
    .map_err(in_file)?;
    let num_kept = result.inliers.iter().filter(|&&kept| kept).count();
    Ok((
        kept_text,
        result.inliers.len(),
        num_kept,
        result.iterations,
        result.converged,
        result.num_compatible,
        result.num_incompatible,
        result.lambda,
        result.similarity,
    ))
}

/// Parses a match file's `text` into `(points_source (N, 3), points_target (N, 3), values (N,),
/// beliefs (N,) or None)`; `label` names the file in error messages.
#[pyfunction]
#[pyo3(name = "parse_match_text", signature = (text, label))]
#[allow(clippy::type_complexity)]
fn py_parse_match_text<'py>(
    py: Python<'py>,
    text: String,
    label: String,
) -> PyResult<(Bound<'py, PyArray2<f64>>, Bound<'py, PyArray2<f64>>, Bound<'py, PyArray1<f64>>, Option<Bound<'py, PyArray1<f64>>>)> {
    let rows = py
        .detach(|| run_parallel(|| match_file::parse_match_text(&text)))
        .map_err(|error| InvalidInputError::new_err(format!("match_file: {label}: {error}")))?;
    let to_array = |points: Vec<Point3>| {
        let count = points.len();
        Array2::from_shape_vec((count, 3), points.into_iter().flatten().collect())
            .map_err(|e| EngineFailure::new_err(format!("internal error: {e}")))
            .map(|array| array.into_pyarray(py))
    };
    let beliefs = rows.beliefs.map(|beliefs| beliefs.into_pyarray(py));
    Ok((to_array(rows.points_source)?, to_array(rows.points_target)?, rows.values.into_pyarray(py), beliefs))
}

/// The match-file text of the rows (Python-`repr` floats, so a round trip is exact).
#[pyfunction]
#[pyo3(name = "format_match_text", signature = (points_source, points_target, values))]
fn py_format_match_text<'py>(
    py: Python<'py>,
    points_source: PyReadonlyArray2<'py, f64>,
    points_target: PyReadonlyArray2<'py, f64>,
    values: PyReadonlyArray1<'py, f64>,
) -> PyResult<String> {
    let source = points_from(py, "points_source", &points_source)?;
    let target = points_from(py, "points_target", &points_target)?;
    let values: Vec<f64> = values.as_array().iter().copied().collect();
    if target.len() != source.len() || values.len() != source.len() {
        return Err(shape_err(py, "values", &format!("{} rows like points_source", source.len()), &[target.len(), values.len()]));
    }
    Ok(py.detach(|| match_file::format_match_text(&source, &target, &values)))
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
    // Point evaluations at most: hypotheses times matches.
    let steps = max_iterations as f64 * source.len() as f64;
    let result = call_engine(py, interruptible(steps), move || {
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
    m.add_function(wrap_pyfunction!(py_filter_match_file, m)?)?;
    m.add_function(wrap_pyfunction!(py_default_rmbp_options, m)?)?;
    m.add_function(wrap_pyfunction!(py_parse_match_text, m)?)?;
    m.add_function(wrap_pyfunction!(py_format_match_text, m)?)?;
    m.add_function(wrap_pyfunction!(py_ransac, m)?)?;
    m.add_function(wrap_pyfunction!(num_threads, m)?)?;
    Ok(())
}
