//! The particle-free flow step (`depsim::flow`) on MPI ranks: the Stokes step
//! ([`crate::stokes`]) and the semi-Lagrangian advection, each rank on its slab, with the
//! serial solver's wall motion, through-flow inlet and extrapolated start.
//!
//! The advection `u2(x_i) = u1(x_i - dt u1(x_i))` at each owned node: the node's position and
//! its foot point are computed on the global mesh's lines and located there, exactly as the
//! serial `advect` does, then `u1` is interpolated from the local nodes of that tetrahedron
//! (the local mesh splits its cells as the global one, its cell index shifted by an even
//! number). The same numbers in the same order: the distributed advection is bit-identical
//! to the serial one when `u1` is. The foot point of a node off the walls must lie in the
//! local mesh: from the rank's lower ghost grid plane (two cells below its slab, or the box's
//! wall) to its upper grid plane (half a cell above its top node plane, or the wall). A step
//! whose velocity carries a foot point past that stops every rank with one line naming the
//! step, the displacement in cells and what the halo allows.

use crate::potential::SlabComm;
use crate::slab::global_runs;
use crate::stokes::{DistributedStokes, DistributedStokesInfo};
use depsim::flow::{face_flux, on_inlet, wall_motion_at, FlowParams};
use depsim::linalg::vec3;
use depsim::mesh::Mesh;
use depsim::scenario::{Inflow, Wall, WallMotion};
use std::time::Instant;

/// Seconds of a step by phase (this rank).
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct FlowSeconds {
    /// The Stokes step, its right-hand side and start included.
    pub stokes: f64,
    /// The advection, its halo exchange included.
    pub advection: f64,
}

/// What one distributed step did.
#[derive(Clone, Debug)]
pub struct FlowStepReport {
    /// The Stokes solve.
    pub stokes: DistributedStokesInfo,
    /// Seconds by phase.
    pub seconds: FlowSeconds,
}

/// One rank's part of the particle-free flow.
pub struct DistributedFlow {
    /// The Stokes solver of the rank.
    pub stokes: DistributedStokes,
    params: FlowParams,
    /// Velocity (three components) and pressure at the local nodes (ghosts current between
    /// steps).
    pub u: [Vec<f64>; 3],
    /// Pressure at the local P1 vertices (Pa).
    pub p: Vec<f64>,
    u1: [Vec<f64>; 3],
    du: [Vec<f64>; 3],
    dp: Vec<f64>,
    u_start: [Vec<f64>; 3],
    p_start: Vec<f64>,
    rhs: [Vec<f64>; 3],
    /// The local wall nodes with velocity data and their values.
    boundary: Vec<usize>,
    boundary_values: Vec<[f64; 3]>,
    /// Simulated time (s) and steps taken.
    pub time: f64,
    /// Steps taken.
    pub steps: usize,
}

impl DistributedFlow {
    /// The solver on `global` with the serial run's parameters (`FlowParams`: density,
    /// viscosity, dt, the Stokes options with the outlet); the liquid and the walls at rest.
    pub fn new(
        global: &Mesh,
        params: FlowParams,
        comm: &mut SlabComm,
    ) -> Result<DistributedFlow, String> {
        let alpha = params.density / params.dt;
        let stokes =
            DistributedStokes::new(global, alpha, params.viscosity, params.stokes.clone(), comm)?;
        let (n2, n1) = stokes.sizes();
        let boundary: Vec<usize> = (0..n2).filter(|&n| stokes.is_fixed(n)).collect();
        let zeros = || [vec![0.0; n2], vec![0.0; n2], vec![0.0; n2]];
        Ok(DistributedFlow {
            boundary_values: vec![[0.0; 3]; boundary.len()],
            boundary,
            stokes,
            params,
            u: zeros(),
            p: vec![0.0; n1],
            u1: zeros(),
            du: zeros(),
            dp: vec![0.0; n1],
            u_start: zeros(),
            p_start: vec![0.0; n1],
            rhs: zeros(),
            time: 0.0,
            steps: 0,
        })
    }

    /// The global position of local node `n` (on the global mesh's lines, as the serial solver
    /// computes it).
    pub fn point(&self, n: usize) -> [f64; 3] {
        let s = &self.stokes;
        s.global.p2_point(s.slab.global_node(n))
    }

    fn apply_boundary(&mut self) {
        for (k, &n) in self.boundary.iter().enumerate() {
            for c in 0..3 {
                self.u[c][n] = self.boundary_values[k][c];
            }
        }
    }

    /// Sliding walls, as `FlowSolver::set_wall_motion`: a node on a moving wall takes its
    /// velocity (on two, their mean); every other wall node is at rest.
    pub fn set_wall_motion(&mut self, walls: &[WallMotion]) {
        let size = self.stokes.global.size();
        for k in 0..self.boundary.len() {
            self.boundary_values[k] = wall_motion_at(walls, size, self.point(self.boundary[k]));
        }
        self.apply_boundary();
    }

    /// A through-flow, as `FlowSolver::set_inflow`: the inlet's nodes off its edges take the
    /// duct profile scaled so that the inlet's flux (summed over the ranks) is the flow rate,
    /// the liquid starts as the profile carried along the channel. The solver must have been
    /// built with the inflow's outlet. Call after [`DistributedFlow::set_wall_motion`].
    pub fn set_inflow(&mut self, inflow: &Inflow, comm: &mut SlabComm) -> Result<(), String> {
        if self.params.stokes.outlet != Some(inflow.outlet()) {
            return Err("set_inflow: the solver's outlet must be the inflow's".into());
        }
        let size = self.stokes.global.size();
        let profile = inflow.profile(size);
        let mut inlet = Vec::new();
        for k in 0..self.boundary.len() {
            let x = self.point(self.boundary[k]);
            if on_inlet(inflow, size, x) {
                self.boundary_values[k] = inflow.velocity_at(&profile, x);
                inlet.push(k);
            }
        }
        self.apply_boundary();
        let scale = profile.flow_rate() / -self.wall_flux(inflow.wall, comm);
        for &k in &inlet {
            self.boundary_values[k] = vec3::scale(scale, self.boundary_values[k]);
        }
        for n in 0..self.u[0].len() {
            if !self.stokes.is_fixed(n) {
                let v = inflow.velocity_at(&profile, self.point(n));
                for c in 0..3 {
                    self.u[c][n] = scale * v[c];
                }
            }
        }
        self.apply_boundary();
        Ok(())
    }

    /// The velocity at `x` (the serial `depsim::flow::interpolate`: located on the global
    /// mesh's lines, the P2 interpolant of the tetrahedron there) on every rank, from the rank
    /// owning the cell; `None` outside the box (collective).
    pub fn velocity_at(&self, comm: &mut SlabComm, x: [f64; 3]) -> Option<[f64; 3]> {
        let s = &self.stokes;
        let (g, slab) = (&s.global, &s.slab);
        let loc = g.locate(x)?;
        let mut v = [0.0; 3];
        if slab.cells.contains(&loc.cell[slab.axis]) {
            let mut c = loc.cell;
            c[slab.axis] -= slab.local_cells.start;
            let nodes = s.mesh.tet_nodes(c, loc.tet);
            let phi = depsim::fem::p2_values(loc.bary);
            for l in 0..10 {
                for k in 0..3 {
                    v[k] += phi[l] * self.u[k][nodes[l]];
                }
            }
        }
        comm.sum(&mut v);
        Some(v)
    }

    /// The net flux through `wall` (m^3/s, outward) of the velocity, as
    /// `FlowSolver::wall_flux`: each rank the wall's faces it counts (`Slab::owns_wall_face`),
    /// summed over the ranks.
    pub fn wall_flux(&self, wall: Wall, comm: &mut SlabComm) -> f64 {
        let s = &self.stokes;
        let (g, slab) = (&s.global, &s.slab);
        let axis = slab.axis;
        let a = wall.axis();
        let mut q = 0.0;
        for f in g.wall_faces(wall) {
            let pmin = f
                .iter()
                .map(|&n| g.p2_coords(n)[axis])
                .min()
                .expect("6 nodes");
            if slab.owns_wall_face(a, pmin) {
                q += face_flux(g, wall, &f, |n| {
                    self.u[a][slab.local_node(n).expect("an owned cell's node")]
                });
            }
        }
        let mut v = [q];
        comm.sum(&mut v);
        v[0]
    }

    /// One particle-free Marchuk-Yanenko step: the Stokes step from `rho/dt M u^n` started
    /// from `u^n` plus the last step's change (`FlowParams::extrapolate`), then the advection.
    pub fn step(&mut self, comm: &mut SlabComm) -> Result<FlowStepReport, String> {
        // The particles' operator of an earlier step (all of them gone) removed.
        let (stokes, seconds) = self.flow_phases(comm, Instant::now(), |s, comm, _| {
            if s.rigid().is_some() {
                s.set_rigid(comm, None, false);
            }
            Ok(())
        })?;
        self.time += self.params.dt;
        self.steps += 1;
        Ok(FlowStepReport { stokes, seconds })
    }

    /// The Stokes step ([`DistributedFlow::stokes_phase`] with `load`) and the advection, their
    /// seconds (the Stokes step's counted from `t0`).
    pub(crate) fn flow_phases(
        &mut self,
        comm: &mut SlabComm,
        t0: Instant,
        load: impl FnOnce(
            &mut DistributedStokes,
            &mut SlabComm,
            &mut [Vec<f64>; 3],
        ) -> Result<(), String>,
    ) -> Result<(DistributedStokesInfo, FlowSeconds), String> {
        let stokes = self.stokes_phase(comm, load)?;
        let mut seconds = FlowSeconds {
            stokes: t0.elapsed().as_secs_f64(),
            ..Default::default()
        };
        let t1 = Instant::now();
        self.advection_phase(comm)?;
        seconds.advection = t1.elapsed().as_secs_f64();
        Ok((stokes, seconds))
    }

    /// The parameters the solver was built with.
    pub fn params(&self) -> &FlowParams {
        &self.params
    }

    /// The Stokes step (1): the load `rho/dt M u^n` on the owned rows, then `load(stokes,
    /// comm, rhs)` (the particles' rigid-body operator set and its right-hand side added; nothing
    /// without particles), the wall data, the extrapolated start and the solve.
    pub(crate) fn stokes_phase(
        &mut self,
        comm: &mut SlabComm,
        load: impl FnOnce(
            &mut DistributedStokes,
            &mut SlabComm,
            &mut [Vec<f64>; 3],
        ) -> Result<(), String>,
    ) -> Result<DistributedStokesInfo, String> {
        let alpha = self.params.density / self.params.dt;
        self.stokes.mass_apply3(&self.u, &mut self.rhs, alpha);
        load(&mut self.stokes, comm, &mut self.rhs)?;
        self.apply_boundary();
        let extrapolate = self.params.extrapolate;
        if extrapolate {
            for c in 0..3 {
                for n in 0..self.u[c].len() {
                    self.u_start[c][n] = self.u[c][n];
                    if !self.stokes.is_fixed(n) {
                        self.u[c][n] += self.du[c][n];
                    }
                }
            }
            self.p_start.copy_from_slice(&self.p);
            self.p.iter_mut().zip(&self.dp).for_each(|(p, d)| *p += d);
        }
        let stokes = self
            .stokes
            .solve(comm, &self.rhs, &mut self.u, &mut self.p)
            .map_err(|e| format!("Stokes phase: {e}"))?;
        if extrapolate {
            for c in 0..3 {
                for n in 0..self.u[c].len() {
                    self.du[c][n] = self.u[c][n] - self.u_start[c][n];
                }
            }
            for (i, d) in self.dp.iter_mut().enumerate() {
                *d = self.p[i] - self.p_start[i];
            }
        }
        Ok(stokes)
    }

    /// The advection (2) at the owned nodes, the wall data, the halo exchange.
    pub(crate) fn advection_phase(&mut self, comm: &mut SlabComm) -> Result<(), String> {
        if !self.params.advection {
            return Ok(());
        }
        for c in 0..3 {
            self.u1[c].copy_from_slice(&self.u[c]);
        }
        let mut out = std::mem::take(&mut self.u);
        let worst = advect_owned(&self.stokes, &self.u1, self.params.dt, &mut out);
        self.u = out;
        // Every rank learns every rank's worst foot point, and all stop with the line of
        // the lowest rank that has one.
        let (rank, size) = comm.rank_size();
        let mut all = vec![0.0; size];
        all[rank] = worst.map_or(-1.0, |w| w.0 + 1.0);
        comm.sum(&mut all);
        if let Some((r, d)) = all.iter().enumerate().find(|(_, &d)| d > 0.0) {
            return Err(format!(
                "advection at step {} (dt = {:e} s) on rank {r} of {size}: a characteristic's foot lies {:.2} cells \
                 along {} from its node, outside that rank's part of the mesh, which reaches two cells below its \
                 slab and half a cell above its top node plane; dt |u| / h below 0.5 along the slab axis always \
                 fits: a smaller time step, or one rank",
                self.steps + 1,
                self.params.dt,
                d - 1.0,
                ["x", "y", "z"][self.stokes.slab.axis],
            ));
        }
        self.apply_boundary();
        let n2 = self.u[0].len();
        let mut flat = vec![0.0; 3 * n2];
        for c in 0..3 {
            flat[c * n2..(c + 1) * n2].copy_from_slice(&self.u[c]);
        }
        self.stokes.exchange_u(comm, &mut flat);
        for c in 0..3 {
            self.u[c].copy_from_slice(&flat[c * n2..(c + 1) * n2]);
        }
        let bad = self.u.iter().any(|c| c.iter().any(|v| !v.is_finite()));
        if comm.max(if bad { 1.0 } else { 0.0 }) > 0.0 {
            return Err("advection phase: the velocity is NaN or infinite".into());
        }
        Ok(())
    }
}

/// Where the flow's arrays lie in a checkpoint file being written (byte offsets of "u", "p"
/// and "stokes_change": `depsim::checkpoint::Checkpoint::offset`).
#[derive(Clone, Copy, Debug)]
pub struct StatePlaces {
    /// The velocity, its three components one after another.
    pub u: u64,
    /// The pressure.
    pub p: u64,
    /// The velocity's change (as `u`), then the pressure's.
    pub change: u64,
}

impl DistributedFlow {
    /// Writes this rank's owned nodes and vertices into their places of a checkpoint file
    /// (the serial run's layout, `FlowSolver`'s `u.concat()` in `Mesh::p2_index` order and
    /// the pressure in `Mesh::p1_index` order: a value at its array's offset plus 8 bytes its
    /// global index, a component's `3 n2` values one after another), one write a run of
    /// consecutive global indices: no rank holds more than its own, and every value of the
    /// arrays is written by exactly one rank.
    pub fn write_owned_state(&self, file: &std::fs::File, at: &StatePlaces) -> std::io::Result<()> {
        use depsim::checkpoint::write_values_at;
        let slab = &self.stokes.slab;
        let n2 = slab.global_counts().0;
        let nodes = self.stokes.owned_runs().iter().cloned().flatten();
        for (g0, ls) in global_runs(nodes, |n| slab.global_node(n)) {
            for c in 0..3 {
                let k = 8 * (c * n2 + g0) as u64;
                write_values_at(file, at.u + k, &self.u[c][ls.clone()])?;
                write_values_at(file, at.change + k, &self.du[c][ls.clone()])?;
            }
        }
        let vertices = self.stokes.owned_p1_runs().iter().cloned().flatten();
        for (v0, ls) in global_runs(vertices, |v| slab.global_p1(v)) {
            write_values_at(file, at.p + 8 * v0 as u64, &self.p[ls.clone()])?;
            write_values_at(file, at.change + 8 * (3 * n2 + v0) as u64, &self.dp[ls])?;
        }
        Ok(())
    }

    /// Sets this rank's nodes, ghosts included, from checkpoint `ck` (the serial run's arrays
    /// "time", "u", "p" and "stokes_change", this one absent in older files: no change),
    /// reading only their values ([`Checkpoint::rows`]), with `steps` steps taken; the
    /// lengths must be the global mesh's.
    ///
    /// [`Checkpoint::rows`]: depsim::checkpoint::Checkpoint::rows
    pub fn read_local_state(
        &mut self,
        ck: &depsim::checkpoint::Checkpoint,
        steps: usize,
    ) -> Result<(), String> {
        let slab = self.stokes.slab.clone();
        let (n2, n1) = slab.global_counts();
        let time = ck.array("time", Some(1))?[0];
        let change = ck.has("stokes_change");
        for (name, want) in [
            ("u", Some(3 * n2)),
            ("p", Some(n1)),
            ("stokes_change", change.then_some(3 * n2 + n1)),
        ] {
            if let Some(want) = want {
                let have = ck
                    .array_len(name)
                    .ok_or_else(|| format!("the checkpoint has no array \"{name}\""))?;
                if have != want {
                    return Err(format!(
                        "the checkpoint's {name} has {have} values, the mesh {want} (another mesh?)"
                    ));
                }
            }
        }
        // `out.len()` values of `name` from `start` into `out` (zeros for a change the file has
        // not got).
        let read = |name: &str, start: usize, out: &mut [f64]| -> Result<(), String> {
            if name == "stokes_change" && !change {
                out.fill(0.0);
            } else {
                out.copy_from_slice(&ck.rows(name, start, out.len())?);
            }
            Ok(())
        };
        for (g0, ls) in global_runs(0..self.u[0].len(), |n| slab.global_node(n)) {
            for k in 0..3 {
                read("u", k * n2 + g0, &mut self.u[k][ls.clone()])?;
                read("stokes_change", k * n2 + g0, &mut self.du[k][ls.clone()])?;
            }
        }
        for (v0, ls) in global_runs(0..self.p.len(), |v| slab.global_p1(v)) {
            read("p", v0, &mut self.p[ls.clone()])?;
            read("stokes_change", 3 * n2 + v0, &mut self.dp[ls])?;
        }
        self.time = time;
        self.steps = steps;
        Ok(())
    }
}

/// The semi-Lagrangian advection at the owned nodes of `stokes`'s slab: `out(x_i) = u(x_i - dt
/// u(x_i))` (the serial `depsim::flow::advect` at those nodes; `u`'s ghosts current; the
/// other entries of `out` untouched). Returns `None`, or where a foot point of a node off the
/// walls left the local mesh the largest such displacement along the slab axis (in cells of
/// the node's cell) and the node; such a node (and a wall node whose foot is off the local
/// mesh, whose value the wall's replaces) keeps its own value.
pub fn advect_owned(
    stokes: &DistributedStokes,
    u: &[Vec<f64>; 3],
    dt: f64,
    out: &mut [Vec<f64>; 3],
) -> Option<(f64, usize)> {
    let (g, slab, mesh) = (&stokes.global, &stokes.slab, &stokes.mesh);
    let size = g.size();
    let axis = slab.axis;
    let mut worst: Option<(f64, usize)> = None;
    for run in slab.owned_runs() {
        for i in run {
            let v = [u[0][i], u[1][i], u[2][i]];
            let r = if v == [0.0; 3] {
                v
            } else {
                let x = g.p2_point(slab.global_node(i));
                let mut foot = [0.0; 3];
                for k in 0..3 {
                    foot[k] = (x[k] - dt * v[k]).clamp(0.0, size[k]);
                }
                match g.locate(foot) {
                    Some(loc) if slab.local_cells.contains(&loc.cell[axis]) => {
                        let mut c = loc.cell;
                        c[axis] -= slab.local_cells.start;
                        let nodes = mesh.tet_nodes(c, loc.tet);
                        let phi = depsim::fem::p2_values(loc.bary);
                        let mut w = [0.0; 3];
                        for l in 0..10 {
                            for c in 0..3 {
                                w[c] += phi[l] * u[c][nodes[l]];
                            }
                        }
                        w
                    }
                    // A wall node's value is replaced by the wall's: its foot is not needed.
                    Some(_) if stokes.is_fixed(i) => v,
                    Some(_) => {
                        let q = g.p2_coords(slab.global_node(i))[axis];
                        let h = g.axes[axis].width((q / 2).min(g.cells()[axis] - 1));
                        let d = (dt * v[axis]).abs() / h;
                        if worst.is_none_or(|(w, _)| d > w) {
                            worst = Some((d, i));
                        }
                        v
                    }
                    None => v,
                }
            };
            for c in 0..3 {
                out[c][i] = r[c];
            }
        }
    }
    worst
}
