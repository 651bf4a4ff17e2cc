//! The distributed Stokes step and advection against the serial ones, under `mpirun -n P`:
//! a lid-driven closed box (cut along z) and a through-flow channel (inlet x-, traction-free
//! outlet x+, cut along x, the liquid started at half the duct profile), each solved to
//! `rtol` by the serial `Stokes::solve` (GMRES) and by `DistributedStokes::solve`; rank 0
//! gathers the velocity and the pressure at every node and prints the largest differences
//! relative to max |u| and max |p|, failing above `bound`. Then the semi-Lagrangian advection
//! of a smooth field on the channel (dt such that the feet move up to 0.4 cells along the
//! cut) against the serial `advect`, which must be bit-identical, and a velocity that carries
//! the feet past the halo, which every rank but the last must report.
//!
//! `flow_check [rtol] [bound]` (defaults 1e-10 and 1e-8: the two solves each stop at a W-norm
//! residual of rtol / 2 of the yardstick E, and their nodal difference, measured at 0.6-4
//! times rtol on 1-3 ranks, is held to 100 times rtol, which leaves a factor 25 for the
//! conditioning of these meshes while a wrong row or halo shows at 1e-3 or more).

#![allow(clippy::needless_range_loop)]

use depsim::flow::{advect, FlowParams, FlowSolver};
use depsim::mesh::Mesh;
use depsim::scenario::{Inflow, Wall, WallMotion};
use depsim::stokes::{Stokes, StokesMethod, StokesOptions};
use depsim_mpi::flow::{advect_owned, DistributedFlow};
use depsim_mpi::potential::{gather_on_root as gather, SlabComm};

/// The largest |a - b| / max |b| over the gathered entries, and whether every index came once.
fn compare(got: &(Vec<u64>, Vec<f64>), want: &[f64]) -> (f64, bool) {
    let mut seen = vec![false; want.len()];
    let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let mut worst = 0.0f64;
    for (&i, &v) in got.0.iter().zip(&got.1) {
        seen[i as usize] = true;
        worst = worst.max((v - want[i as usize]).abs() / scale);
    }
    (worst, got.0.len() == want.len() && seen.iter().all(|&s| s))
}

struct Case {
    name: &'static str,
    mesh: Mesh,
    walls: Vec<WallMotion>,
    inflow: Option<Inflow>,
}

fn main() {
    let args: Vec<f64> = std::env::args()
        .skip(1)
        .map(|a| a.parse().expect("a number"))
        .collect();
    let rtol = args.first().copied().unwrap_or(1e-10);
    let bound = args.get(1).copied().unwrap_or(1e-8);
    let universe = mpi::initialize().expect("MPI");
    let mut comm = SlabComm::new(&universe.world());
    let (rank, size) = comm.rank_size();
    let (rho, eta, dt) = (1000.0, 1e-3, 1e-3);
    let cases = [
        Case {
            name: "lid-driven box 8x6x12",
            mesh: Mesh::uniform([1.0e-3, 0.8e-3, 1.2e-3], [8, 6, 12]),
            walls: vec![WallMotion {
                wall: Wall::ZPlus,
                velocity: [1e-3, 0.5e-3, 0.0],
            }],
            inflow: None,
        },
        Case {
            name: "channel 16x6x6",
            mesh: Mesh::uniform([0.8e-3, 0.2e-3, 0.24e-3], [16, 6, 6]),
            walls: vec![],
            inflow: Some(Inflow {
                wall: Wall::XMinus,
                mean_velocity: 1e-3,
            }),
        },
    ];
    let mut failed = false;
    for case in &cases {
        let mut params = FlowParams::new(rho, eta, dt);
        params.stokes = StokesOptions {
            method: StokesMethod::Gmres,
            rtol,
            max_outer: 2000,
            report_divergence: false,
            outlet: case.inflow.map(|i| i.outlet()),
            ..StokesOptions::default()
        };
        let mut flow = DistributedFlow::new(&case.mesh, params.clone(), &mut comm).expect("set-up");
        flow.set_wall_motion(&case.walls);
        if let Some(i) = &case.inflow {
            flow.set_inflow(i, &mut comm).expect("inflow");
        }
        let n2 = flow.u[0].len();
        for n in 0..n2 {
            if !flow.stokes.is_fixed(n) {
                for c in 0..3 {
                    flow.u[c][n] *= 0.5;
                }
            }
        }
        let alpha = rho / dt;
        let mut rhs = [vec![0.0; n2], vec![0.0; n2], vec![0.0; n2]];
        flow.stokes.mass_apply3(&flow.u, &mut rhs, alpha);
        let (mut u, mut p) = (flow.u.clone(), flow.p.clone());
        let info = flow
            .stokes
            .solve(&mut comm, &rhs, &mut u, &mut p)
            .expect("distributed solve");
        let s = &flow.stokes;
        let mut idx = vec![];
        let mut vals: [Vec<f64>; 3] = Default::default();
        for n in s.owned_runs().iter().flat_map(|r| r.clone()) {
            idx.push(s.slab.global_node(n) as u64);
            for c in 0..3 {
                vals[c].push(u[c][n]);
            }
        }
        let mut pidx = vec![];
        let mut pval = vec![];
        for v in s.owned_p1_runs().iter().flat_map(|r| r.clone()) {
            let q = s.global.p2_coords(s.slab.global_node(s.slab.p2_of_p1(v)));
            pidx.push(s.global.p1_index([q[0] / 2, q[1] / 2, q[2] / 2]) as u64);
            pval.push(p[v]);
        }
        let gu: Vec<_> = (0..3).map(|c| gather(&comm, &idx, &vals[c])).collect();
        let gp = gather(&comm, &pidx, &pval);
        if rank == 0 {
            let mut serial =
                FlowSolver::new(case.mesh.clone(), params.clone()).expect("serial set-up");
            serial.set_wall_motion(&case.walls);
            if let Some(i) = &case.inflow {
                serial.set_inflow(i);
            }
            let mut su = serial.u.clone();
            let fixed: Vec<bool> = {
                let mut f = vec![false; case.mesh.n_p2()];
                let st =
                    Stokes::new(&case.mesh, alpha, eta, params.stokes.clone()).expect("serial");
                for &b in st.boundary_nodes() {
                    f[b] = true;
                }
                f
            };
            for n in 0..case.mesh.n_p2() {
                if !fixed[n] {
                    for c in su.iter_mut() {
                        c[n] *= 0.5;
                    }
                }
            }
            let mut st =
                Stokes::new(&case.mesh, alpha, eta, params.stokes.clone()).expect("serial");
            let mut srhs = [
                vec![0.0; su[0].len()],
                vec![0.0; su[0].len()],
                vec![0.0; su[0].len()],
            ];
            st.mass_apply3(&su, &mut srhs, alpha);
            let mut sp = vec![0.0; case.mesh.n_p1()];
            let sinfo = st.solve(&srhs, &mut su, &mut sp).expect("serial solve");
            let mut du = 0.0f64;
            let mut all = true;
            let umax = su.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
            for c in 0..3 {
                let g = gu[c].as_ref().expect("rank 0");
                let (w, ok) = compare(g, &su[c]);
                let cmax = su[c].iter().fold(0.0f64, |m, v| m.max(v.abs()));
                du = du.max(w * cmax / umax);
                all &= ok;
            }
            let (dp, okp) = compare(gp.as_ref().expect("rank 0"), &sp);
            let bad = !(all && okp && du <= bound && dp <= bound);
            println!(
                "{} on {size} ranks: {} GMRES iterations ({} cycles, relative residual {:.2e}; serial {} to {:.2e}), \
                 max |u - u_serial| / max |u| = {du:.3e}, max |p - p_serial| / max |p| = {dp:.3e} (bound {bound:.0e}){}",
                case.name,
                info.iterations,
                info.cycles,
                info.residual,
                sinfo.outer_iterations,
                sinfo.residual,
                if bad { ": FAILED" } else { "" }
            );
            failed |= bad;
        }
    }

    // The advection of a smooth field on the channel's mesh.
    let mesh = &cases[1].mesh;
    let mut params = FlowParams::new(rho, eta, dt);
    params.stokes.outlet = Some(Wall::XPlus);
    let flow = DistributedFlow::new(mesh, params, &mut comm).expect("set-up");
    let h = mesh.size()[0] / mesh.cells()[0] as f64;
    let extent = mesh.size();
    let field = |x: [f64; 3]| {
        let s = [x[0] / extent[0], x[1] / extent[1], x[2] / extent[2]];
        [
            0.4 * h / dt * (1.0 + (6.0 * s[1]).sin() * (5.0 * s[2]).cos()) / 2.0,
            0.3 * h / dt * (7.0 * s[0]).sin(),
            -0.3 * h / dt * (4.0 * s[0] + 3.0 * s[1]).cos(),
        ]
    };
    let n2 = flow.u[0].len();
    let mut u: [Vec<f64>; 3] = [vec![0.0; n2], vec![0.0; n2], vec![0.0; n2]];
    for n in 0..n2 {
        let v = field(flow.point(n));
        for c in 0..3 {
            u[c][n] = v[c];
        }
    }
    let mut out = u.clone();
    let worst = advect_owned(&flow.stokes, &u, dt, &mut out);
    assert!(
        worst.is_none(),
        "a foot point left the local mesh: {worst:?}"
    );
    let s = &flow.stokes;
    let idx: Vec<u64> = s
        .owned_runs()
        .iter()
        .flat_map(|r| r.clone())
        .map(|n| s.slab.global_node(n) as u64)
        .collect();
    let gu: Vec<_> = (0..3)
        .map(|c| {
            let v: Vec<f64> = s
                .owned_runs()
                .iter()
                .flat_map(|r| r.clone())
                .map(|n| out[c][n])
                .collect();
            gather(&comm, &idx, &v)
        })
        .collect();
    if rank == 0 {
        let gu0: [Vec<f64>; 3] = [0, 1, 2].map(|c| {
            (0..mesh.n_p2())
                .map(|n| field(mesh.p2_point(n))[c])
                .collect()
        });
        let mut want = gu0.clone();
        advect(mesh, &gu0, dt, &mut want);
        let mut differ = 0usize;
        let mut worst = 0.0f64;
        let mut count = 0usize;
        for c in 0..3 {
            let g = gu[c].as_ref().expect("rank 0");
            count += g.0.len();
            for (&i, &v) in g.0.iter().zip(&g.1) {
                if v.to_bits() != want[c][i as usize].to_bits() {
                    differ += 1;
                    worst = worst.max((v - want[c][i as usize]).abs());
                }
            }
        }
        let ok = differ == 0 && count == 3 * mesh.n_p2();
        println!(
            "advection on {size} ranks: {count} values, {differ} differ from the serial advect's bits (largest difference {worst:.3e} m/s){}",
            if ok { "" } else { ": FAILED" }
        );
        failed |= !ok;
    }
    // A velocity that carries the feet 0.8 cells up the cut axis (past the half cell the halo
    // allows above a rank's top node plane): every rank but the last (whose top is the wall)
    // must report a foot point off its mesh, of 0.8 cells.
    let mut up = u.clone();
    for n in 0..n2 {
        up[0][n] = -0.8 * h / dt;
    }
    let mut scratch = up.clone();
    let off = advect_owned(&flow.stokes, &up, dt, &mut scratch);
    let expected = !flow.stokes.slab.is_last();
    let ok = off.is_some() == expected && off.is_none_or(|(d, _)| (d - 0.8).abs() < 1e-9);
    let mut bad = [
        if ok { 0.0 } else { 1.0 },
        if off.is_some() { 1.0 } else { 0.0 },
    ];
    comm.sum(&mut bad);
    if rank == 0 {
        println!(
            "advection past the halo on {size} ranks: {} of {size} ranks report a foot point 0.8 cells off \
             their mesh (expected {}){}",
            bad[1],
            size - 1,
            if bad[0] == 0.0 { "" } else { ": FAILED" }
        );
    }
    failed |= bad[0] > 0.0;
    let mut f = [if failed { 1.0 } else { 0.0 }];
    comm.sum(&mut f);
    if f[0] > 0.0 {
        std::process::exit(1);
    }
}
