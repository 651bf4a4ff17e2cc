//! The Maxwell-stress force and torque as a weighted volume integral over a shell around the
//! particle (Coulomb's virtual work, the "eggshell" method: Coulomb, IEEE Trans. Magn.
//! 19:2514, 1983; Henrotte et al., COMPEL 23:996, 2004), with the particle-free field's
//! stress subtracted.
//!
//! For a cut-off g that is 1 on the particle and 0 away from it, and T the liquid's stress,
//!
//!   F = -int_liquid T . grad g dV + int_wall g T n dS,
//!   tau_i = -int_liquid eps_ikl (x - c)_k (T grad g)_l dV + int_wall g ((x - c) x T n)_i dS,
//!
//! n the box's outward normal. Both are identities for the exact field (div T = 0 in the
//! liquid, T symmetric) and equal the surface integral over any closed surface in the shell.
//! The same integrals of the particle-free field T_0 vanish exactly (the particle-free field
//! is charge-free wherever the shell is), so subtracting them adds no modelling error; on the
//! mesh it removes the spurious discrete divergence of the stress that the electrode edges and
//! the walls leave in both fields alike (measured: the same shell on the particle-free
//! potential gives 0.4-1.1 of the force next to a wall, shared/notes/mst-near-walls.md).
//!
//! The fields are the element gradients -grad phi_h (not the recovered E): T is then a
//! polynomial of degree 2 on each tetrahedron and the integrand is smooth except where grad g
//! is, so a fixed product rule on every tetrahedron the shell meets integrates it.
//!
//! g is radial: 1 for r <= r1, 1 - s^3 (10 - 15 s + 6 s^2) with s = (r - r1) / (r2 - r1) in
//! between (twice continuously differentiable), 0 for r >= r2.

use super::ForceError;
use crate::electrostatics::FieldSolution;
use crate::fem;
use crate::linalg::vec3::{cross, dot, scale};
use crate::mesh::Mesh;
use crate::neighbours::SphereTree;
use rayon::prelude::*;

/// 1 - s^3 (10 - 15 s + 6 s^2) on [0, 1] (1 below, 0 above) and its derivative in s.
#[inline]
fn step_down(s: f64) -> (f64, f64) {
    if s <= 0.0 {
        (1.0, 0.0)
    } else if s >= 1.0 {
        (0.0, 0.0)
    } else {
        (
            1.0 - s * s * s * (10.0 - 15.0 * s + 6.0 * s * s),
            -30.0 * s * s * (1.0 - s) * (1.0 - s),
        )
    }
}

/// Another particle close enough to meet the shell: g is multiplied by a factor P(r_j - r_i)
/// that is 1 on this particle and its cut layer and 0 on the other's (r_i, r_j the distances
/// from the two centres; level sets are hyperboloids with the centres as foci).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Neighbour {
    /// Centre of the other particle (m).
    pub center: [f64; 3],
    /// P rises from 0 at t = t_mid - t_half to 1 at t_mid + t_half, t = r_j - r_i.
    pub t_mid: f64,
    /// Half-width of the rise of P (m).
    pub t_half: f64,
}

/// Where the shell of one particle lies: the radial cut-off r1 < r < r2 around its centre and
/// the neighbours that cut it.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct ShellGeometry {
    /// Centre of the particle (m).
    pub center: [f64; 3],
    /// Inner radius of the shell (m).
    pub r1: f64,
    /// Outer radius of the shell (m).
    pub r2: f64,
    /// The other particles that cut the shell.
    pub neighbours: Vec<Neighbour>,
    /// Distance from the centre to the nearest electrode edge \[m\] (infinite without one).
    pub edge_distance: f64,
}

impl ShellGeometry {
    /// g and grad g at `x`.
    #[inline]
    fn cutoff(&self, x: [f64; 3]) -> (f64, [f64; 3]) {
        let d = [
            x[0] - self.center[0],
            x[1] - self.center[1],
            x[2] - self.center[2],
        ];
        let r = dot(d, d).sqrt();
        if r >= self.r2 {
            return (0.0, [0.0; 3]);
        }
        let w = self.r2 - self.r1;
        let (mut g, dg) = step_down((r - self.r1) / w);
        let mut grad = if dg != 0.0 {
            let c = dg / (w * r);
            [c * d[0], c * d[1], c * d[2]]
        } else {
            [0.0; 3]
        };
        for nb in &self.neighbours {
            let dj = [
                x[0] - nb.center[0],
                x[1] - nb.center[1],
                x[2] - nb.center[2],
            ];
            let rj = dot(dj, dj).sqrt();
            let t = rj - r;
            // P(t) = 1 - step_down(s) with s the position in the rise.
            let (q, dq) = step_down((t - nb.t_mid + nb.t_half) / (2.0 * nb.t_half));
            let (p, dp) = (1.0 - q, -dq / (2.0 * nb.t_half));
            if p == 0.0 {
                return (0.0, [0.0; 3]);
            }
            // grad(g p) = p grad g + g p' (grad r_j - grad r).
            for k in 0..3 {
                grad[k] = p * grad[k] + g * dp * (dj[k] / rj - d[k] / r.max(f64::MIN_POSITIVE));
            }
            g *= p;
        }
        (g, grad)
    }
}

/// Quadrature rules of the shell integral, built once: a collapsed Gauss rule on every
/// tetrahedron the shell meets and a collapsed Gauss rule on every wall triangle.
#[derive(Clone, Debug)]
pub struct ShellRule {
    tet: Vec<([f64; 4], f64)>,
    tri: Vec<([f64; 3], f64)>,
}

impl ShellRule {
    /// `n` Gauss points per direction (tetrahedra: n^3 points, exact to degree 2n - 3;
    /// triangles: n^2 points, exact to degree 2n - 2).
    pub fn new(n: usize) -> Result<Self, ForceError> {
        if !(2..=12).contains(&n) {
            return Err(ForceError(format!(
                "shell rule: {n} Gauss points per direction: allowed 2..=12"
            )));
        }
        let g = fem::gauss_legendre_01(n);
        let mut tri = Vec::with_capacity(n * n);
        for &(u, wu) in &g {
            for &(v, wv) in &g {
                let (x, y) = (u, v * (1.0 - u));
                // Reference triangle area 1/2: weight fraction = 2 * w * (1 - u).
                tri.push(([1.0 - x - y, x, y], 2.0 * wu * wv * (1.0 - u)));
            }
        }
        Ok(ShellRule {
            tet: fem::tet_rule_collapsed(n),
            tri,
        })
    }
}

/// The liquid's stress (per eps0 eps_c) of the field `e` minus that of `e0`, applied to `v`:
/// (E E - |E|^2 I / 2) v - (E0 E0 - |E0|^2 I / 2) v.
#[inline]
fn stress_diff_apply(e: [f64; 3], e0: [f64; 3], v: [f64; 3]) -> [f64; 3] {
    let (ev, e2) = (dot(e, v), dot(e, e));
    let (e0v, e02) = (dot(e0, v), dot(e0, e0));
    let mut out = [0.0; 3];
    for k in 0..3 {
        out[k] = e[k] * ev - 0.5 * e2 * v[k] - (e0[k] * e0v - 0.5 * e02 * v[k]);
    }
    out
}

/// -grad of the P2 function with nodal values `v` from the basis gradients `gr`.
#[inline]
fn minus_grad(v: &[f64], nodes: &[usize; 10], gr: &[[f64; 3]; 10]) -> [f64; 3] {
    let mut e = [0.0; 3];
    for a in 0..10 {
        let p = v[nodes[a]];
        for k in 0..3 {
            e[k] -= p * gr[a][k];
        }
    }
    e
}

/// The range of cells along one axis that meet [lo, hi] (clamped into the box).
fn cell_range(mesh: &Mesh, k: usize, lo: f64, hi: f64) -> (usize, usize) {
    let ax = &mesh.axes[k];
    let len = ax.length();
    let i0 = ax.locate(lo.clamp(0.0, len)).map_or(0, |(i, _)| i);
    let i1 = ax
        .locate(hi.clamp(0.0, len))
        .map_or(ax.cells() - 1, |(i, _)| i);
    (i0, i1)
}

/// Force and torque [per eps0 eps_c: V^2 and V^2 m] of the shell r1 < r < r2 around `center`
/// from the element gradients of the nodal potentials `phi` (with the particles), minus the
/// same of `phi0` (the particle-free potential on the same mesh). AC fields pass their
/// imaginary parts in `phi_im` / `phi0_im` (the time-averaged stress is the stress of the real
/// part plus that of the imaginary part).
#[allow(clippy::too_many_arguments)]
fn shell_integral(
    mesh: &Mesh,
    phi: &[f64],
    phi0: &[f64],
    phi_im: Option<(&[f64], &[f64])>,
    shell: &ShellGeometry,
    rule: &ShellRule,
) -> ([f64; 3], [f64; 3]) {
    let (center, r1, r2) = (shell.center, shell.r1, shell.r2);
    let n = mesh.cells();
    let mut ranges = [(0, 0); 3];
    for k in 0..3 {
        ranges[k] = cell_range(mesh, k, center[k] - r2, center[k] + r2);
    }
    // One layer of cells (fixed z) per task; the layers' sums are added in z order, so the
    // result does not depend on the thread count.
    let layers: Vec<([f64; 3], [f64; 3])> = (ranges[2].0..=ranges[2].1)
        .into_par_iter()
        .map(|cz| {
            let mut f = [0.0; 3];
            let mut t = [0.0; 3];
            let mut add = |x: [f64; 3], e: [f64; 3], e0: [f64; 3], v: [f64; 3], w: f64| {
                // s = T v (per eps0 eps_c), accumulated with weight w (negative for the volume part).
                let s = stress_diff_apply(e, e0, v);
                let d = [x[0] - center[0], x[1] - center[1], x[2] - center[2]];
                let ts = cross(d, s);
                for k in 0..3 {
                    f[k] += w * s[k];
                    t[k] += w * ts[k];
                }
            };
            for cy in ranges[1].0..=ranges[1].1 {
                for cx in ranges[0].0..=ranges[0].1 {
                    let c = [cx, cy, cz];
                    let o = mesh.cell_origin(c);
                    let h = mesh.cell_widths(c);
                    // Distances from the centre to the nearest and farthest points of the cell.
                    let (dmin2, dmax2) = fem::box_distances2(o, h, center);
                    if dmin2 >= r2 * r2 {
                        continue;
                    }
                    let volume_part = dmax2 > r1 * r1 || !shell.neighbours.is_empty();
                    // Walls this cell lies on: (axis, upper side).
                    let mut walls = [(0usize, false); 6];
                    let mut nw = 0;
                    for k in 0..3 {
                        if c[k] == 0 {
                            walls[nw] = (k, false);
                            nw += 1;
                        }
                        if c[k] + 1 == n[k] {
                            walls[nw] = (k, true);
                            nw += 1;
                        }
                    }
                    if !volume_part && nw == 0 {
                        continue;
                    }
                    let refl = Mesh::reflection(c);
                    for tet in 0..6 {
                        let geom = fem::tet_geom(h, refl, tet);
                        let nodes = mesh.tet_nodes(c, tet);
                        let point = |l: [f64; 4]| {
                            let mut x = o;
                            for v in 0..4 {
                                for k in 0..3 {
                                    x[k] += l[v] * geom.corners[v][k] * h[k];
                                }
                            }
                            x
                        };
                        // -grad phi_h is linear on the tetrahedron (P2): its values at the four
                        // vertices give it everywhere, E(l) = sum_v l_v E_v.
                        // A tetrahedron inside the ball r < r1 (its farthest point is a vertex)
                        // has grad g = 0.
                        let mut dmax_t: f64 = 0.0;
                        for v in 0..4 {
                            let mut l = [0.0; 4];
                            l[v] = 1.0;
                            let x = point(l);
                            let d = [x[0] - center[0], x[1] - center[1], x[2] - center[2]];
                            dmax_t = dmax_t.max(dot(d, d));
                        }
                        let volume_t =
                            volume_part && (dmax_t > r1 * r1 || !shell.neighbours.is_empty());
                        if !volume_t && nw == 0 {
                            continue;
                        }
                        let mut vert: [[[f64; 3]; 4]; 4] = [[[0.0; 3]; 4]; 4];
                        for v in 0..4 {
                            let mut l = [0.0; 4];
                            l[v] = 1.0;
                            let gr = fem::p2_grads(&geom, l);
                            vert[0][v] = minus_grad(phi, &nodes, &gr);
                            vert[1][v] = minus_grad(phi0, &nodes, &gr);
                            if let Some((pi, p0i)) = phi_im {
                                vert[2][v] = minus_grad(pi, &nodes, &gr);
                                vert[3][v] = minus_grad(p0i, &nodes, &gr);
                            }
                        }
                        let at = |k: usize, l: [f64; 4]| {
                            let mut e = [0.0; 3];
                            for v in 0..4 {
                                for c in 0..3 {
                                    e[c] += l[v] * vert[k][v][c];
                                }
                            }
                            e
                        };
                        let fields = |l: [f64; 4]| {
                            let im = phi_im.map(|_| (at(2, l), at(3, l)));
                            (at(0, l), at(1, l), im)
                        };
                        if volume_t {
                            for &(l, w) in &rule.tet {
                                let x = point(l);
                                let (_, gg) = shell.cutoff(x);
                                if gg == [0.0; 3] {
                                    continue;
                                }
                                let (e, e0, im) = fields(l);
                                let wv = -w * geom.volume;
                                add(x, e, e0, gg, wv);
                                if let Some((ei, e0i)) = im {
                                    add(x, ei, e0i, gg, wv);
                                }
                            }
                        }
                        for &(axis, upper) in &walls[..nw] {
                            // The tetrahedron's face on this wall: the three corners with the
                            // wall's cell-local coordinate.
                            let side = if upper { 1.0 } else { 0.0 };
                            let mut on = [0usize; 4];
                            let mut n_on = 0;
                            for v in 0..4 {
                                if geom.corners[v][axis] == side {
                                    on[n_on] = v;
                                    n_on += 1;
                                }
                            }
                            if n_on != 3 {
                                continue;
                            }
                            let mut normal = [0.0; 3];
                            normal[axis] = if upper { 1.0 } else { -1.0 };
                            let [t0, t1] = match axis {
                                0 => [1, 2],
                                1 => [0, 2],
                                _ => [0, 1],
                            };
                            let area = 0.5 * h[t0] * h[t1];
                            for &(b, w) in &rule.tri {
                                let mut l = [0.0; 4];
                                for j in 0..3 {
                                    l[on[j]] = b[j];
                                }
                                let x = point(l);
                                let (g, _) = shell.cutoff(x);
                                if g == 0.0 {
                                    continue;
                                }
                                let (e, e0, im) = fields(l);
                                let ws = w * area * g;
                                add(x, e, e0, normal, ws);
                                if let Some((ei, e0i)) = im {
                                    add(x, ei, e0i, normal, ws);
                                }
                            }
                        }
                    }
                }
            }
            (f, t)
        })
        .collect();
    let mut f = [0.0; 3];
    let mut t = [0.0; 3];
    for (lf, lt) in layers {
        for k in 0..3 {
            f[k] += lf[k];
            t[k] += lt[k];
        }
    }
    (f, t)
}

/// The shell force and torque [N, N m] on a particle: the stress of `field` (with the
/// particles) minus that of `free` (the same device without them, on the same mesh) over
/// `shell` (see the module documentation); `eps_c` the liquid's relative permittivity (the
/// real part of eps* for AC fields).
pub fn shell_force(
    field: &FieldSolution,
    free: &FieldSolution,
    eps_c: f64,
    shell: &ShellGeometry,
    rule: &ShellRule,
) -> Result<([f64; 3], [f64; 3]), ForceError> {
    if field.mesh.p2_dims() != free.mesh.p2_dims() || field.mesh.size() != free.mesh.size() {
        return Err(ForceError(
            "shell force: the particle-free field lies on another mesh".into(),
        ));
    }
    let im = if field.is_complex() || free.is_complex() {
        if !(field.is_complex() && free.is_complex()) {
            return Err(ForceError(
                "shell force: one field is complex (AC), the other is not".into(),
            ));
        }
        Some((&field.phi_im[..], &free.phi_im[..]))
    } else {
        None
    };
    shell_force_nodal(&field.mesh, &field.phi, &free.phi, im, eps_c, shell, rule)
}

/// [`shell_force`] of a real field from the nodal potentials on `mesh` (nothing copied):
/// `phi` with the particles, `phi0` without them.
pub fn shell_force_real(
    mesh: &Mesh,
    phi: &[f64],
    phi0: &[f64],
    eps_c: f64,
    shell: &ShellGeometry,
    rule: &ShellRule,
) -> Result<([f64; 3], [f64; 3]), ForceError> {
    shell_force_nodal(mesh, phi, phi0, None, eps_c, shell, rule)
}

/// [`shell_force`] from the nodal potentials on `mesh` (nothing copied): `phi` with the
/// particles, `phi0` without them, and for an AC field `im`, their imaginary parts (in
/// that order): the time-averaged force and torque.
pub fn shell_force_nodal(
    mesh: &Mesh,
    phi: &[f64],
    phi0: &[f64],
    im: Option<(&[f64], &[f64])>,
    eps_c: f64,
    shell: &ShellGeometry,
    rule: &ShellRule,
) -> Result<([f64; 3], [f64; 3]), ForceError> {
    let mut lens = vec![phi.len(), phi0.len()];
    if let Some((a, b)) = im {
        lens.extend([a.len(), b.len()]);
    }
    if lens.iter().any(|&l| l != mesh.n_p2()) {
        return Err(ForceError(format!(
            "shell force: {lens:?} potential values for {} nodes",
            mesh.n_p2()
        )));
    }
    check_radii(shell)?;
    let (f, t) = shell_integral(mesh, phi, phi0, im, shell, rule);
    let c = super::EPS0 * eps_c;
    Ok((scale(c, f), scale(c, t)))
}

fn check_radii(shell: &ShellGeometry) -> Result<(), ForceError> {
    if !(shell.r1 > 0.0 && shell.r2 > shell.r1 && shell.r2.is_finite()) {
        return Err(ForceError(format!(
            "shell force: radii {:.4e} < r < {:.4e} m: need 0 < r1 < r2",
            shell.r1, shell.r2
        )));
    }
    Ok(())
}

/// A straight electrode edge inside a wall (the line where a Dirichlet patch meets the
/// insulating wall or another patch): the potential is singular there (|E| ~ r^(-1/2)) and
/// the discrete field is polluted within a cell or two of it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EdgeLine {
    /// One end of the edge (m).
    pub from: [f64; 3],
    /// The other end of the edge (m).
    pub to: [f64; 3],
}

impl EdgeLine {
    /// Distance from `x` to the segment.
    pub fn distance(&self, x: [f64; 3]) -> f64 {
        let d = [
            self.to[0] - self.from[0],
            self.to[1] - self.from[1],
            self.to[2] - self.from[2],
        ];
        let v = [
            x[0] - self.from[0],
            x[1] - self.from[1],
            x[2] - self.from[2],
        ];
        let dd = dot(d, d);
        let t = if dd > 0.0 {
            (dot(v, d) / dd).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let p = [v[0] - t * d[0], v[1] - t * d[1], v[2] - t * d[2]];
        dot(p, p).sqrt()
    }
}

/// The electrode edges of a scenario that lie inside a wall (sides of an electrode's
/// rectangle on the box's edges are not singular lines of the potential and are left out).
pub fn electrode_edges(sc: &crate::scenario::Scenario) -> Vec<EdgeLine> {
    sc.electrodes
        .iter()
        .flat_map(|e| edges_of(e, sc.domain.size))
        .map(|(_, _, line)| line)
        .collect()
}

/// The edges of one electrode that lie inside its wall (box of sides `size`): the tangential
/// axis the edge is at a fixed coordinate of, the side (0 lower, 1 upper) and the segment.
pub fn edges_of(
    e: &crate::scenario::Electrode,
    size: [f64; 3],
) -> impl Iterator<Item = (usize, usize, EdgeLine)> + '_ {
    let a = e.wall.axis();
    let w = if e.wall.is_upper() { size[a] } else { 0.0 };
    let [t0, t1] = e.wall.tangential_axes();
    [(t0, t1), (t1, t0)]
        .into_iter()
        .flat_map(|uv| [(uv, 0), (uv, 1)])
        .filter_map(move |((u, v), side)| {
            let c = e.extent[u][side];
            let tol = 1e-9 * size[u];
            if c <= tol || c >= size[u] - tol {
                return None;
            }
            let mut from = [0.0; 3];
            from[a] = w;
            from[u] = c;
            from[v] = e.extent[v][0];
            let mut to = from;
            to[v] = e.extent[v][1];
            Some((u, side, EdgeLine { from, to }))
        })
}

/// How the shell is placed, in cells h of the mesh at the particle (the smallest width of the
/// cell holding its centre). Chosen by measurement against body-fitted references
/// (docs/VALIDATION.md, "forces near walls and electrode edges").
#[derive(Clone, Debug, serde::Serialize)]
pub struct ShellOptions {
    /// r1 = a + `inner` h where the shell has room (the particle's cut cells pollute the
    /// element field within about a cell of its surface).
    pub inner: f64,
    /// The smallest inner offset, used where the shell is squeezed.
    pub inner_min: f64,
    /// The widest shell, r2 - a <= `outer_max` h.
    pub outer_max: f64,
    /// The narrowest shell, r2 - r1 >= `width_min` h.
    pub width_min: f64,
    /// r2 <= (distance to the nearest electrode edge) + `edge_reach` h: the shell stops at
    /// the singular line instead of enclosing its polluted neighbourhood.
    pub edge_reach: f64,
    /// Gauss points per direction of the quadrature ([`ShellRule::new`]).
    pub rule_points: usize,
}

impl Default for ShellOptions {
    fn default() -> Self {
        ShellOptions {
            inner: 0.5,
            inner_min: 0.25,
            outer_max: 3.0,
            width_min: 1.0,
            edge_reach: 0.375,
            rule_points: 4,
        }
    }
}

/// The shell of particle `i` of the spheres of `tree` (centres and radii \[m\]) on a mesh of
/// cell width `h` at the particle, with the electrode edges `edges`.
pub fn place_shell(
    tree: &SphereTree,
    i: usize,
    h: f64,
    edges: &[EdgeLine],
    opts: &ShellOptions,
) -> ShellGeometry {
    let (c, a) = (tree.center(i), tree.radius(i));
    let mut outer = opts.outer_max * h;
    let d_edge = edges
        .iter()
        .map(|e| e.distance(c))
        .fold(f64::INFINITY, f64::min);
    outer = outer.min(d_edge - a + opts.edge_reach * h);
    outer = outer.max((opts.inner_min + opts.width_min) * h);
    // The inner offset shrinks from `inner` to `inner_min` where the shell is squeezed to
    // less than `inner + width_min + 0.25` cells.
    let mut inner = (outer / h - opts.width_min - 0.25).clamp(opts.inner_min, opts.inner) * h;
    let r2 = a + outer;
    // The neighbours the radial shell would reach (within j's cut layer); a close one
    // squeezes the inner offset too, so that the two cut layers leave room between them.
    // The tree gives every sphere whose gap is below r2 - a + inner (and a margin for
    // rounding), the test below those it reaches.
    let dist = |cj: [f64; 3]| {
        let d = [cj[0] - c[0], cj[1] - c[1], cj[2] - c[2]];
        dot(d, d).sqrt()
    };
    let mut close = Vec::new();
    tree.within(i, (outer + inner) * (1.0 + 1e-9) + 1e-9 * a, &mut close);
    close.retain(|&j| r2 > dist(tree.center(j)) - tree.radius(j) - inner);
    for &j in &close {
        let gap = dist(tree.center(j)) - a - tree.radius(j);
        inner = inner.min((0.4 * gap).max(opts.inner_min * h));
    }
    let r1 = a + inner;
    let mut neighbours = vec![];
    for &j in &close {
        let (cj, aj) = (tree.center(j), tree.radius(j));
        let d = dist(cj);
        // On particle i and its cut layer t = r_j - r_i >= d - 2 r1; on j's, t <= 2 (a_j +
        // inner) - d: the rise fits between the two where the gap exceeds twice `inner`.
        let gap = d - a - aj;
        let (hi, lo) = (d - 2.0 * r1, 2.0 * (aj + inner) - d);
        let (t_mid, t_half) = if hi > lo {
            (0.5 * (hi + lo), 0.5 * (hi - lo))
        } else {
            (aj - a, 0.5 * gap.max(0.0))
        };
        neighbours.push(Neighbour {
            center: cj,
            t_mid,
            t_half: t_half.max(1e-3 * h),
        });
    }
    ShellGeometry {
        center: c,
        r1,
        r2,
        neighbours,
        edge_distance: d_edge,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The interpolant of an exact harmonic potential (a uniform field plus a dipole at the
    /// centre, the field of a sphere in a uniform field): the shell force of the dipole in the
    /// uniform field is zero, and that of the same dipole in a linear field is the exact
    /// (p . grad) E0. Checks the quadrature, the cut-off and the signs.
    fn dipole_in_linear_field(n: usize, c: [f64; 3], r1: f64, r2: f64) -> (f64, f64) {
        let size = [1.0, 1.0, 1.0];
        let mesh = Mesh::uniform(size, [n, n, n]);
        // E0 = -grad phi0 with phi0 = -(e0 . x) - (x^T q x) / 2, q symmetric traceless.
        let e0 = [0.3, -0.2, 1.0];
        let q = [[0.4, 0.1, 0.0], [0.1, -0.7, 0.2], [0.0, 0.2, 0.3]];
        let p = [0.02, -0.01, 0.03];
        let phi_free = |x: [f64; 3]| {
            let d = [x[0] - c[0], x[1] - c[1], x[2] - c[2]];
            let mut v = -dot(e0, d);
            for i in 0..3 {
                for j in 0..3 {
                    v -= 0.5 * q[i][j] * d[i] * d[j];
                }
            }
            v
        };
        // Dipole potential p . d / (4 pi |d|^3) (eps = 1): the force on it is (p . grad) E0
        // = q p, with the stress integrated at eps0 eps_c = 1.
        let phi_dip = |x: [f64; 3]| {
            let d = [x[0] - c[0], x[1] - c[1], x[2] - c[2]];
            let r = dot(d, d).sqrt().max(1e-3);
            dot(p, d) / (4.0 * std::f64::consts::PI * r * r * r)
        };
        let pts = mesh.p2_points();
        let phi0: Vec<f64> = pts.iter().map(|&x| phi_free(x)).collect();
        let phi: Vec<f64> = pts.iter().map(|&x| phi_free(x) + phi_dip(x)).collect();
        let rule = ShellRule::new(4).unwrap();
        let shell = ShellGeometry {
            center: c,
            r1,
            r2,
            neighbours: vec![],
            edge_distance: f64::INFINITY,
        };
        let (f, t) = shell_integral(&mesh, &phi, &phi0, None, &shell, &rule);
        let exact = [dot(q[0], p), dot(q[1], p), dot(q[2], p)];
        // The torque on a dipole: p x E0(c).
        let texact = cross(p, e0);
        let err =
            ((f[0] - exact[0]).powi(2) + (f[1] - exact[1]).powi(2) + (f[2] - exact[2]).powi(2))
                .sqrt()
                / dot(exact, exact).sqrt();
        let terr =
            ((t[0] - texact[0]).powi(2) + (t[1] - texact[1]).powi(2) + (t[2] - texact[2]).powi(2))
                .sqrt()
                / dot(texact, texact).sqrt();
        (err, terr)
    }

    #[test]
    fn shell_integral_of_a_dipole_in_a_linear_field_is_the_exact_force() {
        // Measured 4.6e-5 for both (the shell 4.8-8.4 cells from the singularity).
        let (err, terr) = dipole_in_linear_field(24, [0.5, 0.5, 0.5], 0.2, 0.35);
        assert!(err < 2e-4, "force error {err:.2e}");
        assert!(terr < 2e-4, "torque error {terr:.2e}");
    }

    /// The same with the shell cut by the wall x = 0 (the centre 0.2 from it, r1 = 0.15, r2 = 0.35): the
    /// wall term closes the surface.
    #[test]
    fn the_wall_term_closes_a_shell_cut_by_a_wall() {
        // The P2 interpolant of the dipole 3.6 cells (at 24 cells) from its singularity limits
        // the accuracy: measured 3.4e-3 at 24 cells, 1.2e-3 at 48.
        let (e24, t24) = dipole_in_linear_field(24, [0.2, 0.45, 0.55], 0.15, 0.35);
        let (e48, t48) = dipole_in_linear_field(48, [0.2, 0.45, 0.55], 0.15, 0.35);
        assert!(
            e48 < 1.5e-3 && e48 < 0.5 * e24,
            "force errors {e24:.2e} / {e48:.2e}"
        );
        assert!(
            t48 < 1.5e-3 && t48 < 0.5 * t24,
            "torque errors {t24:.2e} / {t48:.2e}"
        );
    }

    #[test]
    fn the_cage_has_eight_edge_lines_inside_its_walls() {
        let sc = crate::scenario::Scenario::from_toml_str(include_str!(
            "../../../../scenarios/cage.toml"
        ))
        .unwrap();
        let edges = electrode_edges(&sc);
        // Four electrodes, each with two edges inside its wall (the electrodes span the
        // whole depth in y: those sides lie on the box's edges).
        assert_eq!(edges.len(), 8);
        // The lower edge of the x- electrode: x = 0, z = 0.25 mm, all y.
        let x = [0.104e-3, 0.25e-3, 0.206e-3];
        let d = edges
            .iter()
            .map(|e| e.distance(x))
            .fold(f64::INFINITY, f64::min);
        assert!((d - (0.104e-3f64.hypot(0.044e-3))).abs() < 1e-12, "{d:e}");
    }

    #[test]
    fn the_shell_stops_at_an_electrode_edge_and_a_neighbour_cuts_it() {
        let opts = ShellOptions::default();
        let h = 1.0;
        let a = 1.6;
        // Far from everything: the widest shell.
        let g = place_shell(&SphereTree::new(&[[10.0; 3]], &[a]), 0, h, &[], &opts);
        assert!((g.r1 - (a + opts.inner * h)).abs() < 1e-12);
        assert!((g.r2 - (a + opts.outer_max * h)).abs() < 1e-12);
        assert!(g.neighbours.is_empty());
        // An edge 2 cells from the surface: r2 = edge distance + reach.
        let edge = EdgeLine {
            from: [10.0 + a + 2.0, -100.0, 10.0],
            to: [10.0 + a + 2.0, 100.0, 10.0],
        };
        let g = place_shell(&SphereTree::new(&[[10.0; 3]], &[a]), 0, h, &[edge], &opts);
        assert!((g.r2 - (a + 2.0 + opts.edge_reach * h)).abs() < 1e-12);
        assert!(g.r1 < g.r2 - opts.width_min * h + 1e-12);
        // An edge on the surface: the narrowest shell.
        let edge = EdgeLine {
            from: [10.0 + a, -100.0, 10.0],
            to: [10.0 + a, 100.0, 10.0],
        };
        let g = place_shell(&SphereTree::new(&[[10.0; 3]], &[a]), 0, h, &[edge], &opts);
        assert!((g.r1 - (a + opts.inner_min * h)).abs() < 1e-12);
        assert!((g.r2 - g.r1 - opts.width_min * h).abs() < 1e-12);
        // A neighbour 0.5 a away: g is 1 on this particle and its cut layer, 0 on the other's.
        let c = [[10.0; 3], [10.0 + 2.5 * a, 10.0, 10.0]];
        let g = place_shell(&SphereTree::new(&c, &[a, a]), 0, h, &[], &opts);
        assert_eq!(g.neighbours.len(), 1);
        let near_i = [10.0 + a + opts.inner_min * h, 10.0, 10.0];
        let near_j = [10.0 + 1.5 * a - opts.inner_min * h, 10.0, 10.0];
        assert_eq!(g.cutoff(near_i).0, 1.0);
        assert_eq!(g.cutoff(near_j).0, 0.0);
        // Off the axis, where only the radial cut-off acts, g falls from 1 to 0.
        let (g_mid, grad) = g.cutoff([10.0, 10.0 + 0.5 * (g.r1 + g.r2), 10.0]);
        assert!(g_mid > 0.0 && g_mid < 1.0 && grad[1] < 0.0);
    }

    /// grad g by central differences, with a neighbour (the product rule of `cutoff`).
    #[test]
    fn the_cutoff_gradient_is_the_derivative_of_the_cutoff() {
        let a = 1.6;
        let c = [[10.0; 3], [10.0 + 2.5 * a, 10.4, 9.8]];
        let g = place_shell(
            &SphereTree::new(&c, &[a, 1.2 * a]),
            0,
            1.0,
            &[],
            &ShellOptions::default(),
        );
        assert_eq!(g.neighbours.len(), 1);
        let mut checked = 0;
        for k in 0..40 {
            // Points on spirals around the centre between 1.5 and 4.5 from it.
            let t = k as f64 * 0.61;
            let r = 1.5 + 3.0 * (k as f64 / 40.0);
            let z = (k as f64 / 20.0) - 1.0;
            let s = (1.0 - z * z).max(0.0).sqrt();
            let x = [10.0 + r * s * t.cos(), 10.0 + r * s * t.sin(), 10.0 + r * z];
            let (v, grad) = g.cutoff(x);
            if v == 0.0 || v == 1.0 {
                continue;
            }
            checked += 1;
            for k in 0..3 {
                let (mut xp, mut xm) = (x, x);
                xp[k] += 1e-6;
                xm[k] -= 1e-6;
                let fd = (g.cutoff(xp).0 - g.cutoff(xm).0) / 2e-6;
                assert!(
                    (fd - grad[k]).abs() < 1e-6 * (1.0 + fd.abs()),
                    "{x:?} {k}: {fd} vs {}",
                    grad[k]
                );
            }
        }
        assert!(checked >= 8, "only {checked} points in the transition");
    }
}
