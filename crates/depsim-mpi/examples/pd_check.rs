//! The point-dipole force of a run on MPI ranks against the serial run's, under `mpirun -n P`:
//! the particle-free potential of `SCENARIO` solved to `rtol` on the ranks (`PhasorPotential`:
//! the scenario's real problem, or for an AC field its real and imaginary parts, two real
//! problems), its field recovered on each rank's slab (`SlabField`) and sampled at the
//! scenario's particles and at copies of them moved along the slab axis across the box, on the
//! cuts between the slabs and a third of a cell below them among them (`SlabField::at_points`), and the PD force and torque
//! from those samples (`simulation::pd_wrenches`, as `depsim run` on ranks does), against the
//! serial particle-free potential solved to the same `rtol` (`PotentialSolver`: the complex
//! solver for an AC field) and its field (`PotentialSolver::field`, as the serial PD run's).
//! Rank 0 prints the largest difference of the potential at the nodes relative to the largest
//! |phi| (each part, gathered on rank 0), of the force relative to the largest force and of the
//! torque relative to the largest torque, and fails above `bound` (or if an AC field gives no
//! torque). Apart from the solves: the slabs' samples against the serial recovery of the
//! gathered potential at the same points (E, grad|E|^2 and the twist relative to their
//! largest), which must agree to 1e-12 (rounding: the slabs' coordinates are shifted).
//!
//! `pd_check SCENARIO [rtol] [bound]` (defaults 1e-12 and 1e-9).

use depsim::electrostatics::{FieldSolution, PotentialOptions, PotentialSolver};
use depsim::forces::CentreField;
use depsim::linalg::vec3;
use depsim::particles::RigidBody;
use depsim::scenario::Scenario;
use depsim::simulation::{pd_force_rule, pd_wrenches};
use depsim_mpi::field::SlabField;
use depsim_mpi::potential::{PhasorPotential, SlabComm};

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
    let mut dp = PhasorPotential::for_scenario(&free, opts.clone(), &mut comm)
        .expect("the distributed set-up");
    let info = dp.solve(&mut comm).expect("the distributed solve");
    // The coarse correction by the sparse factor on rank 0 and by the dense one on every rank:
    // the same matrix, so the same correction to rounding.
    let coarse = dp.parts[0]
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
    let axis = dp.parts[0].slab.axis;
    let field = SlabField::recover(&dp, &[], &mut comm);
    // The scenario's particles, copies moved along the slab axis to 0.2, 0.4, 0.6, 0.8 of the
    // box (across the cuts) and onto and just below every cut between the slabs.
    let mesh = depsim::electrostatics::scenario_mesh(&sc).expect("the mesh");
    let lines = &mesh.axes[axis].lines;
    // Each cut, and a third of a cell below it (in the top cell of the slab below, whose
    // upper nodes' field reads the planes the rank above sends).
    let cuts: Vec<f64> = (1..size)
        .flat_map(|r| {
            let c = depsim_mpi::slab::cell_range(mesh.cells()[axis], size, r).start;
            [lines[c], lines[c] - (lines[c] - lines[c - 1]) / 3.0]
        })
        .collect();
    let templates = sc.particles.clone();
    for at in [0.2, 0.4, 0.6, 0.8]
        .map(|f| f * sc.domain.size[axis])
        .iter()
        .chain(&cuts)
    {
        for p in &templates {
            let mut q = p.clone();
            q.center[axis] = *at;
            sc.particles.push(q);
        }
    }
    let bodies: Vec<RigidBody> = sc
        .particles
        .iter()
        .map(|p| RigidBody::new(p.center, p.radius, p.density))
        .collect();
    let centres: Vec<[f64; 3]> = bodies.iter().map(|b| b.center).collect();
    let samples: Vec<CentreField> = field
        .at_points(&centres, &mut comm)
        .into_iter()
        .map(|c| c.expect("every centre in the box"))
        .collect();
    let Some(phi) = dp.gather_phi(&comm).expect("the gathered potential") else {
        return;
    };
    let rule = pd_force_rule(&sc).expect("the PD rule");
    let on_ranks =
        pd_wrenches(&sc, &bodies, &samples, dp.is_complex(), &mesh, &rule).expect("the PD force");
    // The slabs' recovery against the serial recovery of the same nodal potential.
    let gathered_field = match &phi[..] {
        [re] => FieldSolution::recover(&mesh, re, &[]),
        [re, im] => FieldSolution::recover_complex(&mesh, re, im, &[]),
        _ => unreachable!("one or two parts"),
    };
    let same: Vec<CentreField> = centres
        .iter()
        .map(|&x| CentreField::sample(&gathered_field, x).expect("in the box"))
        .collect();
    let rel = |get: &dyn Fn(&CentreField) -> [f64; 3]| {
        let scale = same
            .iter()
            .map(|c| vec3::norm(get(c)))
            .fold(0.0f64, f64::max);
        let d = samples
            .iter()
            .zip(&same)
            .map(|(a, b)| vec3::dist(get(a), get(b)))
            .fold(
                0.0f64,
                |m, v| if v.is_nan() { f64::INFINITY } else { m.max(v) },
            );
        if scale > 0.0 {
            d / scale
        } else {
            d
        }
    };
    let recovery = [
        rel(&|c| c.field.e),
        rel(&|c| c.field.grad_e2),
        rel(&|c| c.twist.unwrap_or([0.0; 3])),
    ];
    println!(
        "{size} ranks: the field on the slabs at {} points ({} on and below the cuts) against the serial \
         recovery of the gathered potential: E {:.2e}, grad|E|^2 {:.2e}, twist {:.2e} of \
         their largest (bound 1e-12)",
        centres.len(),
        cuts.len() * templates.len(),
        recovery[0],
        recovery[1],
        recovery[2]
    );
    assert!(
        recovery.iter().all(|&r| r <= 1e-12),
        "the field on the slabs differs from the serial recovery: {recovery:?}"
    );
    let mut serial = PotentialSolver::for_scenario(&free, opts).expect("the serial set-up");
    let sinfo = serial.solve(false).expect("the serial solve");
    let serial_field = serial.field();
    assert_eq!(serial_field.is_complex(), dp.is_complex());
    // The potential at the nodes, each part relative to the largest |phi| (complex modulus).
    let parts = [&serial_field.phi, &serial_field.phi_im];
    let scale_phi = (0..serial_field.phi.len())
        .map(|i| {
            parts
                .iter()
                .filter(|p| !p.is_empty())
                .map(|p| p[i] * p[i])
                .sum::<f64>()
        })
        .fold(0.0f64, f64::max)
        .sqrt();
    let phi_rel: Vec<f64> = phi
        .iter()
        .zip(parts)
        .map(|(a, b)| {
            let d = a.iter().zip(b).map(|(x, y)| (x - y).abs());
            d.fold(0.0f64, f64::max) / scale_phi
        })
        .collect();
    let serial_samples: Vec<CentreField> = centres
        .iter()
        .map(|&x| CentreField::sample(&serial_field, x).expect("in the box"))
        .collect();
    let want = pd_wrenches(
        &sc,
        &bodies,
        &serial_samples,
        serial_field.is_complex(),
        &mesh,
        &rule,
    )
    .expect("the serial PD force");
    let largest = |k: usize| {
        want.iter()
            .map(|w| vec3::norm(if k == 0 { w.0 } else { w.1 }))
            .fold(0.0f64, f64::max)
    };
    let worst = |k: usize| {
        on_ranks
            .iter()
            .zip(&want)
            .map(|(a, b)| match k {
                0 => vec3::dist(a.0, b.0),
                _ => vec3::dist(a.1, b.1),
            })
            .fold(0.0f64, f64::max)
    };
    let (scale_f, scale_t) = (largest(0), largest(1));
    let rel_f = worst(0) / scale_f;
    // A real field's torque is zero on both sides (a dipole parallel to the field).
    let rel_t = if scale_t > 0.0 {
        worst(1) / scale_t
    } else {
        worst(1)
    };
    let its: Vec<String> = info.iter().map(|i| i.iterations.to_string()).collect();
    println!(
        "{size} ranks: {} potential at the nodes within {} of max |phi| {scale_phi:.3e} V; \
         PD force at {} points within {rel_f:.2e} of the largest {scale_f:.3e} N, torque within \
         {rel_t:.2e} of the largest {scale_t:.3e} N m (bound {bound:e}); {} distributed CG \
         iterations, serial {} (rtol {rtol:e})",
        if dp.is_complex() {
            "AC: both parts of the"
        } else {
            "the"
        },
        phi_rel
            .iter()
            .map(|r| format!("{r:.2e}"))
            .collect::<Vec<_>>()
            .join(" / "),
        bodies.len(),
        its.join(" + "),
        sinfo.iterations
    );
    let torque_missing = dp.is_complex() && scale_t <= 0.0;
    let phi_ok = phi_rel.iter().all(|&r| r <= bound);
    if !(scale_f > 0.0 && rel_f <= bound && rel_t <= bound && phi_ok) || torque_missing {
        eprintln!("pd_check: the PD force on ranks differs from the serial one");
        std::process::exit(1);
    }
}
