//! depsim-validation: every verification and validation case of the depsim library, each
//! returning [`verification::Check`]s (computed against reference, tolerance, pass/fail), the
//! independent 2D reference solver, and the case list that `depsim validate` runs. It imports
//! the library `depsim` and nothing of the command line. See ARCHITECTURE.md for the map.

// Element kernels index small fixed arrays by the same loop variable on several arrays at
// once (nodes, axes, barycentric components); iterator chains would hide the formulas.
#![allow(clippy::needless_range_loop)]

pub mod ac_cases;
pub mod cm_cases;
pub mod flow_validation;
pub mod force_cases;
pub mod measurements;
pub mod reference2d;
pub mod stokes_cases;
pub mod validate;
pub mod verification;
