//! depsim-cli: the `depsim` command line over the library `depsim` and the cases of
//! `depsim-validation`: the commands (`field`, `run`, `cm`, `params`, `validate`, `bench`,
//! `convergence`, `compare`), the progress bar, Ctrl-C and checkpoints of a run, its
//! pictures. The binary itself is src/main.rs (clap). See ARCHITECTURE.md for the map.

#![allow(clippy::needless_range_loop)]

pub mod app;
pub mod bench;
pub mod cm;
pub mod convergence;
#[cfg(feature = "mpi")]
pub mod distributed;
pub mod measure;
#[cfg(feature = "mpi")]
mod mpi_particles;
#[cfg(feature = "mpi")]
pub mod mpi_run;
pub mod params;
pub mod pictures;
pub mod run;
pub mod sweep;
pub mod validate;
