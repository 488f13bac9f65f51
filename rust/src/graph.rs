//! To be written (see rmbp.rs).
