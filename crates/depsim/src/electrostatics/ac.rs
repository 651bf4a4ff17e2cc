//! The complex (AC) potential: div(eps* grad phi) = 0 with the relative complex permittivity
//! eps* = eps_r - j sigma / (omega eps0) (docs/MODEL.md section 1), RMS phasors V e^{j phase} on the
//! electrodes.
//!
//! Phases, as in the real solver [`super::Electrostatics`]: `new` (pattern, the two real
//! matrices of the cells with the particles, Dirichlet elimination, multigrid) -> `solve`
//! (GMRES with the PRESB preconditioner) -> `field` (E = -grad phi recovered for the real and
//! the imaginary part alike).
//!
//! **Discrete problem.** With eps* = eps' - j eps'' (eps'' = sigma/(omega eps0) >= 0), the
//! stiffness is K' - j K'' with K' assembled from eps' and K'' from eps'', both symmetric
//! positive semi-definite (in cut cells the laminate average is taken in complex arithmetic;
//! its real part and minus its imaginary part stay positive, so this survives). The conjugate
//! system (K' + j K'') conj(phi) = conj(b), written with x = Re phi, y = -Im phi, is the real
//! two-by-two block system
//!
//! ```text
//! [ K'  -K'' ] [x]   [f]
//! [ K''  K'  ] [y] = [g]
//! ```
//!
//! **Solver: PRESB** (preconditioned square block; Axelsson, Neytcheva & Ahmad, Numer.
//! Algorithms 66:811, 2014): the preconditioner `[K', -K''; K'', K' + 2 K'']` is applied with
//! two solves with the real SPD matrix K' + K'' (here one multigrid V-cycle each, the
//! existing [`Multigrid`] built on K' + K'') and one product with K''. For any symmetric
//! positive semi-definite K', K'' with K' + K'' definite, the eigenvalues of the preconditioned
//! matrix lie in [1/2, 1], whatever the mesh and the loss tangent eps''/eps', so the outer
//! Krylov method (restarted GMRES, right preconditioned) converges in a bounded number of
//! iterations; the measured counts are in docs/VALIDATION.md. When K'' = 0 and the data are
//! real, the preconditioner is the block diagonal of two V-cycles of K', every Krylov vector
//! has y = 0, and x is the real solve to solver tolerance.

use super::{
    build_multigrid, cell_runs, contribution, electrode_dirichlet, nodal_average, spheres_by_cell,
    CgInfo, ElectrodePatch, FieldError, FieldSolution, PotentialOptions, SetupTimes, Sides,
};
use crate::assembly::{self, Dirichlet, P2Pattern, Scatter};
use crate::dielectric::{Complex, ShelledSphere, EPS0};
use crate::fem::{self, CellMatrix, CellReference, Sphere};
use crate::linalg::cg::{LinOp, Preconditioner};
use crate::linalg::csr::Csr;
use crate::linalg::gmres::{self, GmresError};
use crate::linalg::map_mut;
use crate::linalg::multigrid::Multigrid;
use crate::mesh::Mesh;
use crate::scenario::Scenario;
use rayon::prelude::*;
use std::f64::consts::PI;
use std::time::Instant;

/// A sphere of relative complex permittivity `eps = eps' - j eps''` (eps'' >= 0).
#[derive(Clone, Copy, Debug)]
pub struct LossySphere {
    /// Centre (m).
    pub center: [f64; 3],
    /// Radius (m).
    pub radius: f64,
    /// Relative complex permittivity `eps' - j eps''`.
    pub eps: Complex,
}

impl LossySphere {
    /// A shelled (or homogeneous) sphere as the equivalent homogeneous sphere at `f > 0` Hz,
    /// relative permittivity (the [`ShelledSphere`] formula, divided by eps0).
    pub fn equivalent(center: [f64; 3], s: &ShelledSphere, f: f64) -> LossySphere {
        let e = s.equivalent_permittivity(f);
        LossySphere {
            center,
            radius: s.radius,
            eps: Complex::new(e.re / EPS0, e.im / EPS0),
        }
    }

    /// Its geometry (the real permittivity is the real part; only centre and radius are used
    /// by the cut-cell geometry and the recovery).
    pub fn geometry(&self) -> Sphere {
        Sphere {
            center: self.center,
            radius: self.radius,
            eps: self.eps.re,
        }
    }
}

/// An electrode carrying the RMS phasor `voltage * e^{j phase}`.
#[derive(Clone, Debug)]
pub struct AcElectrode {
    /// The electrode's rectangle and its RMS voltage magnitude (V).
    pub patch: ElectrodePatch,
    /// Degrees.
    pub phase_deg: f64,
}

/// The relative complex permittivity eps_r - j sigma / (omega eps0) of a medium at `f > 0` Hz.
pub fn relative_complex(eps_r: f64, sigma: f64, f: f64) -> Complex {
    Complex::new(eps_r, -sigma / (2.0 * PI * f * EPS0))
}

/// Does the scenario need the complex solver: an electrode phase != 0, or f > 0 with any
/// conducting medium (liquid, particle, shell)?
pub fn needs_complex(sc: &Scenario) -> bool {
    let conducting = sc.fluid.conductivity > 0.0
        || sc
            .particles
            .iter()
            .any(|p| p.conductivity > 0.0 || p.shells.iter().any(|s| s.conductivity > 0.0));
    sc.electrodes.iter().any(|e| e.phase_deg != 0.0) || (sc.field.frequency > 0.0 && conducting)
}

/// The particle-free potential of an AC scenario as two real problems: without particles the
/// liquid's complex permittivity eps* is one constant, so div(eps* grad phi) = 0 with the
/// electrodes' phasors V e^{j phase} is Laplace's equation for each part of phi on the same
/// walls, the real part fixed to V cos(phase) on the electrodes and the imaginary part to
/// V sin(phase) (the values [`AcElectrostatics`] fixes, computed by the same expression).
/// Returns the scenarios of the real and of the imaginary part: `sc` without particles, with
/// those voltages, every phase 0, no conductivity and f = 0, which the real solver
/// ([`super::Electrostatics`], the distributed one) takes as they are; their permittivity, the
/// liquid's eps', scales out of the solution.
pub fn particle_free_parts(sc: &Scenario) -> [Scenario; 2] {
    let part = |f: fn(f64) -> f64| {
        let mut s = sc.clone();
        s.particles.clear();
        s.injections.clear();
        s.fluid.conductivity = 0.0;
        s.field.frequency = 0.0;
        for e in &mut s.electrodes {
            e.voltage *= f(e.phase_deg.to_radians());
            e.phase_deg = 0.0;
        }
        s
    };
    [part(f64::cos), part(f64::sin)]
}

/// Do the electrodes carry phases other than 0 and 180 degrees apart (a field that turns or
/// travels)? Otherwise the particle-free RMS phasor is one real field times a constant (all
/// electrodes in phase or in antiphase in a homogeneous liquid), Re E x Im E = 0 and a
/// concentric sphere feels no electric torque, whatever its K: the time loop applies the MST
/// torque only when this holds (`simulation`).
pub fn phases_differ(sc: &Scenario) -> bool {
    let first = sc.electrodes.first().map_or(0.0, |e| e.phase_deg);
    sc.electrodes.iter().any(|e| {
        let d = (e.phase_deg - first).rem_euclid(180.0);
        d > 1e-9 && d < 180.0 - 1e-9
    })
}

/// The preconditioner of the block system.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BlockPreconditioner {
    /// PRESB (the default): two inner solves with K' + K''.
    Presb,
    /// diag(C, C) with C ~ (K' + K'')^{-1}: the simple alternative, kept for the measured
    /// comparison in docs/VALIDATION.md (its iterations grow with the loss tangent).
    BlockDiagonal,
}

/// Refuses a frequency the complex potential cannot take (f <= 0: conduction at DC).
pub fn check_frequency(f: f64) -> Result<(), FieldError> {
    if f > 0.0 {
        return Ok(());
    }
    Err(FieldError::Input(format!(
        "field.frequency = {f}: the complex (AC) potential needs a frequency > 0; \
         conduction at DC (div(sigma grad phi) = 0) is not supported"
    )))
}

fn centers_of(sc: &Scenario) -> Vec<[f64; 3]> {
    sc.particles.iter().map(|p| p.center).collect()
}

/// The scenario's particles at `centers` as lossy spheres at the scenario frequency (shelled
/// particles as their equivalent homogeneous sphere): what [`AcElectrostatics::for_scenario`]
/// sets up with and the time loop passes to [`AcElectrostatics::set_particles`].
pub fn scenario_lossy_spheres(sc: &Scenario, centers: &[[f64; 3]]) -> Vec<LossySphere> {
    sc.particles
        .iter()
        .zip(centers)
        .map(|(p, &c)| {
            LossySphere::equivalent(c, &ShelledSphere::of_particle(p), sc.field.frequency)
        })
        .collect()
}

/// Restarted GMRES parameters.
#[derive(Clone, Copy, Debug)]
pub struct GmresParams {
    /// Krylov vectors per cycle.
    pub restart: usize,
    /// V-cycles per solve with K' + K'' inside the preconditioner.
    pub vcycles: usize,
    /// The block preconditioner of GMRES.
    pub preconditioner: BlockPreconditioner,
}

impl Default for GmresParams {
    fn default() -> Self {
        GmresParams {
            restart: 40,
            vcycles: 1,
            preconditioner: BlockPreconditioner::Presb,
        }
    }
}

/// The complex potential solver of one device.
pub struct AcElectrostatics {
    /// The mesh the P2 potential lives on.
    pub mesh: Mesh,
    /// The solver's options.
    pub options: PotentialOptions,
    /// Parameters of the restarted GMRES.
    pub gmres: GmresParams,
    /// Relative complex permittivity of the liquid.
    pub eps_c: Complex,
    /// The particles as they are in the current matrix.
    pub spheres: Vec<LossySphere>,
    /// The conjugate block system (K', K'' eliminated, [f; g], the fixed nodes).
    sys: AcSystem,
    /// Multigrid of K' + K''.
    mg: Multigrid,
    /// Real part of the potential at the P2 nodes (V).
    pub phi_re: Vec<f64>,
    /// Imaginary part of the potential at the P2 nodes (V).
    pub phi_im: Vec<f64>,
    /// Wall-clock seconds of the set-up phases.
    pub setup: SetupTimes,
    /// What re-assembles the rows a move changes.
    asm: AcAssembly,
    /// Whether the potential is a solution (or a checkpoint's): a warm start starts from it.
    solved: bool,
    /// Boxes around the particles moved since the last solve, for the local correction, and
    /// one corrector per box (as in the real solver, `super::local`).
    moved: Vec<super::local::NodeBox>,
    local: Vec<super::local::AcLocalCorrector>,
    /// Nodes and local CG iterations of the last warm solve's local corrections.
    last_local: (usize, usize),
    /// GMRES's Krylov basis, the iterate and the preconditioner's work vectors, kept between
    /// the time loop's solves (a basis of 2 x 41 vectors of the node count is not allocated
    /// afresh every step).
    work: Option<(gmres::GmresWorkspace, Vec<f64>, [Vec<f64>; 5])>,
}

/// The change of a cell's two stiffness matrices (from eps' into `re`, from eps'' into `ls`)
/// caused by lossy spheres: [`fem::add_sphere_delta`] in complex arithmetic, the same
/// sub-tetrahedra and the same laminate average (harmonic across, arithmetic along the
/// surface), whose complex harmonic mean is what makes the two parts not separable.
#[allow(clippy::too_many_arguments)]
fn add_lossy_sphere_delta(
    reference: &CellReference,
    r: usize,
    origin: [f64; 3],
    h: [f64; 3],
    eps_c: Complex,
    spheres: &[LossySphere],
    geo: &[Sphere],
    depth: u32,
    laminate: bool,
    re: &mut CellMatrix,
    ls: &mut CellMatrix,
) {
    let one = Complex::real(1.0);
    fem::visit_sphere_cell(r, origin, h, geo, depth, |part| match part {
        fem::SpherePart::Inside(i) => {
            let de = spheres[i].eps - eps_c;
            reference.add_constant(r, h, de.re, re);
            reference.add_constant(r, h, -de.im, ls);
        }
        fem::SpherePart::Cut(geom, nodes, shares) => {
            let frac: f64 = shares.iter().map(|s| s.frac).sum();
            if laminate && frac < 1.0 - 1e-12 {
                let zero = Complex::real(0.0);
                let arith = shares
                    .iter()
                    .fold(zero, |a, s| a + s.frac * spheres[s.sphere].eps)
                    + (1.0 - frac) * eps_c;
                let harm = one
                    / (shares
                        .iter()
                        .fold(zero, |a, s| a + s.frac * (one / spheres[s.sphere].eps))
                        + (1.0 - frac) * (one / eps_c));
                let n = fem::laminate_projector(shares);
                // d = arith (I - N) + harm N - eps_c I, real part and minus imaginary part.
                let mut d = [[[0.0; 3]; 3]; 2];
                for a in 0..3 {
                    for b in 0..3 {
                        let id = if a == b { 1.0 } else { 0.0 };
                        let nn = n[a][b];
                        d[0][a][b] = arith.re * (id - nn) + harm.re * nn - eps_c.re * id;
                        d[1][a][b] = -(arith.im * (id - nn) + harm.im * nn - eps_c.im * id);
                    }
                }
                fem::add_tensor_stiffness(geom, &nodes, &d[0], re);
                fem::add_tensor_stiffness(geom, &nodes, &d[1], ls);
            } else {
                let gg = fem::grad_products(geom);
                for s in shares {
                    let de = spheres[s.sphere].eps - eps_c;
                    let k = fem::stiffness_from_moments(&s.moments, &gg);
                    for i in 0..10 {
                        for j in 0..10 {
                            re[nodes[i]][nodes[j]] += de.re * k[i][j];
                            ls[nodes[i]][nodes[j]] -= de.im * k[i][j];
                        }
                    }
                }
            }
        }
    });
}

/// Refuses a sphere that is not a passive medium (real part >= 0, imaginary part <= 0, not
/// both 0, finite).
pub fn check_spheres(spheres: &[LossySphere]) -> Result<(), FieldError> {
    for (i, s) in spheres.iter().enumerate() {
        if !(s.eps.re >= 0.0 && s.eps.im <= 0.0 && s.eps.abs() > 0.0 && s.eps.abs().is_finite()) {
            return Err(FieldError::Input(format!(
                "particles[{i}]: complex permittivity {} {:+} j: needs a real part >= 0, an \
                 imaginary part <= 0 (a passive medium), not both 0",
                s.eps.re, s.eps.im
            )));
        }
    }
    Ok(())
}

type PairValues = (Vec<usize>, Vec<Vec<f64>>, Vec<Vec<f64>>);

/// Pair values of K' and K'' of every cell a sphere touches (sorted by cell index).
fn lossy_cut_cell_values(
    mesh: &Mesh,
    reference: &CellReference,
    eps_c: Complex,
    spheres: &[LossySphere],
    depth: u32,
    laminate: bool,
) -> PairValues {
    let geo: Vec<Sphere> = spheres.iter().map(|s| s.geometry()).collect();
    let pairs = spheres_by_cell(mesh, &geo);
    let runs = cell_runs(&pairs);
    let cells = runs.iter().map(|(c, _)| *c).collect();
    let (vr, vs): (Vec<Vec<f64>>, Vec<Vec<f64>>) = runs
        .par_iter()
        .map(|(ci, range)| {
            let c = mesh.cell_coords(*ci);
            let (r, h) = (Mesh::reflection(c), mesh.cell_widths(c));
            // The spheres meeting this cell, in index order (the others add nothing).
            let ids = pairs[range.clone()].iter().map(|&(_, i)| i);
            let near: Vec<LossySphere> = ids.clone().map(|i| spheres[i]).collect();
            let near_geo: Vec<Sphere> = ids.map(|i| geo[i]).collect();
            let mut kr: CellMatrix = [[0.0; 27]; 27];
            let mut ks: CellMatrix = [[0.0; 27]; 27];
            reference.add_constant(r, h, eps_c.re, &mut kr);
            reference.add_constant(r, h, -eps_c.im, &mut ks);
            add_lossy_sphere_delta(
                reference,
                r,
                mesh.cell_origin(c),
                h,
                eps_c,
                &near,
                &near_geo,
                depth,
                laminate,
                &mut kr,
                &mut ks,
            );
            let pick = |k: &CellMatrix| {
                reference.pairs[r]
                    .iter()
                    .map(|&(a, b)| k[a as usize][b as usize])
                    .collect::<Vec<f64>>()
            };
            (pick(&kr), pick(&ks))
        })
        .unzip();
    (cells, vr, vs)
}

/// The Dirichlet data of the conjugate system's unknowns x = Re phi and y = -Im phi on
/// `mesh` from the electrodes' phasors `V e^{j phase}`; an electrode whose voltage is NaN takes
/// its nodal values from `phi_d(x)`. A mesh with no node on an electrode gets no fixed node
/// (the caller refuses it, or a part of a mesh has none).
pub fn phasor_dirichlet(
    mesh: &Mesh,
    electrodes: &[AcElectrode],
    phi_d: &dyn Fn([f64; 3]) -> Complex,
) -> (Dirichlet, Dirichlet) {
    let part = |f: &dyn Fn(f64, f64) -> f64| -> Dirichlet {
        let patches: Vec<ElectrodePatch> = electrodes
            .iter()
            .map(|e| {
                let ph = e.phase_deg.to_radians();
                let mut p = e.patch.clone();
                if !p.voltage.is_nan() {
                    p.voltage = f(p.voltage * ph.cos(), p.voltage * ph.sin());
                }
                p
            })
            .collect();
        electrode_dirichlet(mesh, &patches)
    };
    let mut bx = part(&|re, _| re);
    let mut by = part(&|_, im| -im);
    for i in 0..mesh.n_p2() {
        if bx.fixed[i] && bx.value[i].is_nan() {
            let v = phi_d(mesh.p2_point(i));
            bx.value[i] = v.re;
            by.value[i] = -v.im;
        }
    }
    (bx, by)
}

/// Refuses a liquid that is not a passive medium (real part > 0, imaginary part <= 0, finite).
pub fn check_liquid(eps_c: Complex) -> Result<(), FieldError> {
    if !(eps_c.re > 0.0 && eps_c.im <= 0.0 && eps_c.re.is_finite() && eps_c.im.is_finite()) {
        return Err(FieldError::Input(format!(
            "liquid complex permittivity {} {:+} j: needs a real part > 0 and an imaginary part <= 0",
            eps_c.re, eps_c.im
        )));
    }
    Ok(())
}

/// The electrodes of `sc` as phasors (their extents as the potential takes them), refused
/// where there is none.
pub fn scenario_ac_electrodes(sc: &Scenario) -> Result<Vec<AcElectrode>, FieldError> {
    if sc.electrodes.is_empty() {
        return Err(FieldError::Input(
            "electrodes: none given: the potential problem needs at least one [[electrodes]] entry"
                .into(),
        ));
    }
    Ok(sc
        .electrodes
        .iter()
        .map(|e| AcElectrode {
            patch: ElectrodePatch {
                wall: e.wall,
                extent: super::effective_extent(sc, e),
                voltage: e.voltage,
            },
            phase_deg: e.phase_deg,
        })
        .collect())
}

/// The conjugate block system on the nodes of a mesh (module documentation): K' and K'' with
/// the Dirichlet nodes eliminated (K'' empty on the fixed rows), the right-hand side [f; g],
/// and which nodes are fixed.
pub struct AcSystem {
    /// K', eliminated.
    pub kr: Csr,
    /// K'', eliminated, its fixed rows zero.
    pub ks: Csr,
    /// [f; g]: twice the nodes.
    pub b: Vec<f64>,
    /// The Dirichlet nodes.
    pub fixed: Vec<bool>,
}

impl AcSystem {
    /// K' + K'' (the preconditioner's matrix, symmetric positive definite).
    pub fn sum(&self) -> Csr {
        let mut sum = self.kr.clone();
        sum.vals
            .par_iter_mut()
            .zip(self.ks.vals.par_iter())
            .for_each(|(a, b)| *a += b);
        sum
    }

    /// The rows `rows` of K' + K'' written into `vals` (the values of a matrix of their
    /// pattern), after a move changed them.
    pub fn sum_rows(&self, rows: &[usize], vals: &mut [f64]) {
        let (kr, ks) = (&self.kr, &self.ks);
        for &i in rows {
            for pos in kr.row_ptr[i]..kr.row_ptr[i + 1] {
                vals[pos] = kr.vals[pos] + ks.vals[pos];
            }
        }
    }
}

/// The raw K' and K'' of a mesh with its lossy particles, before the Dirichlet elimination,
/// and what assembled them: kept by [`AcElectrostatics`] (and by a solver that holds a part
/// of a mesh, `depsim-mpi`) to re-assemble the rows a move of the particles changes.
pub struct AcAssembly {
    reference: CellReference,
    scatter: Scatter,
    pattern: P2Pattern,
    raw_r: Vec<f64>,
    raw_s: Vec<f64>,
    /// Cells touched by the particles (sorted) and their pair values of K' and K''.
    cut_cells: Vec<usize>,
    cut_vr: Vec<Vec<f64>>,
    cut_vs: Vec<Vec<f64>>,
    eps_c: Complex,
    /// The Dirichlet data of x = Re phi and of y = -Im phi.
    pub bc_x: Dirichlet,
    /// See `bc_x`.
    pub bc_y: Dirichlet,
}

impl AcAssembly {
    /// Pattern, cut cells, the gather assembly of K' and K'' on `mesh` with the liquid
    /// `eps_c` and the particles `spheres`, and the system with the Dirichlet data `bx`, `by`
    /// (of x and y) eliminated; the seconds of the pattern, the assembly and the elimination
    /// into `setup`.
    pub fn new(
        mesh: &Mesh,
        eps_c: Complex,
        bx: Dirichlet,
        by: Dirichlet,
        spheres: &[LossySphere],
        options: &PotentialOptions,
        setup: &mut SetupTimes,
    ) -> (AcAssembly, AcSystem) {
        let t = Instant::now();
        let reference = CellReference::new();
        let scatter = Scatter::new(&reference);
        let pattern = P2Pattern::new(mesh, &reference);
        setup.pattern = t.elapsed().as_secs_f64();

        let t = Instant::now();
        let (cut_cells, vr, vs) = lossy_cut_cell_values(
            mesh,
            &reference,
            eps_c,
            spheres,
            options.cut_depth,
            options.laminate,
        );
        let nnz = pattern.matrix.nnz();
        let (mut raw_r, mut raw_s) = (vec![0.0; nnz], vec![0.0; nnz]);
        assembly::assemble_rows(
            mesh,
            &pattern,
            &scatter,
            &reference,
            &mut raw_r,
            None,
            |c| contribution(mesh, &cut_cells, &vr, eps_c.re, c),
        );
        assembly::assemble_rows(
            mesh,
            &pattern,
            &scatter,
            &reference,
            &mut raw_s,
            None,
            |c| contribution(mesh, &cut_cells, &vs, -eps_c.im, c),
        );
        setup.assembly = t.elapsed().as_secs_f64();

        let t = Instant::now();
        let n = mesh.n_p2();
        let zero = vec![0.0; n];
        let a = &pattern.matrix;
        let mut kr = a.clone();
        let mut ks = a.clone();
        let (mut brx, mut bry, mut bsx, mut bsy) =
            (vec![0.0; n], vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        assembly::eliminate_dirichlet(a, &raw_r, &zero, &bx, &mut kr.vals, &mut brx);
        assembly::eliminate_dirichlet(a, &raw_r, &zero, &by, &mut kr.vals, &mut bry);
        assembly::eliminate_dirichlet(a, &raw_s, &zero, &bx, &mut ks.vals, &mut bsx);
        assembly::eliminate_dirichlet(a, &raw_s, &zero, &by, &mut ks.vals, &mut bsy);
        let fixed = bx.fixed.clone();
        for i in 0..n {
            if fixed[i] {
                for pos in a.row_ptr[i]..a.row_ptr[i + 1] {
                    ks.vals[pos] = 0.0;
                }
            }
        }
        // Free rows: f = -K' x_d + K'' y_d, g = -K'' x_d - K' y_d; fixed rows: K'_ii x = K'_ii x_d,
        // K'_ii y = K'_ii y_d.
        let mut b = vec![0.0; 2 * n];
        for i in 0..n {
            if fixed[i] {
                b[i] = brx[i];
                b[n + i] = bry[i];
            } else {
                b[i] = brx[i] - bsy[i];
                b[n + i] = bsx[i] + bry[i];
            }
        }
        setup.dirichlet = t.elapsed().as_secs_f64();
        let asm = AcAssembly {
            reference,
            scatter,
            pattern,
            raw_r,
            raw_s,
            cut_cells,
            cut_vr: vr,
            cut_vs: vs,
            eps_c,
            bc_x: bx,
            bc_y: by,
        };
        (asm, AcSystem { kr, ks, b, fixed })
    }

    /// The particles moved to `spheres` (the same media): the rows of K' and K'' of every
    /// node of the cells the previous or the new spheres touch gathered again and
    /// re-eliminated into `sys`, with their right-hand sides. Returns those rows (sorted).
    pub fn move_particles(
        &mut self,
        mesh: &Mesh,
        spheres: &[LossySphere],
        options: &PotentialOptions,
        sys: &mut AcSystem,
    ) -> Vec<usize> {
        let eps_c = self.eps_c;
        let (new_cells, vr, vs) = lossy_cut_cell_values(
            mesh,
            &self.reference,
            eps_c,
            spheres,
            options.cut_depth,
            options.laminate,
        );
        let rows = super::rows_of_cells(mesh, &self.cut_cells, &new_cells);
        self.cut_cells = new_cells;
        self.cut_vr = vr;
        self.cut_vs = vs;
        let cc = &self.cut_cells;
        let (pattern, scatter, reference) = (&self.pattern, &self.scatter, &self.reference);
        let (vr, vs) = (&self.cut_vr, &self.cut_vs);
        assembly::assemble_rows(
            mesh,
            pattern,
            scatter,
            reference,
            &mut self.raw_r,
            Some(&rows),
            |c| contribution(mesh, cc, vr, eps_c.re, c),
        );
        assembly::assemble_rows(
            mesh,
            pattern,
            scatter,
            reference,
            &mut self.raw_s,
            Some(&rows),
            |c| contribution(mesh, cc, vs, -eps_c.im, c),
        );
        let a = &self.pattern.matrix;
        let n = a.nrows;
        let (bx, by) = (&self.bc_x, &self.bc_y);
        for &i in &rows {
            let (s, e) = (a.row_ptr[i], a.row_ptr[i + 1]);
            let brx =
                assembly::eliminate_row(a, &self.raw_r, 0.0, bx, i, &mut sys.kr.vals[s..e], s);
            let bry = assembly::eliminated_rhs(a, &self.raw_r, 0.0, by, i);
            if sys.fixed[i] {
                sys.ks.vals[s..e].iter_mut().for_each(|v| *v = 0.0);
                sys.b[i] = brx;
                sys.b[n + i] = bry;
            } else {
                let bsx =
                    assembly::eliminate_row(a, &self.raw_s, 0.0, bx, i, &mut sys.ks.vals[s..e], s);
                let bsy = assembly::eliminated_rhs(a, &self.raw_s, 0.0, by, i);
                sys.b[i] = brx - bsy;
                sys.b[n + i] = bsx + bry;
            }
        }
        rows
    }

    /// The potential's real and imaginary part with the electrodes' values at the fixed
    /// nodes and zero elsewhere (where a cold solve starts).
    pub fn electrode_potential(&self) -> (Vec<f64>, Vec<f64>) {
        let (bx, by) = (&self.bc_x, &self.bc_y);
        let part = |b: &Dirichlet, s: f64| -> Vec<f64> {
            (0..b.fixed.len())
                .map(|i| if b.fixed[i] { s * b.value[i] } else { 0.0 })
                .collect()
        };
        (part(bx, 1.0), part(by, -1.0))
    }

    /// Whether cell `ci` is touched by a particle.
    pub fn touches(&self, ci: usize) -> bool {
        self.cut_cells.binary_search(&ci).is_ok()
    }
}

/// The block matrix `[K', -K''; K'', K']` of the conjugate system on `[x; y]`; K' and K'' share
/// one pattern, and each row is the two matrices' row products (the same bits as two separate
/// products added).
struct BlockOp<'a> {
    kr: &'a Csr,
    ks: &'a Csr,
}

impl LinOp for BlockOp<'_> {
    fn nrows(&self) -> usize {
        2 * self.kr.nrows
    }
    fn apply(&self, x: &[f64], y: &mut [f64]) {
        let n = self.kr.nrows;
        let (xr, xi) = x.split_at(n);
        let (yr, yi) = y.split_at_mut(n);
        let (kr, ks) = (self.kr, self.ks);
        // One sweep over the shared pattern reads each column index and both values once
        // (20 bytes a non-zero against 48 for four separate row products: the product is
        // bound by memory). Rows in parallel chunks.
        let chunk = 4096;
        yr.par_chunks_mut(chunk)
            .zip(yi.par_chunks_mut(chunk))
            .enumerate()
            .for_each(|(c, (yr, yi))| {
                for (k, (a, b)) in yr.iter_mut().zip(yi.iter_mut()).enumerate() {
                    (*a, *b) = block_row(kr, ks, c * chunk + k, xr, xi);
                }
            });
    }
}

/// Row `i` of `[K', -K''; K'', K'] [xr; xi]`: (K' xr - K'' xi, K'' xr + K' xi), the two
/// matrices sharing one pattern.
#[inline]
pub fn block_row(kr: &Csr, ks: &Csr, i: usize, xr: &[f64], xi: &[f64]) -> (f64, f64) {
    let (s, e) = (kr.row_ptr[i], kr.row_ptr[i + 1]);
    let (cols, vr, vs) = (&kr.col_idx[s..e], &kr.vals[s..e], &ks.vals[s..e]);
    // Four independent sums (the adds' latency bounds the loop otherwise).
    let (mut rr, mut si, mut ri, mut sr) = (0.0, 0.0, 0.0, 0.0);
    for ((&c, &a), &b) in cols.iter().zip(vr).zip(vs) {
        let (p, q) = (xr[c as usize], xi[c as usize]);
        rr += a * p;
        si += b * q;
        ri += a * q;
        sr += b * p;
    }
    (rr - si, sr + ri)
}

/// The preconditioner of the block system (module documentation), with its work vectors.
struct Presb<'a> {
    kr: &'a Csr,
    ks: &'a Csr,
    /// Multigrid of K' + K''.
    mg: &'a mut Multigrid,
    vcycles: usize,
    kind: BlockPreconditioner,
    scratch: [Vec<f64>; 5],
}

/// C r: `vcycles` V-cycles of K' + K'' (as a stationary iteration from zero); `w`, `t`, `res`:
/// work.
#[allow(clippy::too_many_arguments)]
fn inner(
    kr: &Csr,
    ks: &Csr,
    mg: &mut Multigrid,
    vcycles: usize,
    r: &[f64],
    z: &mut [f64],
    w: &mut [f64],
    t: &mut [f64],
    res: &mut [f64],
) {
    mg.apply(r, z);
    for _ in 1..vcycles {
        // z += V(r - (K' + K'') z)
        kr.matvec(z, t);
        map_mut(res, |i, v| *v = r[i] - t[i]);
        ks.matvec(z, t);
        map_mut(res, |i, v| *v -= t[i]);
        mg.apply(res, w);
        map_mut(z, |i, v| *v += w[i]);
    }
}

impl Preconditioner for Presb<'_> {
    /// PRESB: [f; g] -> h = C(f + g), y = C(g - K'' h), x = h - y; the block diagonal:
    /// [f; g] -> [C f; C g].
    fn apply(&mut self, r: &[f64], z: &mut [f64]) {
        let n = self.kr.nrows;
        let (f, g) = r.split_at(n);
        let (kr, ks, vc) = (self.kr, self.ks, self.vcycles);
        let mg = &mut *self.mg;
        let [s, h, w, t, res] = &mut self.scratch;
        let (zr, zi) = z.split_at_mut(n);
        if self.kind == BlockPreconditioner::BlockDiagonal {
            inner(kr, ks, mg, vc, f, zr, w, t, res);
            inner(kr, ks, mg, vc, g, zi, w, t, res);
            return;
        }
        map_mut(s, |i, v| *v = f[i] + g[i]);
        inner(kr, ks, mg, vc, s, h, w, t, res);
        ks.matvec(h, t);
        map_mut(s, |i, v| *v = g[i] - t[i]);
        inner(kr, ks, mg, vc, s, zi, w, t, res);
        map_mut(zr, |i, v| *v = h[i] - zi[i]);
    }
}

impl AcElectrostatics {
    /// Set up with electrode phasors `V e^{j phase}`; an electrode whose voltage is NaN takes
    /// its nodal values from `phi_d(x)` (verification with exact complex boundary data).
    pub fn new_with_dirichlet(
        mesh: Mesh,
        eps_c: Complex,
        electrodes: &[AcElectrode],
        phi_d: &dyn Fn([f64; 3]) -> Complex,
        spheres: &[LossySphere],
        options: PotentialOptions,
    ) -> Result<Self, FieldError> {
        check_liquid(eps_c)?;
        check_spheres(spheres)?;
        let mut setup = SetupTimes::default();
        let t = Instant::now();
        let (bx, by) = phasor_dirichlet(&mesh, electrodes, phi_d);
        if bx.count() == 0 {
            return Err(FieldError::Input(
                "electrodes: no mesh node lies on any electrode".into(),
            ));
        }
        let dirichlet = t.elapsed().as_secs_f64();
        let (asm, sys) = AcAssembly::new(&mesh, eps_c, bx, by, spheres, &options, &mut setup);
        setup.dirichlet += dirichlet;

        let t = Instant::now();
        let mg = build_multigrid(&mesh, sys.sum(), &asm.bc_x, &options.multigrid)?;
        setup.multigrid = t.elapsed().as_secs_f64();
        let (phi_re, phi_im) = asm.electrode_potential();
        Ok(AcElectrostatics {
            mesh,
            options,
            gmres: GmresParams::default(),
            eps_c,
            spheres: spheres.to_vec(),
            sys,
            mg,
            phi_re,
            phi_im,
            setup,
            asm,
            solved: false,
            moved: Vec::new(),
            local: Vec::new(),
            last_local: (0, 0),
            work: None,
        })
    }

    /// As [`AcElectrostatics::new_with_dirichlet`] with the electrodes' own phasors.
    pub fn new(
        mesh: Mesh,
        eps_c: Complex,
        electrodes: &[AcElectrode],
        spheres: &[LossySphere],
        options: PotentialOptions,
    ) -> Result<Self, FieldError> {
        Self::new_with_dirichlet(
            mesh,
            eps_c,
            electrodes,
            &|_| Complex::new(f64::NAN, f64::NAN),
            spheres,
            options,
        )
    }

    /// Set up for a scenario: the liquid's and every particle's complex permittivity at the
    /// scenario frequency (shelled particles as their equivalent homogeneous sphere).
    pub fn for_scenario(sc: &Scenario, options: PotentialOptions) -> Result<Self, FieldError> {
        let t = Instant::now();
        let f = sc.field.frequency;
        check_frequency(f)?;
        let mesh = super::scenario_mesh(sc)?;
        let electrodes = scenario_ac_electrodes(sc)?;
        let eps_c = relative_complex(sc.fluid.permittivity, sc.fluid.conductivity, f);
        let spheres = scenario_lossy_spheres(sc, &centers_of(sc));
        let tm = t.elapsed().as_secs_f64();
        let mut s = Self::new(mesh, eps_c, &electrodes, &spheres, options)?;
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

    /// Move the particles (new positions, the same media): the rows of K' and K'' of every
    /// node of the cells the previous or the new spheres touch are gathered again and
    /// re-eliminated, with the right-hand side and the fine level of the multigrid of
    /// K' + K'' (its coarse levels only if `rebuild_coarse_on_update`), as
    /// [`super::Electrostatics::set_particles`] does for the real potential; the boxes of
    /// the local correction queued. Returns seconds spent.
    pub fn set_particles(&mut self, spheres: &[LossySphere]) -> Result<f64, FieldError> {
        let t = Instant::now();
        check_spheres(spheres)?;
        let rows = self
            .asm
            .move_particles(&self.mesh, spheres, &self.options, &mut self.sys);
        let (_, _, sum) = self.mg.fine_parts_mut();
        self.sys.sum_rows(&rows, sum);
        if let Some(margin) = self.options.local_margin {
            let old: Vec<Sphere> = self.spheres.iter().map(|s| s.geometry()).collect();
            let new: Vec<Sphere> = spheres.iter().map(|s| s.geometry()).collect();
            super::local::queue_moves(&self.mesh, &old, &new, margin, &mut self.moved);
        }
        self.spheres = spheres.to_vec();
        super::fine_rows_changed(&mut self.mg, &rows)?;
        super::refresh_coarse(&mut self.mg, self.options.rebuild_coarse_on_update)?;
        Ok(t.elapsed().as_secs_f64())
    }

    /// As [`AcElectrostatics::set_particles`], with no local correction queued: for a
    /// potential that comes with the particles already there (a checkpoint's, given next by
    /// [`AcElectrostatics::set_potential`]).
    pub fn place_particles(&mut self, spheres: &[LossySphere]) -> Result<f64, FieldError> {
        let seconds = self.set_particles(spheres)?;
        self.moved.clear();
        Ok(seconds)
    }

    /// Replaces the potential by a checkpointed one (real and imaginary parts) as if it had
    /// been solved here: the next `solve(true)` starts from it.
    pub fn set_potential(&mut self, re: &[f64], im: &[f64]) {
        assert!(
            re.len() == self.phi_re.len() && im.len() == self.phi_im.len(),
            "set_potential: one value per P2 node"
        );
        self.phi_re.copy_from_slice(re);
        self.phi_im.copy_from_slice(im);
        self.solved = true;
    }

    /// Nodes and local CG iterations of the last warm solve's local corrections.
    pub fn last_local(&self) -> (usize, usize) {
        self.last_local
    }

    /// Local corrections around the particles that moved (none after a cold start):
    /// [`super::local::AcLocalCorrector`] on each box, in the order of
    /// [`super::local::correct_boxes`].
    fn correct_locally(&mut self) {
        self.last_local = (0, 0);
        let m = self.moved.len();
        if self.local.len() < m {
            self.local.resize_with(m, Default::default);
        }
        let (mesh, sum, kr, ks, b) = (
            &self.mesh,
            self.mg.fine(),
            &self.sys.kr,
            &self.sys.ks,
            &self.sys.b,
        );
        let mut state = (
            std::mem::take(&mut self.phi_re),
            std::mem::take(&mut self.phi_im),
        );
        super::local::correct_boxes(
            mesh,
            &self.moved,
            &mut self.local[..m],
            &mut state,
            |lc, (re, im), bx| lc.solve_box(mesh, sum, kr, ks, b, re, im, bx),
            |lc, (re, im), bx| lc.apply(mesh, re, im, bx),
        );
        (self.phi_re, self.phi_im) = state;
        for lc in &self.local[..m] {
            self.last_local.0 += lc.info.nodes;
            self.last_local.1 += lc.info.iterations;
        }
        self.moved.clear();
    }

    /// Solve to `options.rtol` relative to the free rows' right-hand side (`warm_rtol` for a
    /// warm start where set), by restarted GMRES ([`gmres::gmres`]) with PRESB right
    /// preconditioning. `warm`: start from the current potential (after the local
    /// corrections around the particles moved since the last solve), else from zero.
    pub fn solve(&mut self, warm: bool) -> Result<CgInfo, FieldError> {
        let warm = warm && self.solved;
        if warm {
            self.correct_locally();
        } else {
            self.moved.clear();
        }
        let n = self.sys.kr.nrows;
        let (ws, x, scratch) = self.work.get_or_insert_with(|| {
            (
                gmres::GmresWorkspace::new(2 * n, self.gmres.restart),
                vec![0.0; 2 * n],
                std::array::from_fn(|_| vec![0.0; n]),
            )
        });
        for i in 0..n {
            let keep = warm || self.sys.fixed[i];
            x[i] = if keep { self.phi_re[i] } else { 0.0 };
            x[n + i] = if keep { -self.phi_im[i] } else { 0.0 };
        }
        let bnorm = (0..n)
            .filter(|&i| !self.sys.fixed[i])
            .map(|i| self.sys.b[i] * self.sys.b[i] + self.sys.b[n + i] * self.sys.b[n + i])
            .sum::<f64>()
            .sqrt();
        let bnorm = if bnorm > 0.0 { bnorm } else { 1.0 };
        let rtol = match (warm, self.options.warm_rtol) {
            (true, Some(r)) => r,
            _ => self.options.rtol,
        };
        let params = gmres::GmresParams {
            tol: rtol * bnorm,
            max_iter: self.options.max_iter,
        };
        let op = BlockOp {
            kr: &self.sys.kr,
            ks: &self.sys.ks,
        };
        let mut pre = Presb {
            kr: &self.sys.kr,
            ks: &self.sys.ks,
            mg: &mut self.mg,
            vcycles: self.gmres.vcycles,
            kind: self.gmres.preconditioner,
            scratch: std::mem::take(scratch),
        };
        let res = gmres::gmres(&op, &mut pre, &self.sys.b, x, &params, ws);
        *scratch = pre.scratch;
        let info = res.map_err(|e| FieldError::Solve {
            phase: "GMRES (complex potential)",
            error: match e {
                GmresError::NoConvergence {
                    iterations,
                    residual,
                } => format!(
                    "no convergence in {iterations} iterations (relative residual {:.3e})",
                    residual / bnorm
                ),
                GmresError::NotFinite { iteration } => {
                    format!("non-finite value at iteration {iteration}")
                }
                e @ GmresError::Indefinite { .. } => e.to_string(),
            },
        })?;
        for i in 0..n {
            self.phi_re[i] = x[i];
            self.phi_im[i] = -x[n + i];
        }
        self.solved = true;
        Ok(CgInfo {
            iterations: info.iterations,
            residual: info.residual / bnorm,
            initial_residual: info.initial_residual / bnorm,
        })
    }

    /// The potential alone, nothing recovered (`e`, `e_im`, `grad_e2`, `twist` empty): for
    /// the shell Maxwell-stress force, which reads the element gradients of both parts.
    pub fn potential_only(&self) -> FieldSolution {
        FieldSolution {
            mesh: self.mesh.clone(),
            phi: self.phi_re.clone(),
            e: vec![],
            grad_e2: vec![],
            phi_im: self.phi_im.clone(),
            e_im: vec![],
            twist: vec![],
        }
    }

    /// The recovered complex field of the current potential.
    pub fn field(&self) -> FieldSolution {
        let geo: Vec<Sphere> = self.spheres.iter().map(|s| s.geometry()).collect();
        FieldSolution::recover_complex(&self.mesh, &self.phi_re, &self.phi_im, &geo)
    }

    /// Mean relative permittivity (real part) of every tetrahedron (cell-major, six per cell).
    pub fn tet_eps(&self) -> Vec<f64> {
        let mesh = &self.mesh;
        let geo: Vec<Sphere> = self.spheres.iter().map(|s| s.geometry()).collect();
        (0..mesh.n_cells())
            .into_par_iter()
            .flat_map_iter(|ci| {
                let c = mesh.cell_coords(ci);
                let (o, h, r) = (
                    mesh.cell_origin(c),
                    mesh.cell_widths(c),
                    Mesh::reflection(c),
                );
                let touched = self.asm.touches(ci);
                let geo = &geo;
                (0..6).map(move |t| {
                    if !touched {
                        return self.eps_c.re;
                    }
                    let g = fem::tet_geom(h, r, t);
                    let mut x = [[0.0; 3]; 4];
                    for v in 0..4 {
                        for k in 0..3 {
                            x[v][k] = o[k] + g.corners[v][k] * h[k];
                        }
                    }
                    fem::tet_mean_eps(&x, g.volume, self.eps_c.re, geo, self.options.cut_depth)
                })
            })
            .collect()
    }
}

/// `curl(Re E x Im E)` at the nodes, recovered like grad|E|^2: for curl- and divergence-free
/// R, I (the particle-free field in the liquid) it is `I_j grad R_j - R_j grad I_j`, at node l
/// `sum_a (I_l . R_a - R_l . I_a) grad phi_a`, volume-averaged.
pub(super) fn twist(
    mesh: &Mesh,
    sides: &Sides,
    e_re: &[[f64; 3]],
    e_im: &[[f64; 3]],
) -> Vec<[f64; 3]> {
    let db = super::dbary_at_nodes();
    nodal_average(mesh, sides, |g, nodes, l| {
        let (rl, il) = (e_re[nodes[l]], e_im[nodes[l]]);
        super::grad_at(&db, g, l, |a| {
            let (ra, ia) = (e_re[nodes[a]], e_im[nodes[a]]);
            (il[0] * ra[0] + il[1] * ra[1] + il[2] * ra[2])
                - (rl[0] * ia[0] + rl[1] * ia[1] + rl[2] * ia[2])
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The electrorotation cage (scenarios/electrorotation.toml) on 16x8x16 cells.
    fn cage() -> Scenario {
        let mut sc =
            Scenario::from_toml_str(include_str!("../../../../scenarios/electrorotation.toml"))
                .unwrap();
        sc.domain.cells = [16, 8, 16];
        sc.particles[0].center = [0.45e-3, 0.25e-3, 0.55e-3];
        sc
    }

    /// The two real problems of `particle_free_parts`, solved by the real solver, are the
    /// complex solver's particle-free potential, both parts at every node (the cage's four
    /// phases and its conducting liquid), within the solvers' tolerance.
    #[test]
    fn the_real_parts_are_the_particle_free_complex_potential() {
        let mut sc = cage();
        sc.particles.clear();
        let opts = PotentialOptions {
            rtol: 1e-12,
            max_iter: 2000,
            ..PotentialOptions::default()
        };
        let mut ac = AcElectrostatics::for_scenario(&sc, opts.clone()).unwrap();
        ac.solve(false).unwrap();
        let scale = (0..ac.phi_re.len())
            .map(|i| ac.phi_re[i].hypot(ac.phi_im[i]))
            .fold(0.0, f64::max);
        let [re, im] = particle_free_parts(&sc);
        for (part, want) in [(re, &ac.phi_re), (im, &ac.phi_im)] {
            assert!(!needs_complex(&part));
            let mut es = super::super::Electrostatics::for_scenario(&part, opts.clone()).unwrap();
            es.solve(false).unwrap();
            let diff = (0..want.len())
                .map(|i| (es.phi[i] - want[i]).abs())
                .fold(0.0, f64::max);
            let size = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            eprintln!("part within {:.2e} of max |phi| {scale:.3e}", diff / scale);
            assert!(size > 0.1 * scale, "a part of size {size:e}");
            assert!(diff < 1e-9 * scale, "{diff:e} of {scale:e}");
        }
    }

    /// A particle moved by a tenth of a cell: the warm re-solve (local correction, then GMRES
    /// from the last potential) gives the cold solve of a solver set up afresh at the new
    /// position, to the solver tolerance, in fewer iterations; the local correction lowers the
    /// residual GMRES starts from; the re-assembled rows equal the fresh assembly's.
    #[test]
    fn a_moved_particle_re_solved_warm_is_the_fresh_cold_solve() {
        let sc = cage();
        let opts = PotentialOptions {
            rtol: 1e-10,
            ..PotentialOptions::default()
        };
        let mut moved = sc.clone();
        moved.particles[0].center[0] += 0.1 * 1e-3 / 16.0;
        let mut fresh = AcElectrostatics::for_scenario(&moved, opts.clone()).unwrap();
        let cold = fresh.solve(false).unwrap();
        let centers: Vec<[f64; 3]> = moved.particles.iter().map(|p| p.center).collect();
        let mut starts = vec![];
        for margin in [None, Some(1)] {
            let mut es = AcElectrostatics::for_scenario(
                &sc,
                PotentialOptions {
                    local_margin: margin,
                    ..opts.clone()
                },
            )
            .unwrap();
            es.solve(false).unwrap();
            es.set_particles(&scenario_lossy_spheres(&moved, &centers))
                .unwrap();
            assert_eq!(es.sys.kr.vals, fresh.sys.kr.vals, "K' re-assembled");
            assert_eq!(es.sys.ks.vals, fresh.sys.ks.vals, "K'' re-assembled");
            assert_eq!(es.sys.b, fresh.sys.b);
            let warm = es.solve(true).unwrap();
            assert!(
                warm.iterations < cold.iterations,
                "warm {} against cold {}",
                warm.iterations,
                cold.iterations
            );
            let scale = fresh.phi_re.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            let diff = (0..es.phi_re.len())
                .map(|i| {
                    (es.phi_re[i] - fresh.phi_re[i])
                        .abs()
                        .max((es.phi_im[i] - fresh.phi_im[i]).abs())
                })
                .fold(0.0, f64::max);
            assert!(diff < 1e-7 * scale, "{margin:?}: {diff:e} of {scale:e}");
            if margin.is_some() {
                assert!(es.last_local().1 > 0, "no local iterations");
            }
            eprintln!(
                "{margin:?}: warm {} cold {} iterations",
                warm.iterations, cold.iterations
            );
            starts.push(warm.initial_residual);
        }
        eprintln!("initial residuals without / with the local correction {starts:?}");
        // The local correction removes most of the move's residual.
        assert!(starts[1] < 0.3 * starts[0], "{starts:?}");
    }
}
