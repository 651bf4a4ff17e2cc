//! The point-dipole force of a run on MPI ranks against the serial run's, under `mpirun -n P`:
//! the particle-free potential of `SCENARIO` solved to `rtol` by `DistributedPotential` and
//! gathered on rank 0 (`gather_phi`), the field recovered there and the PD force and torque
//! evaluated at the scenario's particles and at copies of them moved along the slab axis
//! across the box (`simulation::pd_wrenches`, as `depsim run` on ranks does), against the
//! serial particle-free potential solved to the same `rtol` and its field
//! (`PotentialSolver::field`, as the serial PD run's). Rank 0 prints the largest difference
//! relative to the largest force and fails above `bound`.
//!
//! `pd_check SCENARIO [rtol] [bound]` (defaults 1e-12 and 1e-9).

use depsim::electrostatics::{FieldSolution, PotentialOptions, PotentialSolver};
use depsim::linalg::vec3;
use depsim::particles::RigidBody;
use depsim::scenario::Scenario;
use depsim::simulation::{pd_force_rule, pd_wrenches};
use depsim_mpi::potential::{DistributedPotential, SlabComm};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let path = args.first().expect("pd_check SCENARIO [rtol] [bound]");
    let rtol: f64 = args.get(1).map_or(1e-12, |a| a.parse().expect("a number"));
    let bound: f64 = args.get(2).map_or(1e-9, |a| a.parse().expect("a number"));
    let universe = mpi::initialize().expect("MPI");
    let mut comm = SlabComm::new(&universe.world());
    let (_, size) = comm.rank_size();
    let mut sc = Scenario::from_toml_str(&std::fs::read_to_string(path).expect("the scenario"))
        .expect("a scenario");
    let mut free = sc.clone();
    free.particles.clear();
    let opts = PotentialOptions {
        rtol,
        max_iter: 2000,
        ..PotentialOptions::default()
    };
    let mut dp = DistributedPotential::for_scenario(&free, opts.clone(), &mut comm)
        .expect("the distributed set-up");
    let info = dp.solve(&mut comm).expect("the distributed solve");
    // The coarse correction by the sparse factor on rank 0 and by the dense one on every rank:
    // the same matrix, so the same correction to rounding.
    let coarse = dp
        .coarse_forms_differ(&mut comm)
        .expect("the coarse factors");
    if let Some(d) = coarse {
        if comm.rank_size().0 == 0 {
            println!("{size} ranks: coarse correction, sparse against dense factor: {d:.2e} (bound 1e-10)");
        }
        assert!(
            d <= 1e-10,
            "the coarse factors' corrections differ by {d:e}"
        );
    }
    let axis = dp.slab.axis;
    let Some(phi) = dp.gather_phi(&comm).expect("the gathered potential") else {
        return;
    };
    // The scenario's particles, and copies moved along the slab axis to 0.2, 0.4, 0.6, 0.8
    // of the box (across the cuts).
    let size_axis = sc.domain.size[axis];
    let templates = sc.particles.clone();
    for f in [0.2, 0.4, 0.6, 0.8] {
        for p in &templates {
            let mut q = p.clone();
            q.center[axis] = f * size_axis;
            sc.particles.push(q);
        }
    }
    let bodies: Vec<RigidBody> = sc
        .particles
        .iter()
        .map(|p| RigidBody::new(p.center, p.radius, p.density))
        .collect();
    let rule = pd_force_rule(&sc).expect("the PD rule");
    let mesh = depsim::electrostatics::scenario_mesh(&sc).expect("the mesh");
    let ranks_field = FieldSolution::recover(&mesh, &phi, &[]);
    let on_ranks = pd_wrenches(&sc, &bodies, &ranks_field, &rule).expect("the PD force");
    let mut serial = PotentialSolver::for_scenario(&free, opts).expect("the serial set-up");
    let sinfo = serial.solve(false).expect("the serial solve");
    let serial_field = serial.field();
    let want = pd_wrenches(&sc, &bodies, &serial_field, &rule).expect("the serial PD force");
    let scale = want.iter().map(|w| vec3::norm(w.0)).fold(0.0f64, f64::max);
    let worst = on_ranks
        .iter()
        .zip(&want)
        .map(|(a, b)| vec3::dist(a.0, b.0).max(vec3::dist(a.1, b.1)))
        .fold(0.0f64, f64::max);
    let rel = worst / scale;
    println!(
        "{size} ranks: PD force at {} points within {rel:.2e} of the largest {scale:.3e} N (bound {bound:e}); \
         potential {} distributed CG iterations, serial {} (rtol {rtol:e})",
        bodies.len(),
        info.iterations,
        sinfo.iterations
    );
    if !(scale > 0.0 && rel <= bound) {
        eprintln!("pd_check: the PD force on ranks differs from the serial one");
        std::process::exit(1);
    }
}
