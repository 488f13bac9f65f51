//! rmbp_rs: the matching engine behind the `rmbp_rs` Python package.
//!
//! The stages follow Zhou et al., "Learning and Matching Multi-View Descriptors for Registration
//! of Point Clouds" (ECCV 2018):
//!
//! * [`matching`]: putative matches of descriptors (mutual nearest neighbours, optional Lowe ratio);
//! * [`neighbors`]: 3-D neighbour ranks among the matched points of each cloud (kd-tree);
//! * [`graph`]: the RMBP graph of compatible and incompatible matches (paper section 4.1);
//! * [`bp`]: loopy belief propagation on that graph (paper section 4.2);
//! * [`rmbp`]: the filter that ties graph and belief propagation together;
//! * [`authors`]: the authors' published RMBP, step by step, for users who need that method;
//! * [`ransac`]: a rigid transform from the kept matches (3-point RANSAC + Kabsch refit);
//! * [`similarity`]: the scale-free consensus step (a similarity by least median of squares);
//! * [`match_file`]: the authors' match-file format, read and written.
//!
//! No module here depends on PyO3; the one binding file is `python.rs`, built only with the
//! `python` feature (maturin turns it on).
#![warn(missing_docs)]

pub mod authors;
pub mod bp;
pub mod cancel;
pub mod error;
pub mod graph;
pub mod match_file;
pub mod matching;
pub mod neighbors;
mod prefetch;
mod profile;
pub mod ransac;
pub mod rmbp;
pub mod rng;
pub mod similarity;

#[cfg(feature = "python")]
mod python;

pub use error::EngineError;

/// A 3-D point, in metres by convention (nothing in the engine depends on the unit).
pub type Point3 = [f64; 3];
