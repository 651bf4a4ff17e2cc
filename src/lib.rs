//! depsim: direct numerical simulation of dielectric particles in the non-uniform electric
//! field of a microfluidic device (Amah, Janjua & Singh). See ARCHITECTURE.md for the map.

pub mod assembly;
pub mod electrostatics;
pub mod fem;
pub mod linalg;
pub mod mesh;
pub mod scenario;
pub mod reference2d;
pub mod verification;
pub mod output;
pub mod app;
pub mod bench;
pub mod validate;
