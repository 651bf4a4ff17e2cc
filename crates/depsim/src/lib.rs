//! depsim: direct numerical simulation of dielectric particles in the non-uniform electric
//! field of a microfluidic device (Amah, Janjua & Singh): the library (mesh, elements,
//! assembly, linear algebra, the potential, the forces, Stokes, the particles, the coupled
//! step, scenarios, output). It imports neither the validation cases (crate
//! `depsim-validation`) nor the command line (crate `depsim-cli`). See ARCHITECTURE.md for
//! the map.

#![warn(missing_docs)]
// Element kernels index small fixed arrays by the same loop variable on several arrays at
// once (nodes, axes, barycentric components); iterator chains would hide the formulas.
#![allow(clippy::needless_range_loop)]

pub mod assembly;
pub mod checkpoint;
pub mod dielectric;
pub mod duct;
pub mod electrostatics;
pub mod fate;
pub mod fem;
pub mod field_study;
pub mod flow;
pub mod forces;
pub mod limits;
pub mod linalg;
pub mod mesh;
pub mod neighbours;
pub mod output;
pub mod params;
pub mod particles;
pub mod resources;
pub mod scenario;
pub mod simulation;
pub mod stokes;
