//! The flow step with particles (`depsim::flow::FlowSolver::step`) on MPI ranks, the
//! particles replicated: every rank holds every particle (`RigidBody`) and takes the same
//! decisions with the serial code on the same numbers.
//!
//! 0. The loads and the predicted positions (`depsim::flow::ParticleMotion::predict`) and the
//!    collocation points there (`depsim::particles::Dlm::prepare` on the global mesh's lines):
//!    the same on every rank.
//! 1. The Stokes step with the rigid-body operator (`RigidOperator::rebuild`, every rank the
//!    whole operator in the global numbering): its right-hand side onto the owned rows, its
//!    product in every operator application of the distributed GMRES
//!    ([`crate::stokes::DistributedStokes::set_rigid`]: the ranks' parts of the velocity at
//!    the points all-reduced, 3 values a point). The serial preconditioner's particle blocks
//!    and its pressure weights inside the particles are not used on ranks: the velocity
//!    block is the Chebyshev polynomial of `D^{-1} (A + A_pen)` (its interval estimated when
//!    the particles come and every `INTERVAL_STEPS` steps, as the serial loop's); GMRES
//!    converges to the same tolerance.
//! 2. The advection ([`crate::flow`]).
//! 3. The rigid fit of the velocity (point values all-reduced), then the DLM step on the
//!    nodes its points interpolate from: their velocity gathered onto every rank (one
//!    all-reduction of 3 values a node), the serial `Dlm::step_on_nodes` run on every rank
//!    on those nodes (identical arithmetic on identical numbers: identical particle
//!    velocities), each rank taking back its local nodes (owned and ghosts: the same values
//!    everywhere, so no halo exchange). Then the move (`ParticleMotion::advance`).
//!
//! After the step rank 0's particles are broadcast and each rank measures how far its own
//! differ ([`ParticleStepReport::replica_spread`], zero when every rank did the same
//! arithmetic); every rank continues from rank 0's.
//!
//! Memory: besides its slab every rank holds the particles' data and nothing per global node:
//! the DLM computes the lumped masses at its nodes and indexes them by a map
//! (`Dlm::on_nodes`), the wall nodes are a rule on a node's indices ([`WallNodes`]), and the
//! rigid operator lists its nodes from the DLM's.

use crate::flow::{DistributedFlow, FlowSeconds};
use crate::potential::SlabComm;
use crate::rigid::owned_node_values;
use crate::stokes::DistributedStokesInfo;
use depsim::flow::{barrier_of, ParticleMotion, INTERVAL_STEPS};
use depsim::mesh::Mesh;
use depsim::particles::{Barrier, ContactInfo, Dlm, DlmInfo, RigidBody, RigidOperator, Wrench};
use depsim::scenario::Wall;
use std::time::Instant;

/// The particles' side of the distributed step on this rank (see the module's notes).
pub struct DistributedParticles {
    dlm: Dlm,
    motion: ParticleMotion,
    barrier: Barrier,
    /// The wall nodes of the global mesh (the rigid operator leaves them out).
    fixed: WallNodes,
    /// The velocity at the DLM's nodes (`Dlm::nodes`), component by component.
    u_nodes: [Vec<f64>; 3],
    zero: Vec<[f64; 3]>,
    wrench: Vec<Wrench>,
    fit: Vec<[f64; 6]>,
    values: Vec<f64>,
    /// The velocity on the rank's nodes, components stacked, and the DLM's nodes (work of
    /// the rigid phase, kept between steps).
    flat: Vec<f64>,
    nodes: Vec<usize>,
}

/// What one distributed step with particles did.
#[derive(Clone, Debug)]
pub struct ParticleStepReport {
    /// The Stokes solve.
    pub stokes: DistributedStokesInfo,
    /// The DLM step.
    pub dlm: DlmInfo,
    /// The contacts the collision barrier saw.
    pub contact: ContactInfo,
    /// Overlaps resolved after the move.
    pub hard_contacts: usize,
    /// The largest difference over the ranks between a rank's particle state (centre,
    /// velocity, angular velocity) after the step and rank 0's (0: identical on every rank).
    pub replica_spread: f64,
    /// Seconds of the Stokes step and the advection.
    pub seconds: FlowSeconds,
    /// Seconds of the rigid fit, the DLM step and the move.
    pub dlm_seconds: f64,
}

/// The global wall nodes: on a wall of the box other than the outlet (the rule of the
/// serial flow's wall flags, evaluated at a node: nothing held per node).
struct WallNodes {
    /// The global mesh's P2 nodes along each axis.
    dims: [usize; 3],
    outlet: Option<Wall>,
}

impl WallNodes {
    fn new(global: &Mesh, outlet: Option<Wall>) -> WallNodes {
        WallNodes {
            dims: global.p2_dims(),
            outlet,
        }
    }

    /// Whether global node `n` lies on a wall other than the outlet.
    fn holds(&self, n: usize) -> bool {
        let d = self.dims;
        let q = [n % d[0], (n / d[0]) % d[1], n / (d[0] * d[1])];
        Wall::ALL.iter().any(|&w| {
            let a = w.axis();
            Some(w) != self.outlet && q[a] == if w.is_upper() { d[a] - 1 } else { 0 }
        })
    }
}

impl DistributedParticles {
    /// The particles' data of `flow`'s mesh.
    pub fn new(flow: &DistributedFlow) -> DistributedParticles {
        let g = &flow.stokes.global;
        DistributedParticles {
            dlm: Dlm::on_nodes(g),
            motion: ParticleMotion::default(),
            barrier: barrier_of(g, flow.params()),
            fixed: WallNodes::new(g, flow.params().stokes.outlet),
            u_nodes: Default::default(),
            zero: Vec::new(),
            wrench: Vec::new(),
            fit: Vec::new(),
            values: Vec::new(),
            flat: Vec::new(),
            nodes: Vec::new(),
        }
    }

    /// The collision barrier in use.
    pub fn barrier(&self) -> &Barrier {
        &self.barrier
    }
}

/// The particle state compared and broadcast after a step: centre, velocity, angular
/// velocity.
fn state_of(bodies: &[RigidBody]) -> Vec<f64> {
    bodies
        .iter()
        .flat_map(|b| b.center.into_iter().chain(b.velocity).chain(b.omega))
        .collect()
}

impl DistributedFlow {
    /// One Marchuk-Yanenko step with the particles `bodies` (every rank all of them, the
    /// same), `applied[i]` the force and torque on particle i besides the hydrodynamic one
    /// and its weight (N, N m; the same on every rank). The particles move. Collective.
    pub fn step_with_particles(
        &mut self,
        comm: &mut SlabComm,
        parts: &mut DistributedParticles,
        bodies: &mut [RigidBody],
        applied: &[Wrench],
    ) -> Result<ParticleStepReport, String> {
        if bodies.is_empty() {
            let r = self.step(comm)?;
            return Ok(ParticleStepReport {
                stokes: r.stokes,
                dlm: DlmInfo::default(),
                contact: ContactInfo {
                    min_gap: f64::INFINITY,
                    active: 0,
                },
                hard_contacts: 0,
                replica_spread: 0.0,
                seconds: r.seconds,
                dlm_seconds: 0.0,
            });
        }
        if applied.len() != bodies.len()
            || applied
                .iter()
                .flat_map(|(f, t)| f.iter().chain(t))
                .any(|v| !v.is_finite())
        {
            return Err("particle loads: not one finite force and torque per particle".into());
        }
        let t0 = Instant::now();
        let params = self.params().clone();
        let dp = params.dlm();
        let size = self.stokes.global.size();
        let contact = parts
            .motion
            .predict(&params, &parts.barrier, size, bodies, applied);
        parts
            .dlm
            .prepare(&self.stokes.global, bodies, &dp)
            .map_err(|e| format!("DLM phase: {e}"))?;
        let penalty = params.rigid_penalty > 0.0;
        let steps = self.steps;
        let (stokes, seconds) = {
            let DistributedParticles {
                dlm,
                motion,
                fixed,
                wrench,
                ..
            } = &mut *parts;
            let bodies: &[RigidBody] = bodies;
            self.flow_phases(comm, t0, |stokes, comm, rhs| {
                if !penalty {
                    stokes.set_rigid(comm, None, false);
                    return Ok(());
                }
                let mut op: RigidOperator = stokes.take_rigid().unwrap_or_default();
                op.rebuild(
                    dlm,
                    bodies,
                    |g| fixed.holds(g),
                    params.density,
                    params.dt,
                    params.rigid_penalty,
                );
                wrench.clear();
                wrench.extend(
                    motion
                        .force
                        .iter()
                        .copied()
                        .zip(motion.torque.iter().copied()),
                );
                let slab = &stokes.slab;
                op.rhs_add_with(bodies, wrench, |c, g, val| {
                    if let Some(l) = slab.owned_local_node(g) {
                        rhs[c][l] += val;
                    }
                });
                stokes.set_rigid(comm, Some(op), steps.is_multiple_of(INTERVAL_STEPS));
                Ok(())
            })?
        };
        let t2 = Instant::now();
        let dlm = self.rigid_phase(comm, parts, bodies, penalty)?;
        let hard = parts.motion.advance(&params, size, bodies);
        // Rank 0's particles for every rank, and how far each rank's were from them.
        let mine = state_of(bodies);
        let mut theirs = mine.clone();
        comm.broadcast(&mut theirs);
        let spread = mine
            .iter()
            .zip(&theirs)
            .fold(0.0f64, |a, (m, t)| a.max((m - t).abs()));
        let replica_spread = comm.max(spread);
        for (b, s) in bodies.iter_mut().zip(theirs.chunks_exact(9)) {
            b.center.copy_from_slice(&s[..3]);
            b.velocity.copy_from_slice(&s[3..6]);
            b.omega.copy_from_slice(&s[6..]);
        }
        let dlm_seconds = t2.elapsed().as_secs_f64();
        self.time += params.dt;
        self.steps += 1;
        Ok(ParticleStepReport {
            stokes,
            dlm,
            contact,
            hard_contacts: hard,
            replica_spread,
            seconds,
            dlm_seconds,
        })
    }

    /// (3) The rigid fit of the velocity (with the penalty: the particles' velocities from
    /// the Stokes step), then the DLM step on the nodes its points interpolate from.
    fn rigid_phase(
        &mut self,
        comm: &mut SlabComm,
        parts: &mut DistributedParticles,
        bodies: &mut [RigidBody],
        penalty: bool,
    ) -> Result<DlmInfo, String> {
        let dp = self.params().dlm();
        let slab = &self.stokes.slab;
        let nb = bodies.len();
        if penalty {
            let op = self.stokes.rigid().expect("set in the Stokes phase");
            let n2 = slab.local_nodes();
            let flat = &mut parts.flat;
            flat.resize(3 * n2, 0.0);
            for c in 0..3 {
                flat[c * n2..(c + 1) * n2].copy_from_slice(&self.u[c]);
            }
            crate::rigid::owned_point_values(op, slab, flat, &mut parts.values);
            comm.sum(&mut parts.values);
            op.fit_from_points(&parts.values, &mut parts.fit);
            for (b, y) in bodies.iter_mut().zip(&parts.fit) {
                b.velocity = [y[0], y[1], y[2]];
                b.omega = [y[3], y[4], y[5]];
            }
        }
        let nodes = &mut parts.nodes;
        nodes.clear();
        nodes.extend_from_slice(parts.dlm.nodes());
        owned_node_values(slab, nodes, &self.u, &mut parts.values);
        comm.sum(&mut parts.values);
        for (c, uc) in parts.u_nodes.iter_mut().enumerate() {
            uc.clear();
            uc.extend(parts.values.iter().skip(c).step_by(3));
        }
        parts.zero.clear();
        parts.zero.resize(nb, [0.0; 3]);
        let (force, torque) = if penalty {
            (&parts.zero, &parts.zero)
        } else {
            (&parts.motion.force, &parts.motion.torque)
        };
        let info = parts
            .dlm
            .step_on_nodes(bodies, force, torque, &mut parts.u_nodes, &dp)
            .map_err(|e| format!("DLM phase: {e}"))?;
        for (i, &g) in parts.nodes.iter().enumerate() {
            if let Some(l) = slab.local_node(g) {
                for c in 0..3 {
                    self.u[c][l] = parts.u_nodes[c][i];
                }
            }
        }
        Ok(info)
    }
}
