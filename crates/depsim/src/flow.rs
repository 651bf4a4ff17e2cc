//! The fluid-particle solver: one Marchuk-Yanenko step (the paper's section 2.2; Glowinski,
//! Pan, Hesla & Joseph 1999) on the fixed mesh, with the particles in it by the fictitious
//! domain method.
//!
//! One step from `t^n` to `t^{n+1}`, each stage a method of [`FlowSolver`]:
//! 0. **Prediction** (`predict`): the particles' loads (electric and external, weight less
//!    buoyancy, the collision barrier) and the collocation points at the predicted positions
//!    `X^n + dt U^n`, shared by stages 1 and 3.
//! 1. **Stokes-like problem** (`stokes_step`, `stokes::Stokes`; by default restarted GMRES on
//!    the whole saddle point with the block upper-triangular preconditioner, or MINRES or
//!    Uzawa/CG by `[solver] stokes`): `rho/dt (u1 - u^n) - eta Laplace u1 + grad p = 0`,
//!    `div u1 = 0`, wall velocities on the boundary, with the particles' rigid-body operator
//!    (a penalty that carries their loads and excess inertia). Gravity on the liquid is a
//!    gradient and goes into the pressure; only the particles' excess weight
//!    `(rho_p - rho_L) V g` acts.
//! 2. **Advection** (`advection_step`) `du/dt + (u1 . grad) u = 0` over `dt` by the method of
//!    characteristics (semi-Lagrangian): `u2(x_i) = u1(x_i - dt u1(x_i))`, the foot point
//!    found in constant time (`Mesh::locate`) and `u1` interpolated there by its P2 basis.
//!    This replaces the paper's least-squares CG for the same sub-problem: it is
//!    unconditionally stable, needs no linear solve and no allocation, and is first-order in
//!    time like the splitting itself. A foot point outside the box (a characteristic entering
//!    through a wall) is moved onto the wall, where the velocity is the wall's: through an
//!    inlet that is the P2 interpolant of the duct profile. At an outlet the liquid leaves, the
//!    feet lie inside.
//! 3. **Rigid-body constraint** (`rigid_step`, `particles::Dlm`): the multiplier makes the
//!    velocity rigid in every particle, conserving momentum, from the rigid fit of the
//!    velocity; the particles' velocities and angular velocities are updated there. The
//!    constraint is enforced at the predicted positions; afterwards
//!    `X^{n+1} = X^n + dt (U^n + U^{n+1}) / 2`.
//!
//! Everything that depends only on the mesh is built once in [`FlowSolver::new`]; a step
//! works in the solver's buffers, and after the first steps allocates nothing
//! (crates/depsim-cli/tests/no_alloc.rs counts): the rigid-body operator is rebuilt in place.

use crate::linalg::vec3;
use crate::mesh::Mesh;
use crate::output::vtu::{write_vtu, PointData};
use crate::particles::{
    self, Barrier, ContactInfo, Dlm, DlmError, DlmInfo, DlmParams, RigidBody, Wrench,
};
use crate::scenario::{Inflow, Wall, WallMotion};
use crate::stokes::{Stokes, StokesError, StokesInfo, StokesOptions};
use rayon::prelude::*;
use std::fmt;
use std::time::Instant;

/// Steps between estimates of the Chebyshev interval of the MINRES velocity polynomial (its
/// Lanczos estimate costs 12 operator passes, about a tenth of a step's).
pub const INTERVAL_STEPS: usize = 20;

/// Physical and numerical parameters of the flow.
#[derive(Clone, Debug)]
pub struct FlowParams {
    /// Liquid density (kg/m^3).
    pub density: f64,
    /// Dynamic viscosity (Pa s).
    pub viscosity: f64,
    /// Time step (s).
    pub dt: f64,
    /// m/s^2.
    pub gravity: [f64; 3],
    /// Options of the Stokes solver.
    pub stokes: StokesOptions,
    /// Relative tolerance of the multiplier CG.
    pub dlm_rtol: f64,
    /// Collision barrier: range in smallest cell widths, and stiffness factor.
    pub barrier_cells: f64,
    /// Collision barrier stiffness factor.
    pub barrier_factor: f64,
    /// Skip the advection step (Stokes flow); for tests and Re -> 0 comparisons.
    pub advection: bool,
    /// Penalty of the rigid-body constraint in the Stokes step, relative to rho/dt
    /// (`particles::RigidOperator`); 0 = the constraint of step (3) alone.
    pub rigid_penalty: f64,
    /// Start the Stokes solve from `u^n` plus the last Stokes step's change (and the pressure
    /// plus its last change) instead of `u^n`, `p^n`: the solution moves smoothly from step
    /// to step, so the extrapolated start is closer (measured: 18 % fewer MINRES iterations,
    /// docs/BENCHMARKS.md). The solve's tolerance is the same either way.
    pub extrapolate: bool,
}

impl FlowParams {
    /// Parameters for a liquid of `density` (kg/m^3) and `viscosity` (Pa s) with time step
    /// `dt` (s); the rest at their defaults.
    pub fn new(density: f64, viscosity: f64, dt: f64) -> FlowParams {
        FlowParams {
            density,
            viscosity,
            dt,
            gravity: [0.0; 3],
            // The time loop: GMRES with the block-triangular preconditioner (measured 1.6x
            // faster than MINRES with the block-diagonal one, and that 2.5-6x faster than
            // Uzawa per step with particles, docs/BENCHMARKS.md) to 1e-4 of the energy of the
            // velocity and load (`scenario::DEFAULT_GMRES_RTOL`: the trajectory as accurate as
            // MINRES's at 1e-5).
            stokes: StokesOptions {
                method: crate::stokes::StokesMethod::Gmres,
                rtol: crate::scenario::DEFAULT_GMRES_RTOL,
                report_divergence: false,
                ..StokesOptions::default()
            },
            dlm_rtol: crate::scenario::DEFAULT_DLM_RTOL,
            barrier_cells: 1.0,
            barrier_factor: 4.0,
            advection: true,
            rigid_penalty: 30.0,
            extrapolate: true,
        }
    }
}

impl FlowParams {
    /// The DLM step's parameters (liquid density, dt, the multiplier CG's tolerance).
    pub fn dlm(&self) -> DlmParams {
        DlmParams {
            rho_l: self.density,
            dt: self.dt,
            rtol: self.dlm_rtol,
            max_iter: 2000,
        }
    }
}

/// Why a flow step failed: the phase and what its solver reported.
#[derive(Debug, Clone)]
pub enum FlowError {
    /// The Stokes step failed.
    Stokes(StokesError),
    /// The DLM projection failed.
    Dlm(DlmError),
    /// NaN or Inf in the velocity after a phase.
    NotFinite {
        /// The phase after which the velocity was not finite.
        phase: &'static str,
    },
}

impl fmt::Display for FlowError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            FlowError::Stokes(e) => write!(f, "Stokes phase: {e}"),
            FlowError::Dlm(e) => write!(f, "DLM phase: {e}"),
            FlowError::NotFinite { phase } => {
                write!(f, "{phase} phase: the velocity is NaN or infinite")
            }
        }
    }
}

impl std::error::Error for FlowError {}

/// Wall-clock seconds per phase.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct PhaseTimes {
    /// Stokes step \[s\].
    pub stokes: f64,
    /// Of `stokes`: before the solve (collocation points, rigid operator, particle blocks'
    /// factorisations, start).
    pub stokes_prepare: f64,
    /// Semi-Lagrangian advection \[s\].
    pub advection: f64,
    /// DLM projection \[s\].
    pub dlm: f64,
}

/// What one step did.
#[derive(Clone, Debug)]
pub struct StepReport {
    /// What the Stokes solve did.
    pub stokes: StokesInfo,
    /// What the DLM projection did.
    pub dlm: DlmInfo,
    /// Which contacts the collision barrier saw.
    pub contact: ContactInfo,
    /// Overlaps resolved geometrically after the move (0 unless dt is too large).
    pub hard_contacts: usize,
    /// Wall-clock seconds per phase.
    pub seconds: PhaseTimes,
}

/// The fluid-particle solver on a fixed mesh.
pub struct FlowSolver {
    /// The mesh of the velocity (P2) and the pressure (P1).
    pub mesh: Mesh,
    params: FlowParams,
    stokes: Stokes,
    dlm: Dlm,
    barrier: Barrier,
    /// Velocity (3 components on the P2 nodes, m/s) and pressure (P1 nodes, Pa).
    pub u: [Vec<f64>; 3],
    /// Pressure at the P1 nodes (Pa).
    pub p: Vec<f64>,
    u1: [Vec<f64>; 3],
    /// The last Stokes step's change of the velocity and the pressure (its solution less
    /// `u^n`, `p^n`), added to the next step's initial guess (`FlowParams::extrapolate`); part
    /// of a checkpoint. `u_start`, `p_start`: `u^n`, `p^n` of the current step.
    pub du: [Vec<f64>; 3],
    /// The last Stokes step's change of the pressure (Pa).
    pub dp: Vec<f64>,
    u_start: [Vec<f64>; 3],
    p_start: Vec<f64>,
    rhs: [Vec<f64>; 3],
    boundary: Vec<usize>,
    boundary_values: Vec<[f64; 3]>,
    /// Simulated time (s) and steps taken.
    pub time: f64,
    /// Steps taken.
    pub steps: usize,
    /// The particles' loads, predicted positions and move (stages 0 and 3).
    motion: ParticleMotion,
    fixed: Vec<bool>,
    zero: Vec<[f64; 3]>,
    spheres: Vec<([f64; 3], f64)>,
    /// Per particle: (force, torque) for the rigid operator, and the rigid fit of the
    /// velocity.
    wrench: Vec<Wrench>,
    fit: Vec<[f64; 6]>,
}

/// The particles' side of a step that does not touch the velocity: their loads (applied,
/// weight less buoyancy, the collision barrier) and predicted positions `X^n + dt U^n`
/// before the Stokes step ([`ParticleMotion::predict`]), and their move `X^{n+1} = X^n + dt
/// (U^n + U^{n+1}) / 2` after the rigid-body projection ([`ParticleMotion::advance`]). Its
/// buffers keep their capacity from step to step.
#[derive(Default)]
pub struct ParticleMotion {
    /// Per particle: the force (N) and torque (N m) of the step, the hydrodynamic ones left
    /// out.
    pub force: Vec<[f64; 3]>,
    /// The torque (N m).
    pub torque: Vec<[f64; 3]>,
    old_velocity: Vec<[f64; 3]>,
    saved_center: Vec<[f64; 3]>,
    /// Per particle the barrier force.
    barrier_force: Vec<[f64; 3]>,
    /// The neighbour search of the barrier and the hard contacts.
    pairs: particles::PairSearch,
}

impl ParticleMotion {
    /// The loads on `bodies` (`applied[i]`: electric plus external force and torque) and the
    /// predicted positions in a box of `size` (the bodies sit there until
    /// [`ParticleMotion::advance`]); returns the contacts the barrier saw.
    pub fn predict(
        &mut self,
        params: &FlowParams,
        barrier: &Barrier,
        size: [f64; 3],
        bodies: &mut [RigidBody],
        applied: &[([f64; 3], [f64; 3])],
    ) -> ContactInfo {
        let dt = params.dt;
        let rho = params.density;
        self.force.clear();
        self.torque.clear();
        self.old_velocity.clear();
        self.saved_center.clear();
        if bodies.is_empty() {
            return ContactInfo {
                min_gap: f64::INFINITY,
                active: 0,
            };
        }
        for (b, (f, t)) in bodies.iter().zip(applied) {
            let excess = (b.density - rho) * b.volume();
            self.force
                .push(vec3::add(*f, vec3::scale(excess, params.gravity)));
            self.torque.push(*t);
        }
        let contact = barrier.apply(
            bodies,
            size,
            &mut self.force,
            &mut self.barrier_force,
            &mut self.pairs,
        );
        let open = params.stokes.outlet;
        for b in bodies.iter_mut() {
            self.old_velocity.push(b.velocity);
            self.saved_center.push(b.center);
            for k in 0..3 {
                let x = b.center[k] + dt * b.velocity[k];
                // Towards an outlet the predicted centre may reach the wall's plane (the
                // collocation skips the points outside the box); the move after the step
                // may take it past, and the simulation removes it.
                let (mut lo, mut hi) = (
                    b.radius.min(0.5 * size[k]),
                    (size[k] - b.radius).max(0.5 * size[k]),
                );
                match open {
                    Some(w) if w.axis() == k && w.is_upper() => hi = size[k],
                    Some(w) if w.axis() == k => lo = 0.0,
                    _ => {}
                }
                b.center[k] = x.clamp(lo, hi);
            }
        }
        contact
    }

    /// The move from the positions before [`ParticleMotion::predict`] with the bodies' new
    /// velocities; returns the hard contacts resolved after it.
    pub fn advance(
        &mut self,
        params: &FlowParams,
        size: [f64; 3],
        bodies: &mut [RigidBody],
    ) -> usize {
        for (b, x) in bodies.iter_mut().zip(&self.saved_center) {
            b.center = *x;
        }
        particles::advance_positions(
            bodies,
            &self.old_velocity,
            params.dt,
            size,
            params.stokes.outlet,
            &mut self.pairs,
        )
    }
}

/// The collision barrier of `params` on `mesh`: its range in the smallest cell width.
pub fn barrier_of(mesh: &Mesh, params: &FlowParams) -> Barrier {
    let hmin = (0..3)
        .map(|k| {
            (0..mesh.axes[k].cells())
                .map(|i| mesh.axes[k].width(i))
                .fold(f64::INFINITY, f64::min)
        })
        .fold(f64::INFINITY, f64::min);
    Barrier {
        range: params.barrier_cells * hmin,
        factor: params.barrier_factor,
        viscosity: params.viscosity,
        open: params.stokes.outlet,
    }
}

impl FlowSolver {
    /// Builds the Stokes operators and the DLM data for `mesh`; the liquid starts at rest,
    /// the walls at rest (see [`FlowSolver::set_wall_motion`]).
    pub fn new(mesh: Mesh, params: FlowParams) -> Result<FlowSolver, FlowError> {
        let alpha = params.density / params.dt;
        let stokes = Stokes::new(&mesh, alpha, params.viscosity, params.stokes.clone())
            .map_err(FlowError::Stokes)?;
        let boundary = stokes.boundary_nodes().to_vec();
        let n2 = mesh.n_p2();
        let zeros = || [vec![0.0; n2], vec![0.0; n2], vec![0.0; n2]];
        let barrier = barrier_of(&mesh, &params);
        let dlm = Dlm::new(&mesh);
        let nb = boundary.len();
        let mut fixed = vec![false; n2];
        for &i in &boundary {
            fixed[i] = true;
        }
        Ok(FlowSolver {
            p: vec![0.0; mesh.n_p1()],
            u: zeros(),
            u1: zeros(),
            du: zeros(),
            dp: vec![0.0; mesh.n_p1()],
            u_start: zeros(),
            p_start: vec![0.0; mesh.n_p1()],
            rhs: zeros(),
            boundary_values: vec![[0.0; 3]; nb],
            boundary,
            stokes,
            dlm,
            barrier,
            params,
            mesh,
            time: 0.0,
            steps: 0,
            motion: ParticleMotion::default(),
            fixed,
            zero: Vec::new(),
            spheres: Vec::new(),
            wrench: Vec::new(),
            fit: Vec::new(),
        })
    }

    /// The parameters the solver was built with.
    pub fn params(&self) -> &FlowParams {
        &self.params
    }

    /// The collision barrier in use (its range is reported by runs).
    pub fn barrier(&self) -> &Barrier {
        &self.barrier
    }

    /// Prescribes the velocity on every wall node by a function of position (tests, exact
    /// far fields); the interior velocity is set to it as well when `also_interior`.
    pub fn set_boundary_velocity(&mut self, f: impl Fn([f64; 3]) -> [f64; 3], also_interior: bool) {
        for (k, &n) in self.boundary.iter().enumerate() {
            self.boundary_values[k] = f(self.mesh.p2_point(n));
        }
        if also_interior {
            for n in 0..self.mesh.n_p2() {
                let v = f(self.mesh.p2_point(n));
                for c in 0..3 {
                    self.u[c][n] = v[c];
                }
            }
        }
        self.apply_boundary();
    }

    /// Sliding walls (`[[walls]]`): a node on a moving wall takes its velocity (a node on two
    /// moving walls, their mean; edges shared with a wall at rest belong to the moving wall,
    /// the lid-driven-cavity convention); every other wall node is at rest.
    pub fn set_wall_motion(&mut self, walls: &[WallMotion]) {
        let size = self.mesh.size();
        for (k, &n) in self.boundary.iter().enumerate() {
            self.boundary_values[k] = wall_motion_at(walls, size, self.mesh.p2_point(n));
        }
        self.apply_boundary();
    }

    /// A through-flow (`[inflow]`; the solver built with `StokesOptions::outlet` set to its
    /// outlet): the inlet's nodes off its edges take the fully developed duct profile
    /// ([`crate::duct::DuctProfile`]), and the liquid everywhere starts as that profile carried
    /// along the channel (the steady solution of the continuous problem, divergence-free as
    /// its P2 interpolant: a channel whose flow is established before the particles arrive).
    /// Both are the profile's P2 interpolant scaled so that the inlet's flux (by the rule of
    /// [`FlowSolver::wall_flux`]) is the prescribed flow rate exactly: the interpolant alone
    /// misses it by its quadrature error (1.6e-4 with 8 cells across a square section).
    /// Call after [`FlowSolver::set_wall_motion`].
    pub fn set_inflow(&mut self, inflow: &Inflow) {
        assert_eq!(
            self.params.stokes.outlet,
            Some(inflow.outlet()),
            "FlowSolver::set_inflow: the solver's outlet must be the inflow's"
        );
        let size = self.mesh.size();
        let profile = inflow.profile(size);
        let mut inlet = Vec::new();
        for (k, &n) in self.boundary.iter().enumerate() {
            let x = self.mesh.p2_point(n);
            if on_inlet(inflow, size, x) {
                self.boundary_values[k] = inflow.velocity_at(&profile, x);
                inlet.push(k);
            }
        }
        self.apply_boundary();
        let scale = profile.flow_rate() / -self.wall_flux(inflow.wall);
        for &k in &inlet {
            self.boundary_values[k] = vec3::scale(scale, self.boundary_values[k]);
        }
        for n in 0..self.mesh.n_p2() {
            if !self.fixed[n] {
                let v = inflow.velocity_at(&profile, self.mesh.p2_point(n));
                for c in 0..3 {
                    self.u[c][n] = scale * v[c];
                }
            }
        }
        self.apply_boundary();
    }

    /// The outlet of a through-flow (`StokesOptions::outlet`), if any.
    pub fn outlet(&self) -> Option<Wall> {
        self.params.stokes.outlet
    }

    /// The net flux through `wall` (m^3/s, along its outward normal) of the velocity: the
    /// P2 velocity's normal component integrated over the wall's faces by a rule exact for
    /// quadratics (each quadratic triangle's integral is a third of its area times the sum
    /// of its edge-midpoint values).
    pub fn wall_flux(&self, wall: Wall) -> f64 {
        let a = wall.axis();
        self.mesh
            .wall_faces(wall)
            .iter()
            .map(|f| face_flux(&self.mesh, wall, f, |n| self.u[a][n]))
            .sum()
    }

    fn apply_boundary(&mut self) {
        for (k, &n) in self.boundary.iter().enumerate() {
            for c in 0..3 {
                self.u[c][n] = self.boundary_values[k][c];
            }
        }
    }

    /// The Chebyshev interval of the MINRES velocity polynomial in use (part of a checkpoint)
    /// and its restoration (`None`: estimate it at the next step).
    pub fn chebyshev_interval(&self) -> Option<(f64, f64)> {
        self.stokes.chebyshev_interval()
    }

    /// Set the Chebyshev interval (`None`: estimate it at the next step).
    pub fn set_chebyshev_interval(&mut self, interval: Option<(f64, f64)>) {
        self.stokes.set_chebyshev_interval(interval);
    }

    /// Symbolic analyses of the Stokes preconditioner's particle blocks so far.
    pub fn particle_block_analyses(&self) -> usize {
        self.stokes.particle_block_analyses()
    }

    /// One Marchuk-Yanenko step. `applied[i]` = (force, torque) on particle i besides the
    /// hydrodynamic one and its weight (electric plus external; N, N m). The particles move.
    /// The stages, each a method: the loads and the predicted positions
    /// (`FlowSolver::predict`), the Stokes step (1) (`FlowSolver::stokes_step`), the
    /// advection (2) (`FlowSolver::advection_step`), the rigid-body projection (3) and the
    /// new positions (`FlowSolver::rigid_step`).
    pub fn step(
        &mut self,
        bodies: &mut [RigidBody],
        applied: &[([f64; 3], [f64; 3])],
    ) -> Result<StepReport, FlowError> {
        assert_eq!(bodies.len(), applied.len());
        let mut seconds = PhaseTimes::default();
        let t0 = Instant::now();
        let contact = self.predict(bodies, applied)?;
        let predicted = t0.elapsed().as_secs_f64();
        let (stokes, prepare) = self.stokes_step(bodies)?;
        // The Stokes phase's "prepare" counts the prediction and the collocation with it.
        seconds.stokes_prepare = predicted + prepare;
        seconds.stokes = t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        self.advection_step()?;
        seconds.advection = t1.elapsed().as_secs_f64();
        let t2 = Instant::now();
        let (dlm, hard) = self.rigid_step(bodies)?;
        seconds.dlm = t2.elapsed().as_secs_f64();
        self.time += self.params.dt;
        self.steps += 1;
        Ok(StepReport {
            stokes,
            dlm,
            contact,
            hard_contacts: hard,
            seconds,
        })
    }

    fn dlm_params(&self) -> DlmParams {
        self.params.dlm()
    }

    /// Whether the Stokes step carries the particles' rigid-body operator.
    fn uses_penalty(&self, bodies: &[RigidBody]) -> bool {
        !bodies.is_empty() && self.params.rigid_penalty > 0.0
    }

    /// The forces on the particles (applied, weight less buoyancy, collision barrier) and the
    /// collocation points at the predicted positions X^n + dt U^n, shared by steps (1) and (3);
    /// the bodies sit at the predicted positions until [`FlowSolver::rigid_step`].
    fn predict(
        &mut self,
        bodies: &mut [RigidBody],
        applied: &[([f64; 3], [f64; 3])],
    ) -> Result<ContactInfo, FlowError> {
        let size = self.mesh.size();
        let contact = self
            .motion
            .predict(&self.params, &self.barrier, size, bodies, applied);
        if bodies.is_empty() {
            return Ok(contact);
        }
        let dp = self.dlm_params();
        self.dlm
            .prepare(&self.mesh, bodies, &dp)
            .map_err(FlowError::Dlm)?;
        Ok(contact)
    }

    /// (1) Stokes: rho/dt M u1 + eta K u1 + B^T p = rho/dt M u^n, with the rigid-body operator
    /// of the particles (penalty, excess inertia, applied force and torque), started from u^n
    /// plus the last step's change. Returns the solver's report and the seconds before the
    /// solve (right-hand side, rigid operator, particle regions).
    fn stokes_step(&mut self, bodies: &[RigidBody]) -> Result<(StokesInfo, f64), FlowError> {
        let t0 = Instant::now();
        let (rho, dt) = (self.params.density, self.params.dt);
        let alpha = rho / dt;
        self.stokes.mass_apply3(&self.u, &mut self.rhs, alpha);
        if self.uses_penalty(bodies) {
            let (dlm, fixed, kappa) = (&self.dlm, &self.fixed, self.params.rigid_penalty);
            let interval = self.stokes.chebyshev_interval();
            self.stokes
                .rebuild_rigid(|op| op.rebuild(dlm, bodies, |g| fixed[g], rho, dt, kappa));
            // The velocity polynomial's interval is re-estimated every INTERVAL_STEPS steps
            // (the rigid operator changes little from step to step), and at once should it be
            // too short (Stokes::set_chebyshev_interval).
            if !self.steps.is_multiple_of(INTERVAL_STEPS) {
                self.stokes.set_chebyshev_interval(interval);
            }
            self.wrench.clear();
            self.wrench.extend(
                self.motion
                    .force
                    .iter()
                    .copied()
                    .zip(self.motion.torque.iter().copied()),
            );
            let op = self.stokes.rigid().expect("set above");
            op.rhs_add(bodies, &self.wrench, &mut self.rhs);
            self.spheres.clear();
            self.spheres
                .extend(bodies.iter().map(|b| (b.center, b.radius)));
            self.stokes
                .set_particle_regions(&self.spheres, self.params.rigid_penalty)
                .map_err(FlowError::Stokes)?;
        } else {
            self.stokes.set_rigid(None);
        }
        self.apply_boundary();
        let extrapolate = self.params.extrapolate;
        if extrapolate {
            for c in 0..3 {
                // u_start = u, then u += du off the walls: one parallel pass.
                let fixed = &self.fixed;
                self.u[c]
                    .par_iter_mut()
                    .zip(self.u_start[c].par_iter_mut())
                    .zip(self.du[c].par_iter().zip(fixed.par_iter()))
                    .for_each(|((u, s), (d, f))| {
                        *s = *u;
                        if !f {
                            *u += d;
                        }
                    });
            }
            self.p_start.copy_from_slice(&self.p);
            self.p.iter_mut().zip(&self.dp).for_each(|(p, d)| *p += d);
        }
        let prepare = t0.elapsed().as_secs_f64();
        let stokes = self
            .stokes
            .solve(&self.rhs, &mut self.u, &mut self.p)
            .map_err(FlowError::Stokes)?;
        if extrapolate {
            for c in 0..3 {
                self.du[c]
                    .par_iter_mut()
                    .zip(self.u[c].par_iter().zip(self.u_start[c].par_iter()))
                    .for_each(|(d, (u, s))| *d = u - s);
            }
            let (dp, p, ps) = (&mut self.dp, &self.p, &self.p_start);
            dp.iter_mut()
                .zip(p.iter().zip(ps))
                .for_each(|(d, (p, s))| *d = p - s);
        }
        Ok((stokes, prepare))
    }

    /// (2) Advection of the velocity by characteristics.
    fn advection_step(&mut self) -> Result<(), FlowError> {
        if self.params.advection {
            for c in 0..3 {
                crate::linalg::par_copy(&mut self.u1[c], &self.u[c]);
            }
            advect(&self.mesh, &self.u1, self.params.dt, &mut self.u);
            self.apply_boundary();
            if self.u.iter().any(|c| c.par_iter().any(|v| !v.is_finite())) {
                return Err(FlowError::NotFinite { phase: "advection" });
            }
        }
        Ok(())
    }

    /// (3) The rigid-body constraint, then the move from the positions before
    /// [`FlowSolver::predict`]. With the penalty in step (1) the forces have been applied
    /// there; this step projects the velocity onto rigid motions in the particles conserving
    /// momentum, starting from the rigid fit of the velocity. Returns the multiplier solve's
    /// report and the hard contacts resolved after the move.
    fn rigid_step(&mut self, bodies: &mut [RigidBody]) -> Result<(DlmInfo, usize), FlowError> {
        let nb = bodies.len();
        if nb == 0 {
            return Ok((DlmInfo::default(), 0));
        }
        let dp = self.dlm_params();
        let dlm = if self.uses_penalty(bodies) {
            self.stokes
                .rigid()
                .expect("set in stokes_step")
                .fit(&self.u, &mut self.fit);
            for (b, y) in bodies.iter_mut().zip(&self.fit) {
                b.velocity = [y[0], y[1], y[2]];
                b.omega = [y[3], y[4], y[5]];
            }
            self.zero.clear();
            self.zero.resize(nb, [0.0; 3]);
            self.dlm
                .step_prepared(bodies, &self.zero, &self.zero, &mut self.u, &dp)
                .map_err(FlowError::Dlm)?
        } else {
            self.dlm
                .step_prepared(
                    bodies,
                    &self.motion.force,
                    &self.motion.torque,
                    &mut self.u,
                    &dp,
                )
                .map_err(FlowError::Dlm)?
        };
        let hard = self.motion.advance(&self.params, self.mesh.size(), bodies);
        Ok((dlm, hard))
    }
}

/// The velocity of sliding walls at a wall node `x` of a box of `size` (`[[walls]]`): a
/// moving wall's velocity (two moving walls', their mean; an edge shared with a wall at rest
/// belongs to the moving wall); zero off the moving walls.
pub fn wall_motion_at(walls: &[WallMotion], size: [f64; 3], x: [f64; 3]) -> [f64; 3] {
    let mut v = [0.0; 3];
    let mut count = 0.0;
    for w in walls {
        let a = w.wall.axis();
        let at = if w.wall.is_upper() { size[a] } else { 0.0 };
        if (x[a] - at).abs() <= 1e-12 * size[a] {
            for c in 0..3 {
                v[c] += w.velocity[c];
            }
            count += 1.0;
        }
    }
    if count > 0.0 {
        v = vec3::scale(1.0 / count, v);
    }
    v
}

/// Whether the point `x` of a box of `size` lies on the inlet of `inflow` off its edges (the
/// nodes that take the duct profile; the edges belong to the side walls).
pub fn on_inlet(inflow: &Inflow, size: [f64; 3], x: [f64; 3]) -> bool {
    let (a, [t0, t1]) = (inflow.wall.axis(), inflow.wall.tangential_axes());
    let at = if inflow.wall.is_upper() { size[a] } else { 0.0 };
    let inside = |k: usize| x[k] > 1e-12 * size[k] && x[k] < size[k] * (1.0 - 1e-12);
    (x[a] - at).abs() <= 1e-12 * size[a] && inside(t0) && inside(t1)
}

/// The outward flux through one quadratic face `f` of `wall` (nodes as
/// `Mesh::wall_faces` gives them) of the normal velocity `normal(node)`: a third of the
/// triangle's area times the sum of its edge-midpoint values (exact for quadratics).
pub fn face_flux(mesh: &Mesh, wall: Wall, f: &[usize; 6], normal: impl Fn(usize) -> f64) -> f64 {
    let sign = if wall.is_upper() { 1.0 } else { -1.0 };
    let [t0, t1] = wall.tangential_axes();
    let p = |l: usize| mesh.p2_point(f[l]);
    let (p0, p1, p2) = (p(0), p(1), p(2));
    let area =
        0.5 * ((p1[t0] - p0[t0]) * (p2[t1] - p0[t1]) - (p2[t0] - p0[t0]) * (p1[t1] - p0[t1])).abs();
    let mid: f64 = f[3..].iter().map(|&n| normal(n)).sum();
    sign * area * mid / 3.0
}

/// P2 interpolation of a 3-component nodal field at `x`.
pub fn interpolate(mesh: &Mesh, u: &[Vec<f64>; 3], x: [f64; 3]) -> Option<[f64; 3]> {
    let loc = mesh.locate(x)?;
    let nodes = mesh.tet_nodes(loc.cell, loc.tet);
    let phi = crate::fem::p2_values(loc.bary);
    let mut v = [0.0; 3];
    for l in 0..10 {
        for c in 0..3 {
            v[c] += phi[l] * u[c][nodes[l]];
        }
    }
    Some(v)
}

/// Semi-Lagrangian advection: `out(x_i) = u(x_i - dt u(x_i))` at every node (the boundary
/// nodes are overwritten by the caller's Dirichlet values). Parallel over nodes, no allocation.
pub fn advect(mesh: &Mesh, u: &[Vec<f64>; 3], dt: f64, out: &mut [Vec<f64>; 3]) {
    let size = mesh.size();
    let [o0, o1, o2] = out;
    o0.par_iter_mut()
        .zip(o1.par_iter_mut())
        .zip(o2.par_iter_mut())
        .enumerate()
        .for_each(|(i, ((a, b), c))| {
            let v = [u[0][i], u[1][i], u[2][i]];
            let r = if v == [0.0; 3] {
                v
            } else {
                let x = mesh.p2_point(i);
                let mut foot = [0.0; 3];
                for k in 0..3 {
                    foot[k] = (x[k] - dt * v[k]).clamp(0.0, size[k]);
                }
                interpolate(mesh, u, foot).unwrap_or(v)
            };
            *a = r[0];
            *b = r[1];
            *c = r[2];
        });
}

impl FlowSolver {
    /// Writes the velocity and the pressure at the P2 nodes for ParaView (.vtu with quadratic
    /// tetrahedra; the pressure from the P1 vertices, linear along edges), as `depsim run`
    /// writes its `flow_NNNNNN.vtu` snapshots.
    pub fn write_vtu(&self, path: &std::path::Path) -> std::io::Result<()> {
        let mesh = &self.mesh;
        let vel: Vec<[f64; 3]> = (0..mesh.n_p2())
            .map(|n| [self.u[0][n], self.u[1][n], self.u[2][n]])
            .collect();
        let p2 = pressure_on_p2(mesh, &self.p);
        write_vtu(
            path,
            &mesh.p2_points(),
            &mesh.all_tets(),
            &[
                PointData::Vector("velocity [m/s]", &vel),
                PointData::Scalar("pressure [Pa]", &p2),
            ],
            &[],
        )
    }
}

/// P1 pressure at the P2 nodes: vertices carry their value, each edge midpoint the mean of
/// its edge's two vertices (exactly the linear interpolant on every tetrahedron).
pub fn pressure_on_p2(mesh: &Mesh, p: &[f64]) -> Vec<f64> {
    const EDGES: [[usize; 2]; 6] = [[0, 1], [1, 2], [0, 2], [0, 3], [1, 3], [2, 3]];
    let mut out = vec![0.0; mesh.n_p2()];
    let p1 = |n: usize| {
        let q = mesh.p2_coords(n);
        p[mesh.p1_index([q[0] / 2, q[1] / 2, q[2] / 2])]
    };
    for t in mesh.all_tets() {
        for l in 0..4 {
            out[t[l]] = p1(t[l]);
        }
        for (e, [a, b]) in EDGES.iter().enumerate() {
            out[t[4 + e]] = 0.5 * (p1(t[*a]) + p1(t[*b]));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A particle-free channel (inlet x-, outlet x+) with every Stokes solver: the inlet
    /// carries the prescribed flow rate exactly, the outlet lets the same out to the solver
    /// tolerance, and the centreline velocity mid-channel is the series solution's.
    #[test]
    fn a_channel_lets_out_what_enters_and_keeps_the_developed_profile() {
        let size = [0.6e-3, 0.2e-3, 0.2e-3];
        let inflow = Inflow {
            wall: Wall::XMinus,
            mean_velocity: 1e-3,
        };
        let profile = inflow.profile(size);
        let centre = profile.velocity([0.1e-3, 0.1e-3]);
        for method in [
            crate::stokes::StokesMethod::Gmres,
            crate::stokes::StokesMethod::Minres,
            crate::stokes::StokesMethod::Uzawa,
        ] {
            let mut params = FlowParams::new(1000.0, 1e-3, 1e-3);
            params.stokes.method = method;
            params.stokes.rtol = 1e-10;
            params.stokes.outlet = Some(Wall::XPlus);
            // The flux balance is the Stokes step's (the semi-Lagrangian advection does not
            // conserve a section's flux exactly).
            params.advection = false;
            let mut flow = FlowSolver::new(Mesh::uniform(size, [12, 4, 4]), params).unwrap();
            flow.set_inflow(&inflow);
            let q = profile.flow_rate();
            for _ in 0..3 {
                let r = flow.step(&mut [], &[]).unwrap();
                assert!(
                    r.stokes.residual <= 1e-10,
                    "{method:?}: {}",
                    r.stokes.residual
                );
            }
            let (qin, qout) = (-flow.wall_flux(Wall::XMinus), flow.wall_flux(Wall::XPlus));
            assert!(
                (qin - q).abs() < 1e-14 * q,
                "{method:?}: inlet {qin:e} of {q:e}"
            );
            assert!(
                (qout - q).abs() < 1e-8 * q,
                "{method:?}: outlet {qout:e} of {q:e}"
            );
            let mid = interpolate(&flow.mesh, &flow.u, [0.3e-3, 0.1e-3, 0.1e-3]).unwrap();
            let rel = (mid[0] - centre).abs() / centre;
            // 4 cells across the section: 0.71 % measured.
            assert!(
                rel < 0.01,
                "{method:?}: centreline {:e} against {centre:e}",
                mid[0]
            );
        }
    }

    #[test]
    fn a_uniform_flow_is_advected_unchanged_and_interpolation_is_exact_for_quadratics() {
        let mesh = Mesh::uniform([1.0, 0.5, 1.0], [4, 2, 4]);
        let n = mesh.n_p2();
        let f = |x: [f64; 3]| [1.0 + x[0] * x[2], 2.0 * x[1] - x[0] * x[0], 0.5];
        let mut u = [vec![0.0; n], vec![0.0; n], vec![0.0; n]];
        for i in 0..n {
            let v = f(mesh.p2_point(i));
            for c in 0..3 {
                u[c][i] = v[c];
            }
        }
        let x = [0.313, 0.217, 0.771];
        let v = interpolate(&mesh, &u, x).unwrap();
        let e = f(x);
        for c in 0..3 {
            assert!((v[c] - e[c]).abs() < 1e-13, "{v:?} {e:?}");
        }
        let uni = [vec![0.3; n], vec![-0.2; n], vec![0.1; n]];
        let mut out = [vec![0.0; n], vec![0.0; n], vec![0.0; n]];
        advect(&mesh, &uni, 0.1, &mut out);
        for c in 0..3 {
            assert!(out[c].iter().all(|&w| (w - uni[c][0]).abs() < 1e-14));
        }
    }

    #[test]
    fn a_free_sphere_in_shear_spins_at_about_half_the_shear_rate() {
        // Coarse (8^3 cells, a = 2 cells): the rotation within 10 % of gamma/2; the validated
        // case (depsim validate flow-couette-spin) is finer.
        let l = 1e-3;
        let (rho, eta, gamma) = (1000.0, 1e-3, 10.0);
        let h = l / 8.0;
        let dt = rho * h * h / (2.0 * eta);
        let mesh = Mesh::uniform([l; 3], [8; 3]);
        let mut flow = FlowSolver::new(mesh, FlowParams::new(rho, eta, dt)).unwrap();
        flow.set_boundary_velocity(|x| [gamma * (x[2] - 0.5 * l), 0.0, 0.0], true);
        let mut bodies = vec![RigidBody::new([0.5 * l; 3], 0.25 * l, rho)];
        for _ in 0..8 {
            flow.step(&mut bodies, &[([0.0; 3], [0.0; 3])]).unwrap();
        }
        let w = bodies[0].omega[1] / (0.5 * gamma);
        assert!((w - 1.0).abs() < 0.1, "omega_y / (gamma/2) = {w}");
        // Symmetric set-up: no drift, no spin about x or z.
        let drift = vec3::norm(vec3::sub(bodies[0].center, [0.5 * l; 3]));
        assert!(drift < 1e-6 * l, "drift {drift}");
        assert!(bodies[0].omega[0].abs() + bodies[0].omega[2].abs() < 1e-6 * gamma);
    }

    #[test]
    fn a_non_finite_force_stops_the_step_with_an_error_not_a_panic() {
        let mesh = Mesh::uniform([1e-3; 3], [4; 3]);
        let mut flow = FlowSolver::new(mesh, FlowParams::new(1000.0, 1e-3, 1e-3)).unwrap();
        let mut bodies = vec![RigidBody::new([0.5e-3; 3], 0.3e-3, 1000.0)];
        let e = flow
            .step(&mut bodies, &[([f64::NAN, 0.0, 0.0], [0.0; 3])])
            .unwrap_err();
        let m = e.to_string();
        assert!(
            m.contains("phase") && (m.contains("not finite") || m.contains("NaN")),
            "{m}"
        );
    }
}
