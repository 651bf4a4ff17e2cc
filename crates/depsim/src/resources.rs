//! Memory estimate before any allocation: a mesh too large for the machine is refused as bad
//! input (exit status 2) with the estimate, instead of failing half-way through a set-up.

use crate::scenario::Scenario;

/// Measured peak memory per P2 node of `depsim field` (two potential solvers, with and
/// without the particles, and the recovered fields with the quartic fit's derivatives):
/// 452 MB at 139,425 nodes (32x16x32), 1.47 GB at 461,041 nodes (48x24x48), 3.24 and 3.18 kB
/// per node.
pub const FIELD_BYTES_PER_NODE: f64 = 3.3e3;
/// Measured peak memory per P2 node of `depsim run` (flow solver with the GMRES basis, the two
/// potential solvers of an MST run, snapshots; `depsim bench --step`, two particles): 1.33 GB
/// at 139,425 nodes (32x16x32), 2.63 GB at 269,001 (40x20x40), i.e. 9.6 - 9.8 kB per node
/// (with MINRES 1.15 and 2.33 GB, and 8.8 GB at 1,081,665 nodes, 64x32x64: 8.2 kB, growing
/// with the mesh); with a margin.
pub const RUN_BYTES_PER_NODE: f64 = 1.05e4;
/// Measured peak memory per P2 node of a `depsim run` with `force = "none"` (the flow solver
/// alone, no potential): 1.95 GB at 435,175 nodes (ten Cate E1, 32x32x51), 3.76 GB at 846,369
/// (40x40x64), 4.49 and 4.44 kB per node (`/usr/bin/time -v`, five steps); with a
/// margin for the growth with the mesh seen above.
pub const FLOW_RUN_BYTES_PER_NODE: f64 = 5.0e3;

/// Bytes available to this process: `DEPSIM_MAX_MEMORY_GB` if set (tests, shared machines),
/// else MemAvailable of /proc/meminfo; `None` where neither is known (no check then).
pub fn available_bytes() -> Option<f64> {
    if let Ok(v) = std::env::var("DEPSIM_MAX_MEMORY_GB") {
        if let Ok(g) = v.trim().parse::<f64>() {
            if g.is_finite() && g > 0.0 {
                return Some(g * 1024f64.powi(3));
            }
        }
    }
    let info = std::fs::read_to_string("/proc/meminfo").ok()?;
    info.lines()
        .find(|l| l.starts_with("MemAvailable:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|kb| kb.parse::<f64>().ok())
        .map(|kb| kb * 1024.0)
}

/// Measured peak memory per local P2 node (owned and ghosts) of a rank of `depsim run` on MPI
/// ranks without the Maxwell stress on the slabs (the distributed flow, the particle-free
/// potential solved once, the particles replicated): 240-254 MB at 70,785-75,141 local nodes
/// (the channel at 64x16x16 on 2 ranks, PD), 3.4 kB; with a margin.
pub const MPI_RUN_BYTES_PER_LOCAL_NODE: f64 = 4.5e3;
/// As [`MPI_RUN_BYTES_PER_LOCAL_NODE`] with the Maxwell stress on the slabs (the potential
/// with the particles and its assembly, the particle-free one's values and field, the
/// patches): 381 / 386 MB at 70,785 / 75,141 local nodes on 2 ranks and 207-216 MB at
/// 35,937-40,293 on 4 (the channel at 64x16x16 with two particles), 5.1-5.4 kB; by the
/// surface rule 625 / 643 MB at 117,649 / 127,253 (the tiny channel at 48x24x24 on 2 ranks),
/// 5.1-5.3 kB; with a margin.
pub const MPI_MST_RUN_BYTES_PER_LOCAL_NODE: f64 = 6.5e3;
/// As [`MPI_MST_RUN_BYTES_PER_LOCAL_NODE`] for an AC field (the complex potential with the
/// particles: K', K'' and their raw assembly, K' + K'' and its preconditioner, the GMRES
/// basis of both parts; the particle-free potential's two parts and their field): 973 / 985
/// MB at 117,649 / 127,253 local nodes on 2 ranks and 512-540 MB at 60,025-69,629 on 4 (the
/// tiny channel's two lossy particles at 48x24x24 cells), 7.7-8.5 kB, where the real stage
/// of the same run takes 5.0-5.8 kB; by the surface rule (both parts' field with the
/// particles recovered every step) 961 / 985 MB on 2 ranks, 7.7-8.2 kB; with a margin.
pub const MPI_AC_MST_RUN_BYTES_PER_LOCAL_NODE: f64 = 10e3;

/// Refuse a run on MPI ranks whose ranks on one machine would together need more memory than
/// it has: `need` is the sum of their estimates (bytes), `ranks` how many share the machine,
/// `nodes` their local P2 nodes; `available` what the machine has ([`available_bytes`]).
pub fn check_machine_memory(
    sc: &Scenario,
    need: f64,
    ranks: usize,
    nodes: f64,
    available: Option<f64>,
) -> Result<(), String> {
    let Some(have) = available else {
        return Ok(());
    };
    if need > have {
        let c = sc.domain.cells;
        return Err(format!(
            "domain.cells = [{}, {}, {}]: `depsim run` on MPI ranks needs about {} on a machine running {ranks} of its ranks ({} local P2 nodes) but {} are available; use more machines or fewer cells",
            c[0],
            c[1],
            c[2],
            size_text(need),
            nodes as u64,
            size_text(have)
        ));
    }
    Ok(())
}

/// Bytes as GiB, or as MiB below one GiB.
fn size_text(bytes: f64) -> String {
    let gib = bytes / 1024f64.powi(3);
    if gib >= 1.0 {
        format!("{gib:.1} GiB")
    } else {
        format!("{:.0} MiB", bytes / 1024f64.powi(2))
    }
}

/// Refuse a scenario whose mesh would need more memory than the machine has (the message
/// names `domain.cells`, the estimate and what is available).
pub fn check_memory(sc: &Scenario, bytes_per_node: f64, command: &str) -> Result<(), String> {
    let c = sc.domain.cells;
    let nodes = ((2 * c[0] + 1) * (2 * c[1] + 1) * (2 * c[2] + 1)) as f64;
    let need = nodes * bytes_per_node;
    let Some(have) = available_bytes() else {
        return Ok(());
    };
    if need > have {
        let gib = |b: f64| b / 1024f64.powi(3);
        return Err(format!(
            "domain.cells = [{}, {}, {}]: `depsim {command}` needs about {:.1} GiB ({} P2 nodes x {:.1} kB) but {:.1} GiB are available; use fewer cells",
            c[0],
            c[1],
            c[2],
            gib(need),
            nodes as u64,
            bytes_per_node / 1e3,
            gib(have)
        ));
    }
    Ok(())
}
