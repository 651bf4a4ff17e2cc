//! depsim on MPI ranks.
//!
//! `slab`: the decomposition of the box into slabs of grid planes, one per rank (owned cells
//! and nodes, ghosts, the rank's local mesh, the halo's index maps of the P2 nodes and of the
//! P1 vertices); `coarse`: the global coarse grid of the two-level preconditioners and its
//! interpolation at a rank's nodes; `rigid`, the particles' rigid-body operator on a slab;
//! `window`, a box of cells around a point with its nodes in the global numbering. These
//! without MPI. With the feature `mpi`: `potential`,
//! the distributed potential solve on them; `field`, the particle-free field recovered on
//! each slab and sampled where it is held; `stokes`, the distributed Stokes step; `flow`,
//! the flow step (the Stokes step and the advection); `particles`, the step with particles
//! replicated on every rank (their loads, the rigid-body operator in the Stokes step, the
//! DLM step, the move); `shells`, the patch method's Maxwell-stress force on the slabs (the
//! shells on the mesh's cells from the potentials gathered on a box around each, the refined
//! patches); `mst`, the Maxwell-stress stage of a run (the potential with the moving
//! particles, the lagged patch correction, its checkpoint).
#![warn(missing_docs)]
// Component loops index several arrays by the same component, as the library does.
#![allow(clippy::needless_range_loop)]

#[cfg(feature = "mpi")]
pub mod ac;
pub mod coarse;
#[cfg(feature = "mpi")]
pub mod field;
#[cfg(feature = "mpi")]
pub mod flow;
#[cfg(feature = "mpi")]
pub mod mst;
#[cfg(feature = "mpi")]
pub mod particles;
#[cfg(feature = "mpi")]
pub mod potential;
pub mod rigid;
#[cfg(feature = "mpi")]
pub mod shells;
pub mod slab;
#[cfg(feature = "mpi")]
pub mod stokes;
pub mod window;
