//! Moving the particles of the potential on MPI ranks against setting it up anew, under
//! `mpirun -n P`: the potential of `SCENARIO` with its particles, set up on the ranks with
//! what moves them kept (`DistributedPotential::for_moving_particles`), its particles moved in
//! `MOVES` steps of 0.3 of a cell along the slab axis (across the cuts between the slabs)
//! and 0.1 of a cell across it (`set_particles`), is at each position compared with a
//! potential set up anew with the particles there (`for_scenario`): every owned row of the
//! matrix and of the right-hand side, and the owned block of the preconditioner's V-cycle,
//! must be the same bits, and both solved to `rtol` (the
//! moved one warm, from the last position's solution) must agree at every owned node to
//! `bound` of the largest |phi|. Rank 0 prints the largest differences.
//!
//! With `rebuild` the coarse levels and the coarse grid are rebuilt at every move
//! (`rebuild_coarse_on_update`).
//!
//! `move_check SCENARIO [moves] [rtol] [bound] [rebuild]` (defaults 6, 1e-12 and 1e-9).

use depsim::electrostatics::{scenario_spheres, PotentialOptions};
use depsim::scenario::Scenario;
use depsim_mpi::potential::{DistributedPotential, SlabComm};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let path = args
        .first()
        .expect("move_check SCENARIO [moves] [rtol] [bound]");
    let moves: usize = args.get(1).map_or(6, |a| a.parse().expect("a count"));
    let rtol: f64 = args.get(2).map_or(1e-12, |a| a.parse().expect("a number"));
    let bound: f64 = args.get(3).map_or(1e-9, |a| a.parse().expect("a number"));
    let universe = mpi::initialize().expect("MPI");
    let mut comm = SlabComm::new(&universe.world());
    let (rank, size) = comm.rank_size();
    let mut sc = Scenario::from_toml_str(&std::fs::read_to_string(path).expect("the scenario"))
        .expect("a scenario");
    assert!(!sc.particles.is_empty(), "{path}: no particles to move");
    let rebuild = args.get(4).is_some_and(|a| a == "rebuild");
    let opts = PotentialOptions {
        rtol,
        max_iter: 2000,
        rebuild_coarse_on_update: rebuild,
        ..PotentialOptions::default()
    };
    let mut moved = DistributedPotential::for_moving_particles(&sc, opts.clone(), &mut comm)
        .expect("the distributed set-up");
    moved.solve(&mut comm).expect("the first solve");
    let axis = moved.slab.axis;
    let h: Vec<f64> = (0..3)
        .map(|k| sc.domain.size[k] / sc.domain.cells[k] as f64)
        .collect();
    let across = (axis + 1) % 3;
    let mut worst_phi = 0.0f64;
    let mut rows_changed = 0usize;
    for step in 1..=moves {
        for p in &mut sc.particles {
            // Back and forth along the axis within the box, a drift across it.
            let sign = if (step / 3) % 2 == 0 { 1.0 } else { -1.0 };
            p.center[axis] += sign * 0.3 * h[axis];
            p.center[across] += 0.1 * h[across];
        }
        rows_changed += moved
            .set_particles(&scenario_spheres(&sc), &mut comm)
            .expect("the move");
        let mut fresh = DistributedPotential::for_scenario(&sc, opts.clone(), &mut comm)
            .expect("the fresh set-up");
        let (a, b) = (moved.owned_system(), fresh.owned_system());
        assert_eq!(a.len(), b.len(), "owned rows");
        for ((g, ra, ba), (h, rb, bb)) in a.iter().zip(&b) {
            assert_eq!(g, h, "owned rows in the same order");
            assert!(
                ra == rb && ba.to_bits() == bb.to_bits(),
                "step {step}, global row {g}: the moved system differs from the fresh one"
            );
        }
        let (ba, bb) = (moved.block_matrix(), fresh.block_matrix());
        assert!(
            ba.col_idx == bb.col_idx
                && ba
                    .vals
                    .iter()
                    .zip(&bb.vals)
                    .all(|(x, y)| x.to_bits() == y.to_bits()),
            "step {step}: the owned block's matrix differs from the fresh one"
        );
        let warm = moved.solve_from(&mut comm, true).expect("the warm solve");
        fresh.solve(&mut comm).expect("the fresh solve");
        let (mut d, mut m) = (0.0f64, 0.0f64);
        for l in moved.owned_runs().iter().cloned().flatten() {
            d = d.max((moved.phi[l] - fresh.phi[l]).abs());
            m = m.max(fresh.phi[l].abs());
        }
        let rel = comm.max(d) / comm.max(m);
        worst_phi = worst_phi.max(rel);
        if rank == 0 {
            println!(
                "{size} ranks, move {step}: system identical; phi {rel:.2e} of max |phi| \
                 ({} warm CG iterations)",
                warm.iterations
            );
        }
    }
    let rows = comm.max(rows_changed as f64);
    if rank == 0 {
        println!(
            "{size} ranks{}: {moves} moves ({rows} rows changed on the busiest rank), phi within \
             {worst_phi:.2e} (bound {bound:e})",
            if rebuild {
                ", coarse levels rebuilt"
            } else {
                ""
            }
        );
    }
    assert!(rows > 0.0, "no row changed: the particles did not move");
    assert!(
        worst_phi <= bound,
        "phi differs by {worst_phi:e} > {bound:e}"
    );
}
