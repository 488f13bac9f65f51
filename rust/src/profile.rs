//! Opt-in per-phase timings on stderr (`RMBP_PROFILE` set), shared by the filter's modules so
//! that none of them imports another just for this switch.

/// Whether per-phase timings are printed to stderr (env var `RMBP_PROFILE` set; read once).
pub(crate) fn profiling() -> bool {
    static P: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *P.get_or_init(|| std::env::var_os("RMBP_PROFILE").is_some())
}
