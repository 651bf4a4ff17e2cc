//! The distributed flow step with particles against the serial `FlowSolver::step`, under
//! `mpirun -n P`: a closed box of 12x6x6 cells (cut along x) with two heavy spheres settling
//! under gravity, one across the cut of two ranks (x = 6 cells) and one across the second
//! cut of three (x = 8 cells), closer than the collision barrier's range, and a sliding lid,
//! so that the spheres also drift and spin; `steps` steps (default 5) with the Stokes step
//! to `rtol` (default 1e-10) on both sides.
//! Rank 0 prints, per step, the largest difference of the particles' velocities and angular
//! velocities relative to the largest speed, of their centres relative to the largest
//! displacement, and at the end of the velocity at every node relative to max |u|, failing
//! above `bound` (default 1e-8: 100 times the default rtol, as for flow_check; measured at
//! most 6.3e-10 on 1-3 ranks), or where the ranks' particles were not identical
//! (`ParticleStepReport::replica_spread`).
//!
//! `particle_check [steps] [rtol] [bound]`

use depsim::flow::{FlowParams, FlowSolver};
use depsim::linalg::vec3;
use depsim::mesh::Mesh;
use depsim::particles::RigidBody;
use depsim::scenario::{Wall, WallMotion};
use depsim_mpi::flow::DistributedFlow;
use depsim_mpi::particles::DistributedParticles;
use depsim_mpi::potential::{gather_on_root, SlabComm};

/// Whether `x` is at most `bound` (NaN is not).
fn within(x: f64, bound: f64) -> bool {
    x <= bound
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let steps: usize = args.first().map_or(5, |a| a.parse().expect("a step count"));
    let rtol: f64 = args.get(1).map_or(1e-10, |a| a.parse().expect("a number"));
    let bound: f64 = args.get(2).map_or(1e-8, |a| a.parse().expect("a number"));
    let universe = mpi::initialize().expect("MPI");
    let mut comm = SlabComm::new(&universe.world());
    let (rank, size) = comm.rank_size();
    let l = 0.1e-3;
    let mesh = Mesh::uniform([12.0 * l, 6.0 * l, 6.0 * l], [12, 6, 6]);
    let (rho, eta, dt) = (1000.0, 1e-3, 1e-3);
    let mut params = FlowParams::new(rho, eta, dt);
    params.gravity = [0.0, 0.0, -9.81];
    params.stokes.rtol = rtol;
    let walls = [WallMotion {
        wall: Wall::ZPlus,
        velocity: [2e-4, 0.0, 0.0],
    }];
    let start = vec![
        RigidBody::new([6.0 * l, 3.1 * l, 3.2 * l], 1.3 * l, 1100.0),
        RigidBody::new([9.0 * l, 2.9 * l, 2.8 * l], 1.0 * l, 1200.0),
    ];
    let applied = vec![([0.0; 3], [0.0; 3]); start.len()];

    let mut serial = FlowSolver::new(mesh.clone(), params.clone()).expect("serial set-up");
    serial.set_wall_motion(&walls);
    let mut sb = start.clone();
    let mut flow = DistributedFlow::new(&mesh, params, &mut comm).expect("distributed set-up");
    flow.set_wall_motion(&walls);
    let mut parts = DistributedParticles::new(&flow);
    let mut db = start.clone();
    let mut failed = false;
    for step in 1..=steps {
        serial.step(&mut sb, &applied).expect("serial step");
        let r = flow
            .step_with_particles(&mut comm, &mut parts, &mut db, &applied)
            .expect("distributed step");
        let speed = sb
            .iter()
            .flat_map(|b| [vec3::norm(b.velocity), vec3::norm(b.omega) * b.radius])
            .fold(0.0f64, f64::max);
        let moved = sb
            .iter()
            .zip(&start)
            .map(|(b, s)| vec3::dist(b.center, s.center))
            .fold(0.0f64, f64::max);
        let (mut dv, mut dx) = (0.0f64, 0.0f64);
        for (a, b) in sb.iter().zip(&db) {
            dv = dv
                .max(vec3::dist(a.velocity, b.velocity))
                .max(vec3::dist(a.omega, b.omega) * a.radius);
            dx = dx.max(vec3::dist(a.center, b.center));
        }
        let (dv, dx) = (dv / speed, dx / moved);
        if rank == 0 {
            println!(
                "{size} ranks, step {step}: particles' velocities {dv:.2e} of {speed:.3e} m/s, centres {dx:.2e} \
                 of {moved:.3e} m moved; GMRES {} iterations; DLM {} iterations; replicas differ by {:e}",
                r.stokes.iterations, r.dlm.iterations, r.replica_spread
            );
        }
        if !within(dv, bound) || !within(dx, bound) || r.replica_spread != 0.0 {
            failed = true;
        }
    }
    // The velocity at every node at the end.
    let (mut idx, mut val) = (Vec::new(), Vec::new());
    let n2 = mesh.n_p2();
    for n in flow.stokes.owned_runs().iter().cloned().flatten() {
        let g = flow.stokes.slab.global_node(n);
        for c in 0..3 {
            idx.push((c * n2 + g) as u64);
            val.push(flow.u[c][n]);
        }
    }
    if let Some((i, v)) = gather_on_root(&comm, &idx, &val) {
        let want = serial.u.concat();
        let scale = want.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        let worst = i
            .iter()
            .zip(&v)
            .fold(0.0f64, |m, (&i, &x)| m.max((x - want[i as usize]).abs()));
        let rel = worst / scale;
        println!(
            "{size} ranks: velocity at every node after {steps} steps within {rel:.2e} of max |u| {scale:.3e} m/s \
             (bound {bound:e}); {} values",
            i.len()
        );
        if !within(rel, bound) || i.len() != 3 * n2 {
            failed = true;
        }
    }
    let f = comm.max(if failed { 1.0 } else { 0.0 });
    if f > 0.0 {
        if rank == 0 {
            eprintln!("particle_check: the distributed step differs from the serial one");
        }
        std::process::exit(1);
    }
}
