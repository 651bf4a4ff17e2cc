//! The particles of `depsim run` on MPI ranks (`mpi_run`): every rank holds every particle
//! and steps them with `DistributedFlow::step_with_particles` (`depsim_mpi::particles`).
//! Their loads are the serial PD run's: every rank holds the particle-free field recovered on
//! its slab (`depsim_mpi::field::SlabField`: the serial recovery, of both parts of an AC
//! field too), the field at the centres comes from the ranks owning them (one all-reduction),
//! and rank 0 evaluates the point-dipole force and torque (an AC field's electrorotation
//! torque) from it (`simulation::pd_wrenches`, the serial arithmetic).
//! The Maxwell stress is evaluated on the slabs: of a real field by
//! `depsim_mpi::mst::SlabMst` (the potential with the particles re-solved there every step,
//! every rank holding its part; each refined patch of the patch method on the rank owning
//! its particle's centre, each shell of the shell rule on a box gathered around it, each
//! surface of the surface rule sampled where it lies), of an
//! AC field by `depsim_mpi::mst::SlabAcMst` (the complex potential with the lossy particles
//! on the slabs); every rank ends with the same forces. Rank 0's loads are
//! broadcast, and the scenario's external loads added on every rank. After a step
//! the serial checks and bookkeeping: the motion per step (`simulation::check_motion`), the
//! particles whose centre crossed a through-flow's outlet leave (with the Maxwell stress those
//! whose surface comes within a barrier range of it, the stage set up anew), one row a
//! particle in trajectories.csv (the serial run's columns), `[[injections]]` entering as the
//! serial run's (the liquid's velocity at the entry from the rank owning it), and at the end each particle's
//! last state and fate (`depsim::fate`). A checkpoint holds the particles as the serial run's
//! (`Simulation::save_state`'s "bodies" and "departed", and the stage's arrays: `SlabMst::save`
//! or `SlabAcMst::save` with each rank's rows of its potential), so either
//! continues the other's.

use crate::app::AppError;
use crate::run::SavedRun;
use depsim::checkpoint::Checkpoint;
use depsim::forces::ElectricForces;
use depsim::linalg::vec3::{norm, sub};
use depsim::particles::{RigidBody, Wrench};
use depsim::scenario::{ForceModel, Particle, Scenario};
use depsim::simulation::{
    body_of_values, body_values, check_motion, checkpoint_departures, checkpoint_injections,
    departure_values, due_injections, final_states_of, past_outlet, pd_force_rule, pd_wrenches,
    save_injections, Departure, MstDiagnostics, RunTimes, BODY_VALUES,
};
use depsim_mpi::field::SlabField;
use depsim_mpi::flow::DistributedFlow;
use depsim_mpi::mst::{SlabAcMst, SlabMst};
use depsim_mpi::particles::{DistributedParticles, ParticleStepReport};
use depsim_mpi::potential::{PhasorPotential, PhiRuns, SlabComm};
use serde_json::{json, Value};
use std::time::Instant;

pub(crate) use crate::run::TRAJECTORIES_HEADER;

/// What the particles of a run accumulate over its steps.
#[derive(Default)]
pub(crate) struct ParticleTotals {
    /// The smallest gap the barrier saw (m) and the hard contacts resolved.
    pub min_gap: f64,
    pub hard_contacts: usize,
    /// DLM multiplier iterations.
    pub dlm_iterations: usize,
    /// The largest difference of a rank's particles from rank 0's after a step.
    pub replica_spread: f64,
    /// Seconds of the DLM phase and of the force evaluation (rank 0's PD or Maxwell stress
    /// and the broadcast).
    pub dlm_seconds: f64,
    pub force_seconds: f64,
    /// The Maxwell stress's potential with the particles: its CG iterations this
    /// session (with the patches' coarse corrections), its seconds (potential and force, as the serial
    /// run's phases), and the stress's view of its own resolution.
    pub potential_iterations: usize,
    pub electric_times: RunTimes,
    pub mst: MstDiagnostics,
}

/// Whether a run of `sc` with particles takes the Maxwell stress on the slabs ([`SlabMst`]:
/// a real field by the patch method, the shell rule or the surface rule; [`SlabAcMst`]: an
/// AC field by the shell rule, which the patch method takes there, or the surface rule):
/// every Maxwell-stress run with electrodes.
pub(crate) fn mst_on_slabs(sc: &Scenario) -> bool {
    sc.solver.force == ForceModel::Mst && !sc.electrodes.is_empty()
}

/// The Maxwell-stress stage of a run on ranks.
enum Stage {
    /// The potentials in pieces on the slabs (every rank): a real field's, an AC field's.
    Slabs(Box<SlabMst>),
    AcSlabs(Box<SlabAcMst>),
}

/// The particles of a run on ranks (the same on every rank).
pub(crate) struct RunParticles {
    parts: DistributedParticles,
    bodies: Vec<RigidBody>,
    /// The scenario index of each body, and the scenario with the particles in the box.
    ids: Vec<usize>,
    present: Scenario,
    departed: Vec<Departure>,
    /// `[[injections]]`: how many of each entry have entered, the particles that entered
    /// (entry, number, time), the steps an entry waited for room (the serial run's rules).
    injected: Vec<usize>,
    entered: Vec<(usize, usize, f64)>,
    waits: usize,
    /// The scenario as given.
    scenario: Scenario,
    /// The particle-free field on this rank's slab and the PD force rule (PD runs).
    pd: Option<(SlabField, ElectricForces)>,
    pd_run: bool,
    /// The Maxwell stress's stage on the slabs.
    electric: Option<Stage>,
    mst_run: bool,
    /// trajectories.csv so far.
    pub csv: String,
    /// Totals over the steps.
    pub totals: ParticleTotals,
}

impl RunParticles {
    /// The scenario's particles at their starting positions on `flow`'s mesh; `field`: the
    /// particle-free field on this rank's slab (PD runs with electrodes, and the Maxwell stress
    /// on the slabs with `free`, the particle-free potential, [`mst_on_slabs`]). With the
    /// Maxwell stress the stage is set up on the slabs, its potential with the particles solved unless `resume` (the checkpoint brings it).
    /// Collective.
    pub fn new(
        sc: &Scenario,
        flow: &DistributedFlow,
        field: Option<SlabField>,
        free: Option<PhasorPotential>,
        resume: bool,
        comm: &mut SlabComm,
    ) -> Result<RunParticles, AppError> {
        let pd_run = sc.solver.force == ForceModel::Pd;
        let mst_run = sc.solver.force == ForceModel::Mst;
        let (field, electric) = match (free, field) {
            (Some(mut free), Some(field0)) if mst_run => {
                let stage = if free.is_complex() {
                    SlabAcMst::new(sc, free, field0, resume, comm)
                        .map(|s| Stage::AcSlabs(Box::new(s)))
                } else {
                    SlabMst::new(sc, free.parts.swap_remove(0), field0, resume, comm)
                        .map(|s| Stage::Slabs(Box::new(s)))
                };
                let stage = crate::distributed::agree(comm, stage.map_err(AppError::failed))?;
                (None, Some(stage))
            }
            (_, field) => (field, None),
        };
        let pd = match field {
            Some(f) if pd_run => Some((
                f,
                pd_force_rule(sc).map_err(|e| AppError::failed(e.to_string()))?,
            )),
            _ => None,
        };
        let bodies: Vec<RigidBody> = sc
            .particles
            .iter()
            .map(|p| RigidBody::new(p.center, p.radius, p.density))
            .collect();
        let mut r = RunParticles {
            parts: DistributedParticles::new(flow),
            ids: (0..bodies.len()).collect(),
            bodies,
            present: sc.clone(),
            departed: Vec::new(),
            injected: vec![0; sc.injections.len()],
            entered: Vec::new(),
            waits: 0,
            scenario: sc.clone(),
            pd,
            pd_run,
            electric,
            mst_run,
            csv: TRAJECTORIES_HEADER.to_string(),
            totals: ParticleTotals {
                min_gap: f64::INFINITY,
                ..Default::default()
            },
        };
        let zero = vec![([0.0; 3], [0.0; 3]); r.bodies.len()];
        r.push_rows(0.0, &zero);
        Ok(r)
    }

    /// The particles' arrays of a checkpoint, as `Simulation::save_state` writes them: the
    /// departures (id, time, last state) and the bodies in the box.
    pub fn save(&self, c: &mut Checkpoint) {
        if !self.scenario.injections.is_empty() {
            save_injections(c, &self.injected, &self.entered, self.waits);
        }
        if !self.departed.is_empty() {
            let d = self.departed.iter();
            let d = d.flat_map(|d| departure_values(d.id, d.time, &d.body));
            c.push("departed", d.collect());
        }
        c.push("bodies", self.bodies.iter().flat_map(body_values).collect());
        if let Some(stage) = &self.electric {
            let at = match stage {
                Stage::Slabs(s) => s.set_up_at(),
                Stage::AcSlabs(s) => s.set_up_at(),
            };
            if !self.departed.is_empty() || !self.entered.is_empty() {
                if let Some(at) = at {
                    c.push("electric_at", at.concat());
                }
            }
            match stage {
                Stage::Slabs(s) => s.save(c),
                Stage::AcSlabs(s) => s.save(c),
            }
        }
    }

    /// Where the Maxwell stress's stage runs: "slabs" (every rank its part), or `None`
    /// without one.
    pub fn mst_stage(&self) -> Option<&'static str> {
        self.electric.as_ref().map(|_| "slabs")
    }

    /// Before a checkpoint (collective): this rank's rows of the Maxwell stress's potential
    /// with the particles where it is held on the slabs (its "phi"; the rest gathered for
    /// [`RunParticles::save`] on rank 0).
    pub fn gather(&mut self, comm: &mut SlabComm) -> Option<Vec<PhiRuns>> {
        match &mut self.electric {
            Some(Stage::Slabs(s)) => Some(vec![s.gather(comm)]),
            Some(Stage::AcSlabs(s)) => Some(s.gather()),
            _ => None,
        }
    }

    /// The checkpoint's "stats" (`Simulation::save_state`'s): the Maxwell stress's spurious
    /// torque, the closest approach, the smallest clearance of its surfaces in cells and the
    /// steps it called unresolved.
    pub fn stats(&self) -> Vec<f64> {
        let m = &self.totals.mst;
        vec![
            m.spurious_torque,
            self.totals.min_gap,
            m.min_clearance_cells,
            m.unresolved_steps as f64,
        ]
    }

    /// The particles of checkpoint `c` (written on ranks or by the serial run): the departures
    /// taken out, the bodies in the box, the trajectories so far and the closest approach and
    /// hard contacts of the run's record.
    pub fn restore(&mut self, c: &Checkpoint, comm: &mut SlabComm) -> Result<(), String> {
        if c.has("entered") {
            let (counts, entered, waits) = checkpoint_injections(c, &self.scenario)?;
            for (body, p, entry) in entered {
                self.admit(body, p, entry);
            }
            self.injected = counts;
            self.waits = waits;
        }
        if c.has("departed") {
            for (i, d) in checkpoint_departures(c, &self.present, &self.ids)? {
                self.departed.push(d);
                self.ids.remove(i);
                self.bodies.remove(i);
                self.present.particles.remove(i);
            }
        }
        let b = c.array("bodies", Some(BODY_VALUES * self.bodies.len()))?;
        for (body, v) in self.bodies.iter_mut().zip(b.chunks_exact(BODY_VALUES)) {
            *body = body_of_values(v);
        }
        let saved: SavedRun = serde_json::from_value(c.header.run.clone())
            .map_err(|e| format!("the run record does not parse: {e}"))?;
        self.csv = saved.csv;
        self.totals.hard_contacts = saved.hard_contacts;
        let stats = c.array("stats", None)?;
        self.totals.min_gap = stats.get(1).copied().unwrap_or(f64::INFINITY);
        if let [torque, _, clearance, unresolved, ..] = *stats {
            self.totals.mst = MstDiagnostics {
                spurious_torque: torque,
                min_clearance_cells: clearance,
                unresolved_steps: unresolved as usize,
            };
        }
        match &mut self.electric {
            Some(Stage::Slabs(s)) => s.restore(c, &self.present, &self.bodies, comm)?,
            Some(Stage::AcSlabs(s)) => s.restore(c, &self.present, &self.bodies, comm)?,
            None => {}
        }
        Ok(())
    }

    /// The particles in the box.
    pub fn count(&self) -> usize {
        self.bodies.len()
    }

    /// One row per particle in the box at time `t` with the loads `f` (the serial run's).
    fn push_rows(&mut self, t: f64, f: &[Wrench]) {
        crate::run::push_trajectory_rows(&mut self.csv, t, &self.bodies, &self.ids, f);
    }

    /// A particle enters: its body, its template, and (entry, number, time) of its injection;
    /// it takes the next index after the scenario's particles and those entered before it.
    fn admit(&mut self, body: RigidBody, p: Particle, entry: (usize, usize, f64)) {
        self.ids
            .push(self.scenario.particles.len() + self.entered.len());
        self.entered.push(entry);
        self.bodies.push(body);
        self.present.particles.push(p);
    }

    /// The `[[injections]]` due at the flow's time enter (`Simulation::inject_due`'s rules):
    /// each at its template's position with the liquid's velocity there, unless within a
    /// barrier range of a particle present (then it and the later ones of its entry wait).
    /// Collective (the velocity from the rank that owns the point). With the Maxwell stress
    /// the stage is set up anew with the particles where they are.
    fn inject_due(&mut self, comm: &mut SlabComm, flow: &DistributedFlow) -> Result<(), String> {
        let due = due_injections(
            &self.scenario,
            &mut self.injected,
            &mut self.waits,
            flow.time,
            &self.bodies,
            self.parts.barrier().range,
            |x| flow.velocity_at(comm, x),
        );
        let added = !due.is_empty();
        for (body, p, entry) in due {
            self.admit(body, p, entry);
        }
        if added {
            self.rebuild_electric(comm)
                .map_err(|e| format!("electric set-up (a particle entered): {e}"))?;
        }
        Ok(())
    }

    /// The Maxwell-stress stage set up anew for the particles in the box, where they are
    /// (`Simulation::rebuild_electric`; collective on the slabs).
    fn rebuild_electric(&mut self, comm: &mut SlabComm) -> Result<(), String> {
        let at = self.bodies.iter().map(|b| b.center).collect();
        match &mut self.electric {
            Some(Stage::Slabs(s)) => s.rebuild(&self.present, at, true, comm),
            Some(Stage::AcSlabs(s)) => s.rebuild(&self.present, at, true, comm),
            None => Ok(()),
        }
    }

    /// What the injections did for summary.json (none without `[[injections]]`).
    pub fn injections(&self) -> Option<Value> {
        let total: usize = self.scenario.injections.iter().map(|j| j.count).sum();
        (!self.scenario.injections.is_empty()).then(|| {
            json!({
                "entered": self.entered.len(),
                "pending": total - self.entered.len(),
                "waited_steps": self.waits,
            })
        })
    }

    /// The electric (rank 0's PD, or the Maxwell stress on the slabs, broadcast) and external
    /// loads on the particles in the box.
    fn loads(&mut self, comm: &mut SlabComm) -> Result<Vec<Wrench>, String> {
        let n = self.bodies.len();
        // Six numbers a particle and a last one that says whether rank 0's evaluation failed.
        let mut flat = vec![0.0; 6 * n + 1];
        let mut failure = None;
        // The point dipole's field at the centres, from the ranks holding them (collective).
        let centres: Vec<[f64; 3]> = self.bodies.iter().map(|b| b.center).collect();
        let samples = self.pd.as_ref().map(|(f, _)| f.at_points(&centres, comm));
        // Rank 0's PD evaluation, or every rank's Maxwell stress.
        let tt = &mut self.totals;
        let mine = if self.pd_run && comm.rank_size().0 == 0 {
            self.pd.as_ref().zip(samples).map(|((f, rule), s)| {
                let s: Vec<_> = s
                    .into_iter()
                    .enumerate()
                    .map(|(i, c)| {
                        c.ok_or_else(|| {
                            format!("particle {i}: centre outside the particle-free field's box")
                        })
                    })
                    .collect::<Result<_, _>>()?;
                pd_wrenches(
                    &self.present,
                    &self.bodies,
                    &s,
                    f.is_complex(),
                    &f.global,
                    rule,
                )
            })
        } else if self.mst_run {
            // On the slabs every rank evaluates (collective; the same forces on every rank,
            // rank 0's broadcast).
            let (present, bodies) = (&self.present, &self.bodies);
            let r = match self.electric.as_mut() {
                Some(Stage::Slabs(s)) => {
                    Some(s.wrenches(present, bodies, comm, &mut tt.electric_times, &mut tt.mst))
                }
                Some(Stage::AcSlabs(s)) => {
                    Some(s.wrenches(present, bodies, comm, &mut tt.electric_times, &mut tt.mst))
                }
                None => None,
            };
            r.map(|r| {
                r.map(|(w, its)| {
                    tt.potential_iterations += its;
                    w
                })
            })
        } else {
            None
        };
        match mine {
            Some(Ok(w)) => {
                for (k, (f, t)) in w.iter().enumerate() {
                    flat[6 * k..6 * k + 3].copy_from_slice(f);
                    flat[6 * k + 3..6 * k + 6].copy_from_slice(t);
                }
            }
            Some(Err(e)) => {
                flat[6 * n] = 1.0;
                failure = Some(e);
            }
            None => {}
        }
        if self.pd_run || self.mst_run {
            comm.broadcast(&mut flat);
        }
        if flat[6 * n] != 0.0 {
            return Err(format!(
                "electric force: {}",
                failure.unwrap_or_else(|| "on rank 0".into())
            ));
        }
        Ok(self
            .present
            .particles
            .iter()
            .enumerate()
            .map(|(k, p)| {
                let mut w = ([0.0; 3], [0.0; 3]);
                for c in 0..3 {
                    w.0[c] = flat[6 * k + c] + p.external_force[c];
                    w.1[c] = flat[6 * k + 3 + c] + p.external_torque[c];
                }
                w
            })
            .collect())
    }

    /// One step of the flow with the particles, then the serial run's checks, departures and
    /// rows (collective).
    pub fn step(
        &mut self,
        comm: &mut SlabComm,
        flow: &mut DistributedFlow,
    ) -> Result<ParticleStepReport, String> {
        self.inject_due(comm, flow)?;
        let t = Instant::now();
        let applied = self.loads(comm)?;
        self.totals.force_seconds += t.elapsed().as_secs_f64();
        let r = flow.step_with_particles(comm, &mut self.parts, &mut self.bodies, &applied)?;
        let tt = &mut self.totals;
        tt.min_gap = tt.min_gap.min(r.contact.min_gap);
        tt.hard_contacts += r.hard_contacts;
        tt.dlm_iterations += r.dlm.iterations;
        tt.replica_spread = tt.replica_spread.max(r.replica_spread);
        tt.dlm_seconds += r.dlm_seconds;
        check_motion(&flow.stokes.global, &self.bodies, self.present.time.dt)
            .map_err(|e| e.message)?;
        let mut applied = applied;
        // The particles whose centre is past the outlet's plane leave; with the Maxwell stress
        // those whose surface comes within a barrier range of it, and the stage is set up
        // anew with the rest (`Simulation::remove_departed`).
        if let Some(wall) = self.present.inflow.map(|i| i.outlet()) {
            let size = self.present.domain.size;
            let mst_range = self.mst_run.then_some(self.parts.barrier().range);
            let mut i = 0;
            let before = self.bodies.len();
            while i < self.bodies.len() {
                let past = past_outlet(&self.bodies[i], wall, size, mst_range);
                if past {
                    self.departed.push(Departure {
                        id: self.ids[i],
                        time: flow.time,
                        wall,
                        body: self.bodies.remove(i),
                    });
                    self.ids.remove(i);
                    self.present.particles.remove(i);
                    applied.remove(i);
                } else {
                    i += 1;
                }
            }
            if self.bodies.len() < before {
                self.rebuild_electric(comm)
                    .map_err(|e| format!("electric set-up (a particle left): {e}"))?;
            }
        }
        self.push_rows(flow.time, &applied);
        Ok(r)
    }

    /// Each particle of the scenario, in its order: its last state and fate (the serial
    /// run's `Simulation::final_states`), as summary.json entries.
    pub fn summary(&self) -> Vec<Value> {
        let sc = &self.scenario;
        let n0 = sc.particles.len();
        let states = final_states_of(
            n0 + self.entered.len(),
            &self.bodies,
            &self.ids,
            &self.departed,
            &self.present,
            self.parts.barrier().range,
        );
        states
            .into_iter()
            .enumerate()
            .map(|(i, (b, fate))| {
                let (start, entered_at) = match i.checked_sub(n0) {
                    None => (sc.particles[i].center, None),
                    Some(k) => {
                        let (j, _, t) = self.entered[k];
                        (sc.injections[j].particle.center, Some(t))
                    }
                };
                json!({
                    "id": i,
                    "entered_at": entered_at,
                    "start": start,
                    "center": b.center,
                    "velocity": b.velocity,
                    "omega": b.omega,
                    "distance_travelled": norm(sub(b.center, start)),
                    "fate": fate.to_string(),
                    "fate_detail": fate,
                })
            })
            .collect()
    }
}
