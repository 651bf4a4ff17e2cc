//! Nothing is allocated inside the time loop: the fluid-particle step with each Stokes solver
//! (GMRES, the default; MINRES; Uzawa) and the pressure multigrid's refresh. A counting global
//! allocator (this test binary only) wraps the system allocator and counts the
//! `alloc`/`realloc` calls made on the threads of a rayon pool made for the test, whatever code
//! makes them, rayon's included.
//!
//! The solver runs inside `ThreadPool::install` of a two-thread pool of its own, so every
//! thread that runs a part of a step, its parallel loops' chunks included, is counted, and
//! nothing else (the tests run side by side, each with its own pool and counter). Not
//! counted: the test's own thread, which only waits in `install`. A parallel call from a
//! thread outside the pool (as `depsim run`'s main thread makes them on the global pool) is
//! injected into rayon's global job queue, which allocates a block for every 63 jobs on the
//! calling thread: measured on this problem from outside the pool, 22 to 25 allocations a step
//! after warm-up, every one in `crossbeam_deque::Injector::push` under
//! `rayon_core::registry::Registry::inject`. That is rayon's bookkeeping, not the solver's,
//! and is what this set-up leaves out.
//!
//! `DEPSIM_ALLOC_TRACE=1` prints a backtrace for every counted allocation (to find one).

use depsim::flow::{FlowParams, FlowSolver};
use depsim::mesh::Mesh;
use depsim::particles::RigidBody;
use depsim::stokes::StokesMethod;
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

struct Counting;

static TRACE: AtomicBool = AtomicBool::new(false);

thread_local! {
    /// The counter of the pool this thread belongs to (None: not counted).
    static COUNTER: Cell<Option<&'static AtomicUsize>> = const { Cell::new(None) };
    /// Set while this thread prints a backtrace (whose allocations are not counted).
    static IN_TRACE: Cell<bool> = const { Cell::new(false) };
}

fn record() {
    let Some(counter) = COUNTER.try_with(|c| c.get()).ok().flatten() else {
        return;
    };
    if IN_TRACE.try_with(|c| c.get()).unwrap_or(true) {
        return;
    }
    counter.fetch_add(1, Ordering::Relaxed);
    if TRACE.load(Ordering::Relaxed) {
        IN_TRACE.with(|c| c.set(true));
        eprintln!(
            "allocation (counter {:p}, thread {:?}):\n{}",
            counter,
            std::thread::current().id(),
            std::backtrace::Backtrace::force_capture()
        );
        IN_TRACE.with(|c| c.set(false));
    }
}

// SAFETY: every call is forwarded unchanged to `System`; counting touches no memory it returns.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        record();
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        record();
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        record();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

/// A two-thread pool whose threads count into a counter of its own.
struct Counted {
    pool: rayon::ThreadPool,
    counter: &'static AtomicUsize,
}

impl Counted {
    fn new() -> Counted {
        TRACE.store(
            std::env::var_os("DEPSIM_ALLOC_TRACE").is_some(),
            Ordering::Relaxed,
        );
        let counter: &'static AtomicUsize = Box::leak(Box::new(AtomicUsize::new(0)));
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .start_handler(move |_| COUNTER.with(|c| c.set(Some(counter))))
            .build()
            .unwrap();
        Counted { pool, counter }
    }

    /// The pool's allocations while `f` runs (call it on the pool, inside `install`).
    fn count<T>(&self, f: impl FnOnce() -> T) -> (usize, T) {
        let before = self.counter.load(Ordering::SeqCst);
        let out = f();
        (self.counter.load(Ordering::SeqCst) - before, out)
    }
}

/// Whether the counted steps must re-analyse particle blocks: the block solvers (GMRES and
/// MINRES) with the rigid-body penalty use them; Uzawa and the penalty-free step have none.
#[derive(Clone, Copy, PartialEq, Debug)]
enum Blocks {
    Reanalysed,
    None,
}

/// Allocations in each of 3 warm-up steps and 5 more steps of a small problem with two
/// particles, on the pool of `c`, with the Stokes solver `method`.
fn steps_allocations(
    c: &Counted,
    method: StokesMethod,
    blocks: Blocks,
    params: impl FnOnce(&mut FlowParams),
) -> (Vec<usize>, Vec<usize>) {
    // 16^3 cells of a 1 mm box (4913 P1 nodes: the pressure multigrid has two levels; 3 x 35 937
    // velocity unknowns: the parallel paths of the velocity vectors are taken); two spheres of
    // 2.4 cells, heavier than the liquid, under gravity and an applied force and torque, 0.6
    // cells apart (the barrier acts), so they move and the cells they cover change (the
    // pressure Laplacian is reassembled), and so that the particle blocks of the block
    // solvers' velocity preconditioner are re-analysed in the counted steps.
    let l = 1e-3;
    let (rho, eta) = (1000.0, 1e-3);
    let h = l / 16.0;
    let mut p = FlowParams::new(rho, eta, rho * h * h / (4.0 * eta));
    p.gravity = [0.0, 0.0, -9.81];
    p.stokes.method = method;
    params(&mut p);
    let mut flow = FlowSolver::new(Mesh::uniform([l; 3], [16; 3]), p).unwrap();
    let mut bodies = vec![
        RigidBody::new([0.35 * l, 0.5 * l, 0.6 * l], 0.15 * l, 1500.0),
        RigidBody::new([0.65 * l, 0.45 * l, 0.45 * l], 0.15 * l, 1200.0),
    ];
    let applied = [
        ([2e-9, 0.0, 0.0], [0.0, 1e-13, 0.0]),
        ([-2e-9, 1e-9, 0.0], [0.0, 0.0, 0.0]),
    ];
    let start = bodies.clone();
    let mut active = 0;
    let mut step = |flow: &mut FlowSolver| {
        let (n, r) = c.count(|| flow.step(&mut bodies, &applied));
        active += r.unwrap().contact.active;
        n
    };
    let warm_up: Vec<usize> = (0..3).map(|_| step(&mut flow)).collect();
    let analyses = flow.particle_block_analyses();
    let counted: Vec<usize> = (0..5).map(|_| step(&mut flow)).collect();
    let analyses = flow.particle_block_analyses() - analyses;
    eprintln!("{method:?}: particle-block analyses in the counted steps: {analyses}");
    // The particles cross cells of the block lattice: where there are blocks, re-analyses are
    // among the counted steps.
    let seen = if analyses > 0 {
        Blocks::Reanalysed
    } else {
        Blocks::None
    };
    assert_eq!(seen, blocks, "{method:?}: particle-block re-analyses");
    assert!(active > 0, "the barrier never acted");
    assert!(bodies.iter().zip(&start).all(|(b, s)| b.center != s.center));
    eprintln!("{method:?}: allocations per step: warm-up {warm_up:?}, then {counted:?}");
    (warm_up, counted)
}

/// The time loop's step with its default Stokes solver, GMRES: the rigid-body penalty, the
/// particle blocks re-analysed, the pressure V-cycle refreshed.
#[test]
fn a_gmres_flow_step_with_two_particles_allocates_nothing_after_warm_up() {
    assert_eq!(
        FlowParams::new(1.0, 1.0, 1.0).stokes.method,
        StokesMethod::Gmres,
        "GMRES is the time loop's default"
    );
    let c = Counted::new();
    let (_, counted) = c
        .pool
        .install(|| steps_allocations(&c, StokesMethod::Gmres, Blocks::Reanalysed, |_| {}));
    assert_eq!(counted, [0; 5]);
}

/// The same step with MINRES (`[solver] stokes = "minres"`).
#[test]
fn a_minres_flow_step_with_two_particles_allocates_nothing_after_warm_up() {
    let c = Counted::new();
    let (_, counted) = c
        .pool
        .install(|| steps_allocations(&c, StokesMethod::Minres, Blocks::Reanalysed, |_| {}));
    assert_eq!(counted, [0; 5]);
}

/// The same with the Uzawa solver, and GMRES with the constraint of step (3) alone (no
/// penalty, so no particle blocks).
#[test]
fn the_uzawa_and_penalty_free_steps_allocate_nothing_after_warm_up() {
    let c = Counted::new();
    let (_, counted) = c
        .pool
        .install(|| steps_allocations(&c, StokesMethod::Uzawa, Blocks::None, |_| {}));
    assert_eq!(counted, [0; 5], "Uzawa");
    let (_, counted) = c.pool.install(|| {
        steps_allocations(&c, StokesMethod::Gmres, Blocks::None, |p| {
            p.rigid_penalty = 0.0
        })
    });
    assert_eq!(counted, [0; 5], "no penalty");
}

/// On a mesh whose pressure Laplacian has more than 20 000 rows the V-cycle's fine smoother
/// keeps an f32 copy and the Galerkin product runs in parallel: refreshing it for new particle
/// positions allocates nothing either (32^3 cells; `set_particle_regions` alone: the step
/// would take seconds).
#[test]
fn refreshing_the_pressure_multigrid_of_a_large_mesh_allocates_nothing() {
    let c = Counted::new();
    c.pool.install(|| {
        let mesh = Mesh::uniform([1.0; 3], [32; 3]);
        assert!(mesh.n_p1() > 20_000);
        let opts = FlowParams::new(1.0, 1.0, 1.0).stokes;
        let mut stokes = depsim::stokes::Stokes::new(&mesh, 10.0, 1.0, opts).unwrap();
        let mut counts = Vec::new();
        for k in 0..8 {
            let d = 0.01 * k as f64;
            let spheres = [([0.3 + d, 0.5, 0.5], 0.15), ([0.7, 0.5, 0.4 + d], 0.1)];
            let (n, r) = c.count(|| stokes.set_particle_regions(&spheres, 30.0));
            r.unwrap();
            counts.push(n);
        }
        eprintln!("allocations per refresh: {counts:?}");
        assert_eq!(counts[3..], [0; 5]);
    });
}
