//! The electric potential with the particles in it: div(eps grad phi) = 0 (paper eq. 12),
//! phi fixed on the electrodes, insulating elsewhere, P2 elements, multigrid-preconditioned CG.
//!
//! One solver object per device, with named phases called in order:
//! `new` (mesh, pattern, matrix with the particles at their initial positions, Dirichlet
//! data, multigrid hierarchy) ->
//! `set_particles` (local update of the matrix in the cells the particles touch) ->
//! `solve` (PCG, warm-started from the previous potential) -> `field` (recovered E and
//! grad|E|^2 at the nodes, evaluation anywhere).
//!
//! Permittivities are relative (eps0 enters only the forces). The interface conditions (13)
//! are the natural conditions of the weak form; in tetrahedra cut by a particle surface the
//! volume fraction comes from recursive sub-tetrahedra ([`crate::fem::cut_tet_moments`],
//! depth `cut_depth`) and the permittivity is the laminate average ([`fem::add_sphere_delta`]).
//!
//! Dirichlet nodes stay in the system with their row and column cleared (diagonal kept), so
//! the pattern never changes; the P2 -> P1 prolongation has empty rows there, so the coarse
//! levels of the multigrid see only free nodes.

pub mod ac;
mod fit;
mod local;

pub use ac::{
    needs_complex, particle_free_parts, phases_differ, scenario_lossy_spheres, AcElectrode,
    AcElectrostatics, LossySphere,
};

use crate::assembly::{self, Dirichlet, P2Pattern, Scatter};
use crate::fem::{self, CellReference, Sphere};
use crate::linalg::cg::{CgInfo, CgParams, CgWorkspace, SolveError};
use crate::linalg::csr::Csr;
use crate::linalg::multigrid::{Multigrid, MultigridParams};
use crate::mesh::{AxisLines, Mesh};
use crate::scenario::{Scenario, Wall};
use rayon::prelude::*;
use std::time::Instant;

/// Options of the potential solver.
#[derive(Clone, Debug)]
pub struct PotentialOptions {
    /// Relative residual ||b - A phi|| / ||b_free|| to reach (b_free: the right-hand side of
    /// the free nodes, as if the Dirichlet nodes were eliminated).
    pub rtol: f64,
    /// Most CG iterations before the solve fails.
    pub max_iter: usize,
    /// Recursion depth of the sub-tetrahedra in cells cut by a particle surface.
    pub cut_depth: u32,
    /// In cut tetrahedra, replace the two permittivities by their laminate average (harmonic
    /// across the surface, arithmetic along it) instead of integrating the jump exactly.
    pub laminate: bool,
    /// Parameters of the multigrid preconditioner.
    pub multigrid: MultigridParams,
    /// Rebuild the coarse multigrid levels when the particles move (else only the fine level
    /// is updated; the preconditioner stays SPD and close, so CG still converges).
    pub rebuild_coarse_on_update: bool,
    /// Before a warm re-solve, correct the potential locally around each particle that moved
    /// (`electrostatics::local`: its cells plus this many cells each way); None: start from
    /// the previous potential as it is.
    pub local_margin: Option<usize>,
    /// Chebyshev degree of the V-cycle's smoothers in a warm re-solve (None: the cold
    /// solve's, `multigrid.smoother_degree` = 3). After the local correction the residual
    /// left is small; in the time loop (particles moving a twentieth of a cell a step, the
    /// hierarchy out of cache after the Stokes step) degree 2 took 2.2 CG iterations and
    /// 0.052-0.056 s a step against 1.9 and 0.074 s at degree 4 (on `depsim bench`'s re-solve
    /// after a tenth of a cell the two tie: docs/BENCHMARKS.md, coupled step).
    pub warm_smoother_degree: Option<usize>,
    /// Relative residual of a warm re-solve (None: `rtol`). The time loop of `depsim run` uses
    /// [`TIME_LOOP_WARM_RTOL`] ([`PotentialOptions::time_loop`]); every other solve (the field,
    /// the validation, the benchmarks against the peers) keeps `rtol`.
    pub warm_rtol: Option<f64>,
}

/// The warm re-solves' tolerance in the time loop of `depsim run`. Measured (
/// against warm solves at 1e-10): fig. 9's first 400 steps (one particle) move by 6.7e-11 m at
/// 1e-8, 6.6e-10 m at 1e-7 and 8.1e-8 m at 1e-6 (2.8 / 1.8 / 0.8 CG iterations a step); fig.
/// 7a's first 300 (a pair) by 2.0e-11 m at 1e-8 and 5.4e-10 m at 1e-7 (3.6 / 2.0 iterations).
/// 1e-7 keeps the change below what the Stokes tolerance already allows (1.2e-9 m,
/// `scenario::DEFAULT_GMRES_RTOL`) for one to 1.6 CG iterations less a step
/// (docs/BENCHMARKS.md, coupled step).
pub const TIME_LOOP_WARM_RTOL: f64 = 1e-7;

impl PotentialOptions {
    /// The options of `depsim run`'s time loop: the defaults, with warm re-solves to
    /// [`TIME_LOOP_WARM_RTOL`].
    pub fn time_loop() -> Self {
        PotentialOptions {
            warm_rtol: Some(TIME_LOOP_WARM_RTOL),
            ..PotentialOptions::default()
        }
    }

    /// The defaults, every solve to `sc`'s `[solver] potential_rtol` if it gives one.
    pub fn for_scenario(sc: &Scenario) -> Self {
        Self::default().with_rtol(sc.solver.potential_rtol)
    }

    /// [`PotentialOptions::time_loop`], every solve (warm re-solves too) to `sc`'s
    /// `[solver] potential_rtol` if it gives one.
    pub fn time_loop_for(sc: &Scenario) -> Self {
        Self::time_loop().with_rtol(sc.solver.potential_rtol)
    }

    fn with_rtol(mut self, rtol: Option<f64>) -> Self {
        if let Some(r) = rtol {
            self.rtol = r;
            self.warm_rtol = Some(r);
        }
        self
    }
}

impl Default for PotentialOptions {
    fn default() -> Self {
        PotentialOptions {
            rtol: 1e-8,
            max_iter: 200,
            cut_depth: 3,
            laminate: true,
            multigrid: MultigridParams::default(),
            rebuild_coarse_on_update: false,
            local_margin: Some(3),
            warm_smoother_degree: Some(2),
            warm_rtol: None,
        }
    }
}

/// Wall-clock seconds of each set-up phase.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct SetupTimes {
    /// Mesh generation \[s\].
    pub mesh: f64,
    /// Sparsity pattern of the P2 matrix \[s\].
    pub pattern: f64,
    /// Matrix assembly \[s\].
    pub assembly: f64,
    /// Dirichlet data and elimination \[s\].
    pub dirichlet: f64,
    /// Multigrid hierarchy \[s\].
    pub multigrid: f64,
}

/// An electrode as Dirichlet data: an axis-aligned rectangle on a wall and its potential.
#[derive(Clone, Debug)]
pub struct ElectrodePatch {
    /// The wall the electrode lies on.
    pub wall: Wall,
    /// `extent[axis] = [lo, hi]` (m); along the wall normal both are the wall coordinate.
    pub extent: [[f64; 2]; 3],
    /// Potential (V, RMS when AC).
    pub voltage: f64,
}

/// Error from setting up or solving the potential problem.
#[derive(Debug, Clone)]
pub enum FieldError {
    /// The input is refused (the message says why).
    Input(String),
    /// A step of the solve other than the iteration failed.
    Solve {
        /// The step that failed (e.g. "multigrid update").
        phase: &'static str,
        /// What went wrong.
        error: String,
    },
    /// The potential CG itself failed (its iterations and residual are in the error).
    Cg(SolveError),
}

impl std::fmt::Display for FieldError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            FieldError::Input(s) => write!(f, "{s}"),
            FieldError::Solve { phase, error } => {
                write!(f, "potential solve failed in {phase}: {error}")
            }
            FieldError::Cg(e) => write!(f, "potential solve failed in CG: {e}"),
        }
    }
}

impl std::error::Error for FieldError {}

impl From<SolveError> for FieldError {
    fn from(e: SolveError) -> Self {
        FieldError::Cg(e)
    }
}

/// The mesh of a scenario: uniform lines with the nearest line moved onto every electrode edge.
pub fn scenario_mesh(sc: &Scenario) -> Result<Mesh, FieldError> {
    let names = ["x", "y", "z"];
    let mut axes = Vec::with_capacity(3);
    for k in 0..3 {
        let mut targets = vec![];
        for e in &sc.electrodes {
            if e.wall.axis() != k {
                let x = effective_extent(sc, e);
                targets.push(x[k][0]);
                targets.push(x[k][1]);
            }
        }
        let mut walls = [false, false];
        for e in &sc.electrodes {
            let partial = e
                .wall
                .tangential_axes()
                .iter()
                .any(|&t| e.extent[t][0] > 0.0 || e.extent[t][1] < sc.domain.size[t]);
            if e.wall.axis() == k && partial {
                walls[e.wall.is_upper() as usize] = true;
            }
        }
        let a = AxisLines::graded(
            sc.domain.size[k],
            sc.domain.cells[k],
            &targets,
            names[k],
            sc.domain.grading,
            walls,
        )
        .map_err(|m| FieldError::Input(format!("domain.cells: {m}")))?;
        axes.push(a);
    }
    let [x, y, z]: [AxisLines; 3] = axes.try_into().unwrap();
    Ok(Mesh::new([x, y, z]))
}

/// Edge correction, as a fraction of the cell width at the edge: the discrete electrode
/// behaves as if it reached about 0.09 h further than its last Dirichlet node, so every
/// electrode edge that lies inside a wall is moved inwards by that much.
///
/// Why: at an electrode edge the potential goes like r^(1/2) (Dirichlet meets insulating
/// wall), and the P2 solution's error there does not stay local: it pollutes the whole field
/// at first order in h, as if the edge sat slightly elsewhere. Shifting the edge by the
/// right fraction of a cell cancels that first-order term. The fraction is a property of the
/// element and of the local mesh (P2 on uniform, near-cubic J1 cells), not of the device:
/// scanned on both devices of docs/MODEL.md section 3 at 32 and 64 cells against the independent 2D
/// reference, the optimum was -0.09 for both within +-0.01 (docs/VALIDATION.md). It is
/// switched off with `[field] edge_correction = false`.
pub const EDGE_SHIFT_P2: f64 = -0.09;

/// The extent of an electrode in the discrete problem: edges inside the wall moved by
/// `EDGE_SHIFT_P2` times the cell width at the edge (outwards for positive values) when the
/// scenario asks for the correction.
pub fn effective_extent(sc: &Scenario, e: &crate::scenario::Electrode) -> [[f64; 2]; 3] {
    let beta = if sc.field.edge_correction {
        EDGE_SHIFT_P2
    } else {
        0.0
    };
    let mut x = e.extent;
    for t in e.wall.tangential_axes() {
        let h = sc.domain.size[t] / sc.domain.cells[t] as f64 / sc.domain.grading;
        let tol = 1e-9 * sc.domain.size[t];
        if x[t][0] > tol {
            x[t][0] -= beta * h;
        }
        if x[t][1] < sc.domain.size[t] - tol {
            x[t][1] += beta * h;
        }
    }
    x
}

/// Electrode patches of a scenario; refuses what the real solver cannot represent.
pub fn scenario_electrodes(sc: &Scenario) -> Result<Vec<ElectrodePatch>, FieldError> {
    if sc.electrodes.is_empty() {
        return Err(FieldError::Input(
            "electrodes: none given: the potential problem needs at least one [[electrodes]] entry"
                .into(),
        ));
    }
    if needs_complex(sc) {
        return Err(FieldError::Input(
            "the scenario has phase-shifted electrodes or conducting media at f > 0: it needs \
             the complex (AC) solver (`PotentialSolver::for_scenario` picks it)"
                .into(),
        ));
    }
    // Conduction at DC is another problem (div(sigma grad phi) = 0); solving the
    // permittivity problem instead would silently give another field.
    if sc.fluid.conductivity > 0.0 {
        return Err(FieldError::Input(format!(
            "fluid.conductivity = {} with field.frequency = 0: conduction at DC \
             (div(sigma grad phi) = 0) is not supported; allowed: 0, or an AC field \
             (field.frequency > 0), which the complex solver handles",
            sc.fluid.conductivity
        )));
    }
    for (i, p) in sc.particles.iter().enumerate() {
        if p.conductivity > 0.0 || p.shells.iter().any(|s| s.conductivity > 0.0) {
            return Err(FieldError::Input(format!(
                "particles[{i}].conductivity (or a shell's) > 0 with field.frequency = 0: \
                 conduction at DC is not supported; allowed: 0, or an AC field \
                 (field.frequency > 0), which the complex solver handles"
            )));
        }
    }
    Ok(sc
        .electrodes
        .iter()
        .map(|e| ElectrodePatch {
            wall: e.wall,
            extent: effective_extent(sc, e),
            voltage: e.voltage,
        })
        .collect())
}

/// Particles of a scenario as dielectric spheres (real permittivities: a shelled particle of
/// non-conducting layers as its equivalent homogeneous sphere).
pub fn scenario_spheres(sc: &Scenario) -> Vec<Sphere> {
    sc.particles
        .iter()
        .map(|p| Sphere {
            center: p.center,
            radius: p.radius,
            eps: sphere_permittivity(p),
        })
        .collect()
}

/// The relative permittivity of the homogeneous sphere that stands for particle `p` in the
/// real potential: its own, or with shells the equivalent homogeneous sphere of its
/// non-conducting layers (docs/MODEL.md section 1.5).
pub fn sphere_permittivity(p: &crate::scenario::Particle) -> f64 {
    if p.shells.is_empty() {
        p.permittivity
    } else {
        crate::dielectric::ShelledSphere::of_particle(p).equivalent_high_frequency_permittivity()
    }
}

/// Dirichlet data of electrode patches on the P2 nodes (closed rectangles; grid lines lie on
/// the electrode edges, so the test is exact up to round-off).
pub fn electrode_dirichlet(mesh: &Mesh, electrodes: &[ElectrodePatch]) -> Dirichlet {
    let n = mesh.n_p2();
    let mut fixed = vec![false; n];
    let mut value = vec![0.0; n];
    let size = mesh.size();
    let tol = 1e-9 * size.iter().cloned().fold(0.0, f64::max);
    for e in electrodes {
        let [t0, t1] = e.wall.tangential_axes();
        for node in mesh.wall_nodes(e.wall) {
            let x = mesh.p2_point(node);
            let inside = [t0, t1]
                .iter()
                .all(|&k| x[k] >= e.extent[k][0] - tol && x[k] <= e.extent[k][1] + tol);
            if inside {
                fixed[node] = true;
                value[node] = e.voltage;
            }
        }
    }
    Dirichlet { fixed, value }
}

/// Add the entries of an extra nodal source that fall on `rows` (sorted) to `b`: those rows of
/// `b` were just assembled afresh without it.
/// The sorted rows of every node of the cells in `old` or `new` (the cells touched by the
/// particles before and after a move): the rows a move changes.
fn rows_of_cells(mesh: &Mesh, old: &[usize], new: &[usize]) -> Vec<usize> {
    let mut cells: Vec<usize> = old.to_vec();
    cells.extend_from_slice(new);
    cells.sort_unstable();
    cells.dedup();
    let mut rows: Vec<usize> = Vec::with_capacity(cells.len() * 27);
    for &ci in &cells {
        let c = mesh.cell_coords(ci);
        for l in 0..27 {
            rows.push(mesh.cell_node(c, l));
        }
    }
    rows.sort_unstable();
    rows.dedup();
    rows
}

/// The multigrid's fine level after the rows of a move changed ([`Multigrid::fine_rows_changed`]).
fn fine_rows_changed(mg: &mut Multigrid, rows: &[usize]) -> Result<(), FieldError> {
    mg.fine_rows_changed(rows).map_err(|e| FieldError::Solve {
        phase: "multigrid update",
        error: e.to_string(),
    })
}

/// The coarse levels rebuilt from the current fine matrix when `rebuild`
/// (`PotentialOptions::rebuild_coarse_on_update`).
fn refresh_coarse(mg: &mut Multigrid, rebuild: bool) -> Result<(), FieldError> {
    if !rebuild {
        return Ok(());
    }
    mg.refresh(true).map_err(|e| FieldError::Solve {
        phase: "multigrid refresh",
        error: e.to_string(),
    })
}

fn add_source_on(b: &mut [f64], source: &[(usize, f64)], rows: &[usize]) {
    for &(i, v) in source {
        if rows.binary_search(&i).is_ok() {
            b[i] += v;
        }
    }
}

/// The raw assembled matrix of a mesh with its particles, before any Dirichlet elimination,
/// and what assembled it: kept by [`Electrostatics`] (and by a solver that holds a part of a
/// mesh, `depsim-mpi`) to re-assemble the rows a move of the particles changes.
pub struct ParticleAssembly {
    reference: CellReference,
    scatter: Scatter,
    pattern: P2Pattern,
    cut_cells: Vec<usize>,
    cut_values: Vec<Vec<f64>>,
    raw: Vec<f64>,
}

impl ParticleAssembly {
    /// Pattern, cut cells and gather assembly of every row; their seconds into `setup`.
    fn new(
        mesh: &Mesh,
        eps_c: f64,
        spheres: &[Sphere],
        options: &PotentialOptions,
        setup: &mut SetupTimes,
    ) -> Self {
        let t = Instant::now();
        let reference = CellReference::new();
        let scatter = Scatter::new(&reference);
        let pattern = P2Pattern::new(mesh, &reference);
        setup.pattern = t.elapsed().as_secs_f64();

        let t = Instant::now();
        let (cut_cells, cut_values) = cut_cell_values(
            mesh,
            &reference,
            eps_c,
            spheres,
            options.cut_depth,
            options.laminate,
        );
        let mut raw = vec![0.0; pattern.matrix.nnz()];
        assembly::assemble_rows(mesh, &pattern, &scatter, &reference, &mut raw, None, |c| {
            contribution(mesh, &cut_cells, &cut_values, eps_c, c)
        });
        setup.assembly = t.elapsed().as_secs_f64();
        ParticleAssembly {
            reference,
            scatter,
            pattern,
            cut_cells,
            cut_values,
            raw,
        }
    }

    /// The particles moved to `spheres`: the rows of every node of the cells touched by the
    /// previous or the new spheres are gathered again (sorted, returned).
    pub fn move_particles(
        &mut self,
        mesh: &Mesh,
        eps_c: f64,
        spheres: &[Sphere],
        options: &PotentialOptions,
    ) -> Vec<usize> {
        let (new_cells, new_values) = cut_cell_values(
            mesh,
            &self.reference,
            eps_c,
            spheres,
            options.cut_depth,
            options.laminate,
        );
        let rows = rows_of_cells(mesh, &self.cut_cells, &new_cells);
        self.cut_cells = new_cells;
        self.cut_values = new_values;
        let (cc, cv) = (&self.cut_cells, &self.cut_values);
        assembly::assemble_rows(
            mesh,
            &self.pattern,
            &self.scatter,
            &self.reference,
            &mut self.raw,
            Some(&rows),
            |c| contribution(mesh, cc, cv, eps_c, c),
        );
        rows
    }

    /// Row `i` with the Dirichlet conditions `bc` eliminated, written into `vals` (the
    /// values of a matrix of the same pattern); returns its right-hand side.
    pub fn eliminate_row(&self, bc: &Dirichlet, i: usize, vals: &mut [f64]) -> f64 {
        assembly::eliminate_row(&self.pattern.matrix, &self.raw, 0.0, bc, i, vals, 0)
    }
}

/// The potential's system on `mesh` with the particles `spheres` (liquid permittivity
/// `eps_c`): the matrix with the rows and columns of the nodes `bc` fixes cleared but for their
/// diagonal, and its right-hand side (`b_d = a_dd u_d` on the fixed rows), as
/// [`Electrostatics::new`] assembles them, and the assembly that re-assembles the rows of a
/// move ([`ParticleAssembly::move_particles`]). For a solver that keeps its own copy of part
/// of a mesh (the slab of one MPI rank, `depsim-mpi`).
pub fn assemble_system(
    mesh: &Mesh,
    eps_c: f64,
    spheres: &[Sphere],
    bc: &Dirichlet,
    options: &PotentialOptions,
) -> (Csr, Vec<f64>, ParticleAssembly) {
    let a = ParticleAssembly::new(mesh, eps_c, spheres, options, &mut SetupTimes::default());
    let mut sys = a.pattern.matrix.clone();
    let mut b = vec![0.0; mesh.n_p2()];
    let load = vec![0.0; mesh.n_p2()];
    assembly::eliminate_dirichlet(&a.pattern.matrix, &a.raw, &load, bc, &mut sys.vals, &mut b);
    (sys, b, a)
}

/// The points where [`Electrostatics::new_with_dirichlet`] on `mesh` with `electrodes` reads
/// its boundary data (the nodes of the NaN-voltage electrodes, in node order): the order of
/// [`Electrostatics::new_with_data_values`]' values.
pub fn data_points(mesh: &Mesh, electrodes: &[ElectrodePatch]) -> Vec<[f64; 3]> {
    let bc = electrode_dirichlet(mesh, electrodes);
    (0..mesh.n_p2())
        .filter(|&i| bc.fixed[i] && bc.value[i].is_nan())
        .map(|i| mesh.p2_point(i))
        .collect()
}

/// The potential solver of one device.
pub struct Electrostatics {
    /// The mesh the P2 potential lives on.
    pub mesh: Mesh,
    /// The solver's options.
    pub options: PotentialOptions,
    /// Relative permittivity of the liquid.
    pub eps_c: f64,
    /// The assembly with the current particles, before elimination.
    asm: ParticleAssembly,
    bc: Dirichlet,
    b: Vec<f64>,
    /// The multigrid hierarchy; its fine level is the system matrix (Dirichlet rows
    /// eliminated), rewritten in place as the particles move.
    mg: Multigrid,
    ws: CgWorkspace,
    /// The particles as they are in the current matrix.
    pub spheres: Vec<Sphere>,
    /// The potential at the P2 nodes.
    pub phi: Vec<f64>,
    /// Wall-clock seconds of the set-up phases.
    pub setup: SetupTimes,
    solved: bool,
    /// Boxes around the particles moved since the last solve, for the local correction.
    moved: Vec<local::NodeBox>,
    /// One corrector per box of `moved` (grown when more boxes than ever before come).
    local: Vec<local::LocalCorrector>,
    /// Nodes and local CG iterations of the last warm solve's local corrections.
    last_local: (usize, usize),
    /// Whether `ws`'s residual is `b - A phi` (a solve left it, the updates since kept it).
    residual_valid: bool,
    /// The extra source in `b` ([`Electrostatics::set_source`]).
    source: Vec<(usize, f64)>,
    /// The Dirichlet nodes whose values come from boundary data (NaN-voltage electrodes of
    /// [`Electrostatics::new_with_dirichlet`]) and the rows of `b` those values enter.
    data_nodes: Vec<usize>,
    data_rows: Vec<usize>,
}

impl Electrostatics {
    /// Set up the problem with the particles at their initial positions: mesh, pattern,
    /// matrix, Dirichlet data, multigrid.
    pub fn new(
        mesh: Mesh,
        eps_c: f64,
        electrodes: &[ElectrodePatch],
        spheres: &[Sphere],
        options: PotentialOptions,
    ) -> Result<Self, FieldError> {
        Self::new_with_dirichlet(mesh, eps_c, electrodes, &|_| f64::NAN, spheres, options)
    }

    /// As [`Electrostatics::new`], but an electrode whose voltage is NaN takes its nodal
    /// values from `phi_d(x)` (verification with exact boundary data).
    pub fn new_with_dirichlet(
        mesh: Mesh,
        eps_c: f64,
        electrodes: &[ElectrodePatch],
        phi_d: &(dyn Fn([f64; 3]) -> f64 + Sync),
        spheres: &[Sphere],
        options: PotentialOptions,
    ) -> Result<Self, FieldError> {
        Self::new_with_data(mesh, eps_c, electrodes, phi_d, spheres, options)
    }

    /// As [`Electrostatics::new_with_dirichlet`], the boundary data given as values at the
    /// points of [`data_points`] in their order (data read elsewhere, all at once: a potential
    /// held in pieces on MPI ranks).
    pub fn new_with_data_values(
        mesh: Mesh,
        eps_c: f64,
        electrodes: &[ElectrodePatch],
        values: &[f64],
        spheres: &[Sphere],
        options: PotentialOptions,
    ) -> Result<Self, FieldError> {
        let mut k = 0;
        let mut next = || {
            k += 1;
            values.get(k - 1).copied().unwrap_or(f64::NAN)
        };
        let es = Self::new_with_data(mesh, eps_c, electrodes, |_| next(), spheres, options)?;
        if es.data_nodes.len() != values.len() {
            return Err(FieldError::Input(format!(
                "{} boundary values for {} data nodes",
                values.len(),
                es.data_nodes.len()
            )));
        }
        Ok(es)
    }

    fn new_with_data(
        mesh: Mesh,
        eps_c: f64,
        electrodes: &[ElectrodePatch],
        mut phi_d: impl FnMut([f64; 3]) -> f64,
        spheres: &[Sphere],
        options: PotentialOptions,
    ) -> Result<Self, FieldError> {
        let mut setup = SetupTimes::default();
        let asm = ParticleAssembly::new(&mesh, eps_c, spheres, &options, &mut setup);
        let pattern = &asm.pattern;

        let t = Instant::now();
        let mut bc = electrode_dirichlet(&mesh, electrodes);
        if bc.count() == 0 {
            return Err(FieldError::Input(
                "electrodes: no mesh node lies on any electrode".into(),
            ));
        }
        let mut data_nodes = vec![];
        for (i, v) in bc.value.iter_mut().enumerate() {
            if bc.fixed[i] && v.is_nan() {
                *v = phi_d(mesh.p2_point(i));
                data_nodes.push(i);
            }
        }
        let data_rows = if data_nodes.is_empty() {
            vec![]
        } else {
            let mut is_data = vec![false; mesh.n_p2()];
            data_nodes.iter().for_each(|&i| is_data[i] = true);
            let a = &pattern.matrix;
            (0..a.nrows)
                .filter(|&i| {
                    (a.row_ptr[i]..a.row_ptr[i + 1]).any(|k| is_data[a.col_idx[k] as usize])
                })
                .collect()
        };
        let mut sys = pattern.matrix.clone();
        let mut b = vec![0.0; mesh.n_p2()];
        let load = vec![0.0; mesh.n_p2()];
        assembly::eliminate_dirichlet(&pattern.matrix, &asm.raw, &load, &bc, &mut sys.vals, &mut b);
        setup.dirichlet = t.elapsed().as_secs_f64();

        let t = Instant::now();
        let mg = build_multigrid(&mesh, sys, &bc, &options.multigrid)?;
        setup.multigrid = t.elapsed().as_secs_f64();

        let phi: Vec<f64> = (0..mesh.n_p2())
            .map(|i| if bc.fixed[i] { bc.value[i] } else { 0.0 })
            .collect();
        let n = mesh.n_p2();
        Ok(Electrostatics {
            asm,
            bc,
            b,
            mg,
            ws: CgWorkspace::new(n),
            spheres: spheres.to_vec(),
            phi,
            mesh,
            options,
            eps_c,
            setup,
            solved: false,
            moved: Vec::new(),
            local: Vec::new(),
            last_local: (0, 0),
            residual_valid: false,
            source: Vec::new(),
            data_nodes,
            data_rows,
        })
    }

    /// Set up for a scenario (mesh snapped to its electrodes, its liquid permittivity, its
    /// particles at their initial positions).
    pub fn for_scenario(sc: &Scenario, options: PotentialOptions) -> Result<Self, FieldError> {
        let t = Instant::now();
        let mesh = scenario_mesh(sc)?;
        let electrodes = scenario_electrodes(sc)?;
        let tm = t.elapsed().as_secs_f64();
        let mut s = Self::new(
            mesh,
            sc.fluid.permittivity,
            &electrodes,
            &scenario_spheres(sc),
            options,
        )?;
        s.setup.mesh = tm;
        Ok(s)
    }

    /// Number of P2 unknowns (nodes, Dirichlet nodes included).
    pub fn dofs(&self) -> usize {
        self.mesh.n_p2()
    }

    /// Rows and non-zeros of each multigrid level, finest first.
    pub fn multigrid_levels(&self) -> Vec<(usize, usize)> {
        self.mg.levels()
    }

    /// Norms of the right-hand side over the free and over the Dirichlet rows.
    pub fn rhs_norms(&self) -> (f64, f64) {
        let (mut f, mut d) = (0.0, 0.0);
        for (i, b) in self.b.iter().enumerate() {
            if self.bc.fixed[i] {
                d += b * b;
            } else {
                f += b * b;
            }
        }
        (f.sqrt(), d.sqrt())
    }

    /// Move the particles: the rows of every node of the cells touched by the previous or the
    /// new spheres are gathered again and re-eliminated; the multigrid's fine level is
    /// updated (its coarse levels only if `rebuild_coarse_on_update`). Returns seconds spent.
    pub fn set_particles(&mut self, spheres: &[Sphere]) -> Result<f64, FieldError> {
        let t = Instant::now();
        let rows = self
            .asm
            .move_particles(&self.mesh, self.eps_c, spheres, &self.options);
        let (_, _, vals) = self.mg.fine_parts_mut();
        for &i in &rows {
            self.b[i] = self.asm.eliminate_row(&self.bc, i, vals);
        }
        add_source_on(&mut self.b, &self.source, &rows);
        if let Some(margin) = self.options.local_margin {
            local::queue_moves(&self.mesh, &self.spheres, spheres, margin, &mut self.moved);
        }
        self.spheres = spheres.to_vec();
        // Until the rows below are updated the kept residual is stale (an error return
        // leaves it so: the next solve then computes it afresh).
        let keep_residual = std::mem::replace(&mut self.residual_valid, false);
        fine_rows_changed(&mut self.mg, &rows)?;
        if keep_residual {
            self.residual_valid = true;
            // Only these rows of the matrix and the right-hand side changed.
            let r = self.ws.residual_mut();
            for &i in &rows {
                r[i] = self.b[i] - self.mg.fine_row_dot(i, &self.phi);
            }
        }
        refresh_coarse(&mut self.mg, self.options.rebuild_coarse_on_update)?;
        Ok(t.elapsed().as_secs_f64())
    }

    /// As [`Electrostatics::set_particles`], with no local correction queued: for a potential
    /// that comes with the particles already where `spheres` puts them (a checkpoint's, given
    /// next by [`Electrostatics::set_potential`]), so the next move's correction boxes are
    /// those of an uninterrupted run (around the last and the new positions).
    pub fn place_particles(&mut self, spheres: &[Sphere]) -> Result<f64, FieldError> {
        let seconds = self.set_particles(spheres)?;
        self.moved.clear();
        Ok(seconds)
    }

    /// Rebuild the coarse multigrid levels from the current matrix.
    pub fn rebuild_preconditioner(&mut self) -> Result<f64, FieldError> {
        let t = Instant::now();
        self.mg.refresh(true).map_err(|e| FieldError::Solve {
            phase: "multigrid refresh",
            error: e.to_string(),
        })?;
        Ok(t.elapsed().as_secs_f64())
    }

    /// Solve for the potential to `rtol` relative to the free nodes' right-hand side;
    /// warm-started from the current `phi` when `warm` (the previous solution), else from
    /// zero in the interior.
    pub fn solve(&mut self, warm: bool) -> Result<CgInfo, FieldError> {
        let warm = warm && self.solved;
        if !warm {
            for (i, p) in self.phi.iter_mut().enumerate() {
                *p = if self.bc.fixed[i] {
                    self.bc.value[i]
                } else {
                    0.0
                };
            }
            self.moved.clear();
            self.residual_valid = false;
        }
        self.correct_locally();
        // The tolerance is relative to the right-hand side of the free nodes, as when the
        // Dirichlet nodes are eliminated from the system (what other libraries report): the
        // kept Dirichlet rows (b_d = a_dd u_d, residual 0 from the start) would otherwise
        // inflate ||b|| (2.7x for the cage) and loosen the criterion.
        let (bf, bd) = self.rhs_norms();
        let scale = if bf > 0.0 {
            bf / (bf * bf + bd * bd).sqrt()
        } else {
            1.0
        };
        let rtol = match (warm, self.options.warm_rtol) {
            (true, Some(r)) => r,
            _ => self.options.rtol,
        };
        let params = CgParams {
            rtol: rtol * scale,
            atol: 0.0,
            max_iter: self.options.max_iter,
            ..CgParams::default()
        };
        let degree = self.mg.smoother_degree();
        if let (Some(d), true) = (self.options.warm_smoother_degree, warm) {
            self.mg.set_smoother_degree(d);
        }
        let known = warm && self.residual_valid;
        let res = self
            .mg
            .pcg(&self.b, &mut self.phi, &params, &mut self.ws, known);
        self.mg.set_smoother_degree(degree);
        self.residual_valid = res.is_ok();
        let mut info = res.map_err(|e| match e {
            SolveError::NoConvergence {
                iterations,
                residual,
            } => SolveError::NoConvergence {
                iterations,
                residual: residual / scale,
            },
            other => other,
        })?;
        info.residual /= scale;
        info.initial_residual /= scale;
        self.solved = true;
        Ok(info)
    }

    /// Local corrections around the particles that moved (none after a cold reset), the kept
    /// residual brought up to date on the rows they reach: the box and one node around it (a
    /// box face inside the domain lies on a cell's mid-plane, odd half-grid index, whose nodes
    /// couple only with nodes of their own cells, one step away).
    fn correct_locally(&mut self) {
        self.last_local = (0, 0);
        let m = self.moved.len();
        if self.local.len() < m {
            self.local.resize_with(m, Default::default);
        }
        let (mesh, sys, b) = (&self.mesh, self.mg.fine(), &self.b);
        let (boxes, local) = (&self.moved, &mut self.local[..m]);
        local::correct_boxes(
            mesh,
            boxes,
            local,
            &mut self.phi,
            |lc, phi, bx| lc.solve_box(mesh, sys, b, phi, bx),
            |lc, phi, bx| lc.apply(mesh, phi, bx),
        );
        // The kept residual brought up to date on the rows the corrections reach: the box and
        // one node around it (every row coupled to a box node; each row's value is that of the
        // final phi, whatever the order above).
        for (lc, bx) in local.iter().zip(boxes) {
            self.last_local.0 += lc.info.nodes;
            self.last_local.1 += lc.info.iterations;
            if self.residual_valid {
                let (mg, phi, r) = (&self.mg, &self.phi, self.ws.residual_mut());
                bx.grown(mesh, 1).for_each_node(mesh, |i| {
                    r[i] = b[i] - mg.fine_row_dot(i, phi);
                });
            }
        }
        self.moved.clear();
    }

    /// The residual b - A x of the eliminated system at the free nodes listed (the right-hand
    /// side with the source of [`Electrostatics::set_source`]).
    pub fn residual_at(&self, x: &[f64], nodes: &[usize]) -> Vec<f64> {
        nodes
            .iter()
            .map(|&i| self.b[i] - self.mg.fine_row_dot(i, x))
            .collect()
    }

    /// Whether a node carries Dirichlet data.
    pub fn is_fixed(&self, i: usize) -> bool {
        self.bc.fixed[i]
    }

    /// New boundary data `phi_d(x)` on the nodes that took theirs from boundary data at set-up
    /// (the NaN-voltage electrodes of [`Electrostatics::new_with_dirichlet`]); the potential
    /// there takes the new values, the rest of it is kept as a start.
    pub fn set_boundary_data(&mut self, phi_d: &(dyn Fn([f64; 3]) -> f64 + Sync)) {
        let mesh = &self.mesh;
        let values: Vec<f64> = self
            .data_nodes
            .par_iter()
            .map(|&i| phi_d(mesh.p2_point(i)))
            .collect();
        self.set_boundary_values(&values);
    }

    /// The points of the nodes that take boundary data ([`Electrostatics::set_boundary_data`]),
    /// in the order [`Electrostatics::set_boundary_values`] takes their values.
    pub fn data_points(&self) -> Vec<[f64; 3]> {
        self.data_nodes
            .iter()
            .map(|&i| self.mesh.p2_point(i))
            .collect()
    }

    /// [`Electrostatics::set_boundary_data`] with the values at [`Electrostatics::data_points`]
    /// given (one a point, in order).
    pub fn set_boundary_values(&mut self, values: &[f64]) {
        assert_eq!(values.len(), self.data_nodes.len(), "one value a data node");
        for (&i, &v) in self.data_nodes.iter().zip(values) {
            self.bc.value[i] = v;
            self.phi[i] = v;
        }
        // Only b changes: the eliminated matrix does not depend on the Dirichlet values.
        let (a, raw, bc) = (&self.asm.pattern.matrix, &self.asm.raw, &self.bc);
        let rows: Vec<f64> = self
            .data_rows
            .par_iter()
            .map(|&i| assembly::eliminated_rhs(a, raw, 0.0, bc, i))
            .collect();
        for (&i, v) in self.data_rows.iter().zip(rows) {
            self.b[i] = v;
        }
        add_source_on(&mut self.b, &self.source, &self.data_rows);
        self.residual_valid = false;
    }

    /// The extra nodal source of [`Electrostatics::set_source`].
    pub fn source(&self) -> &[(usize, f64)] {
        &self.source
    }

    /// Replace the extra nodal source added to the right-hand side (pairs of free node and
    /// value; the previous source is taken out first). The local defect correction of
    /// `forces::patch` passes the fine patches' defects through it.
    pub fn set_source(&mut self, source: Vec<(usize, f64)>) {
        for &(i, v) in &self.source {
            self.b[i] -= v;
        }
        for &(i, v) in &source {
            debug_assert!(!self.bc.fixed[i]);
            self.b[i] += v;
        }
        self.source = source;
        self.residual_valid = false;
    }

    /// The system matrix (Dirichlet rows eliminated): what each CG iteration multiplies by.
    pub fn system_matrix(&self) -> &Csr {
        self.mg.fine()
    }

    /// Replaces the potential by `phi` (a checkpointed solution) as if it had been solved
    /// here: the next `solve(true)` starts from it.
    pub fn set_potential(&mut self, phi: &[f64]) {
        assert_eq!(
            phi.len(),
            self.phi.len(),
            "set_potential: one value per P2 node"
        );
        self.phi.copy_from_slice(phi);
        self.solved = true;
        self.residual_valid = false;
    }

    /// Electrostatic energy per eps0 of the current potential, (1/2) phi^T A phi =
    /// (1/2) int eps |grad phi|^2 (J per F/m; multiply by eps0 for joules).
    pub fn energy(&self) -> f64 {
        let a = &self.asm.pattern.matrix;
        let mut s = 0.0;
        for i in 0..a.nrows {
            let mut r = 0.0;
            for pos in a.row_ptr[i]..a.row_ptr[i + 1] {
                r += self.asm.raw[pos] * self.phi[a.col_idx[pos] as usize];
            }
            s += self.phi[i] * r;
        }
        0.5 * s
    }

    /// The recovered field of the current potential.
    pub fn field(&self) -> FieldSolution {
        FieldSolution::recover(&self.mesh, &self.phi, &self.spheres)
    }

    /// [`Electrostatics::field_e_only`] in the balls `(centre, radius)` only
    /// ([`FieldSolution::recover_e_near`]; NaN elsewhere).
    pub fn field_e_near(&self, balls: &[([f64; 3], f64)]) -> FieldSolution {
        FieldSolution::recover_e_near(&self.mesh, &self.phi, &self.spheres, balls)
    }

    /// The potential alone, nothing recovered (`e` and `grad_e2` empty): for the shell
    /// Maxwell-stress force, which reads the element gradients of phi.
    pub fn potential_only(&self) -> FieldSolution {
        FieldSolution::real(&self.mesh, &self.phi, vec![], vec![])
    }

    /// [`Electrostatics::field`] without grad|E|^2 ([`FieldSolution::recover_e_only`]).
    pub fn field_e_only(&self) -> FieldSolution {
        FieldSolution::recover_e_only(&self.mesh, &self.phi, &self.spheres)
    }

    /// Mean relative permittivity of every tetrahedron (cell-major, six per cell).
    pub fn tet_eps(&self) -> Vec<f64> {
        let mesh = &self.mesh;
        (0..mesh.n_cells())
            .into_par_iter()
            .flat_map_iter(|ci| {
                let c = mesh.cell_coords(ci);
                let (o, h, r) = (
                    mesh.cell_origin(c),
                    mesh.cell_widths(c),
                    Mesh::reflection(c),
                );
                let touched = self.asm.cut_cells.binary_search(&ci).is_ok();
                (0..6).map(move |t| {
                    if !touched {
                        return self.eps_c;
                    }
                    let g = fem::tet_geom(h, r, t);
                    let mut x = [[0.0; 3]; 4];
                    for v in 0..4 {
                        for k in 0..3 {
                            x[v][k] = o[k] + g.corners[v][k] * h[k];
                        }
                    }
                    fem::tet_mean_eps(
                        &x,
                        g.volume,
                        self.eps_c,
                        &self.spheres,
                        self.options.cut_depth,
                    )
                })
            })
            .collect()
    }
}

/// The potential solver a scenario needs: the real one ([`Electrostatics`]) for DC and for
/// non-conducting media with all phases 0 (the paper's case, unchanged), the complex one
/// ([`AcElectrostatics`]) when an electrode carries a phase or a medium conducts at f > 0.
/// One per device, built once: the size difference of the variants does not matter.
#[allow(clippy::large_enum_variant)]
pub enum PotentialSolver {
    /// The real potential (DC, or non-conducting media with all phases 0).
    Real(Electrostatics),
    /// The complex RMS phasor potential (AC with phases or conducting media).
    Complex(AcElectrostatics),
}

impl PotentialSolver {
    /// The solver the scenario needs, set up with the particles at their initial positions.
    pub fn for_scenario(sc: &Scenario, options: PotentialOptions) -> Result<Self, FieldError> {
        Ok(if needs_complex(sc) {
            PotentialSolver::Complex(AcElectrostatics::for_scenario(sc, options)?)
        } else {
            PotentialSolver::Real(Electrostatics::for_scenario(sc, options)?)
        })
    }

    /// Solve for the potential (`warm`: start from the current one).
    pub fn solve(&mut self, warm: bool) -> Result<CgInfo, FieldError> {
        match self {
            PotentialSolver::Real(s) => s.solve(warm),
            PotentialSolver::Complex(s) => s.solve(warm),
        }
    }

    /// The recovered field of the current potential.
    pub fn field(&self) -> FieldSolution {
        match self {
            PotentialSolver::Real(s) => s.field(),
            PotentialSolver::Complex(s) => s.field(),
        }
    }

    /// The mesh the potential lives on.
    pub fn mesh(&self) -> &Mesh {
        match self {
            PotentialSolver::Real(s) => &s.mesh,
            PotentialSolver::Complex(s) => &s.mesh,
        }
    }

    /// Number of P2 unknowns.
    pub fn dofs(&self) -> usize {
        self.mesh().n_p2()
    }

    /// Wall-clock seconds of the set-up phases.
    pub fn setup(&self) -> &SetupTimes {
        match self {
            PotentialSolver::Real(s) => &s.setup,
            PotentialSolver::Complex(s) => &s.setup,
        }
    }

    /// Rows and non-zeros of each multigrid level, finest first.
    pub fn multigrid_levels(&self) -> Vec<(usize, usize)> {
        match self {
            PotentialSolver::Real(s) => s.multigrid_levels(),
            PotentialSolver::Complex(s) => s.multigrid_levels(),
        }
    }

    /// Mean relative permittivity (real part) of every tetrahedron.
    pub fn tet_eps(&self) -> Vec<f64> {
        match self {
            PotentialSolver::Real(s) => s.tet_eps(),
            PotentialSolver::Complex(s) => s.tet_eps(),
        }
    }

    /// Whether this is the complex (AC phasor) solver.
    pub fn is_complex(&self) -> bool {
        matches!(self, PotentialSolver::Complex(_))
    }

    /// "CG" or "GMRES (PRESB)": what the iteration count counts.
    pub fn method(&self) -> &'static str {
        match self {
            PotentialSolver::Real(_) => "CG",
            PotentialSolver::Complex(_) => "GMRES (PRESB)",
        }
    }
}

/// The contribution of cell `c`: its precomputed pair values if a particle touches it, else
/// the liquid's constant permittivity.
fn contribution<'a>(
    mesh: &Mesh,
    cut_cells: &[usize],
    cut_values: &'a [Vec<f64>],
    eps_c: f64,
    c: [usize; 3],
) -> assembly::CellContribution<'a> {
    if !cut_cells.is_empty() {
        if let Ok(i) = cut_cells.binary_search(&mesh.cell_index(c)) {
            return assembly::CellContribution::Pairs(&cut_values[i]);
        }
    }
    let h = mesh.cell_widths(c);
    let v = eps_c * h[0] * h[1] * h[2];
    assembly::CellContribution::Scaled([v / (h[0] * h[0]), v / (h[1] * h[1]), v / (h[2] * h[2])])
}

/// Pair values of every cell a sphere touches (sorted by cell index): the liquid's stiffness
/// plus the spheres' change, integrated by sub-tetrahedra in cut cells.
fn cut_cell_values(
    mesh: &Mesh,
    reference: &CellReference,
    eps_c: f64,
    spheres: &[Sphere],
    depth: u32,
    laminate: bool,
) -> (Vec<usize>, Vec<Vec<f64>>) {
    let pairs = spheres_by_cell(mesh, spheres);
    let runs = cell_runs(&pairs);
    let cells = runs.iter().map(|(c, _)| *c).collect();
    let values = runs
        .par_iter()
        .map(|(ci, range)| {
            let c = mesh.cell_coords(*ci);
            let (r, h) = (Mesh::reflection(c), mesh.cell_widths(c));
            // The spheres meeting this cell, in index order (the others add nothing).
            let near: Vec<Sphere> = pairs[range.clone()]
                .iter()
                .map(|&(_, i)| spheres[i])
                .collect();
            let mut k: fem::CellMatrix = [[0.0; 27]; 27];
            reference.add_constant(r, h, eps_c, &mut k);
            fem::add_sphere_delta(
                reference,
                r,
                mesh.cell_origin(c),
                h,
                eps_c,
                &near,
                depth,
                laminate,
                &mut k,
            );
            reference.pairs[r]
                .iter()
                .map(|&(a, b)| k[a as usize][b as usize])
                .collect()
        })
        .collect();
    (cells, values)
}

/// Cells whose box meets any sphere.
pub fn cells_touching(mesh: &Mesh, spheres: &[Sphere]) -> Vec<usize> {
    let mut out: Vec<usize> = spheres_by_cell(mesh, spheres)
        .into_iter()
        .map(|(c, _)| c)
        .collect();
    out.dedup();
    out
}

/// Every (cell, sphere) pair whose cell box meets the sphere, sorted by cell, then by sphere:
/// each cut cell's spheres without looking at the others (the assembly's cost is then linear
/// in the particles).
pub fn spheres_by_cell(mesh: &Mesh, spheres: &[Sphere]) -> Vec<(usize, usize)> {
    let mut out = vec![];
    for (i, s) in spheres.iter().enumerate() {
        let mut lo = [0usize; 3];
        let mut hi = [0usize; 3];
        for k in 0..3 {
            let ax = &mesh.axes[k];
            let a = (s.center[k] - s.radius).max(0.0);
            let b = (s.center[k] + s.radius).min(ax.length());
            lo[k] = ax.locate(a).map(|x| x.0).unwrap_or(0);
            hi[k] = ax.locate(b).map(|x| x.0).unwrap_or(ax.cells() - 1);
        }
        for z in lo[2]..=hi[2] {
            for y in lo[1]..=hi[1] {
                for x in lo[0]..=hi[0] {
                    let c = [x, y, z];
                    if fem::classify_box(mesh.cell_origin(c), mesh.cell_widths(c), s)
                        != fem::Side::Outside
                    {
                        out.push((mesh.cell_index(c), i));
                    }
                }
            }
        }
    }
    out.sort_unstable();
    out
}

/// The cells of [`spheres_by_cell`] with the index range of each one's pairs.
pub fn cell_runs(pairs: &[(usize, usize)]) -> Vec<(usize, std::ops::Range<usize>)> {
    let mut runs: Vec<(usize, std::ops::Range<usize>)> = vec![];
    for (k, &(c, _)) in pairs.iter().enumerate() {
        match runs.last_mut() {
            Some((last, r)) if *last == c => r.end = k + 1,
            _ => runs.push((c, k..k + 1)),
        }
    }
    runs
}

/// The multigrid hierarchy: P2 -> P1 on the same mesh -> P1 on meshes coarsened by two along
/// every axis while the cell counts stay even.
pub fn build_multigrid(
    mesh: &Mesh,
    sys: Csr,
    bc: &Dirichlet,
    params: &MultigridParams,
) -> Result<Multigrid, FieldError> {
    let mut ps = vec![assembly::prolongation_p1_to_p2(mesh, &bc.fixed)];
    let mut cells = mesh.cells();
    let mut dofs = mesh.n_p1();
    while cells.iter().all(|&c| c % 2 == 0 && c >= 2) && dofs > params.coarse_max_dofs {
        ps.push(assembly::prolongation_p1_coarse(cells));
        cells = [cells[0] / 2, cells[1] / 2, cells[2] / 2];
        dofs = (cells[0] + 1) * (cells[1] + 1) * (cells[2] + 1);
    }
    Multigrid::new(sys, ps, params).map_err(|e| FieldError::Solve {
        phase: "multigrid set-up",
        error: e.to_string(),
    })
}

/// Values at a point.
#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct PointField {
    /// The point (m).
    pub point: [f64; 3],
    /// V
    pub phi: f64,
    /// V/m
    #[serde(rename = "E")]
    pub e: [f64; 3],
    /// |E| (V/m).
    pub abs_e: f64,
    /// V^2/m^3
    pub grad_e2: [f64; 3],
    /// Imaginary parts of the RMS phasors phi and E (AC fields only; `phi` and `E` are then
    /// the real parts, `abs_e` = sqrt(E . E^*), `grad_e2` = grad(E . E^*)).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub phi_im: Option<f64>,
    /// Imaginary part of E (V/m; AC fields only).
    #[serde(rename = "E_im", skip_serializing_if = "Option::is_none")]
    pub e_im: Option<[f64; 3]>,
}

/// The field of a potential, continuous P2 fields at the nodes:
/// - grad|E|^2 = 2 H grad phi from a local quartic fit of the potential around each node
///   (`fit`); at nodes whose fitting block reaches into a cell a particle touches, by
///   averaging (below) from the gradient of |E_rec|^2 (2 (grad E_rec)^T E_rec);
/// - E = -grad phi: in a particle-free field from the same fit; with particles by
///   volume-weighted averaging of the element gradients at every P2 node, on each side of a
///   particle surface separately (for the Maxwell stress; see `recover_e` for why not the fit).
///
/// Why recovery: the raw gradient of a P2 potential is linear per element and
/// discontinuous, and its derivative (needed for grad|E|^2) piecewise constant. Evaluating
/// the raw derivative of E_rec at a point instead of the averaged G was measured worse (cage
/// worst point 150 % against 10 %), and the averaged G is itself first-order at best (10 %
/// at the cage's worst point at 32x16x32 cells, 2.0 % with the fit); the errors against the
/// independent 2D reference are in docs/VALIDATION.md.
///
/// AC fields (RMS phasors, [`AcElectrostatics`]): `phi` and `e` are the real parts, `phi_im`
/// and `e_im` the imaginary parts, recovered the same way; `grad_e2` is grad(E . E^*) =
/// grad|Re E|^2 + grad|Im E|^2 and `twist` is curl(Re E x Im E), the travelling-wave term of
/// the point-dipole force. For real fields the three AC vectors are empty.
pub struct FieldSolution {
    /// The mesh the nodal values live on (a copy: a mesh is its grid lines).
    pub mesh: Mesh,
    /// Potential at the P2 nodes (V; the real part for AC).
    pub phi: Vec<f64>,
    /// E = -grad phi at the P2 nodes (V/m; the real part for AC).
    pub e: Vec<[f64; 3]>,
    /// grad|E|^2 at the P2 nodes (V^2/m^3; grad(E . E^*) for AC).
    pub grad_e2: Vec<[f64; 3]>,
    /// Imaginary part of the potential at the P2 nodes (V; empty for real fields).
    pub phi_im: Vec<f64>,
    /// Imaginary part of E at the P2 nodes (V/m; empty for real fields).
    pub e_im: Vec<[f64; 3]>,
    /// curl(Re E x Im E) at the P2 nodes (V^2/m^3; empty for real fields).
    pub twist: Vec<[f64; 3]>,
}

/// The ten barycentric node positions of a P2 tetrahedron, VTK order.
fn p2_node_bary() -> [[f64; 4]; 10] {
    let mut v = [[0.0; 4]; 10];
    for (i, row) in v.iter_mut().enumerate().take(4) {
        row[i] = 1.0;
    }
    for (e, [a, b]) in crate::mesh::TET_EDGES.iter().enumerate() {
        v[4 + e][*a] = 0.5;
        v[4 + e][*b] = 0.5;
    }
    v
}

/// Which material each tetrahedron and each P2 node lies in: 0 the liquid, i + 1 inside
/// particle i, `CUT` a tetrahedron cut by a particle surface. Only cells a particle touches
/// are looked at; everything else is liquid.
struct Sides {
    cells: Vec<usize>,
    tets: Vec<[u16; 6]>,
    node: std::collections::HashMap<usize, u16>,
}

const CUT: u16 = u16::MAX;

impl Sides {
    fn new(mesh: &Mesh, spheres: &[Sphere]) -> Sides {
        let cells = cells_touching(mesh, spheres);
        let mut tets = Vec::with_capacity(cells.len());
        let mut node = std::collections::HashMap::new();
        for &ci in &cells {
            let c = mesh.cell_coords(ci);
            let (o, h, r) = (
                mesh.cell_origin(c),
                mesh.cell_widths(c),
                Mesh::reflection(c),
            );
            let mut tags = [0u16; 6];
            for (t, tag) in tags.iter_mut().enumerate() {
                let g = fem::tet_geom(h, r, t);
                let mut x = [[0.0; 3]; 4];
                for v in 0..4 {
                    for k in 0..3 {
                        x[v][k] = o[k] + g.corners[v][k] * h[k];
                    }
                }
                for (i, s) in spheres.iter().enumerate() {
                    match fem::classify_tet(&x, s) {
                        fem::Side::Outside => {}
                        fem::Side::Inside => *tag = i as u16 + 1,
                        fem::Side::Cut => *tag = CUT,
                    }
                }
            }
            tets.push(tags);
            for l in 0..27 {
                let n = mesh.cell_node(c, l);
                let p = mesh.p2_point(n);
                let side = spheres
                    .iter()
                    .position(|s| {
                        (0..3).map(|k| (p[k] - s.center[k]).powi(2)).sum::<f64>()
                            < s.radius * s.radius
                    })
                    .map(|i| i as u16 + 1)
                    .unwrap_or(0);
                node.insert(n, side);
            }
        }
        Sides { cells, tets, node }
    }

    fn tet(&self, ci: usize, t: usize) -> u16 {
        match self.cells.binary_search(&ci) {
            Ok(i) => self.tets[i][t],
            Err(_) => 0,
        }
    }

    fn node(&self, n: usize) -> u16 {
        if self.cells.is_empty() {
            return 0;
        }
        self.node.get(&n).copied().unwrap_or(0)
    }
}

/// Volume-weighted nodal average of a per-element quantity evaluated at the element's nodes:
/// `f(geom, nodes, local_node) -> [f64; 3]`, over the elements on the node's side of every
/// particle surface (elements in the same material; a node with none, e.g. surrounded by cut
/// elements, takes all). Averaging across a permittivity jump would mix the two one-sided
/// limits of the normal field, and the Maxwell stress is integrated just outside a particle.
/// Cells of one index parity share no node, so the eight parity classes are accumulated one
/// after another, each in parallel.
fn nodal_average<F>(mesh: &Mesh, sides: &Sides, f: F) -> Vec<[f64; 3]>
where
    F: Fn(&fem::TetGeom, &[usize; 10], usize) -> [f64; 3] + Sync,
{
    nodal_average_on(mesh, sides, None, f)
}

/// [`nodal_average`] over the cells of `only` (by parity class) instead of all: a node gets the
/// same value, bit for bit, if all its cells are listed (the same contributions in the same
/// order), a partial one if some are, NaN if none is.
fn nodal_average_on<F>(
    mesh: &Mesh,
    sides: &Sides,
    only: Option<&[Vec<[usize; 3]>; 8]>,
    f: F,
) -> Vec<[f64; 3]>
where
    F: Fn(&fem::TetGeom, &[usize; 10], usize) -> [f64; 3] + Sync,
{
    #[derive(Clone, Copy)]
    struct Shared(*mut [f64; 8]);
    unsafe impl Send for Shared {}
    unsafe impl Sync for Shared {}
    impl Shared {
        fn get(&self) -> *mut [f64; 8] {
            self.0
        }
    }
    let n = mesh.n_p2();
    let mut acc = vec![[0.0f64; 8]; n];
    let ptr = Shared(acc.as_mut_ptr());
    let nc = mesh.cells();
    let cell = |c: [usize; 3]| {
        let (h, r) = (mesh.cell_widths(c), Mesh::reflection(c));
        let ci = mesh.cell_index(c);
        // A cell no particle touches is liquid, and so are all its nodes (a node inside
        // a particle makes every cell around it touched): no look-ups there.
        let touched = sides.cells.binary_search(&ci).is_ok();
        for t in 0..6 {
            let g = fem::tet_geom(h, r, t);
            let nodes = mesh.tet_nodes(c, t);
            let tag = if touched { sides.tet(ci, t) } else { 0 };
            for l in 0..10 {
                let v = f(&g, &nodes, l);
                let same = !touched || tag == sides.node(nodes[l]);
                // SAFETY: cells of one parity class share no node; nodes[l] < n.
                let a = unsafe { &mut *ptr.get().add(nodes[l]) };
                for k in 0..3 {
                    a[k] += g.volume * v[k];
                }
                a[3] += g.volume;
                if same {
                    for k in 0..3 {
                        a[4 + k] += g.volume * v[k];
                    }
                    a[7] += g.volume;
                }
            }
        }
    };
    for color in 0..8usize {
        match only {
            Some(lists) => lists[color]
                .par_iter()
                .with_min_len(16)
                .for_each(|&c| cell(c)),
            None => {
                let per = [
                    (nc[0] + 1 - (color & 1)) / 2,
                    (nc[1] + 1 - ((color >> 1) & 1)) / 2,
                    (nc[2] + 1 - ((color >> 2) & 1)) / 2,
                ];
                (0..per[0] * per[1] * per[2])
                    .into_par_iter()
                    .with_min_len(16)
                    .for_each(|i| {
                        cell([
                            2 * (i % per[0]) + (color & 1),
                            2 * ((i / per[0]) % per[1]) + ((color >> 1) & 1),
                            2 * (i / (per[0] * per[1])) + ((color >> 2) & 1),
                        ])
                    });
            }
        }
    }
    acc.par_iter()
        .map(|a| {
            if a[7] > 0.0 {
                [a[4] / a[7], a[5] / a[7], a[6] / a[7]]
            } else {
                [a[0] / a[3], a[1] / a[3], a[2] / a[3]]
            }
        })
        .collect()
}

/// `d phi_a / d l_k` of the ten P2 basis functions at the ten P2 nodes: `[node][a][k]`.
fn dbary_at_nodes() -> [[[f64; 4]; 10]; 10] {
    let nb = p2_node_bary();
    let mut t = [[[0.0; 4]; 10]; 10];
    for (l, b) in nb.iter().enumerate() {
        t[l] = fem::p2_dbary(*b);
    }
    t
}

/// grad f at node l of a tetrahedron = sum_k (sum_a f_a d phi_a/d l_k) grad l_k.
#[inline(always)]
fn grad_at<F: Fn(usize) -> f64>(
    db: &[[[f64; 4]; 10]; 10],
    g: &fem::TetGeom,
    l: usize,
    fa: F,
) -> [f64; 3] {
    let mut s = [0.0; 4];
    for a in 0..10 {
        let f = fa(a);
        for k in 0..4 {
            s[k] += f * db[l][a][k];
        }
    }
    let mut v = [0.0; 3];
    for k in 0..4 {
        for c in 0..3 {
            v[c] += s[k] * g.grad_bary[k][c];
        }
    }
    v
}

/// The recovered E = -grad phi at the P2 nodes (averaged on each side of the particles'
/// surfaces).
fn recover_e_nodal(mesh: &Mesh, sides: &Sides, phi: &[f64]) -> Vec<[f64; 3]> {
    recover_e_nodal_on(mesh, sides, None, phi)
}

/// [`recover_e_nodal`] over the listed cells only (see [`nodal_average_on`]).
fn recover_e_nodal_on(
    mesh: &Mesh,
    sides: &Sides,
    only: Option<&[Vec<[usize; 3]>; 8]>,
    phi: &[f64],
) -> Vec<[f64; 3]> {
    let db = dbary_at_nodes();
    nodal_average_on(mesh, sides, only, |g, nodes, l| {
        let v = grad_at(&db, g, l, |a| phi[nodes[a]]);
        [-v[0], -v[1], -v[2]]
    })
}

/// A vector per P2 node.
type NodalVectors = Vec<[f64; 3]>;

/// E = -grad phi and grad|E|^2 recovered at the nodes (see [`FieldSolution`]), and the
/// fitted derivatives of phi where there are any ([`fit::fit_derivatives`]).
fn recover_e(
    mesh: &Mesh,
    sides: &Sides,
    phi: &[f64],
) -> (NodalVectors, NodalVectors, Vec<Option<fit::Derivs>>) {
    let fits = fit::fit_derivatives(mesh, &sides.cells, phi);
    // A particle-free field fitted at every node needs no averaging at all.
    if sides.cells.is_empty() && fits.iter().all(Option::is_some) {
        let (e, grad_e2) = fits
            .par_iter()
            .map(|f| {
                let (g, h) = f.expect("every node fitted");
                let v = fit::hess_times(&h, g);
                ([-g[0], -g[1], -g[2]], [2.0 * v[0], 2.0 * v[1], 2.0 * v[2]])
            })
            .unzip();
        return (e, grad_e2, fits);
    }
    let e = recover_e_nodal(mesh, sides, phi);
    let particle_free = sides.cells.is_empty();
    let (e, grad_e2) = grad_e2_from(mesh, sides, e, &fits, particle_free);
    (e, grad_e2, fits)
}

/// The second half of [`recover_e`]: grad|E|^2 from the fit where there is one, else by
/// averaging the gradient of |E_rec|^2 of the averaged `e`; in a `particle_free` field E from
/// the fit too.
fn grad_e2_from(
    mesh: &Mesh,
    sides: &Sides,
    e: NodalVectors,
    fits: &[Option<fit::Derivs>],
    particle_free: bool,
) -> (NodalVectors, NodalVectors) {
    let db = dbary_at_nodes();
    let e_ref = &e;
    let mut grad_e2 = nodal_average(mesh, sides, |g, nodes, l| {
        // grad |E|^2 = 2 J^T E with J_ij = d E_i / d x_j of the recovered P2 field:
        // 2 sum_a (E_a . E_l) grad phi_a at node l.
        let en = e_ref[nodes[l]];
        let v = grad_at(&db, g, l, |a| {
            let ea = e_ref[nodes[a]];
            ea[0] * en[0] + ea[1] * en[1] + ea[2] * en[2]
        });
        [2.0 * v[0], 2.0 * v[1], 2.0 * v[2]]
    });
    // grad |E|^2 = grad |grad phi|^2 = 2 H grad phi from the fit, where there is one.
    // E from the fit too, but only in a particle-free field (the point-dipole model's): with
    // particles the fit covers only the nodes away from them, and a Maxwell-stress surface
    // reaching from averaged into fitted nodes was measured less accurate (the pair forces of
    // `depsim validate force-pair`: worst 7.9 % against 4.0 % with averaged E throughout).
    let mut e = e;
    if particle_free {
        e.par_iter_mut().zip(fits).for_each(|(v, f)| {
            if let Some((g, _)) = f {
                *v = [-g[0], -g[1], -g[2]];
            }
        });
    }
    grad_e2.par_iter_mut().zip(fits).for_each(|(g, f)| {
        if let Some((gr, h)) = f {
            let v = fit::hess_times(h, *gr);
            *g = [2.0 * v[0], 2.0 * v[1], 2.0 * v[2]];
        }
    });
    (e, grad_e2)
}

impl FieldSolution {
    /// Recover the field of a potential computed with `spheres` present (none for a
    /// particle-free field), averaging on each side of their surfaces separately.
    pub fn recover(mesh: &Mesh, phi: &[f64], spheres: &[Sphere]) -> Self {
        let sides = Sides::new(mesh, spheres);
        let (e, grad_e2, _) = recover_e(mesh, &sides, phi);
        Self::real(mesh, phi, e, grad_e2)
    }

    /// The first half of [`FieldSolution::recover`] with particles: E at the nodes, the
    /// element gradients averaged over each node's cells on each side of the surfaces of
    /// `spheres` (not empty). For a field held in pieces (MPI ranks): grad|E|^2 at a node
    /// reads E at the nodes of its cells, so the pieces complete their E where they meet
    /// before [`FieldSolution::recover_with_e`].
    pub fn recover_e_averaged(mesh: &Mesh, phi: &[f64], spheres: &[Sphere]) -> Vec<[f64; 3]> {
        recover_e_nodal(mesh, &Sides::new(mesh, spheres), phi)
    }

    /// The second half: the field of `phi` with `spheres` present from E at the nodes (`e`,
    /// [`FieldSolution::recover_e_averaged`]'s); [`FieldSolution::recover`]'s arithmetic. E
    /// stays the averaged one everywhere, as in the whole field with particles, also on a
    /// piece of the mesh that none of them touches.
    pub fn recover_with_e(mesh: &Mesh, phi: &[f64], spheres: &[Sphere], e: Vec<[f64; 3]>) -> Self {
        let sides = Sides::new(mesh, spheres);
        let fits = fit::fit_derivatives(mesh, &sides.cells, phi);
        let (e, grad_e2) = grad_e2_from(mesh, &sides, e, &fits, spheres.is_empty());
        Self::real(mesh, phi, e, grad_e2)
    }

    /// [`FieldSolution::recover`] without grad|E|^2 (half the work): for the Maxwell stress,
    /// which needs E only. [`FieldSolution::at`] then gives grad|E|^2 as NaN.
    pub fn recover_e_only(mesh: &Mesh, phi: &[f64], spheres: &[Sphere]) -> Self {
        if spheres.is_empty() {
            // The particle-free E comes from the fit (see `recover_e`).
            let mut f = Self::recover(mesh, phi, spheres);
            f.grad_e2.clear();
            return f;
        }
        let sides = Sides::new(mesh, spheres);
        Self::real(mesh, phi, recover_e_nodal(mesh, &sides, phi), vec![])
    }

    /// [`FieldSolution::recover_e_only`] in and around the balls `(centre, radius)` only: E at
    /// the nodes of every cell that meets a ball is the whole recovery's, bit for bit; every
    /// other node's E is NaN (so that a use outside shows). For the Maxwell stress of the time
    /// loop, whose surfaces lie in these balls: 2-6 % of the cells at 32x16x32 instead of all.
    pub fn recover_e_near(
        mesh: &Mesh,
        phi: &[f64],
        spheres: &[Sphere],
        balls: &[([f64; 3], f64)],
    ) -> Self {
        if spheres.is_empty() {
            return Self::recover_e_only(mesh, phi, spheres);
        }
        let nc = mesh.cells();
        // Per ball, the cells meeting its bounding box, one cell more each way: every node of a
        // cell meeting the ball then has all its cells in the box.
        let boxes: Vec<[[usize; 2]; 3]> = balls
            .iter()
            .map(|(c, r)| {
                std::array::from_fn(|k| {
                    let ax = &mesh.axes[k];
                    let at = |t: f64| ax.locate(t.clamp(0.0, ax.length())).map_or(0, |(i, _)| i);
                    [
                        at(c[k] - r).saturating_sub(1),
                        (at(c[k] + r) + 1).min(nc[k] - 1),
                    ]
                })
            })
            .collect();
        let mut listed = vec![false; mesh.n_cells()];
        let mut lists: [Vec<[usize; 3]>; 8] = Default::default();
        for b in &boxes {
            for cz in b[2][0]..=b[2][1] {
                for cy in b[1][0]..=b[1][1] {
                    for cx in b[0][0]..=b[0][1] {
                        let c = [cx, cy, cz];
                        let ci = mesh.cell_index(c);
                        if !std::mem::replace(&mut listed[ci], true) {
                            lists[(cx & 1) | ((cy & 1) << 1) | ((cz & 1) << 2)].push(c);
                        }
                    }
                }
            }
        }
        let sides = Sides::new(mesh, spheres);
        let mut e = recover_e_nodal_on(mesh, &sides, Some(&lists), phi);
        // A node keeps its value only if all its cells were listed (one box holds them all).
        e.par_iter_mut().enumerate().for_each(|(n, v)| {
            let p = mesh.p2_coords(n);
            let inside = boxes.iter().any(|b| {
                (0..3).all(|k| {
                    let lo = if p[k] % 2 == 1 {
                        p[k] / 2
                    } else {
                        (p[k] / 2).saturating_sub(1)
                    };
                    let hi = (p[k] / 2).min(nc[k] - 1);
                    b[k][0] <= lo && hi <= b[k][1]
                })
            });
            if !inside {
                *v = [f64::NAN; 3];
            }
        });
        Self::real(mesh, phi, e, vec![])
    }

    /// A real field from its nodal parts.
    fn real(mesh: &Mesh, phi: &[f64], e: Vec<[f64; 3]>, grad_e2: Vec<[f64; 3]>) -> Self {
        FieldSolution {
            mesh: mesh.clone(),
            phi: phi.to_vec(),
            e,
            grad_e2,
            phi_im: vec![],
            e_im: vec![],
            twist: vec![],
        }
    }

    /// Recover a complex (RMS phasor) field: both parts as in [`FieldSolution::recover`],
    /// grad(E . E^*) as the sum of the two parts' grad|E|^2, and curl(Re E x Im E).
    pub fn recover_complex(
        mesh: &Mesh,
        phi_re: &[f64],
        phi_im: &[f64],
        spheres: &[Sphere],
    ) -> Self {
        let sides = Sides::new(mesh, spheres);
        let (e, g_re, f_re) = recover_e(mesh, &sides, phi_re);
        let (e_im, g_im, f_im) = recover_e(mesh, &sides, phi_im);
        Self::complex_from(
            mesh,
            &sides,
            [phi_re, phi_im],
            [e, e_im],
            [g_re, g_im],
            [&f_re, &f_im],
        )
    }

    /// [`FieldSolution::recover_complex`] with particles from E of both parts at the nodes
    /// (each [`FieldSolution::recover_e_averaged`]'s), as [`FieldSolution::recover_with_e`]
    /// for a real field: for a field held in pieces (MPI ranks), which complete E where they
    /// meet first (grad(E . E^*) and the twist at a node read E at the nodes of its cells).
    pub fn recover_complex_with_e(
        mesh: &Mesh,
        phi: [&[f64]; 2],
        spheres: &[Sphere],
        e: [Vec<[f64; 3]>; 2],
    ) -> Self {
        let sides = Sides::new(mesh, spheres);
        let free = spheres.is_empty();
        let [f_re, f_im] = phi.map(|p| fit::fit_derivatives(mesh, &sides.cells, p));
        let [e_re, e_im] = e;
        let (e_re, g_re) = grad_e2_from(mesh, &sides, e_re, &f_re, free);
        let (e_im, g_im) = grad_e2_from(mesh, &sides, e_im, &f_im, free);
        Self::complex_from(
            mesh,
            &sides,
            phi,
            [e_re, e_im],
            [g_re, g_im],
            [&f_re, &f_im],
        )
    }

    /// The complex field from both parts' E and grad|E|^2 and their fits: the twist
    /// curl(Re E x Im E) averaged, from the fits where both parts have one.
    fn complex_from(
        mesh: &Mesh,
        sides: &Sides,
        phi: [&[f64]; 2],
        e: [NodalVectors; 2],
        g: [NodalVectors; 2],
        fits: [&[Option<fit::Derivs>]; 2],
    ) -> Self {
        let [e, e_im] = e;
        let [f_re, f_im] = fits;
        let mut twist = ac::twist(mesh, sides, &e, &e_im);
        // With R = -grad phi_re, I = -grad phi_im: I_j grad R_j - R_j grad I_j
        // = H_re grad phi_im - H_im grad phi_re, from the fits where both parts have one.
        twist
            .par_iter_mut()
            .zip(f_re.par_iter().zip(f_im))
            .for_each(|(t, f)| {
                if let (Some((gr, hr)), Some((gi, hi))) = f {
                    let (a, b) = (fit::hess_times(hr, *gi), fit::hess_times(hi, *gr));
                    *t = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
                }
            });
        let [g_re, g_im] = g;
        let grad_e2 = g_re
            .iter()
            .zip(&g_im)
            .map(|(a, b)| [a[0] + b[0], a[1] + b[1], a[2] + b[2]])
            .collect();
        FieldSolution {
            mesh: mesh.clone(),
            phi: phi[0].to_vec(),
            e,
            grad_e2,
            phi_im: phi[1].to_vec(),
            e_im,
            twist,
        }
    }

    /// Whether the field carries imaginary parts (AC).
    pub fn is_complex(&self) -> bool {
        !self.phi_im.is_empty()
    }

    /// The P2 interpolant of a nodal vector field at a point.
    pub fn interpolate(&self, nodal: &[[f64; 3]], x: [f64; 3]) -> Option<[f64; 3]> {
        let loc = self.mesh.locate(x)?;
        let nodes = self.mesh.tet_nodes(loc.cell, loc.tet);
        Some(Self::interpolate_nodes(nodal, &nodes, loc.bary))
    }

    /// [`FieldSolution::interpolate`] in the tetrahedron of nodes `nodes` (the nodal field's
    /// numbering) at barycentric coordinates `bary`.
    pub fn interpolate_nodes(nodal: &[[f64; 3]], nodes: &[usize; 10], bary: [f64; 4]) -> [f64; 3] {
        let w = fem::p2_values(bary);
        let mut e = [0.0; 3];
        for a in 0..10 {
            for k in 0..3 {
                e[k] += w[a] * nodal[nodes[a]][k];
            }
        }
        e
    }

    /// phi, E, |E|, grad|E|^2 at a point, by P2 interpolation of the nodal fields.
    pub fn at(&self, x: [f64; 3]) -> Option<PointField> {
        let loc = self.mesh.locate(x)?;
        let nodes = self.mesh.tet_nodes(loc.cell, loc.tet);
        Some(self.at_nodes(x, &nodes, loc.bary))
    }

    /// [`FieldSolution::at`] in the tetrahedron of nodes `nodes` (this solution's numbering)
    /// at barycentric coordinates `bary`, reported as the point `x`: for a solution held on a
    /// part of a mesh, located on the whole mesh.
    pub fn at_nodes(&self, x: [f64; 3], nodes: &[usize; 10], bary: [f64; 4]) -> PointField {
        let w = fem::p2_values(bary);
        let mut phi = 0.0;
        let mut e = [0.0; 3];
        let has_g = !self.grad_e2.is_empty();
        let mut g = if has_g { [0.0; 3] } else { [f64::NAN; 3] };
        for a in 0..10 {
            phi += w[a] * self.phi[nodes[a]];
            for k in 0..3 {
                e[k] += w[a] * self.e[nodes[a]][k];
                if has_g {
                    g[k] += w[a] * self.grad_e2[nodes[a]][k];
                }
            }
        }
        let (mut phi_im, mut e_im) = (None, None);
        let mut e2 = e[0] * e[0] + e[1] * e[1] + e[2] * e[2];
        if self.is_complex() {
            let mut p = 0.0;
            let mut v = [0.0; 3];
            for a in 0..10 {
                p += w[a] * self.phi_im[nodes[a]];
                for k in 0..3 {
                    v[k] += w[a] * self.e_im[nodes[a]][k];
                }
            }
            e2 += v[0] * v[0] + v[1] * v[1] + v[2] * v[2];
            phi_im = Some(p);
            e_im = Some(v);
        }
        PointField {
            point: x,
            phi,
            e,
            abs_e: e2.sqrt(),
            grad_e2: g,
            phi_im,
            e_im,
        }
    }

    /// The raw element gradient E = -grad phi_h at a point (discontinuous across elements).
    pub fn raw_e(&self, x: [f64; 3]) -> Option<[f64; 3]> {
        let loc = self.mesh.locate(x)?;
        let nodes = self.mesh.tet_nodes(loc.cell, loc.tet);
        let g = fem::tet_geom(
            self.mesh.cell_widths(loc.cell),
            Mesh::reflection(loc.cell),
            loc.tet,
        );
        let gr = fem::p2_grads(&g, loc.bary);
        let mut e = [0.0; 3];
        for a in 0..10 {
            for k in 0..3 {
                e[k] -= self.phi[nodes[a]] * gr[a][k];
            }
        }
        Some(e)
    }

    /// The raw element gradient of the imaginary part, -grad Im phi_h (AC fields).
    pub fn raw_e_im(&self, x: [f64; 3]) -> Option<[f64; 3]> {
        if !self.is_complex() {
            return Some([0.0; 3]);
        }
        let loc = self.mesh.locate(x)?;
        let nodes = self.mesh.tet_nodes(loc.cell, loc.tet);
        let g = fem::tet_geom(
            self.mesh.cell_widths(loc.cell),
            Mesh::reflection(loc.cell),
            loc.tet,
        );
        let gr = fem::p2_grads(&g, loc.bary);
        let mut e = [0.0; 3];
        for a in 0..10 {
            for k in 0..3 {
                e[k] -= self.phi_im[nodes[a]] * gr[a][k];
            }
        }
        Some(e)
    }

    /// |E| at the nodes (sqrt(E . E^*) for AC fields).
    pub fn abs_e_nodes(&self) -> Vec<f64> {
        self.e
            .iter()
            .enumerate()
            .map(|(i, v)| {
                let mut s = v[0] * v[0] + v[1] * v[1] + v[2] * v[2];
                if let Some(w) = self.e_im.get(i) {
                    s += w[0] * w[0] + w[1] * w[1] + w[2] * w[2];
                }
                s.sqrt()
            })
            .collect()
    }
}

/// Every wall of a box of `size` as one electrode that takes its values from boundary data
/// (NaN voltage: [`Electrostatics::new_with_dirichlet`]), for manufactured solutions (the
/// library's tests and the cases of depsim-validation).
pub fn data_on_every_wall(size: [f64; 3]) -> Vec<ElectrodePatch> {
    Wall::ALL
        .iter()
        .map(|&wall| {
            let mut extent = [[0.0, size[0]], [0.0, size[1]], [0.0, size[2]]];
            let k = wall.axis();
            let v = if wall.is_upper() { size[k] } else { 0.0 };
            extent[k] = [v, v];
            ElectrodePatch {
                wall,
                extent,
                voltage: f64::NAN,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::linalg::vec3;

    /// The default field scenario (the DEP cage, one particle) on `cells` cells, the particle
    /// at `start` if given, and the spheres with it moved by `dx`, `dz` cell widths (x).
    fn cage_and_move(
        cells: [usize; 3],
        start: Option<[f64; 3]>,
        dx: f64,
        dz: f64,
    ) -> (Scenario, Vec<Sphere>) {
        let mut sc = Scenario::from_toml_str(crate::scenario::DEFAULT_FIELD_SCENARIO).unwrap();
        sc.domain.cells = cells;
        if let Some(c) = start {
            sc.particles[0].center = c;
        }
        let h = sc.domain.size[0] / cells[0] as f64;
        let mut moved = scenario_spheres(&sc);
        moved[0].center[0] += dx * h;
        moved[0].center[2] += dz * h;
        (sc, moved)
    }

    /// Two low-permittivity particles (eps_p / eps_c = 2 / 80) whose surfaces are half a cell
    /// apart, placed so that tetrahedra in the gap are cut by both: the potential's matrix
    /// stays positive definite and CG converges. Averaging such a tetrahedron one sphere at a
    /// time made it indefinite (CG broke down at iteration 3 on this configuration).
    #[test]
    fn two_particles_in_one_tetrahedron_keep_the_potential_solvable() {
        let toml = r#"
title = "tiny channel, two particles half a cell apart"
[domain]
size = [0.4e-3, 0.2e-3, 0.2e-3]
cells = [16, 8, 8]
[fluid]
permittivity = 80.0
[[electrode_arrays]]
wall = "z-"
axis = "x"
first = 0.1e-3
width = 0.05e-3
gap = 0.05e-3
count = 2
voltages = [10.0, -10.0]
[[particles]]
center = [0.1673456639e-3, 0.1e-3, 0.1288077946e-3]
radius = 0.02e-3
permittivity = 2.0
[[particles]]
center = [0.2063347081e-3, 0.1e-3, 0.09368625251e-3]
radius = 0.02e-3
permittivity = 2.0
"#;
        let sc = Scenario::from_toml_str(toml).unwrap();
        let mut es = Electrostatics::for_scenario(&sc, PotentialOptions::default()).unwrap();
        let info = es.solve(false).unwrap();
        assert!(info.residual <= es.options.rtol, "{info:?}");
    }

    /// A particle touching a mesh node (the tiny channel's second particle: its lowest point is
    /// the node (0.15, 0.1, 0.1) mm): E recovered on pieces of the mesh whose coordinates
    /// start at another grid plane (as an MPI slab's do) is the whole mesh's E at the pieces'
    /// interior nodes to rounding. Which side of the surface the touching node and its
    /// elements count on must not depend on the rounding of the shifted coordinates.
    #[test]
    fn the_recovered_field_does_not_depend_on_where_the_coordinates_start() {
        let size = [0.4e-3, 0.2e-3, 0.2e-3];
        let cells = [16, 8, 8];
        let mesh = Mesh::uniform(size, cells);
        let sphere = Sphere {
            center: [0.15e-3, 0.1e-3, 0.12e-3],
            radius: 0.02e-3,
            eps: 2.0,
        };
        // Any smooth potential: the recovery's arithmetic is what is compared.
        let f = |p: [f64; 3]| 1e3 * p[0] * p[2] + 3e2 * p[1] * p[1] - 2e2 * p[2] + 5e2 * p[0];
        let phi: Vec<f64> = mesh.p2_points().iter().map(|&p| f(p)).collect();
        let whole = FieldSolution::recover_e_averaged(&mesh, &phi, &[sphere]);
        let scale = whole.iter().map(|e| vec3::norm(*e)).fold(0.0, f64::max);
        // Pieces from the cell (sx, sy, sz) on, with coordinates starting there (an MPI slab
        // starts on one axis, a box gathered around a particle on all three).
        let corners = (0..7 * 5 * 5).map(|c| [c % 7, (c / 7) % 5, c / 35]);
        for corner in corners.skip(1) {
            let shift: [f64; 3] = std::array::from_fn(|k| mesh.axes[k].lines[corner[k]]);
            let axes: [AxisLines; 3] = std::array::from_fn(|k| {
                let l = &mesh.axes[k].lines[corner[k]..];
                AxisLines::from_lines(l.iter().map(|x| x - shift[k]).collect()).unwrap()
            });
            let piece = Mesh::new(axes);
            let s = Sphere {
                center: vec3::sub(sphere.center, shift),
                ..sphere
            };
            let ph: Vec<f64> = piece
                .p2_points()
                .iter()
                .map(|&p| f(vec3::add(p, shift)))
                .collect();
            let e = FieldSolution::recover_e_averaged(&piece, &ph, &[s]);
            let d = piece.p2_dims();
            let mut worst: f64 = 0.0;
            // The piece's nodes away from its lower faces (whose nodes see only one side).
            let from = |k: usize| if corner[k] > 0 { 2 } else { 0 };
            for k in from(2)..d[2] {
                for j in from(1)..d[1] {
                    for i in from(0)..d[0] {
                        let g = mesh.p2_index([
                            i + 2 * corner[0],
                            j + 2 * corner[1],
                            k + 2 * corner[2],
                        ]);
                        let l = piece.p2_index([i, j, k]);
                        worst = worst.max(vec3::norm(vec3::sub(e[l], whole[g])) / scale);
                    }
                }
            }
            assert!(
                worst < 1e-12,
                "coordinates from cell {corner:?}: E differs by {worst:e}"
            );
        }
    }

    /// A quadratic u lies in the P2 space, so the Galerkin solution of -lap u = f with u on
    /// the walls is u itself at every node when the right-hand side carries the exact load
    /// f_i = int f phi_i (per tetrahedron -V/20 at a vertex, V/5 at an edge midpoint, for the
    /// constant f). Here that load goes in through `set_source` and the wall values through
    /// `set_boundary_data`, on a mesh graded in every direction: first the boundary data of
    /// another quadratic, then u's; the source stays in the rows whose right-hand side the new
    /// data rebuilt. Without the source the solution is harmonic and misses u by O(1).
    #[test]
    fn a_nodal_source_and_new_boundary_data_give_the_quadratic_they_make() {
        let lines = |n: usize, l: f64| {
            let x: Vec<f64> = (0..=n)
                .map(|i| l * (i as f64 / n as f64).powf(1.3))
                .collect();
            AxisLines::from_lines(x).unwrap()
        };
        let mesh = Mesh::new([lines(6, 1.0), lines(5, 0.7), lines(7, 1.2)]);
        let size = mesh.size();
        let walls = data_on_every_wall(size);
        // u_xx = 2, u_yy = -1, u_zz = 4: f = -lap u = -5.
        let u =
            |x: [f64; 3]| x[0] * x[0] - 0.5 * x[1] * x[1] + 2.0 * x[2] * x[2] + x[0] * x[2] - x[1];
        let f = -5.0;
        let other = |x: [f64; 3]| x[0] * x[1] + 3.0 * x[2];
        let opts = PotentialOptions {
            rtol: 1e-12,
            ..Default::default()
        };
        let mut es =
            Electrostatics::new_with_dirichlet(mesh.clone(), 1.0, &walls, &other, &[], opts)
                .unwrap();
        let mut load = vec![0.0; mesh.n_p2()];
        for ci in 0..mesh.n_cells() {
            let c = mesh.cell_coords(ci);
            let w = mesh.cell_widths(c);
            let v = w[0] * w[1] * w[2] / 6.0;
            for t in 0..6 {
                for (l, &n) in mesh.tet_nodes(c, t).iter().enumerate() {
                    load[n] += f * if l < 4 { -v / 20.0 } else { v / 5.0 };
                }
            }
        }
        let exact: Vec<f64> = (0..mesh.n_p2()).map(|i| u(mesh.p2_point(i))).collect();
        let umax = exact.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let error = |phi: &[f64]| {
            phi.iter()
                .zip(&exact)
                .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()))
                / umax
        };
        es.set_boundary_data(&u);
        es.solve(false).unwrap();
        assert!(
            error(&es.phi) > 0.02,
            "harmonic without the source: {}",
            error(&es.phi)
        );
        let source: Vec<(usize, f64)> = (0..mesh.n_p2())
            .filter(|&i| !es.is_fixed(i))
            .map(|i| (i, load[i]))
            .collect();
        assert!(source.len() > 100);
        es.set_boundary_data(&other);
        es.set_source(source);
        es.set_boundary_data(&u);
        es.solve(true).unwrap();
        assert!(error(&es.phi) < 1e-9, "with the source: {}", error(&es.phi));
        // The source taken out again: back to the harmonic solution.
        let harmonic = {
            let mut h = Electrostatics::new_with_dirichlet(
                mesh.clone(),
                1.0,
                &walls,
                &u,
                &[],
                PotentialOptions {
                    rtol: 1e-12,
                    ..Default::default()
                },
            )
            .unwrap();
            h.solve(false).unwrap();
            h.phi
        };
        es.set_source(vec![]);
        es.solve(true).unwrap();
        let d = es
            .phi
            .iter()
            .zip(&harmonic)
            .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
        assert!(d / umax < 1e-9, "source removed: {}", d / umax);
    }

    /// Largest |phi_cold - phi| / max |phi_cold| with phi_cold a cold solve of `moved`.
    fn difference_from_cold(sc: &Scenario, moved: &[Sphere], phi: &[f64]) -> f64 {
        let mut cold = Electrostatics::for_scenario(sc, PotentialOptions::default()).unwrap();
        cold.set_particles(moved).unwrap();
        cold.solve(false).unwrap();
        let vmax = cold.phi.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let dmax = cold
            .phi
            .iter()
            .zip(phi)
            .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
        dmax / vmax
    }

    /// The largest `(b - A phi)_i` difference between the kept residual and a fresh one,
    /// relative to the largest entry of the fresh one.
    fn kept_residual_error(es: &Electrostatics) -> f64 {
        let n = es.phi.len();
        let (mut dmax, mut rmax) = (0.0f64, 0.0f64);
        for i in 0..n {
            let fresh = es.b[i] - es.mg.fine_row_dot(i, &es.phi);
            dmax = dmax.max((fresh - es.ws.residual()[i]).abs());
            rmax = rmax.max(fresh.abs());
        }
        dmax / rmax
    }

    /// The residual carried from one solve to the next is the true one after the matrix rows
    /// change (set_particles) and after the local correction changes phi (the rows within one
    /// node of its box; with none around it the last check fails): bit for bit what a fresh
    /// product gives, row by row.
    #[test]
    fn the_kept_residual_is_the_true_one() {
        let (sc, moved) = cage_and_move([24, 12, 24], None, 0.3, 0.0);
        let mut es = Electrostatics::for_scenario(&sc, PotentialOptions::default()).unwrap();
        es.solve(false).unwrap();
        assert!(es.residual_valid);
        assert_eq!(kept_residual_error(&es), 0.0, "after the solve");
        es.set_particles(&moved).unwrap();
        assert_eq!(kept_residual_error(&es), 0.0, "after the move");
        es.correct_locally();
        assert!(es.last_local.1 > 0);
        assert_eq!(kept_residual_error(&es), 0.0, "after the local correction");
    }

    /// A warm re-solve after a move (local correction, residual carried over, the warm
    /// smoother degree) reaches the potential a cold solve of the moved configuration gives;
    /// the local correction takes out most of the residual and the warm solve needs fewer
    /// iterations than one without it. Measured at 24x12x24, a move of 0.3 cells: the residual
    /// before CG 6.1e-4 without the correction, 1.3e-5 with it (margin 3, 5,491 box nodes, 26
    /// local iterations), 4 and 3 iterations; warm against cold 5.6e-9 of the largest |phi|
    /// (both solves stop at the relative residual 1e-8; bound 5e-8, five times that).
    #[test]
    fn a_warm_re_solve_after_a_move_reaches_the_cold_solution() {
        let (sc, moved) = cage_and_move([24, 12, 24], None, 0.3, -0.1);
        let run = |local: Option<usize>| {
            let opts = PotentialOptions {
                local_margin: local,
                ..Default::default()
            };
            let mut es = Electrostatics::for_scenario(&sc, opts).unwrap();
            es.solve(false).unwrap();
            es.set_particles(&moved).unwrap();
            let info = es.solve(true).unwrap();
            (es, info)
        };
        let (warm, info) = run(Some(3));
        let (plain, info_plain) = run(None);
        assert!(warm.last_local.0 > 0 && warm.last_local.1 > 0);
        assert_eq!(plain.last_local, (0, 0));
        assert!(
            info.initial_residual < 0.1 * info_plain.initial_residual,
            "local correction: initial residual {:.2e} against {:.2e}",
            info.initial_residual,
            info_plain.initial_residual
        );
        assert!(
            info.iterations < info_plain.iterations,
            "{info:?} {info_plain:?}"
        );
        let d = difference_from_cold(&sc, &moved, &warm.phi);
        assert!(d < 5e-8, "warm vs cold: {d:.3e}");
    }

    /// `warm_rtol` sets the warm re-solves' tolerance and only theirs: the cold solve still
    /// reaches `rtol` (1e-8), a warm re-solve at 1e-5 stops at its own tolerance, earlier
    /// (fewer iterations) than one at the default, which reaches 1e-8.
    #[test]
    fn the_warm_tolerance_applies_to_warm_re_solves_only() {
        let (sc, moved) = cage_and_move([16, 8, 16], None, 0.3, 0.0);
        let run = |warm_rtol: Option<f64>| {
            let opts = PotentialOptions {
                warm_rtol,
                ..Default::default()
            };
            let mut es = Electrostatics::for_scenario(&sc, opts).unwrap();
            let cold = es.solve(false).unwrap();
            es.set_particles(&moved).unwrap();
            (cold, es.solve(true).unwrap())
        };
        let (cold_loose, loose) = run(Some(1e-5));
        let (cold_tight, tight) = run(None);
        for cold in [&cold_loose, &cold_tight] {
            assert!(cold.residual <= 1e-8, "cold: {cold:?}");
        }
        assert_eq!(cold_loose.iterations, cold_tight.iterations);
        assert!(loose.residual <= 1e-5 && loose.residual > 1e-8, "{loose:?}");
        assert!(tight.residual <= 1e-8, "{tight:?}");
        assert!(loose.iterations < tight.iterations, "{loose:?} {tight:?}");
        assert_eq!(
            PotentialOptions::time_loop().warm_rtol,
            Some(TIME_LOOP_WARM_RTOL)
        );
    }

    /// The same next to an electrode: the correction box reaches the wall (its nodes from
    /// x = 0 on), the electrode's Dirichlet values stay as they are (to rounding), and the warm
    /// potential is the cold one (measured 6.3e-9; bound as above).
    #[test]
    fn a_warm_re_solve_next_to_an_electrode_keeps_its_boundary_values() {
        let (sc, moved) = cage_and_move([24, 12, 24], Some([0.075e-3, 0.25e-3, 0.5e-3]), -0.2, 0.0);
        let mut es = Electrostatics::for_scenario(&sc, PotentialOptions::default()).unwrap();
        es.solve(false).unwrap();
        es.set_particles(&moved).unwrap();
        assert_eq!(es.moved.len(), 1);
        assert_eq!(es.moved[0].lo[0], 0, "the box reaches the wall");
        es.solve(true).unwrap();
        assert!(es.last_local.1 > 0);
        // To rounding: the Dirichlet rows stay in the system (a_dd phi_d = a_dd u_d), and CG's
        // operator carries them as hi + lo (4e-15 relative): measured up to 1.8e-15 relative.
        for i in 0..es.phi.len() {
            if es.bc.fixed[i] {
                let (p, u) = (es.phi[i], es.bc.value[i]);
                assert!(
                    (p - u).abs() <= 1e-12 * u.abs(),
                    "Dirichlet node {i}: {p} vs {u}"
                );
            }
        }
        let d = difference_from_cold(&sc, &moved, &es.phi);
        assert!(d < 5e-8, "warm vs cold: {d:.3e}");
    }

    /// The E recovery restricted to balls gives the whole recovery's E bit for bit at every
    /// node of a cell meeting a ball, and NaN far from them (two particles, one near a wall).
    #[test]
    fn the_e_recovery_near_balls_is_the_whole_one_there() {
        let mut sc = Scenario::from_toml_str(crate::scenario::DEFAULT_FIELD_SCENARIO).unwrap();
        sc.domain.cells = [16, 8, 16];
        let mut p2 = sc.particles[0].clone();
        p2.center = [0.8e-3, 0.25e-3, 0.12e-3];
        sc.particles.push(p2);
        let mut es = Electrostatics::for_scenario(&sc, PotentialOptions::default()).unwrap();
        es.solve(false).unwrap();
        let balls: Vec<([f64; 3], f64)> = sc
            .particles
            .iter()
            .map(|p| (p.center, 1.7 * p.radius))
            .collect();
        let (whole, near) = (es.field_e_only(), es.field_e_near(&balls));
        let mesh = &es.mesh;
        let (mut inside, mut nan) = (0, 0);
        for ci in 0..mesh.n_cells() {
            let c = mesh.cell_coords(ci);
            let (o, w) = (mesh.cell_origin(c), mesh.cell_widths(c));
            let meets = balls.iter().any(|(x, r)| {
                let d2: f64 = (0..3)
                    .map(|k| (x[k].clamp(o[k], o[k] + w[k]) - x[k]).powi(2))
                    .sum();
                d2 <= r * r
            });
            for l in 0..27 {
                let n = mesh.cell_node(c, l);
                if meets {
                    assert_eq!(near.e[n].map(f64::to_bits), whole.e[n].map(f64::to_bits));
                    inside += 1;
                } else if near.e[n][0].is_nan() {
                    nan += 1;
                }
            }
        }
        assert!(inside > 1000 && nan > inside, "{inside} {nan}");
        // A point far from both balls has no E.
        assert!(near.at([0.5e-3, 0.25e-3, 0.9e-3]).unwrap().e[0].is_nan());
    }

    /// The E-only recovery gives the full recovery's E bit for bit (the particle's cut cells
    /// included) and grad|E|^2 as NaN, never a silent zero.
    #[test]
    fn the_e_only_field_is_the_full_field_without_grad_e2() {
        let mut sc = Scenario::from_toml_str(crate::scenario::DEFAULT_FIELD_SCENARIO).unwrap();
        sc.domain.cells = [8, 4, 8];
        let mut es = Electrostatics::for_scenario(&sc, PotentialOptions::default()).unwrap();
        es.solve(false).unwrap();
        let (full, e_only) = (es.field(), es.field_e_only());
        let c = sc.particles[0].center;
        let r = sc.particles[0].radius;
        for x in [c, [c[0] + 1.3 * r, c[1], c[2]], [0.2e-3, 0.25e-3, 0.7e-3]] {
            let (a, b) = (full.at(x).unwrap(), e_only.at(x).unwrap());
            assert_eq!(a.e, b.e);
            assert_eq!(a.phi, b.phi);
            assert!(a.grad_e2.iter().all(|g| g.is_finite()));
            assert!(b.grad_e2.iter().all(|g| g.is_nan()));
        }
    }

    /// The recovery in two halves (E averaged, then the field from it) is the whole
    /// recovery with particles, bit for bit.
    #[test]
    fn the_recovery_in_two_halves_is_the_whole_one() {
        let mut sc = Scenario::from_toml_str(crate::scenario::DEFAULT_FIELD_SCENARIO).unwrap();
        sc.domain.cells = [8, 4, 8];
        let mut es = Electrostatics::for_scenario(&sc, PotentialOptions::default()).unwrap();
        es.solve(false).unwrap();
        let whole = es.field();
        let spheres = scenario_spheres(&sc);
        let e = FieldSolution::recover_e_averaged(&es.mesh, &whole.phi, &spheres);
        let halves = FieldSolution::recover_with_e(&es.mesh, &whole.phi, &spheres, e);
        let bits = |v: &[[f64; 3]]| v.iter().flatten().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&halves.e), bits(&whole.e));
        assert_eq!(bits(&halves.grad_e2), bits(&whole.grad_e2));
    }

    /// The same for the complex field of a lossy bead in the rotating cage: both parts' E,
    /// grad(E . E^*) and the twist from the halves are the whole recovery's, bit for bit.
    #[test]
    fn the_complex_recovery_in_two_halves_is_the_whole_one() {
        let mut sc =
            Scenario::from_toml_str(include_str!("../../../scenarios/electrorotation.toml"))
                .unwrap();
        sc.domain.cells = [8, 4, 8];
        sc.particles[0].center = [0.45e-3, 0.25e-3, 0.55e-3];
        let mut es = AcElectrostatics::for_scenario(&sc, PotentialOptions::default()).unwrap();
        es.solve(false).unwrap();
        let whole = es.field();
        let spheres = scenario_spheres(&sc);
        let e = [&es.phi_re, &es.phi_im]
            .map(|p| FieldSolution::recover_e_averaged(&es.mesh, p, &spheres));
        let halves =
            FieldSolution::recover_complex_with_e(&es.mesh, [&es.phi_re, &es.phi_im], &spheres, e);
        let bits = |v: &[[f64; 3]]| v.iter().flatten().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert!(whole.is_complex() && !whole.twist.is_empty());
        assert_eq!(bits(&halves.e), bits(&whole.e));
        assert_eq!(bits(&halves.e_im), bits(&whole.e_im));
        assert_eq!(bits(&halves.grad_e2), bits(&whole.grad_e2));
        assert_eq!(bits(&halves.twist), bits(&whole.twist));
    }
}
