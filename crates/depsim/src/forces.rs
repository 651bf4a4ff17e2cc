//! The electric force and torque on every particle, two ways (docs/MODEL.md section 1):
//!
//! 1. Point dipole (PD): the dielectrophoretic force (paper eq. 9) from the particle-free
//!    field at the centre, plus the dipole-dipole pair force (eq. 11, sign corrected).
//! 2. Maxwell stress tensor (MST): sigma = eps0 eps_c (E E - |E|^2 I / 2) (eq. 15) integrated
//!    over a sphere concentric with the particle, in the liquid (eqs. 16-17), with E from the
//!    field computed with every particle present.
//!
//! Entry point: [`ElectricForces::new`] (the surface rule, built once) ->
//! [`ElectricForces::compute`] (one [`ParticleForces`] per particle). The pieces
//! ([`dep_force`], [`dipole_pair_force`], [`mst_on_sphere`]) are public for checks and for
//! the AC/shell module, which supplies its own beta.
//!
//! SI units: forces in N, torques in N m, E in V/m; permittivities are relative and eps0
//! enters here only.

pub mod patch;
pub mod shell;

use crate::electrostatics::{FieldSolution, PointField};
use crate::fem::{self, Sphere};
use crate::linalg::vec3::{add, cross, dot, norm, scale, sub};
use crate::mesh::Mesh;
use crate::neighbours::{SphereTree, PAIR_THETA};
use std::f64::consts::PI;

/// Vacuum permittivity [F/m] (CODATA 2018), the one of [`crate::dielectric`].
pub use crate::dielectric::EPS0;

/// Error from a force evaluation (bad input, a surface leaving the box).
#[derive(Debug, Clone)]
pub struct ForceError(pub String);

impl std::fmt::Display for ForceError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "electric force: {}", self.0)
    }
}

impl std::error::Error for ForceError {}

/// The DC (real-permittivity) Clausius-Mossotti factor (eps_p - eps_c) / (eps_p + 2 eps_c),
/// eq. 10 without conductivities. Between -1/2 and 1 for positive permittivities.
pub fn clausius_mossotti_dc(eps_p: f64, eps_c: f64) -> f64 {
    (eps_p - eps_c) / (eps_p + 2.0 * eps_c)
}

/// A particle as the force module sees it: centre \[m\], radius \[m\] and its Clausius-Mossotti
/// factor K = beta + j beta_im (from [`clausius_mossotti_dc`] at DC, beta_im = 0; AC and
/// shelled particles supply theirs, [`ForceParticle::of_particle`]).
#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct ForceParticle {
    /// Centre \[m\].
    pub center: [f64; 3],
    /// Radius \[m\].
    pub radius: f64,
    /// Re K.
    pub beta: f64,
    /// Im K (0 for real fields and media).
    pub beta_im: f64,
}

impl ForceParticle {
    /// A homogeneous dielectric sphere in a liquid of relative permittivity `eps_c` (DC).
    pub fn dc(s: &Sphere, eps_c: f64) -> Self {
        ForceParticle {
            center: s.center,
            radius: s.radius,
            beta: clausius_mossotti_dc(s.eps, eps_c),
            beta_im: 0.0,
        }
    }

    /// A sphere of complex Clausius-Mossotti factor `k`.
    pub fn with_cm(center: [f64; 3], radius: f64, k: crate::dielectric::Complex) -> Self {
        ForceParticle {
            center,
            radius,
            beta: k.re,
            beta_im: k.im,
        }
    }

    /// A scenario particle (shells included) at the scenario frequency:
    /// K = [`crate::dielectric::cm_factor`].
    pub fn of_particle(p: &crate::scenario::Particle, sc: &crate::scenario::Scenario) -> Self {
        let k = crate::dielectric::cm_factor(
            &crate::dielectric::ShelledSphere::of_particle(p),
            crate::dielectric::Medium::of_fluid(&sc.fluid),
            sc.field.frequency,
        );
        Self::with_cm(p.center, p.radius, k)
    }
}

/// Dielectrophoretic force of a point dipole, F = 2 pi eps0 eps_c a^3 beta grad|E|^2 (eq. 9),
/// with grad|E|^2 [V^2/m^3] of the particle-free field at the centre.
pub fn dep_force(eps_c: f64, radius: f64, beta: f64, grad_e2: [f64; 3]) -> [f64; 3] {
    scale(2.0 * PI * EPS0 * eps_c * radius.powi(3) * beta, grad_e2)
}

/// Induced dipole moment p = 4 pi eps0 eps_c beta a^3 E [C m] of a sphere in the local
/// particle-free field E.
pub fn dipole_moment(eps_c: f64, radius: f64, beta: f64, e: [f64; 3]) -> [f64; 3] {
    scale(4.0 * PI * EPS0 * eps_c * beta * radius.powi(3), e)
}

/// Force on dipole `p_j` at `x_j` due to dipole `p_i` at `x_i` in a liquid of relative
/// permittivity `eps_c`:
/// F = 3 / (4 pi eps0 eps_c r^4) [(p_i.p_j) r^ + (p_i.r^) p_j + (p_j.r^) p_i - 5 (p_i.r^)(p_j.r^) r^],
/// r^ the unit vector from i to j; the force on i is minus this one.
///
/// Why not eq. 11 as printed: with r_ij from i to j it is this expression with the opposite
/// sign read as the force on i, so two equal spheres in line with the field would repel
/// (docs/MODEL.md section 1). Here in line gives -2 * 12 pi eps0 eps_c beta^2 a^6 E^2 / r^4 along r^
/// (attraction) and side by side +12 pi eps0 eps_c beta^2 a^6 E^2 / r^4 (repulsion), the PD
/// columns of docs/MODEL.md section 5.
pub fn dipole_pair_force(
    eps_c: f64,
    p_i: [f64; 3],
    x_i: [f64; 3],
    p_j: [f64; 3],
    x_j: [f64; 3],
) -> [f64; 3] {
    let d = sub(x_j, x_i);
    let r = norm(d);
    let n = scale(1.0 / r, d);
    let (pi_n, pj_n) = (dot(p_i, n), dot(p_j, n));
    let c = 3.0 / (4.0 * PI * EPS0 * eps_c * r.powi(4));
    let mut f = [0.0; 3];
    for k in 0..3 {
        f[k] =
            c * (dot(p_i, p_j) * n[k] + pi_n * p_j[k] + pj_n * p_i[k] - 5.0 * pi_n * pj_n * n[k]);
    }
    f
}

/// A quadrature rule on the unit sphere: directions and weights (summing to 4 pi).
#[derive(Clone, Debug)]
pub struct SphereRule {
    /// Unit directions of the points.
    pub directions: Vec<[f64; 3]>,
    /// Weights of the points (summing to 4 pi).
    pub weights: Vec<f64>,
}

impl SphereRule {
    /// Product rule: `n` Gauss-Legendre points in cos(theta) times `2n` equally spaced
    /// angles in phi (the trapezoid rule, exact for trigonometric polynomials of degree
    /// below 2n). Exact for every spherical harmonic of degree <= 2n - 1.
    ///
    /// Why this rule rather than Lebedev: it is exact to a known degree for any `n`, is
    /// generated in a few lines (no tables to transcribe) and its error on the piecewise
    /// polynomial stress of a P2 field is governed by the element kinks, not by the degree,
    /// where Lebedev's ~1.5x fewer points per degree buys nothing (measured: the force changes
    /// by far less than its discretisation error between n = 8 and n = 16).
    pub fn gauss_product(n: usize) -> Result<Self, ForceError> {
        if !(2..=128).contains(&n) {
            return Err(ForceError(format!(
                "sphere rule: {n} Gauss points in cos(theta): allowed 2..=128"
            )));
        }
        let gl = fem::gauss_legendre_01(n);
        let m = 2 * n;
        let mut directions = Vec::with_capacity(n * m);
        let mut weights = Vec::with_capacity(n * m);
        for &(t, w) in &gl {
            let ct = 2.0 * t - 1.0;
            let st = (1.0 - ct * ct).max(0.0).sqrt();
            for j in 0..m {
                // Half-step offset: no point lies on the mirror planes of the mesh by design.
                let ph = 2.0 * PI * (j as f64 + 0.5) / m as f64;
                directions.push([st * ph.cos(), st * ph.sin(), ct]);
                weights.push(2.0 * w * 2.0 * PI / m as f64);
            }
        }
        Ok(SphereRule {
            directions,
            weights,
        })
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.weights.len()
    }

    /// Whether the rule has no points.
    pub fn is_empty(&self) -> bool {
        self.weights.is_empty()
    }
}

/// Which discrete E the stress is built from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub enum FieldSample {
    /// The recovered continuous P2 field (nodal averages of the element gradients).
    Recovered,
    /// The raw element gradient -grad phi_h (discontinuous, not averaged across the particle
    /// interface, but one order less accurate).
    Raw,
}

/// How the Maxwell stress is integrated.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub enum MstMethod {
    /// The shell integral on a patch of cells refined around each particle the coarse cells
    /// do not resolve (fewer than 2.5 cells per radius and within 4 cells of an electrode
    /// edge, a wall or another particle, or within 0.9 cells), with local defect correction of
    /// the coarse potential ([`patch`]), and on the coarse cells for the others: the default, within 3 % of body-fitted references
    /// down to 0.3 radii from walls, electrode edges and other particles at 1.6 and 3.2 cells
    /// per radius. Computed by [`patch::PatchForces`] and passed in with
    /// [`ElectricForces::compute_patched`].
    Patch,
    /// The weighted volume integral over a shell, the particle-free stress subtracted
    /// ([`shell`]), on the mesh as it is.
    Shell,
    /// The surface integral on one sphere concentric with the particle (eqs. 16-17) of the
    /// recovered field, [`mst_on_sphere`].
    Surface,
}

/// Options of the MST integral. `rule_points`, `clearance_fraction` and `sample` are those of
/// the surface integral ([`MstMethod::Surface`]).
#[derive(Clone, Debug)]
pub struct MstOptions {
    /// How the stress is integrated.
    pub method: MstMethod,
    /// Where the shell lies ([`MstMethod::Shell`], and on the fine cells of [`MstMethod::Patch`]).
    pub shell: shell::ShellOptions,
    /// The refined patches ([`MstMethod::Patch`]).
    pub patch: patch::PatchOptions,
    /// Gauss-Legendre points in cos(theta) of the product rule ([`SphereRule::gauss_product`]).
    pub rule_points: usize,
    /// Integration radius R = a + `clearance_fraction` * c, with c the clearance of
    /// [`mst_radius`]; 1 puts the surface half-way to the nearest other surface.
    pub clearance_fraction: f64,
    /// Which discrete E the stress is built from.
    pub sample: FieldSample,
}

impl Default for MstOptions {
    fn default() -> Self {
        MstOptions {
            method: MstMethod::Patch,
            shell: shell::ShellOptions::default(),
            patch: patch::PatchOptions::default(),
            rule_points: 12,
            clearance_fraction: 1.0,
            sample: FieldSample::Recovered,
        }
    }
}

impl MstOptions {
    /// The defaults with the shell integral on the mesh as it is ([`MstMethod::Shell`]): what
    /// [`ElectricForces::compute`] evaluates on a given field (AC fields, the verification
    /// cases of the integral itself).
    pub fn shell() -> Self {
        MstOptions {
            method: MstMethod::Shell,
            ..Default::default()
        }
    }

    /// The defaults with the method a scenario's `[solver] mst` names, and the patches'
    /// solves to its `[solver] potential_rtol` if it gives one.
    pub fn for_scenario(sc: &crate::scenario::Scenario) -> Self {
        use crate::scenario::MstChoice;
        let mut o = MstOptions {
            method: match sc.solver.mst {
                MstChoice::Patch => MstMethod::Patch,
                MstChoice::Shell => MstMethod::Shell,
                MstChoice::Surface => MstMethod::Surface,
            },
            ..Default::default()
        };
        if let Some(r) = sc.solver.potential_rtol {
            o.patch.warm_rtol = r;
        }
        o
    }
}

/// The clearance c of particle `i`: the smallest of half the gap to the nearest other
/// particle surface, half the distance to the nearest wall, and the radius (beyond 2a the
/// surface gains nothing and the rule would sample the field more coarsely). One particle's,
/// looking at every other; [`mst_radii`] gives all of them from a [`SphereTree`].
pub fn clearance(particles: &[ForceParticle], i: usize, size: [f64; 3]) -> f64 {
    let p = &particles[i];
    let nearest = particles
        .iter()
        .enumerate()
        .filter(|&(j, _)| j != i)
        .map(|(_, q)| norm(sub(q.center, p.center)) - p.radius - q.radius)
        .fold(f64::INFINITY, f64::min);
    clearance_with_gap(p, size, nearest)
}

/// [`clearance`] of `p` with the gap to the nearest other surface known (infinite for none).
fn clearance_with_gap(p: &ForceParticle, size: [f64; 3], nearest: f64) -> f64 {
    let mut c = p.radius;
    for k in 0..3 {
        c = c.min(0.5 * (p.center[k] - p.radius));
        c = c.min(0.5 * (size[k] - p.center[k] - p.radius));
    }
    c.min(0.5 * nearest)
}

/// The tree of the particles' centres and radii.
fn tree_of(particles: &[ForceParticle]) -> SphereTree {
    let centers: Vec<[f64; 3]> = particles.iter().map(|p| p.center).collect();
    let radii: Vec<f64> = particles.iter().map(|p| p.radius).collect();
    SphereTree::new(&centers, &radii)
}

/// The gap from each particle's surface to the nearest other one (`None` for a lone particle),
/// found on `tree` (of those particles).
fn nearest_gaps(tree: &SphereTree) -> Vec<Option<f64>> {
    (0..tree.len())
        .map(|i| tree.nearest(i).map(|(_, g)| g))
        .collect()
}

/// [`clearance`] of every particle from its nearest gap.
fn clearances(particles: &[ForceParticle], gaps: &[Option<f64>], size: [f64; 3]) -> Vec<f64> {
    particles
        .iter()
        .zip(gaps)
        .map(|(p, g)| clearance_with_gap(p, size, g.unwrap_or(f64::INFINITY)))
        .collect()
}

/// The integration radius a + fraction * clearance of every particle ([`mst_radius`]), in
/// time growing as N log N.
pub fn mst_radii(particles: &[ForceParticle], size: [f64; 3], fraction: f64) -> Vec<f64> {
    clearances(particles, &nearest_gaps(&tree_of(particles)), size)
        .into_iter()
        .zip(particles)
        .map(|(c, p)| surface_radius(p, c, fraction))
        .collect()
}

/// The surface rule's integration radius a + fraction * clearance.
fn surface_radius(p: &ForceParticle, clearance: f64, fraction: f64) -> f64 {
    p.radius + fraction * clearance
}

/// The refusal of a surface point `x` outside the box (the sphere of radius `r` around
/// `center`), as [`mst_on_sphere`] and a surface sampled elsewhere give it.
pub fn surface_point_outside(x: [f64; 3], r: f64, center: [f64; 3]) -> ForceError {
    ForceError(format!(
        "MST surface point ({:.4e}, {:.4e}, {:.4e}) m lies outside the box (sphere of radius \
         {r:.4e} m around ({:.4e}, {:.4e}, {:.4e}) m)",
        x[0], x[1], x[2], center[0], center[1], center[2]
    ))
}

/// Refuses integrals or samples that are not one per particle, in [`ElectricForces`]'
/// `compute_*_sampled`: `what` names the integrals, `given` how many there are.
fn check_sampled(
    what: &str,
    given: usize,
    free: usize,
    particles: usize,
) -> Result<(), ForceError> {
    if given != particles || free != particles {
        return Err(ForceError(format!(
            "{given} {what} and {free} field samples for {particles} particles"
        )));
    }
    Ok(())
}

/// Particle counts up to this sum the point dipoles' pair force pair by pair (the sum of
/// [`dipole_pair_force`] in index order); larger ones by the Barnes-Hut sum of
/// [`SphereTree::dipole_pair_forces`] at [`PAIR_THETA`] (its errors are measured there: a few
/// 1e-6 of the largest pair force). The tree sum is no faster below about 4000 particles
/// (measured: 0.10 against 0.12 s at 4000, 0.31 against 0.50 s at 8000), so up to there the
/// sum is exact.
pub const PAIR_DIRECT_MAX: usize = 4000;

/// The pair force on every particle of `tree` from the others' dipoles `moments` and, for
/// a complex field, the imaginary parts `moments_im` too (the time average of the bilinear
/// force: B(Re p_j, Re p_i) + B(Im p_j, Im p_i)).
fn pair_forces(
    tree: &SphereTree,
    moments: &[[f64; 3]],
    moments_im: Option<&[[f64; 3]]>,
    eps_c: f64,
) -> Vec<[f64; 3]> {
    let n = moments.len();
    if n > PAIR_DIRECT_MAX {
        let mut out = vec![[0.0; 3]; n];
        tree.dipole_pair_forces(eps_c, moments, PAIR_THETA, &mut out);
        if let Some(im) = moments_im {
            tree.dipole_pair_forces(eps_c, im, PAIR_THETA, &mut out);
        }
        return out;
    }
    (0..n)
        .map(|i| {
            let (x, mut pair) = (tree.center(i), [0.0; 3]);
            for j in (0..n).filter(|&j| j != i) {
                pair = add(
                    pair,
                    dipole_pair_force(eps_c, moments[j], tree.center(j), moments[i], x),
                );
                if let Some(im) = moments_im {
                    pair = add(
                        pair,
                        dipole_pair_force(eps_c, im[j], tree.center(j), im[i], x),
                    );
                }
            }
            pair
        })
        .collect()
}

/// The integration radius of particle `i`: a + fraction * clearance.
pub fn mst_radius(particles: &[ForceParticle], i: usize, size: [f64; 3], fraction: f64) -> f64 {
    surface_radius(&particles[i], clearance(particles, i, size), fraction)
}

/// E at a point, `None` outside the box. One point location and one P2 interpolation of the
/// three nodal components (recovered), or the element gradient (raw).
fn sample_e(field: &FieldSolution, x: [f64; 3], how: FieldSample) -> Option<[f64; 3]> {
    match how {
        FieldSample::Raw => field.raw_e(x),
        FieldSample::Recovered => {
            let loc = field.mesh.locate(x)?;
            let nodes = field.mesh.tet_nodes(loc.cell, loc.tet);
            let w = fem::p2_values(loc.bary);
            let mut e = [0.0; 3];
            for a in 0..10 {
                let en = field.e[nodes[a]];
                for k in 0..3 {
                    e[k] += w[a] * en[k];
                }
            }
            Some(e)
        }
    }
}

/// Im E at a point (AC fields), the same way as [`sample_e`].
fn sample_e_im(field: &FieldSolution, x: [f64; 3], how: FieldSample) -> Option<[f64; 3]> {
    match how {
        FieldSample::Raw => field.raw_e_im(x),
        FieldSample::Recovered => field.interpolate(&field.e_im, x),
    }
}

/// Force \[N\] and torque about the centre [N m] from the Maxwell stress of `field` (relative
/// liquid permittivity `eps_c`) integrated over the sphere of radius `r` around `center`:
/// F = int sigma.n dS (eq. 16), T = int (x - x_c) x (sigma.n) dS (eq. 17), with
/// sigma.n = eps0 eps_c (E (E.n) - |E|^2 n / 2). On a sphere x - x_c = r n, so the torque
/// density is r eps0 eps_c (E.n) (n x E).
///
/// AC fields (RMS phasors E = R + j I): the time average `<sigma>` = eps0 eps_c Re[E E^* -
/// (E . E^*) I / 2] (docs/MODEL.md section 1) is the stress of R plus the stress of I, so both parts
/// are integrated alike and added; eps_c is the real part of the liquid's eps* (docs/MODEL.md).
pub fn mst_on_sphere(
    field: &FieldSolution,
    eps_c: f64,
    center: [f64; 3],
    r: f64,
    rule: &SphereRule,
    how: FieldSample,
) -> Result<([f64; 3], [f64; 3]), ForceError> {
    let points = surface_points(center, r, rule);
    let mut e = Vec::with_capacity(points.len());
    let mut e_im = Vec::with_capacity(if field.is_complex() { points.len() } else { 0 });
    for &x in &points {
        e.push(sample_e(field, x, how).ok_or_else(|| surface_point_outside(x, r, center))?);
        if field.is_complex() {
            e_im.push(sample_e_im(field, x, how).expect("inside the box: the real part was"));
        }
    }
    let e_im = field.is_complex().then_some(&e_im[..]);
    Ok(mst_from_surface_samples(&e, e_im, eps_c, r, rule))
}

/// The points of `rule` on the sphere of radius `r` around `center`, where
/// [`mst_on_sphere`] samples E (in the rule's order).
pub fn surface_points(center: [f64; 3], r: f64, rule: &SphereRule) -> Vec<[f64; 3]> {
    rule.directions
        .iter()
        .map(|n| add(center, scale(r, *n)))
        .collect()
}

/// [`mst_on_sphere`]'s integral from E sampled at the [`surface_points`] (`e`, and an AC
/// field's Im E, `e_im`): for a field held in pieces (MPI ranks), each point sampled where
/// it is held. The same arithmetic.
pub fn mst_from_surface_samples(
    e: &[[f64; 3]],
    e_im: Option<&[[f64; 3]]>,
    eps_c: f64,
    r: f64,
    rule: &SphereRule,
) -> ([f64; 3], [f64; 3]) {
    let mut f = [0.0; 3];
    let mut t = [0.0; 3];
    for (j, (n, &w)) in rule.directions.iter().zip(&rule.weights).enumerate() {
        let e = e[j];
        let en = dot(e, *n);
        let e2 = dot(e, e);
        let ws = w * r * r;
        for k in 0..3 {
            f[k] += ws * (e[k] * en - 0.5 * e2 * n[k]);
        }
        let tn = cross(*n, e);
        for k in 0..3 {
            t[k] += ws * r * en * tn[k];
        }
        if let Some(e_im) = e_im {
            let ei = e_im[j];
            let (eni, e2i) = (dot(ei, *n), dot(ei, ei));
            let tni = cross(*n, ei);
            for k in 0..3 {
                f[k] += ws * (ei[k] * eni - 0.5 * e2i * n[k]);
                t[k] += ws * r * eni * tni[k];
            }
        }
    }
    let c = EPS0 * eps_c;
    (scale(c, f), scale(c, t))
}

/// The electric force on one particle, both ways, with the indicators of the PD model's
/// validity. SI: N, N m, m.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ParticleForces {
    /// Maxwell-stress force (N).
    pub force_mst: [f64; 3],
    /// Maxwell-stress torque about the centre (N m).
    pub torque_mst: [f64; 3],
    /// `force_pd_dep + force_pd_pair`.
    pub force_pd: [f64; 3],
    /// Point-dipole DEP force from the particle-free field (N).
    pub force_pd_dep: [f64; 3],
    /// Point-dipole pair force from the other particles' dipoles (N).
    pub force_pd_pair: [f64; 3],
    /// Point-dipole torque Re[p x E^*] = -4 pi eps0 eps_c a^3 Im K Im(E x E^*) (RMS phasors;
    /// zero for real fields: electrorotation needs phase-shifted electrodes).
    pub torque_pd: [f64; 3],
    /// Outer radius of the MST shell, or the radius of the MST surface \[m\].
    pub mst_radius: f64,
    /// The shell ([`MstMethod::Shell`]; `None` for the surface integral).
    pub shell: Option<shell::ShellGeometry>,
    /// The room the stress integral has, in cells of the mesh (the smallest cell width near
    /// the particle). Patch: the smallest of the shell's outer offset r2 - a and the gaps from
    /// the particle's surface to the nearest electrode edge, wall and other particle, in cells
    /// of the mesh the shell lies on (fine where the particle has a patch); the references
    /// reach down to 0.96 (0.3 radii at 1.6 coarse cells per radius, refined twice).
    /// Shell: the smaller of the shell's outer offset r2 - a and the distance
    /// from the particle's surface to the nearest electrode edge; below about 1 the edge's
    /// polluted field lies in the particle's cut cells and the force is not resolved.
    /// Surface: the surface's distance from the particle and from whatever bounds it (the
    /// nearest wall or the midpoint of the gap to the nearest particle); below about 1.25 the
    /// surface lies where the recovered field is polluted from both sides. Measured:
    /// docs/VALIDATION.md, "forces near walls and electrode edges".
    pub mst_clearance_cells: f64,
    /// a / l with l = |E| / |grad|E|| of the particle-free field at the centre: the PD model
    /// assumes the field varies little over the particle (a / l << 1). `None` where |E| = 0
    /// and grad|E|^2 is not (l = 0: PD is meaningless there).
    pub pd_size_ratio: Option<f64>,
    /// Gap to the nearest other particle surface in radii of this particle, (d - a_i - a_j)
    /// / a_i: PD (eq. 11) assumes gaps large against the radius. `None` for a lone particle.
    pub gap_nearest_radii: Option<f64>,
}

/// The particle-free field at a particle's centre: what the point-dipole force reads.
#[derive(Clone, Debug)]
pub struct CentreField {
    /// phi, E, |E|, grad|E|^2 (and the imaginary parts of an AC field).
    pub field: PointField,
    /// curl(Re E x Im E), the travelling-wave term of an AC field (None for a real field).
    pub twist: Option<[f64; 3]>,
}

impl CentreField {
    /// The field `f` at `x` (None outside its mesh).
    pub fn sample(f: &FieldSolution, x: [f64; 3]) -> Option<CentreField> {
        let loc = f.mesh.locate(x)?;
        let nodes = f.mesh.tet_nodes(loc.cell, loc.tet);
        Some(Self::sample_in(f, x, &nodes, loc.bary))
    }

    /// The field `f` at `x` in the tetrahedron of nodes `nodes` (`f`'s numbering) at
    /// barycentric `bary`: [`CentreField::sample`] for a field held on part of the mesh the
    /// point was located on.
    pub fn sample_in(
        f: &FieldSolution,
        x: [f64; 3],
        nodes: &[usize; 10],
        bary: [f64; 4],
    ) -> CentreField {
        let field = f.at_nodes(x, nodes, bary);
        let twist = f
            .is_complex()
            .then(|| FieldSolution::interpolate_nodes(&f.twist, nodes, bary));
        CentreField { field, twist }
    }
}

/// Refuses a particle whose radius or contrast is not a finite number (a radius > 0), and
/// one whose clearance in `clear` (none for the point dipole alone) leaves no room for a
/// stress surface.
fn check_particles(particles: &[ForceParticle], clear: &[f64]) -> Result<(), ForceError> {
    for (i, p) in particles.iter().enumerate() {
        if !(p.radius.is_finite() && p.radius > 0.0 && p.beta.is_finite() && p.beta_im.is_finite())
        {
            return Err(ForceError(format!(
                "particle {i}: radius {} m, beta {}: radius must be > 0 and both finite",
                p.radius, p.beta
            )));
        }
        if clear.get(i).is_some_and(|&c| c <= 0.0) {
            return Err(ForceError(format!(
                "particle {i} at ({:.4e}, {:.4e}, {:.4e}) m, radius {:.4e} m touches or \
                 overlaps another particle or a wall: no MST surface fits",
                p.center[0], p.center[1], p.center[2], p.radius
            )));
        }
    }
    Ok(())
}

/// Where the MST forces come from.
#[derive(Clone, Copy)]
enum Mst<'a> {
    /// Integrated here, on the field with the particles (and the particle-free field the
    /// shell subtracts).
    Field(&'a FieldSolution, &'a FieldSolution),
    /// Computed by [`patch::PatchForces`].
    Patched(&'a [patch::PatchResult]),
    /// Integrated elsewhere by the shell rule (potentials held in pieces): each particle's
    /// force and torque and its shell ([`ElectricForces::shell_geometries`]).
    Shells(&'a [(patch::ForceTorque, shell::ShellGeometry)]),
    /// Integrated elsewhere by the surface rule: each particle's force and torque on its
    /// surface of [`ElectricForces::surfaces`].
    Surfaces(&'a [patch::ForceTorque]),
    /// Not computed (the point dipole alone).
    None,
}

/// The electric-force stage of a time step: the surface rule is built once.
#[derive(Clone, Debug)]
pub struct ElectricForces {
    /// The MST options.
    pub options: MstOptions,
    rule: SphereRule,
    shell_rule: shell::ShellRule,
    /// The electrode edges the shells keep clear of ([`shell::electrode_edges`]).
    edges: Vec<shell::EdgeLine>,
}

impl ElectricForces {
    /// The force stage with `options` and its quadrature rules (no electrode edges known).
    pub fn new(options: MstOptions) -> Result<Self, ForceError> {
        if !(options.clearance_fraction > 0.0 && options.clearance_fraction <= 1.0) {
            return Err(ForceError(format!(
                "MST clearance fraction {}: allowed (0, 1]",
                options.clearance_fraction
            )));
        }
        let rule = SphereRule::gauss_product(options.rule_points)?;
        let shell_rule = shell::ShellRule::new(options.shell.rule_points)?;
        Ok(ElectricForces {
            options,
            rule,
            shell_rule,
            edges: vec![],
        })
    }

    /// [`ElectricForces::new`] for the device of `sc`: the shells know its electrode edges.
    pub fn for_scenario(
        options: MstOptions,
        sc: &crate::scenario::Scenario,
    ) -> Result<Self, ForceError> {
        let mut f = Self::new(options)?;
        f.edges = shell::electrode_edges(sc);
        Ok(f)
    }

    /// The quadrature rule of the surface integral.
    pub fn rule(&self) -> &SphereRule {
        &self.rule
    }

    /// MST and PD forces on every particle. `with_particles`: the field solved with all
    /// `particles` present (MST); `particle_free`: the field of the same device without them
    /// (PD: E and grad|E|^2 at the centres). `eps_c`: the liquid's relative permittivity.
    pub fn compute(
        &self,
        particles: &[ForceParticle],
        with_particles: &FieldSolution,
        particle_free: &FieldSolution,
        eps_c: f64,
    ) -> Result<Vec<ParticleForces>, ForceError> {
        if self.options.method == MstMethod::Patch {
            return Err(ForceError(
                "the patch MST needs the potential solver: patch::PatchForces::compute, then \
                 ElectricForces::compute_patched"
                    .into(),
            ));
        }
        self.compute_inner(
            particles,
            Mst::Field(with_particles, particle_free),
            particle_free,
            eps_c,
        )
    }

    /// The point-dipole force and torque alone, from the particle-free field (the MST fields of
    /// the result are zero): what a PD run applies. Unlike [`ElectricForces::compute`] it needs
    /// no room for a stress surface, only each centre inside the box, so a particle may cross
    /// a through-flow's outlet.
    pub fn compute_pd(
        &self,
        particles: &[ForceParticle],
        particle_free: &FieldSolution,
        eps_c: f64,
    ) -> Result<Vec<ParticleForces>, ForceError> {
        self.compute_inner(particles, Mst::None, particle_free, eps_c)
    }

    /// [`ElectricForces::compute_pd`] from the particle-free field sampled at the centres
    /// ([`CentreField::sample`], one per particle, in order) on `mesh`: for a field held in
    /// pieces (MPI ranks), each sampled where it is held. `complex`: whether the field is an
    /// AC one. The same arithmetic as `compute_pd` on the whole field's samples.
    pub fn compute_pd_sampled(
        &self,
        particles: &[ForceParticle],
        free: &[CentreField],
        complex: bool,
        mesh: &Mesh,
        eps_c: f64,
    ) -> Result<Vec<ParticleForces>, ForceError> {
        if free.len() != particles.len() {
            return Err(ForceError(format!(
                "{} field samples for {} particles",
                free.len(),
                particles.len()
            )));
        }
        self.compute_core(particles, Mst::None, free, complex, mesh, eps_c)
    }

    /// As [`ElectricForces::compute`], with the MST forces of [`patch::PatchForces::compute`]
    /// (one per particle, in order); `particle_free` gives the PD force.
    pub fn compute_patched(
        &self,
        particles: &[ForceParticle],
        patched: &[patch::PatchResult],
        particle_free: &FieldSolution,
        eps_c: f64,
    ) -> Result<Vec<ParticleForces>, ForceError> {
        if patched.len() != particles.len() {
            return Err(ForceError(format!(
                "{} patch results for {} particles",
                patched.len(),
                particles.len()
            )));
        }
        self.compute_inner(particles, Mst::Patched(patched), particle_free, eps_c)
    }

    /// [`ElectricForces::compute_patched`] with the particle-free field sampled at the centres
    /// ([`CentreField::sample`], one per particle, in order) on `mesh`, as
    /// [`ElectricForces::compute_pd_sampled`]: for potentials held in pieces (MPI ranks). The
    /// field is a real one, as the patch method's.
    pub fn compute_patched_sampled(
        &self,
        particles: &[ForceParticle],
        patched: &[patch::PatchResult],
        free: &[CentreField],
        mesh: &Mesh,
        eps_c: f64,
    ) -> Result<Vec<ParticleForces>, ForceError> {
        check_sampled("patch results", patched.len(), free.len(), particles.len())?;
        self.compute_core(particles, Mst::Patched(patched), free, false, mesh, eps_c)
    }

    /// The shell of each particle as the shell rule places it ([`MstMethod::Shell`]) on
    /// `mesh` (the device's: its cell widths near the centres, the electrode edges), for a
    /// shell integral evaluated elsewhere (potentials held in pieces) and given back to
    /// [`ElectricForces::compute_shells_sampled`]; refused as [`ElectricForces::compute`]
    /// refuses a particle with no room for a stress surface.
    pub fn shell_geometries(
        &self,
        particles: &[ForceParticle],
        mesh: &Mesh,
    ) -> Result<Vec<shell::ShellGeometry>, ForceError> {
        let tree = tree_of(particles);
        let gaps = nearest_gaps(&tree);
        check_particles(particles, &clearances(particles, &gaps, mesh.size()))?;
        Ok((0..particles.len())
            .map(|i| {
                let h = mesh.min_cell_width_near(particles[i].center);
                shell::place_shell(&tree, i, h, &self.edges, &self.options.shell)
            })
            .collect())
    }

    /// The quadrature rule of the shell integral.
    pub fn shell_rule(&self) -> &shell::ShellRule {
        &self.shell_rule
    }

    /// The forces of the shell rule ([`MstMethod::Shell`]) from each particle's shell
    /// integral (force and torque, in order) on the shells of
    /// [`ElectricForces::shell_geometries`], with the particle-free field sampled at the
    /// centres as [`ElectricForces::compute_pd_sampled`] (`complex`: an AC field): for
    /// potentials held in pieces (MPI ranks). The same arithmetic as `compute` on the whole
    /// fields.
    pub fn compute_shells_sampled(
        &self,
        particles: &[ForceParticle],
        shells: &[(patch::ForceTorque, shell::ShellGeometry)],
        free: &[CentreField],
        complex: bool,
        mesh: &Mesh,
        eps_c: f64,
    ) -> Result<Vec<ParticleForces>, ForceError> {
        check_sampled("shell integrals", shells.len(), free.len(), particles.len())?;
        self.compute_core(particles, Mst::Shells(shells), free, complex, mesh, eps_c)
    }

    /// The surface of each particle as the surface rule places it ([`MstMethod::Surface`]):
    /// its centre and radius (the particle's radius plus `clearance_fraction` of its
    /// clearance on `mesh`), for a surface integral sampled elsewhere (a field held in pieces:
    /// [`surface_points`], [`mst_from_surface_samples`] with [`ElectricForces::surface_rule`])
    /// and given back to [`ElectricForces::compute_surfaces_sampled`]; refused as
    /// [`ElectricForces::compute`] refuses a particle with no room for a stress surface.
    pub fn surfaces(
        &self,
        particles: &[ForceParticle],
        mesh: &Mesh,
    ) -> Result<Vec<([f64; 3], f64)>, ForceError> {
        let clear = clearances(particles, &nearest_gaps(&tree_of(particles)), mesh.size());
        check_particles(particles, &clear)?;
        Ok(particles
            .iter()
            .zip(&clear)
            .map(|(p, &c)| {
                (
                    p.center,
                    surface_radius(p, c, self.options.clearance_fraction),
                )
            })
            .collect())
    }

    /// The quadrature rule of the surface integral.
    pub fn surface_rule(&self) -> &SphereRule {
        &self.rule
    }

    /// The forces of the surface rule ([`MstMethod::Surface`]) from each particle's surface
    /// integral (force and torque, in order) on the surfaces of [`ElectricForces::surfaces`],
    /// with the particle-free field sampled at the centres as
    /// [`ElectricForces::compute_pd_sampled`] (`complex`: an AC field): for fields held in
    /// pieces (MPI ranks). The same arithmetic as `compute` on the whole fields.
    pub fn compute_surfaces_sampled(
        &self,
        particles: &[ForceParticle],
        surfaces: &[patch::ForceTorque],
        free: &[CentreField],
        complex: bool,
        mesh: &Mesh,
        eps_c: f64,
    ) -> Result<Vec<ParticleForces>, ForceError> {
        check_sampled(
            "surface integrals",
            surfaces.len(),
            free.len(),
            particles.len(),
        )?;
        self.compute_core(
            particles,
            Mst::Surfaces(surfaces),
            free,
            complex,
            mesh,
            eps_c,
        )
    }

    fn compute_inner(
        &self,
        particles: &[ForceParticle],
        mst: Mst,
        particle_free: &FieldSolution,
        eps_c: f64,
    ) -> Result<Vec<ParticleForces>, ForceError> {
        let free: Vec<_> = particles
            .iter()
            .enumerate()
            .map(|(i, p)| {
                CentreField::sample(particle_free, p.center).ok_or_else(|| {
                    ForceError(format!(
                        "particle {i}: centre outside the particle-free field's box"
                    ))
                })
            })
            .collect::<Result<_, _>>()?;
        let complex = particle_free.is_complex();
        self.compute_core(particles, mst, &free, complex, &particle_free.mesh, eps_c)
    }

    fn compute_core(
        &self,
        particles: &[ForceParticle],
        mst: Mst,
        free: &[CentreField],
        free_complex: bool,
        mesh: &Mesh,
        eps_c: f64,
    ) -> Result<Vec<ParticleForces>, ForceError> {
        if !(eps_c.is_finite() && eps_c > 0.0) {
            return Err(ForceError(format!(
                "liquid permittivity {eps_c}: must be a finite number > 0"
            )));
        }
        let size = mesh.size();
        let tree = tree_of(particles);
        let gaps = nearest_gaps(&tree);
        let clear = match mst {
            Mst::None => vec![],
            _ => clearances(particles, &gaps, size),
        };
        check_particles(particles, &clear)?;
        // RMS phasors E = R + j I and p = 4 pi eps0 eps_c a^3 K E, K = beta + j beta_im:
        // Re p = c (beta R - beta_im I), Im p = c (beta I + beta_im R).
        let complex = free_complex || particles.iter().any(|p| p.beta_im != 0.0);
        let e_im = |f: &crate::electrostatics::PointField| f.e_im.unwrap_or([0.0; 3]);
        let moments: Vec<[f64; 3]> = particles
            .iter()
            .zip(free.iter().map(|c| &c.field))
            .map(|(p, f)| {
                let m = dipole_moment(eps_c, p.radius, p.beta, f.e);
                if complex {
                    sub(m, dipole_moment(eps_c, p.radius, p.beta_im, e_im(f)))
                } else {
                    m
                }
            })
            .collect();
        let moments_im: Vec<[f64; 3]> = particles
            .iter()
            .zip(free.iter().map(|c| &c.field))
            .map(|(p, f)| {
                add(
                    dipole_moment(eps_c, p.radius, p.beta, e_im(f)),
                    dipole_moment(eps_c, p.radius, p.beta_im, f.e),
                )
            })
            .collect();
        let pairs = pair_forces(&tree, &moments, complex.then_some(&moments_im[..]), eps_c);
        let mut out = Vec::with_capacity(particles.len());
        for (i, p) in particles.iter().enumerate() {
            let h = mesh.min_cell_width_near(p.center);
            let (force_mst, torque_mst, r, clear, geom) = match (mst, self.options.method) {
                (Mst::Patched(res), _) => {
                    let q = &res[i];
                    let g = &q.shell;
                    // The gaps to the walls and the other particles bound it too: the
                    // references reach down to 0.96 cells.
                    let gap =
                        patch::surface_gap(p.center, p.radius, gaps[i], size, g.edge_distance);
                    let room = (g.r2 - p.radius).min(gap) / q.h_fine;
                    (q.force, q.torque, g.r2, room, Some(g.clone()))
                }
                (Mst::Shells(s), _) => {
                    let ((f, t), g) = &s[i];
                    let room = (g.r2 - p.radius).min(g.edge_distance - p.radius) / h;
                    (*f, *t, g.r2, room, Some(g.clone()))
                }
                (Mst::Surfaces(s), _) => {
                    let r = surface_radius(p, clear[i], self.options.clearance_fraction);
                    (s[i].0, s[i].1, r, (r - p.radius) / h, None)
                }
                (Mst::Field(..), MstMethod::Patch) => unreachable!("refused in compute"),
                (Mst::None, _) => ([0.0; 3], [0.0; 3], p.radius, f64::INFINITY, None),
                (Mst::Field(with_particles, _), MstMethod::Surface) => {
                    let r = surface_radius(p, clear[i], self.options.clearance_fraction);
                    let (f, t) = mst_on_sphere(
                        with_particles,
                        eps_c,
                        p.center,
                        r,
                        &self.rule,
                        self.options.sample,
                    )?;
                    (f, t, r, (r - p.radius) / h, None)
                }
                (Mst::Field(with_particles, particle_free), MstMethod::Shell) => {
                    let g = shell::place_shell(&tree, i, h, &self.edges, &self.options.shell);
                    let (f, t) = shell::shell_force(
                        with_particles,
                        particle_free,
                        eps_c,
                        &g,
                        &self.shell_rule,
                    )?;
                    let room = (g.r2 - p.radius).min(g.edge_distance - p.radius) / h;
                    (f, t, g.r2, room, Some(g))
                }
            };
            let f = &free[i].field;
            let mut dep = dep_force(eps_c, p.radius, p.beta, f.grad_e2);
            let mut torque_pd = [0.0; 3];
            if complex {
                // <F> = Re[(p . grad) E^*] = 2 pi eps0 eps_c a^3 (Re K grad(E . E^*)
                //       - 2 Im K curl(R x I)); <T> = Re[p x E^*] = 8 pi eps0 eps_c a^3 Im K R x I
                // (RMS phasors; Jones, Electromechanics of Particles, 1995, eqs. 3.21 and 4.6
                // with E_rms = E_peak / sqrt 2).
                let c = 4.0 * PI * EPS0 * eps_c * p.radius.powi(3) * p.beta_im;
                if free_complex {
                    if let Some(tw) = free[i].twist {
                        dep = sub(dep, scale(c, tw));
                    }
                }
                torque_pd = scale(2.0 * c, cross(f.e, e_im(f)));
            }
            let pair = pairs[i];
            let gap = gaps[i].map(|g| g / p.radius);
            let e2 = dot(f.e, f.e);
            let g2 = norm(f.grad_e2);
            // l = |E| / |grad|E|| = 2 |E|^2 / |grad|E|^2|.
            let ratio = p.radius * g2 / (2.0 * e2);
            out.push(ParticleForces {
                force_mst,
                torque_mst,
                force_pd: add(dep, pair),
                force_pd_dep: dep,
                force_pd_pair: pair,
                torque_pd,
                mst_radius: r,
                shell: geom,
                mst_clearance_cells: clear,
                pd_size_ratio: if g2 == 0.0 {
                    Some(0.0)
                } else if ratio.is_finite() {
                    Some(ratio)
                } else {
                    None
                },
                gap_nearest_radii: gap,
            });
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::electrostatics::{ElectrodePatch, Electrostatics, PotentialOptions};
    use crate::mesh::Mesh;
    use crate::scenario::Wall;

    /// |a - b| / |b|.
    fn rel_err(a: [f64; 3], b: [f64; 3]) -> f64 {
        norm(sub(a, b)) / norm(b)
    }

    #[test]
    fn above_the_direct_count_the_pair_forces_and_nearest_gaps_match_every_pair() {
        // PAIR_DIRECT_MAX + 200 spheres (the Barnes-Hut sum) in the field of the harmonic
        // phi = x^2 - z^2 + x y, so that the moments differ in size and direction: the pair
        // force against the sum over every pair of the same moments, the nearest gap against
        // every pair's.
        let n = PAIR_DIRECT_MAX + 200;
        let phi = |x: [f64; 3]| x[0] * x[0] - x[2] * x[2] + x[0] * x[1];
        let walls: Vec<ElectrodePatch> = Wall::ALL
            .iter()
            .map(|&w| {
                let mut extent = [[0.0, 1.0]; 3];
                extent[w.axis()] = if w.is_upper() { [1.0, 1.0] } else { [0.0, 0.0] };
                ElectrodePatch {
                    wall: w,
                    extent,
                    voltage: f64::NAN,
                }
            })
            .collect();
        let mut es = Electrostatics::new_with_dirichlet(
            Mesh::uniform([1.0; 3], [6; 3]),
            2.0,
            &walls,
            &phi,
            &[],
            PotentialOptions::default(),
        )
        .unwrap();
        es.solve(false).unwrap();
        let field = es.field();
        let (centers, radii) = crate::neighbours::tests::spheres(n, 0.9, 5);
        let (betas, _) = crate::neighbours::tests::spheres(n, 1.0, 6);
        let ps: Vec<ForceParticle> = (0..n)
            .map(|i| ForceParticle {
                center: add(centers[i], [0.05; 3]),
                radius: 0.004 * radii[i],
                beta: betas[i][0] - 0.3,
                beta_im: 0.0,
            })
            .collect();
        let r = ElectricForces::new(MstOptions::default())
            .unwrap()
            .compute_pd(&ps, &field, 2.0)
            .unwrap();
        let moments: Vec<[f64; 3]> = ps
            .iter()
            .map(|p| dipole_moment(2.0, p.radius, p.beta, field.at(p.center).unwrap().e))
            .collect();
        let exact: Vec<[f64; 3]> = (0..n)
            .map(|i| {
                (0..n).filter(|&j| j != i).fold([0.0; 3], |f, j| {
                    add(
                        f,
                        dipole_pair_force(2.0, moments[j], ps[j].center, moments[i], ps[i].center),
                    )
                })
            })
            .collect();
        // The largest error against the largest pair force, and the root mean square
        // error against the root mean square force.
        let fmax = exact.iter().map(|f| norm(*f)).fold(0.0, f64::max);
        let err: Vec<f64> = (0..n)
            .map(|i| norm(sub(r[i].force_pd_pair, exact[i])))
            .collect();
        let worst = err.iter().fold(0.0f64, |a, &e| a.max(e)) / fmax;
        let rms = (err.iter().map(|e| e * e).sum::<f64>()
            / exact.iter().map(|f| dot(*f, *f)).sum::<f64>())
        .sqrt();
        eprintln!("pair sum of {n}: largest error {worst:.2e}, rms {rms:.2e}");
        assert!(worst < 1e-5 && rms < 2e-5, "{worst:e} {rms:e}");
        for i in 0..n {
            let gap = (0..n)
                .filter(|&j| j != i)
                .map(|j| norm(sub(ps[j].center, ps[i].center)) - ps[i].radius - ps[j].radius)
                .fold(f64::INFINITY, f64::min);
            assert_eq!(
                r[i].gap_nearest_radii,
                Some(gap / ps[i].radius),
                "particle {i}"
            );
        }
    }

    #[test]
    fn pair_forces_are_equal_and_opposite_for_unequal_spheres_in_any_field() {
        let (x1, x2) = ([0.1, -0.2, 0.3], [1.7, 0.4, -0.9]);
        let p1 = dipole_moment(2.5, 0.3, 0.7, [0.3, -1.2, 0.8]);
        let p2 = dipole_moment(2.5, 0.5, -0.4, [1.1, 0.2, -0.5]);
        let f2 = dipole_pair_force(2.5, p1, x1, p2, x2);
        let f1 = dipole_pair_force(2.5, p2, x2, p1, x1);
        let m = norm(f2);
        assert!(m > 0.0);
        for k in 0..3 {
            assert!((f1[k] + f2[k]).abs() < 1e-12 * m);
        }
    }

    #[test]
    fn gauss_product_rule_integrates_spherical_harmonics_to_its_degree() {
        let r = SphereRule::gauss_product(4).unwrap();
        let integral = |f: &dyn Fn([f64; 3]) -> f64| -> f64 {
            r.directions
                .iter()
                .zip(&r.weights)
                .map(|(n, w)| w * f(*n))
                .sum()
        };
        assert!((integral(&|_| 1.0) - 4.0 * PI).abs() < 1e-12);
        // x^2 y^2 z^2 (degree 6): 4 pi / 105; x^7 y (degree 8 > 7, odd: still 0 by symmetry).
        let v = integral(&|n| (n[0] * n[1] * n[2]).powi(2));
        assert!((v - 4.0 * PI / 105.0).abs() < 1e-12, "{v}");
        assert!((integral(&|n| n[0].powi(4) * n[2].powi(2)) - 4.0 * PI / 35.0).abs() < 1e-12);
        assert!(SphereRule::gauss_product(1).is_err());
    }

    #[test]
    fn travelling_wave_pd_force_and_torque_match_the_direct_dipole_formula() {
        // phi = e^{j k x - k z} (RMS phasor, harmonic): a travelling wave whose field has
        // curl(Re E x Im E) = (-2 k^3 e^{-2kz}, 0, 0) and grad(E.E^*) = (0, 0, -4 k^3 e^{-2kz}).
        // Reference: <F> = Re[(p . grad) E^*], <T> = Re[p x E^*] with p = 4 pi eps0 eps_c a^3 K E,
        // evaluated directly from the exact field (central differences), not from the
        // closed form used in `compute`.
        use crate::dielectric::Complex as C;
        use crate::electrostatics::{AcElectrode, AcElectrostatics, ElectrodePatch};
        let k = 2.0;
        let phi = move |x: [f64; 3]| {
            let m = (-k * x[2]).exp();
            C::new(m * (k * x[0]).cos(), m * (k * x[0]).sin())
        };
        let e_at = |x: [f64; 3]| -> [C; 3] {
            let p = phi(x);
            // E = -grad phi = (-j k, 0, k) phi
            [C::new(0.0, -k) * p, C::real(0.0), C::real(k) * p]
        };
        let electrodes: Vec<AcElectrode> = Wall::ALL
            .iter()
            .map(|&w| {
                let mut extent = [[0.0, 1.0]; 3];
                let a = w.axis();
                extent[a] = if w.is_upper() { [1.0, 1.0] } else { [0.0, 0.0] };
                AcElectrode {
                    patch: ElectrodePatch {
                        wall: w,
                        extent,
                        voltage: f64::NAN,
                    },
                    phase_deg: 0.0,
                }
            })
            .collect();
        let mut es = AcElectrostatics::new_with_dirichlet(
            Mesh::uniform([1.0; 3], [16; 3]),
            C::real(1.0),
            &electrodes,
            &phi,
            &[],
            PotentialOptions {
                rtol: 1e-10,
                ..Default::default()
            },
        )
        .unwrap();
        es.solve(false).unwrap();
        let field = es.field();
        let kcm = C::new(0.2, -0.4);
        let (x0, a) = ([0.5, 0.5, 0.45], 0.1);
        let ps = [ForceParticle::with_cm(x0, a, kcm)];
        let r = ElectricForces::new(MstOptions::shell())
            .unwrap()
            .compute(&ps, &field, &field, 1.0)
            .unwrap();
        let c = 4.0 * PI * EPS0 * a.powi(3);
        let e0 = e_at(x0);
        let p: Vec<C> = e0.iter().map(|&e| c * (kcm * e)).collect();
        let conj = |z: C| C::new(z.re, -z.im);
        let h = 1e-5;
        let mut f = [0.0; 3];
        for j in 0..3 {
            let (mut xp, mut xm) = (x0, x0);
            xp[j] += h;
            xm[j] -= h;
            let (ep, em) = (e_at(xp), e_at(xm));
            for i in 0..3 {
                let d = C::new(
                    (ep[i].re - em[i].re) / (2.0 * h),
                    (ep[i].im - em[i].im) / (2.0 * h),
                );
                f[i] += (p[j] * conj(d)).re;
            }
        }
        let t = [
            (p[1] * conj(e0[2]) - p[2] * conj(e0[1])).re,
            (p[2] * conj(e0[0]) - p[0] * conj(e0[2])).re,
            (p[0] * conj(e0[1]) - p[1] * conj(e0[0])).re,
        ];
        println!(
            "PD force {:?} vs direct {f:?}; torque {:?} vs {t:?}",
            r[0].force_pd_dep, r[0].torque_pd
        );
        // Measured 1.8 % (16^3 cells, k h = 1/8): the recovered derivatives of E.
        assert!(
            rel_err(r[0].force_pd_dep, f) < 0.03,
            "{:?} vs {f:?}",
            r[0].force_pd_dep
        );
        assert!(
            rel_err(r[0].torque_pd, t) < 0.01,
            "{:?} vs {t:?}",
            r[0].torque_pd
        );
        // Both terms matter here: the travelling-wave part alone is comparable to the DEP part.
        assert!(f[0].abs() > 0.3 * f[2].abs());
    }
}
