//! depsim on MPI ranks.
#![warn(missing_docs)]
//!
//! `slab`: the decomposition of the box into slabs of grid planes, one per rank (owned cells
//! and nodes, ghosts, the rank's local mesh, the halo's index maps), without MPI. With the
//! feature `mpi`: `potential`, the distributed potential solve on it.

pub mod coarse;
#[cfg(feature = "mpi")]
pub mod potential;
pub mod slab;
