//! P2 Lagrange elements on the tetrahedra of [`Mesh`](crate::mesh::Mesh): basis, quadrature, element kernels.
//!
//! Everything here is local: a kernel receives one cell (its widths, its reflection flags, its
//! coefficient) and returns the 27 x 27 matrix on the cell's 3x3x3 block of P2 nodes, or the
//! values of a function at points; it never sees the global numbering ([`crate::assembly`]
//! does).
//!
//! Because every cell is an axis-aligned box split in the same way, the stiffness of a cell
//! with a constant coefficient is `eps * sum_k (hx hy hz / h_k^2) R_k`, with three reference
//! matrices `R_k` per reflection pattern (the gradient in physical space is the reference one
//! scaled by `1/h_k` along axis k). In cells cut by a particle surface, recursive
//! sub-tetrahedra ([`cut_tet_moments`]) give each tetrahedron the part inside the sphere, and
//! [`add_sphere_delta`] turns that into the stiffness change.

use crate::linalg::vec3::dist2;
use crate::mesh::{block_coords, tet_block_nodes, PERMS, TET_EDGES};

/// The degree-2 four-point rule on a tetrahedron: barycentric points and weights (sum 1).
pub fn tet_rule_deg2() -> [([f64; 4], f64); 4] {
    let a = 0.585_410_196_624_968_5;
    let b = 0.138_196_601_125_010_5;
    [
        ([a, b, b, b], 0.25),
        ([b, a, b, b], 0.25),
        ([b, b, a, b], 0.25),
        ([b, b, b, a], 0.25),
    ]
}

/// Gauss-Legendre nodes and weights on [0, 1].
pub fn gauss_legendre_01(n: usize) -> Vec<(f64, f64)> {
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        // Newton on P_n from the Chebyshev-like initial guess.
        let mut x = (std::f64::consts::PI * (i as f64 + 0.75) / (n as f64 + 0.5)).cos();
        let mut dp = 0.0;
        for _ in 0..100 {
            let (mut p0, mut p1) = (1.0, x);
            for k in 2..=n {
                let p2 = ((2 * k - 1) as f64 * x * p1 - (k - 1) as f64 * p0) / k as f64;
                p0 = p1;
                p1 = p2;
            }
            let pn = if n == 0 { 1.0 } else { p1 };
            let pm = if n == 1 { 1.0 } else { p0 };
            dp = n as f64 * (x * pn - pm) / (x * x - 1.0);
            let dx = pn / dp;
            x -= dx;
            if dx.abs() < 1e-16 {
                break;
            }
        }
        let w = 2.0 / ((1.0 - x * x) * dp * dp);
        out.push((0.5 * (1.0 - x), 0.5 * w));
    }
    out
}

/// A conical-product (Duffy-collapsed Gauss) rule on the tetrahedron with `n` points per
/// direction, exact for polynomials of degree `2n - 3` or less: barycentric points, weights
/// summing to 1.
pub fn tet_rule_collapsed(n: usize) -> Vec<([f64; 4], f64)> {
    let g = gauss_legendre_01(n);
    let mut out = Vec::with_capacity(n * n * n);
    for &(u, wu) in &g {
        for &(v, wv) in &g {
            for &(w, ww) in &g {
                let x = u;
                let y = v * (1.0 - u);
                let z = w * (1.0 - u) * (1.0 - v);
                let jac = (1.0 - u) * (1.0 - u) * (1.0 - v);
                // Reference tet volume 1/6: weight fraction = 6 * w * jac.
                out.push(([1.0 - x - y - z, x, y, z], 6.0 * wu * wv * ww * jac));
            }
        }
    }
    out
}

/// P2 basis values at barycentric point `l` (VTK order).
pub fn p2_values(l: [f64; 4]) -> [f64; 10] {
    let mut v = [0.0; 10];
    for i in 0..4 {
        v[i] = l[i] * (2.0 * l[i] - 1.0);
    }
    for (e, [a, b]) in TET_EDGES.iter().enumerate() {
        v[4 + e] = 4.0 * l[*a] * l[*b];
    }
    v
}

/// Derivatives of the P2 basis with respect to the barycentric coordinates: `d[a][k]`.
pub fn p2_dbary(l: [f64; 4]) -> [[f64; 4]; 10] {
    let mut d = [[0.0; 4]; 10];
    for i in 0..4 {
        d[i][i] = 4.0 * l[i] - 1.0;
    }
    for (e, [a, b]) in TET_EDGES.iter().enumerate() {
        d[4 + e][*a] = 4.0 * l[*b];
        d[4 + e][*b] = 4.0 * l[*a];
    }
    d
}

/// Geometry of tetrahedron `t` of a cell with widths `h` and reflection flags `r`:
/// gradients of the barycentric coordinates, volume, and the cell-local coordinates (in
/// \[0,1\]^3, cell frame) of its four vertices.
#[derive(Clone, Copy, Debug)]
pub struct TetGeom {
    /// Gradients of the four barycentric coordinates (1/m).
    pub grad_bary: [[f64; 3]; 4],
    /// Volume (m^3).
    pub volume: f64,
    /// Cell-local coordinates of the four vertices (in \[0,1\]^3).
    pub corners: [[f64; 3]; 4],
}

/// The geometry of tetrahedron `t` of a cell with widths `h` (m) and reflection flags `r`.
pub fn tet_geom(h: [f64; 3], r: usize, t: usize) -> TetGeom {
    let p = PERMS[t];
    let s = [
        if r & 1 == 1 { -1.0 } else { 1.0 },
        if (r >> 1) & 1 == 1 { -1.0 } else { 1.0 },
        if (r >> 2) & 1 == 1 { -1.0 } else { 1.0 },
    ];
    // In the reflected frame xi': l0 = 1 - xi'_p0, l1 = xi'_p0 - xi'_p1, l2 = xi'_p1 - xi'_p2, l3 = xi'_p2.
    let mut g = [[0.0; 3]; 4];
    g[0][p[0]] = -1.0;
    g[1][p[0]] = 1.0;
    g[1][p[1]] = -1.0;
    g[2][p[1]] = 1.0;
    g[2][p[2]] = -1.0;
    g[3][p[2]] = 1.0;
    for gv in g.iter_mut() {
        for k in 0..3 {
            gv[k] *= s[k] / h[k];
        }
    }
    let nodes = tet_block_nodes(r, t);
    let mut corners = [[0.0; 3]; 4];
    for v in 0..4 {
        let b = block_coords(nodes[v]);
        corners[v] = [0.5 * b[0] as f64, 0.5 * b[1] as f64, 0.5 * b[2] as f64];
    }
    TetGeom {
        grad_bary: g,
        volume: h[0] * h[1] * h[2] / 6.0,
        corners,
    }
}

/// Physical gradients of the ten P2 basis functions at barycentric point `l`.
pub fn p2_grads(geom: &TetGeom, l: [f64; 4]) -> [[f64; 3]; 10] {
    let d = p2_dbary(l);
    let mut out = [[0.0; 3]; 10];
    for a in 0..10 {
        for k in 0..4 {
            if d[a][k] != 0.0 {
                for c in 0..3 {
                    out[a][c] += d[a][k] * geom.grad_bary[k][c];
                }
            }
        }
    }
    out
}

/// Dense 27x27 cell matrix on the 3x3x3 node block.
pub type CellMatrix = [[f64; 27]; 27];

/// Reference data shared by every cell: per reflection pattern, the three axis stiffness
/// matrices of the unit cube and the list of coupled node pairs.
pub struct CellReference {
    /// `axis[r][k]`: integral over the unit cube of d_k(phi_a) d_k(phi_b).
    pub axis: Vec<[Box<CellMatrix>; 3]>,
    /// `pairs[r]`: block node pairs (a, b) that share a tetrahedron.
    pub pairs: Vec<Vec<(u8, u8)>>,
    /// `axis_pairs[r][k][p]`: `axis[r][k]` at pair p.
    pub axis_pairs: Vec<[Vec<f64>; 3]>,
}

impl CellReference {
    /// The reference data of all 8 reflection patterns.
    pub fn new() -> Self {
        let mut axis = Vec::with_capacity(8);
        let mut pairs = Vec::with_capacity(8);
        for r in 0..8 {
            let mut mats: [Box<CellMatrix>; 3] = [
                Box::new([[0.0; 27]; 27]),
                Box::new([[0.0; 27]; 27]),
                Box::new([[0.0; 27]; 27]),
            ];
            let mut coupled = [[false; 27]; 27];
            for t in 0..6 {
                let geom = tet_geom([1.0, 1.0, 1.0], r, t);
                let nodes = tet_block_nodes(r, t);
                for &a in &nodes {
                    for &b in &nodes {
                        coupled[a][b] = true;
                    }
                }
                for (l, w) in tet_rule_deg2() {
                    let g = p2_grads(&geom, l);
                    for i in 0..10 {
                        for j in 0..10 {
                            for (k, m) in mats.iter_mut().enumerate() {
                                m[nodes[i]][nodes[j]] += w * geom.volume * g[i][k] * g[j][k];
                            }
                        }
                    }
                }
            }
            let mut list = Vec::new();
            for (a, row) in coupled.iter().enumerate() {
                for (b, &c) in row.iter().enumerate() {
                    if c {
                        list.push((a as u8, b as u8));
                    }
                }
            }
            axis.push(mats);
            pairs.push(list);
        }
        let axis_pairs = (0..8)
            .map(|r| {
                let g = |k: usize| {
                    pairs[r]
                        .iter()
                        .map(|&(a, b): &(u8, u8)| axis[r][k][a as usize][b as usize])
                        .collect::<Vec<f64>>()
                };
                [g(0), g(1), g(2)]
            })
            .collect();
        CellReference {
            axis,
            pairs,
            axis_pairs,
        }
    }

    /// Stiffness of a cell with constant coefficient `eps`, one value per coupled pair
    /// (overwrites `out`).
    pub fn constant_pairs(&self, r: usize, h: [f64; 3], eps: f64, out: &mut [f64]) {
        let v = h[0] * h[1] * h[2];
        let w = [
            eps * v / (h[0] * h[0]),
            eps * v / (h[1] * h[1]),
            eps * v / (h[2] * h[2]),
        ];
        let [m0, m1, m2] = &self.axis_pairs[r];
        for (p, o) in out.iter_mut().enumerate() {
            *o = w[0] * m0[p] + w[1] * m1[p] + w[2] * m2[p];
        }
    }

    /// Stiffness of a cell with constant coefficient `eps`, added into `out` (pairs only).
    pub fn add_constant(&self, r: usize, h: [f64; 3], eps: f64, out: &mut CellMatrix) {
        let v = h[0] * h[1] * h[2];
        let w = [
            eps * v / (h[0] * h[0]),
            eps * v / (h[1] * h[1]),
            eps * v / (h[2] * h[2]),
        ];
        let m = &self.axis[r];
        for &(a, b) in &self.pairs[r] {
            let (a, b) = (a as usize, b as usize);
            out[a][b] += w[0] * m[0][a][b] + w[1] * m[1][a][b] + w[2] * m[2][a][b];
        }
    }
}

impl Default for CellReference {
    fn default() -> Self {
        Self::new()
    }
}

/// A sphere of permittivity `eps` (relative) in the cell-local frame is described by its
/// centre and radius in physical coordinates; the caller supplies the cell origin.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sphere {
    /// Centre (m).
    pub center: [f64; 3],
    /// Radius (m).
    pub radius: f64,
    /// Relative permittivity.
    pub eps: f64,
}

/// Moments of the part of a tetrahedron inside a sphere, in the tetrahedron's barycentric
/// coordinates: `m[0][0]` = volume, `m[0][i+1]` = integral of l_i, `m[i+1][j+1]` = integral of
/// l_i l_j (a symmetric 5x5 matrix over (1, l0..l3)).
pub type Moments = [[f64; 5]; 5];

/// Exact moments of a whole (sub-)tetrahedron whose vertices have parent barycentric
/// coordinates `pv`, volume `vol`.
fn full_moments(pv: &[[f64; 4]; 4], vol: f64, m: &mut Moments) {
    // For linear f, g on a tetrahedron: int f g = vol/20 (sum_a f_a g_a + sum_a f_a sum_b g_b),
    // int f = vol/4 sum_a f_a.
    let mut s = [0.0; 4];
    for v in pv {
        for i in 0..4 {
            s[i] += v[i];
        }
    }
    m[0][0] += vol;
    for i in 0..4 {
        m[0][i + 1] += vol * s[i] / 4.0;
        m[i + 1][0] += vol * s[i] / 4.0;
        for j in 0..4 {
            let mut ff = 0.0;
            for v in pv {
                ff += v[i] * v[j];
            }
            m[i + 1][j + 1] += vol / 20.0 * (ff + s[i] * s[j]);
        }
    }
}

/// Moments of the part of a tetrahedron (physical vertices `x`) inside `sphere`, by recursive
/// subdivision: sub-tetrahedra wholly inside count exactly, wholly outside not at all, and
/// those still cut at `depth` are integrated with the four-point rule and the indicator of the
/// sphere at its points. `depth = 0` is plain four-point quadrature of the indicator.
///
/// Sub-tetrahedra are Bey's eight children (four corners and the inner octahedron split along
/// one diagonal), all of volume 1/8, so the rule stays exact for every uncut child.
pub fn cut_tet_moments(x: &[[f64; 3]; 4], vol: f64, sphere: &Sphere, depth: u32) -> Moments {
    let mut m = [[0.0; 5]; 5];
    let id = [
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ];
    recurse(x, &id, vol, sphere, depth, &mut m);
    m
}

fn to_phys(x: &[[f64; 3]; 4], l: &[f64; 4]) -> [f64; 3] {
    let mut p = [0.0; 3];
    for v in 0..4 {
        for k in 0..3 {
            p[k] += l[v] * x[v][k];
        }
    }
    p
}

/// Where a tetrahedron lies with respect to a sphere.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub enum Side {
    /// Entirely inside the sphere.
    Inside,
    /// Entirely outside the sphere.
    Outside,
    /// Cut by the sphere's surface.
    Cut,
}

/// Classify a tetrahedron (physical vertices) against a sphere: inside when all vertices are
/// inside (the ball is convex), outside when its bounding ball misses the sphere.
pub fn classify_tet(p: &[[f64; 3]; 4], s: &Sphere) -> Side {
    let r2 = s.radius * s.radius;
    if p.iter().all(|&q| dist2(q, s.center) < r2) {
        return Side::Inside;
    }
    let mut c = [0.0; 3];
    for q in p {
        for k in 0..3 {
            c[k] += 0.25 * q[k];
        }
    }
    let rb = p.iter().map(|&q| dist2(q, c)).fold(0.0, f64::max).sqrt();
    if dist2(c, s.center).sqrt() - rb >= s.radius {
        Side::Outside
    } else {
        Side::Cut
    }
}

fn recurse(
    x: &[[f64; 3]; 4],
    pv: &[[f64; 4]; 4],
    vol: f64,
    s: &Sphere,
    depth: u32,
    m: &mut Moments,
) {
    let phys = [
        to_phys(x, &pv[0]),
        to_phys(x, &pv[1]),
        to_phys(x, &pv[2]),
        to_phys(x, &pv[3]),
    ];
    match classify_tet(&phys, s) {
        Side::Inside => full_moments(pv, vol, m),
        Side::Outside => {}
        Side::Cut if depth == 0 => {
            let r2 = s.radius * s.radius;
            for (l, w) in tet_rule_deg2() {
                let mut lp = [0.0; 4];
                for v in 0..4 {
                    for i in 0..4 {
                        lp[i] += l[v] * pv[v][i];
                    }
                }
                if dist2(to_phys(x, &lp), s.center) < r2 {
                    let wv = w * vol;
                    m[0][0] += wv;
                    for i in 0..4 {
                        m[0][i + 1] += wv * lp[i];
                        m[i + 1][0] += wv * lp[i];
                        for j in 0..4 {
                            m[i + 1][j + 1] += wv * lp[i] * lp[j];
                        }
                    }
                }
            }
        }
        Side::Cut => {
            let mid = |a: usize, b: usize| {
                let mut q = [0.0; 4];
                for i in 0..4 {
                    q[i] = 0.5 * (pv[a][i] + pv[b][i]);
                }
                q
            };
            let (p0, p1, p2, p3) = (pv[0], pv[1], pv[2], pv[3]);
            let (m01, m02, m03, m12, m13, m23) = (
                mid(0, 1),
                mid(0, 2),
                mid(0, 3),
                mid(1, 2),
                mid(1, 3),
                mid(2, 3),
            );
            let children = [
                [p0, m01, m02, m03],
                [m01, p1, m12, m13],
                [m02, m12, p2, m23],
                [m03, m13, m23, p3],
                [m01, m02, m03, m13],
                [m01, m02, m12, m13],
                [m02, m03, m13, m23],
                [m02, m12, m13, m23],
            ];
            for ch in &children {
                recurse(x, ch, vol / 8.0, s, depth - 1, m);
            }
        }
    }
}

/// `int D_ak D_bl` over a region with moments `m`, where D_ak = d phi_a / d l_k is linear in
/// l, as a `[10][4][10][4]` table flattened to 40x40, then contracted with the barycentric
/// gradient products `gg[k][l] = grad l_k . grad l_l` into a 10x10 matrix.
pub fn stiffness_from_moments(m: &Moments, gg: &[[f64; 4]; 4]) -> [[f64; 10]; 10] {
    // Coefficients of D_ak(l) = c[a][k][0] + sum_i c[a][k][i+1] l_i.
    let mut c = [[[0.0f64; 5]; 4]; 10];
    for i in 0..4 {
        c[i][i][0] = -1.0;
        c[i][i][i + 1] = 4.0;
    }
    for (e, [a, b]) in TET_EDGES.iter().enumerate() {
        c[4 + e][*a][*b + 1] = 4.0;
        c[4 + e][*b][*a + 1] = 4.0;
    }
    // u[a][k] = M c[a][k]
    let mut u = [[[0.0f64; 5]; 4]; 10];
    for a in 0..10 {
        for k in 0..4 {
            for p in 0..5 {
                let mut s = 0.0;
                for q in 0..5 {
                    s += m[p][q] * c[a][k][q];
                }
                u[a][k][p] = s;
            }
        }
    }
    let mut out = [[0.0; 10]; 10];
    for a in 0..10 {
        for b in a..10 {
            let mut s = 0.0;
            for k in 0..4 {
                for l in 0..4 {
                    if gg[k][l] == 0.0 {
                        continue;
                    }
                    let mut f = 0.0;
                    for p in 0..5 {
                        f += c[b][l][p] * u[a][k][p];
                    }
                    s += gg[k][l] * f;
                }
            }
            out[a][b] = s;
            out[b][a] = s;
        }
    }
    out
}

/// Barycentric gradient products of a tetrahedron.
pub fn grad_products(geom: &TetGeom) -> [[f64; 4]; 4] {
    let mut gg = [[0.0; 4]; 4];
    for k in 0..4 {
        for l in 0..4 {
            gg[k][l] = (0..3)
                .map(|c| geom.grad_bary[k][c] * geom.grad_bary[l][c])
                .sum();
        }
    }
    gg
}

/// One sphere's part of a tetrahedron that it cuts.
#[derive(Clone, Copy, Debug)]
pub struct TetShare {
    /// The sphere's index in the list given to [`visit_sphere_cell`].
    pub sphere: usize,
    /// The moments of the part inside the sphere ([`cut_tet_moments`]).
    pub moments: Moments,
    /// The volume fraction of the tetrahedron inside the sphere.
    pub frac: f64,
    /// The sphere's outward unit normal at the tetrahedron's centroid (the laminate's normal).
    pub normal: [f64; 3],
}

/// What spheres do to one cell, as [`visit_sphere_cell`] reports it.
pub enum SpherePart<'a> {
    /// Sphere `i` contains the whole cell.
    Inside(usize),
    /// A tetrahedron of the cell (its geometry and its ten nodes in the cell's block) cut by
    /// the spheres in `shares` (one entry each, in sphere order; usually one, two where
    /// particles nearly touch).
    Cut(&'a TetGeom, [usize; 10], &'a [TetShare]),
}

/// Visits the spheres' effect on the cell with reflection pattern `r`, lower corner `origin`
/// and widths `h`: `visit(Inside(i))` for each sphere containing the whole cell, then
/// `visit(Cut(..))` once for each of the six tetrahedra that any sphere cuts, with every
/// sphere's share of it. A tetrahedron cut by two spheres is visited once, so that its
/// permittivity can be averaged over both particles and the liquid together (adding two
/// one-sphere averages would count the liquid's part twice). Returns false when no sphere
/// touches the cell.
pub fn visit_sphere_cell(
    r: usize,
    origin: [f64; 3],
    h: [f64; 3],
    spheres: &[Sphere],
    depth: u32,
    mut visit: impl FnMut(SpherePart),
) -> bool {
    let mut touched = false;
    let mut near = vec![];
    for (i, s) in spheres.iter().enumerate() {
        match classify_box(origin, h, s) {
            Side::Outside => {}
            Side::Inside => {
                visit(SpherePart::Inside(i));
                touched = true;
            }
            Side::Cut => near.push(i),
        }
    }
    if near.is_empty() {
        return touched;
    }
    let mut shares = Vec::with_capacity(near.len());
    for t in 0..6 {
        let geom = tet_geom(h, r, t);
        let mut x = [[0.0; 3]; 4];
        for v in 0..4 {
            for k in 0..3 {
                x[v][k] = origin[k] + geom.corners[v][k] * h[k];
            }
        }
        let mut c = [0.0; 3];
        for v in &x {
            for k in 0..3 {
                c[k] += 0.25 * v[k];
            }
        }
        shares.clear();
        for &i in &near {
            let s = &spheres[i];
            if classify_tet(&x, s) == Side::Outside {
                continue;
            }
            let m = cut_tet_moments(&x, geom.volume, s, depth);
            if m[0][0] == 0.0 {
                continue;
            }
            let mut nrm = [c[0] - s.center[0], c[1] - s.center[1], c[2] - s.center[2]];
            let len = (nrm[0] * nrm[0] + nrm[1] * nrm[1] + nrm[2] * nrm[2]).sqrt();
            if len > 0.0 {
                nrm.iter_mut().for_each(|v| *v /= len);
            }
            shares.push(TetShare {
                sphere: i,
                moments: m,
                frac: m[0][0] / geom.volume,
                normal: nrm,
            });
        }
        if !shares.is_empty() {
            touched = true;
            visit(SpherePart::Cut(&geom, tet_block_nodes(r, t), &shares));
        }
    }
    touched
}

/// The laminate (subpixel) average's normal projector of a cut tetrahedron: `n n^T` of the
/// one sphere cutting it, the fraction-weighted mean of the spheres' projectors where several
/// do. A convex combination of projectors has its eigenvalues in [0, 1], so the tensor
/// `arith (I - N) + harm N` has its eigenvalues between the harmonic and the arithmetic mean
/// and stays positive definite (Farjadpour et al., Opt. Lett. 31:2972, 2006, for the
/// one-interface average).
pub fn laminate_projector(shares: &[TetShare]) -> [[f64; 3]; 3] {
    let total: f64 = shares.iter().map(|s| s.frac).sum();
    let mut p = [[0.0; 3]; 3];
    for s in shares {
        let w = if shares.len() == 1 {
            1.0
        } else {
            s.frac / total
        };
        for a in 0..3 {
            for b in 0..3 {
                p[a][b] += w * s.normal[a] * s.normal[b];
            }
        }
    }
    p
}

/// Adds the stiffness of a constant tensor coefficient `d` on one tetrahedron (`int (d grad
/// phi_i) . grad phi_j`, by the degree-2 rule: the gradients are linear) into the cell's
/// matrix at its ten `nodes`.
pub fn add_tensor_stiffness(
    geom: &TetGeom,
    nodes: &[usize; 10],
    d: &[[f64; 3]; 3],
    out: &mut CellMatrix,
) {
    for (l, w) in tet_rule_deg2() {
        let g = p2_grads(geom, l);
        for i in 0..10 {
            let mut dg = [0.0; 3];
            for a in 0..3 {
                for b in 0..3 {
                    dg[a] += d[a][b] * g[i][b];
                }
            }
            for j in 0..10 {
                out[nodes[j]][nodes[i]] +=
                    w * geom.volume * (dg[0] * g[j][0] + dg[1] * g[j][1] + dg[2] * g[j][2]);
            }
        }
    }
}

/// The change of a cell's stiffness caused by spheres, added into `out`: `(eps_p - eps_c)`
/// times the stiffness of tetrahedra wholly inside a sphere; in cut tetrahedra either the
/// same restricted to the part inside each sphere (`laminate = false`, from the sub-tetrahedron
/// moments) or the stiffness of the laminate-average permittivity tensor minus eps_c
/// (`laminate = true`): across the surface the permittivities act in series (harmonic mean),
/// along it in parallel (arithmetic mean), over the liquid and every particle's fraction.
/// Returns false when no sphere touches the cell (nothing added).
#[allow(clippy::too_many_arguments)]
pub fn add_sphere_delta(
    reference: &CellReference,
    r: usize,
    origin: [f64; 3],
    h: [f64; 3],
    eps_c: f64,
    spheres: &[Sphere],
    depth: u32,
    laminate: bool,
    out: &mut CellMatrix,
) -> bool {
    visit_sphere_cell(r, origin, h, spheres, depth, |part| match part {
        SpherePart::Inside(i) => reference.add_constant(r, h, spheres[i].eps - eps_c, out),
        SpherePart::Cut(geom, nodes, shares) => {
            let frac: f64 = shares.iter().map(|s| s.frac).sum();
            if laminate && frac < 1.0 - 1e-12 {
                let arith = shares
                    .iter()
                    .fold(0.0, |a, s| a + s.frac * spheres[s.sphere].eps)
                    + (1.0 - frac) * eps_c;
                let harm = 1.0
                    / (shares
                        .iter()
                        .fold(0.0, |a, s| a + s.frac / spheres[s.sphere].eps)
                        + (1.0 - frac) / eps_c);
                let n = laminate_projector(shares);
                let mut d = [[0.0; 3]; 3];
                for a in 0..3 {
                    for b in 0..3 {
                        let id = if a == b { 1.0 } else { 0.0 };
                        d[a][b] = arith * (id - n[a][b]) + harm * n[a][b] - eps_c * id;
                    }
                }
                add_tensor_stiffness(geom, &nodes, &d, out);
            } else {
                let gg = grad_products(geom);
                for s in shares {
                    let de = spheres[s.sphere].eps - eps_c;
                    let k = stiffness_from_moments(&s.moments, &gg);
                    for i in 0..10 {
                        for j in 0..10 {
                            out[nodes[i]][nodes[j]] += de * k[i][j];
                        }
                    }
                }
            }
        }
    })
}

/// Volume fraction of a tetrahedron (physical vertices) inside any of the spheres and the
/// mean relative permittivity over it (for output).
pub fn tet_mean_eps(
    x: &[[f64; 3]; 4],
    vol: f64,
    eps_c: f64,
    spheres: &[Sphere],
    depth: u32,
) -> f64 {
    let mut eps = eps_c;
    for s in spheres {
        if classify_tet(x, s) == Side::Outside {
            continue;
        }
        let m = cut_tet_moments(x, vol, s, depth);
        eps += (s.eps - eps_c) * m[0][0] / vol;
    }
    eps
}

/// Squared distances from `center` to the nearest and the farthest point of the box with lower
/// corner `origin` and widths `h`.
pub fn box_distances2(origin: [f64; 3], h: [f64; 3], center: [f64; 3]) -> (f64, f64) {
    let mut dmin = 0.0;
    let mut dmax = 0.0;
    for k in 0..3 {
        let lo = origin[k] - center[k];
        let hi = origin[k] + h[k] - center[k];
        let near = if lo > 0.0 {
            lo
        } else if hi < 0.0 {
            -hi
        } else {
            0.0
        };
        let far = lo.abs().max(hi.abs());
        dmin += near * near;
        dmax += far * far;
    }
    (dmin, dmax)
}

/// Where a cell (box) lies with respect to a sphere.
pub fn classify_box(origin: [f64; 3], h: [f64; 3], s: &Sphere) -> Side {
    let (dmin, dmax) = box_distances2(origin, h, s.center);
    let r2 = s.radius * s.radius;
    if dmax < r2 {
        Side::Inside
    } else if dmin >= r2 {
        Side::Outside
    } else {
        Side::Cut
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn collapsed_rule_integrates_monomials_exactly() {
        // int over the unit tet of x^a y^b z^c = a! b! c! / (a+b+c+3)!
        let fact = |n: u32| (1..=n).map(|k| k as f64).product::<f64>();
        let rule = tet_rule_collapsed(4); // degree 5
        for a in 0..=5u32 {
            for b in 0..=(5 - a) {
                for c in 0..=(5 - a - b) {
                    let exact = fact(a) * fact(b) * fact(c) / fact(a + b + c + 3);
                    let q: f64 = rule
                        .iter()
                        .map(|(l, w)| {
                            w / 6.0
                                * l[1].powi(a as i32)
                                * l[2].powi(b as i32)
                                * l[3].powi(c as i32)
                        })
                        .sum();
                    assert!((q - exact).abs() < 1e-14, "{a} {b} {c}");
                }
            }
        }
    }

    #[test]
    fn deg2_rule_is_exact_for_quadratics() {
        let fact = |n: u32| (1..=n).map(|k| k as f64).product::<f64>();
        for a in 0..=2u32 {
            for b in 0..=(2 - a) {
                let exact = fact(a) * fact(b) / fact(a + b + 3);
                let q: f64 = tet_rule_deg2()
                    .iter()
                    .map(|(l, w)| w / 6.0 * l[1].powi(a as i32) * l[2].powi(b as i32))
                    .sum();
                assert!((q - exact).abs() < 1e-15);
            }
        }
    }

    #[test]
    fn p2_basis_is_nodal_and_sums_to_one() {
        let nodes: Vec<[f64; 4]> = {
            let mut v = vec![
                [1.0, 0.0, 0.0, 0.0],
                [0.0, 1.0, 0.0, 0.0],
                [0.0, 0.0, 1.0, 0.0],
                [0.0, 0.0, 0.0, 1.0],
            ];
            for [a, b] in TET_EDGES {
                let mut l = [0.0; 4];
                l[a] = 0.5;
                l[b] = 0.5;
                v.push(l);
            }
            v
        };
        for (i, l) in nodes.iter().enumerate() {
            let v = p2_values(*l);
            for (j, x) in v.iter().enumerate() {
                assert!((x - if i == j { 1.0 } else { 0.0 }).abs() < 1e-15);
            }
        }
        let l = [0.1, 0.2, 0.3, 0.4];
        assert!((p2_values(l).iter().sum::<f64>() - 1.0).abs() < 1e-15);
    }

    #[test]
    fn constant_cell_stiffness_matches_tetwise_quadrature() {
        let reference = CellReference::new();
        let h = [0.3, 0.7, 1.1];
        for r in 0..8 {
            let mut a = [[0.0; 27]; 27];
            reference.add_constant(r, h, 2.5, &mut a);
            let mut b = [[0.0; 27]; 27];
            for t in 0..6 {
                let geom = tet_geom(h, r, t);
                let nodes = tet_block_nodes(r, t);
                for (l, w) in tet_rule_collapsed(3) {
                    let g = p2_grads(&geom, l);
                    for i in 0..10 {
                        for j in 0..10 {
                            b[nodes[i]][nodes[j]] += 2.5
                                * w
                                * geom.volume
                                * (0..3).map(|c| g[i][c] * g[j][c]).sum::<f64>();
                        }
                    }
                }
            }
            for i in 0..27 {
                let rs: f64 = a[i].iter().sum();
                assert!(rs.abs() < 1e-12, "rows of a stiffness matrix sum to zero");
                for j in 0..27 {
                    assert!((a[i][j] - b[i][j]).abs() < 1e-12);
                }
            }
        }
    }

    #[test]
    fn moments_of_a_fully_inside_tet_give_the_plain_stiffness() {
        let h = [1.0, 1.0, 1.0];
        let geom = tet_geom(h, 3, 2);
        let x = geom.corners;
        let big = Sphere {
            center: [0.5, 0.5, 0.5],
            radius: 10.0,
            eps: 1.0,
        };
        let m = cut_tet_moments(&x, geom.volume, &big, 3);
        let k = stiffness_from_moments(&m, &grad_products(&geom));
        let mut b = [[0.0; 10]; 10];
        for (l, w) in tet_rule_deg2() {
            let g = p2_grads(&geom, l);
            for i in 0..10 {
                for j in 0..10 {
                    b[i][j] += w * geom.volume * (0..3).map(|c| g[i][c] * g[j][c]).sum::<f64>();
                }
            }
        }
        for i in 0..10 {
            for j in 0..10 {
                assert!((k[i][j] - b[i][j]).abs() < 1e-13);
            }
        }
    }

    #[test]
    fn sub_tet_volume_of_a_ball_converges() {
        // The volume inside a sphere summed over the tets of a block of cells tends to 4/3 pi a^3.
        let s = Sphere {
            center: [0.5, 0.5, 0.5],
            radius: 0.3,
            eps: 1.0,
        };
        let exact = 4.0 / 3.0 * std::f64::consts::PI * 0.027;
        let n = 6;
        let h = [1.0 / n as f64; 3];
        let mut errs = vec![];
        for depth in [0u32, 2, 4] {
            let mut v = 0.0;
            for ci in 0..n * n * n {
                let c = [ci % n, (ci / n) % n, ci / (n * n)];
                let r = (c[0] & 1) | ((c[1] & 1) << 1) | ((c[2] & 1) << 2);
                for t in 0..6 {
                    let geom = tet_geom(h, r, t);
                    let mut x = [[0.0; 3]; 4];
                    for vv in 0..4 {
                        for k in 0..3 {
                            x[vv][k] = (c[k] as f64 + geom.corners[vv][k]) * h[k];
                        }
                    }
                    v += cut_tet_moments(&x, geom.volume, &s, depth)[0][0];
                }
            }
            errs.push((v - exact).abs() / exact);
        }
        assert!(errs[2] < errs[0] && errs[2] < 2e-3, "{errs:?}");
    }

    /// The smallest pivot of the Cholesky factorisation of `k + s 1 1^T` (s = the mean
    /// diagonal): positive when `k` is positive semi-definite with only the constants in its
    /// kernel, negative or NaN when `k` has a negative eigenvalue.
    fn deflated_min_pivot(k: &CellMatrix) -> f64 {
        let n = 27;
        let s = (0..n).map(|i| k[i][i]).sum::<f64>() / n as f64;
        let mut a = [[0.0; 27]; 27];
        for i in 0..n {
            for j in 0..n {
                a[i][j] = k[i][j] + s;
            }
        }
        let mut min = f64::INFINITY;
        for j in 0..n {
            let d = a[j][j] - (0..j).map(|m| a[j][m] * a[j][m]).sum::<f64>();
            min = min.min(d / s);
            if d.is_nan() || d <= 0.0 {
                return min.min(d);
            }
            let d = d.sqrt();
            a[j][j] = d;
            for i in j + 1..n {
                a[i][j] = (a[i][j] - (0..j).map(|m| a[i][m] * a[j][m]).sum::<f64>()) / d;
            }
        }
        min
    }

    #[test]
    fn two_spheres_in_one_tetrahedron_keep_the_cell_positive() {
        // Two low-permittivity spheres (eps_p / eps_c = 0.025, polystyrene in water) whose
        // surfaces are 0.1 cells apart in the middle of a unit cell: the main diagonal that
        // all six tetrahedra share crosses the gap, so every tetrahedron is cut by both.
        // Averaged one sphere at a time, the normal permittivity of such a tetrahedron is
        // harm_1 + harm_2 - eps_c < 0 and the cell matrix is indefinite.
        let eps_c = 1.0;
        let spheres = [
            Sphere {
                center: [-1.55, 0.5, 0.5],
                radius: 2.0,
                eps: 0.025,
            },
            Sphere {
                center: [2.55, 0.5, 0.5],
                radius: 2.0,
                eps: 0.025,
            },
        ];
        let reference = CellReference::new();
        let (h, origin) = ([1.0; 3], [0.0; 3]);
        for r in 0..8 {
            let mut two = 0;
            visit_sphere_cell(r, origin, h, &spheres, 3, |part| {
                if let SpherePart::Cut(_, _, shares) = part {
                    if shares.len() == 2 {
                        two += 1;
                    }
                }
            });
            assert!(two > 0, "reflection {r}: no tetrahedron cut by both");
            for laminate in [true, false] {
                let mut k: CellMatrix = [[0.0; 27]; 27];
                reference.add_constant(r, h, eps_c, &mut k);
                add_sphere_delta(
                    &reference, r, origin, h, eps_c, &spheres, 3, laminate, &mut k,
                );
                // The constants stay in the kernel (each row sums to zero).
                for row in &k {
                    assert!(row.iter().sum::<f64>().abs() < 1e-13);
                }
                let p = deflated_min_pivot(&k);
                assert!(
                    p > 1e-6,
                    "reflection {r}, laminate {laminate}: min pivot {p:e}"
                );
            }
        }
    }

    #[test]
    fn the_laminate_projector_is_n_n_for_one_sphere_and_the_fraction_weighted_mean_for_two() {
        // One sphere cutting a tetrahedron: the projector is n n^T of the sphere's normal.
        let share = TetShare {
            sphere: 0,
            moments: [[0.0; 5]; 5],
            frac: 0.3,
            normal: [0.6, 0.0, 0.8],
        };
        let p = laminate_projector(&[share]);
        let n = share.normal;
        for a in 0..3 {
            for b in 0..3 {
                assert_eq!(p[a][b], n[a] * n[b]);
            }
        }
        // Two spheres with opposite normals (the two sides of a gap): the same projector,
        // whatever their fractions; with perpendicular normals the fraction-weighted mean.
        let other = TetShare {
            frac: 0.5,
            normal: [-0.6, 0.0, -0.8],
            ..share
        };
        let q = laminate_projector(&[share, other]);
        let side = TetShare {
            frac: 0.5,
            normal: [0.8, 0.0, -0.6],
            ..share
        };
        let m = laminate_projector(&[share, side]);
        for a in 0..3 {
            for b in 0..3 {
                assert!((q[a][b] - n[a] * n[b]).abs() < 1e-15);
                let w = (0.3 * n[a] * n[b] + 0.5 * side.normal[a] * side.normal[b]) / 0.8;
                assert!((m[a][b] - w).abs() < 1e-15);
            }
        }
    }
}
