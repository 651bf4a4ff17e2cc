//! depsim: direct numerical simulation of dielectric particles in the non-uniform electric
//! field of a microfluidic device (Amah, Janjua & Singh). See ARCHITECTURE.md for the map.

// Element kernels index small fixed arrays by the same loop variable on several arrays at
// once (nodes, axes, barycentric components); iterator chains would hide the formulas.
#![allow(clippy::needless_range_loop)]

pub mod app;
pub mod assembly;
pub mod bench;
pub mod checkpoint;
pub mod cm;
pub mod convergence;
pub mod dielectric;
pub mod electrostatics;
pub mod fate;
pub mod fem;
pub mod flow;
pub mod flow_validation;
pub mod forces;
pub mod limits;
pub mod linalg;
pub mod mesh;
pub mod output;
pub mod params;
pub mod particles;
pub mod pictures;
pub mod reference2d;
pub mod resources;
pub mod run;
pub mod scenario;
pub mod simulation;
pub mod stokes;
pub mod validate;
pub mod verification;
