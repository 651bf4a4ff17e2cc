//! Neighbours among the particles: a k-d tree over their centres that answers, for one
//! sphere, the nearest other surface and the spheres within a reach, and gives every
//! particle's point-dipole pair force by a Barnes-Hut sum.
//!
//! Why: looking at every other particle for each particle (the stress surface's clearance,
//! the shell's neighbours, the nearest gap, the dipole pair force) costs N^2 a step. On the
//! balanced tree a nearest or within query visits O(log N) nodes, and the pair
//! sum costs N log N at a fixed opening angle. Written here rather than taken from a k-d
//! tree crate because the queries are on sphere surfaces of unequal radii (gaps, not centre
//! distances) and the pair sum needs the nodes' multipole moments, which such crates do not
//! keep.
//!
//! The pair sum (Barnes & Hut 1986, with the dipole distribution's moments to the second):
//! the dipoles p_j at x_j = c + d_j of a node of centre c act on a dipole u at x, R = x - c,
//! as F = (1 / 4 pi eps) u_c [P_a G_acd - D_ab G_abcd + T_abe G_abecd / 2] + O((s/|R|)^3 F),
//! G_... the derivatives of G = 1/|R|, P = sum p_j, D_ab = sum p_j,a d_j,b, T_abe = sum
//! p_j,a d_j,b d_j,e (the Taylor expansion of each dipole's kernel in d_j), s the node's half
//! diagonal. A node is used whole where s / |R| < theta, else its children are looked at,
//! down to the leaves' own particles one by one. Its cost per particle grows as log N only
//! once the near field (the particles within s / theta of it, several hundred at theta =
//! 0.3) is a small part of the whole: measured on random spheres at a fixed density, 0.010 /
//! 0.033 / 0.10 / 0.31 s at N = 1000 / 2000 / 4000 / 8000 against 0.0076 / 0.030 / 0.12 /
//! 0.50 s for every pair. A fast multipole method would be linear at any N; it is not built.

use crate::linalg::vec3::{add, dot, norm, scale, sub};
use std::f64::consts::PI;

/// Particles in a leaf.
const LEAF: usize = 8;

/// The nodes a depth-first walk has still to visit, on the stack frame: a walk holds at most
/// one pending sibling per level plus the two children just pushed, and the median splits
/// keep the depth below log2(N) + 1, so 130 entries serve any N a machine can hold. The
/// queries run once per particle per step and allocate nothing.
struct NodeStack {
    items: [usize; 130],
    len: usize,
}

impl NodeStack {
    fn root() -> NodeStack {
        NodeStack {
            items: [0; 130],
            len: 1,
        }
    }

    fn pop(&mut self) -> Option<usize> {
        self.len = self.len.checked_sub(1)?;
        Some(self.items[self.len])
    }

    fn push2(&mut self, a: usize, b: usize) {
        self.items[self.len] = a;
        self.items[self.len + 1] = b;
        self.len += 2;
    }
}

/// Opening angle of [`SphereTree::dipole_pair_forces`]: a node is summed whole where its
/// half diagonal is below this fraction of its distance. Measured (the tests below and in
/// `forces`): on 1000 random spheres with aligned and with random moments the largest error
/// of a particle's pair force is 7.6e-7 and 2.3e-6 of the largest pair force, the root mean
/// square error 2.7e-6 and 5.9e-6 of the root mean square force, at most 1.8e-3 of a
/// particle's own sum of |F_ij|; on 4200 dilute spheres of mixed-sign moments 2.9e-6 and
/// 6.0e-6. At 0.5 the last are 6.7e-3 and 3.5e-3.
pub const PAIR_THETA: f64 = 0.3;

#[derive(Clone, Debug)]
struct Node {
    /// Bounding box of the centres in the node.
    lo: [f64; 3],
    hi: [f64; 3],
    /// The node's particles: `order[start..end]`.
    start: usize,
    end: usize,
    /// Children (indices into `nodes`), none for a leaf.
    children: Option<(usize, usize)>,
    /// Largest radius in the node.
    max_radius: f64,
}

impl Node {
    fn center(&self) -> [f64; 3] {
        scale(0.5, add(self.lo, self.hi))
    }

    fn half_diagonal(&self) -> f64 {
        0.5 * norm(sub(self.hi, self.lo))
    }

    /// Distance from `x` to the box (0 inside).
    fn distance(&self, x: [f64; 3]) -> f64 {
        let mut d2 = 0.0;
        for k in 0..3 {
            let e = (self.lo[k] - x[k]).max(x[k] - self.hi[k]).max(0.0);
            d2 += e * e;
        }
        d2.sqrt()
    }
}

/// A k-d tree over sphere centres (median splits along the widest axis of each node's
/// centres, leaves of up to eight), built in N log N.
#[derive(Clone, Debug)]
pub struct SphereTree {
    centers: Vec<[f64; 3]>,
    radii: Vec<f64>,
    order: Vec<usize>,
    nodes: Vec<Node>,
}

impl SphereTree {
    /// The tree of the spheres of `centers` and `radii` (the same length; finite centres).
    pub fn new(centers: &[[f64; 3]], radii: &[f64]) -> SphereTree {
        assert_eq!(centers.len(), radii.len(), "one radius per centre");
        let mut t = SphereTree {
            centers: centers.to_vec(),
            radii: radii.to_vec(),
            order: (0..centers.len()).collect(),
            nodes: Vec::with_capacity(2 * centers.len().div_ceil(LEAF) + 1),
        };
        if !centers.is_empty() {
            t.build(0, centers.len());
        }
        t
    }

    /// Builds the node of `order[start..end]` and its subtree; returns its index.
    fn build(&mut self, start: usize, end: usize) -> usize {
        let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        let mut max_radius: f64 = 0.0;
        for &j in &self.order[start..end] {
            for k in 0..3 {
                lo[k] = lo[k].min(self.centers[j][k]);
                hi[k] = hi[k].max(self.centers[j][k]);
            }
            max_radius = max_radius.max(self.radii[j]);
        }
        let id = self.nodes.len();
        self.nodes.push(Node {
            lo,
            hi,
            start,
            end,
            children: None,
            max_radius,
        });
        if end - start > LEAF {
            let axis = (0..3)
                .max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b])))
                .unwrap_or(0);
            let mid = start + (end - start) / 2;
            let centers = &self.centers;
            self.order[start..end].select_nth_unstable_by(mid - start, |&a, &b| {
                centers[a][axis]
                    .total_cmp(&centers[b][axis])
                    .then(a.cmp(&b))
            });
            let left = self.build(start, mid);
            let right = self.build(mid, end);
            self.nodes[id].children = Some((left, right));
        }
        id
    }

    /// The centre of sphere `i`.
    pub fn center(&self, i: usize) -> [f64; 3] {
        self.centers[i]
    }

    /// The radius of sphere `i`.
    pub fn radius(&self, i: usize) -> f64 {
        self.radii[i]
    }

    /// Number of spheres.
    pub fn len(&self) -> usize {
        self.centers.len()
    }

    /// Whether the tree holds no sphere.
    pub fn is_empty(&self) -> bool {
        self.centers.is_empty()
    }

    /// The surface gap |c_j - c_i| - a_i - a_j (negative where they overlap).
    pub fn gap(&self, i: usize, j: usize) -> f64 {
        norm(sub(self.centers[j], self.centers[i])) - self.radii[i] - self.radii[j]
    }

    /// A lower bound of the gap from sphere `i` to every sphere of `node`.
    fn gap_bound(&self, i: usize, node: &Node) -> f64 {
        node.distance(self.centers[i]) - self.radii[i] - node.max_radius
    }

    /// The other sphere whose surface is nearest to that of sphere `i`, and the gap
    /// ([`SphereTree::gap`]; the lowest index among equal gaps); `None` for a lone sphere.
    pub fn nearest(&self, i: usize) -> Option<(usize, f64)> {
        let mut best: Option<(usize, f64)> = None;
        if self.nodes.is_empty() {
            return None;
        }
        let mut stack = NodeStack::root();
        while let Some(id) = stack.pop() {
            let node = &self.nodes[id];
            if best.is_some_and(|(_, g)| self.gap_bound(i, node) > g) {
                continue;
            }
            match node.children {
                Some((l, r)) => {
                    // The nearer child last, so that it is looked at first.
                    let (bl, br) = (
                        self.gap_bound(i, &self.nodes[l]),
                        self.gap_bound(i, &self.nodes[r]),
                    );
                    if bl <= br {
                        stack.push2(r, l);
                    } else {
                        stack.push2(l, r);
                    }
                }
                None => {
                    for &j in &self.order[node.start..node.end] {
                        if j == i {
                            continue;
                        }
                        let g = self.gap(i, j);
                        let better = match best {
                            None => !g.is_nan(),
                            Some((bj, bg)) => g < bg || (g == bg && j < bj),
                        };
                        if better {
                            best = Some((j, g));
                        }
                    }
                }
            }
        }
        best
    }

    /// Every other sphere whose gap to sphere `i` is below `reach`, in increasing order, in
    /// `out` (cleared first).
    pub fn within(&self, i: usize, reach: f64, out: &mut Vec<usize>) {
        out.clear();
        if self.nodes.is_empty() {
            return;
        }
        let mut stack = NodeStack::root();
        while let Some(id) = stack.pop() {
            let node = &self.nodes[id];
            // The bound is exact to rounding; a sphere just above it is tested below.
            if self.gap_bound(i, node) >= reach + 1e-12 * reach.abs() {
                continue;
            }
            match node.children {
                Some((l, r)) => stack.push2(l, r),
                None => out.extend(
                    self.order[node.start..node.end]
                        .iter()
                        .filter(|&&j| j != i && self.gap(i, j) < reach),
                ),
            }
        }
        out.sort_unstable();
    }

    /// The point-dipole pair force on every particle from the dipoles `moments` of all the
    /// others, in a liquid of relative permittivity `eps_c` (the sum of
    /// [`crate::forces::dipole_pair_force`] over the other particles), by the Barnes-Hut sum
    /// of opening angle `theta` (0: every pair one by one, [`PAIR_THETA`] for the force
    /// stage). Added to `out`.
    pub fn dipole_pair_forces(
        &self,
        eps_c: f64,
        moments: &[[f64; 3]],
        theta: f64,
        out: &mut [[f64; 3]],
    ) {
        let n = self.len();
        assert!(
            moments.len() == n && out.len() == n,
            "one moment and force per sphere"
        );
        if n < 2 {
            return;
        }
        // The nodes' moments about their centres, children before parents (they follow
        // their parent in `nodes`).
        let mut sums = vec![Moments::default(); self.nodes.len()];
        for id in (0..self.nodes.len()).rev() {
            let node = &self.nodes[id];
            let c = node.center();
            let mut m = Moments::default();
            match node.children {
                Some((l, r)) => {
                    for ch in [l, r] {
                        m.add_shifted(&sums[ch], sub(self.nodes[ch].center(), c));
                    }
                }
                None => {
                    for &j in &self.order[node.start..node.end] {
                        let one = Moments {
                            p: moments[j],
                            ..Default::default()
                        };
                        m.add_shifted(&one, sub(self.centers[j], c));
                    }
                }
            }
            sums[id] = m;
        }
        let k = 1.0 / (4.0 * PI * crate::forces::EPS0 * eps_c);
        let mut stack = Vec::new();
        for (i, f_out) in out.iter_mut().enumerate() {
            let (x, u) = (self.centers[i], moments[i]);
            let mut f = [0.0; 3];
            stack.clear();
            stack.push(0);
            while let Some(id) = stack.pop() {
                let node = &self.nodes[id];
                let c = node.center();
                let r = norm(sub(x, c));
                if node.half_diagonal() < theta * r {
                    f = add(f, sums[id].force(k, c, u, x));
                    continue;
                }
                match node.children {
                    Some((l, r)) => stack.extend([r, l]),
                    None => {
                        for &j in &self.order[node.start..node.end] {
                            if j != i {
                                f = add(
                                    f,
                                    crate::forces::dipole_pair_force(
                                        eps_c,
                                        moments[j],
                                        self.centers[j],
                                        u,
                                        x,
                                    ),
                                );
                            }
                        }
                    }
                }
            }
            *f_out = add(*f_out, f);
        }
    }
}

/// A node's dipoles p_j at c + d_j as moments about its centre c: P = sum p_j,
/// D_ab = sum p_j,a d_j,b, T_abe = sum p_j,a d_j,b d_j,e.
#[derive(Clone, Copy, Debug, Default)]
struct Moments {
    p: [f64; 3],
    d: [[f64; 3]; 3],
    t: [[[f64; 3]; 3]; 3],
}

impl Moments {
    /// Adds `m`, the moments about a point `o` from this centre, as moments about this
    /// centre (d_j = d'_j + o).
    fn add_shifted(&mut self, m: &Moments, o: [f64; 3]) {
        for a in 0..3 {
            self.p[a] += m.p[a];
            for b in 0..3 {
                self.d[a][b] += m.d[a][b] + m.p[a] * o[b];
                for e in 0..3 {
                    self.t[a][b][e] +=
                        m.t[a][b][e] + m.d[a][b] * o[e] + m.d[a][e] * o[b] + m.p[a] * o[b] * o[e];
                }
            }
        }
    }

    /// The force on dipole `u` at `x` of dipoles with these moments about `c`: the Taylor
    /// expansion u_c [P_a G_acd - D_ab G_abcd + T_abe G_abecd / 2] in the offsets, G_... the
    /// derivatives of 1/|R| at R = x - c (module documentation); `k` = 1 / (4 pi eps0 eps_c).
    /// With n = R / r, the derivatives of 1/r are
    /// G_acd = [-15 nnn + 3 (three d n)] / r^4, G_abcd = [105 nnnn - 15 (six d n n) + 3 (three
    /// d d)] / r^5, G_abecd = [-945 n^5 + 105 (ten d n n n) - 15 (fifteen d d n)] / r^6,
    /// here contracted term by term with the moments' symmetries (T_abe = T_aeb).
    fn force(&self, k: f64, c: [f64; 3], u: [f64; 3], x: [f64; 3]) -> [f64; 3] {
        let (p, d, t) = (self.p, &self.d, &self.t);
        let rv = sub(x, c);
        let r = norm(rv);
        let n = scale(1.0 / r, rv);
        let (pn, un, pu) = (dot(p, n), dot(u, n), dot(p, u));
        let mv = |m: &[[f64; 3]; 3], v: [f64; 3]| [dot(m[0], v), dot(m[1], v), dot(m[2], v)];
        let dt = [
            [d[0][0], d[1][0], d[2][0]],
            [d[0][1], d[1][1], d[2][1]],
            [d[0][2], d[1][2], d[2][2]],
        ];
        let (du, dtu, dn, dtn) = (mv(d, u), mv(&dt, u), mv(d, n), mv(&dt, n));
        let tr = d[0][0] + d[1][1] + d[2][2];
        let (udn, ndn, ndu) = (dot(u, dn), dot(n, dn), dot(n, du));
        // T contracted: t1(x, y, z) = T(x, y, z); the vectors T(., y, z), T(x, ., z) and the
        // traces w_e = T_aae (= T_aea), z_a = T_abb.
        let t3 = |x: [f64; 3], y: [f64; 3], z: [f64; 3]| {
            let mut s = 0.0;
            for a in 0..3 {
                for b in 0..3 {
                    for e in 0..3 {
                        s += t[a][b][e] * x[a] * y[b] * z[e];
                    }
                }
            }
            s
        };
        let first_free = |y: [f64; 3], z: [f64; 3]| {
            let mut v = [0.0; 3];
            for a in 0..3 {
                for b in 0..3 {
                    for e in 0..3 {
                        v[a] += t[a][b][e] * y[b] * z[e];
                    }
                }
            }
            v
        };
        let second_free = |x: [f64; 3], z: [f64; 3]| {
            let mut v = [0.0; 3];
            for a in 0..3 {
                for b in 0..3 {
                    for e in 0..3 {
                        v[b] += t[a][b][e] * x[a] * z[e];
                    }
                }
            }
            v
        };
        let (mut w, mut z) = ([0.0; 3], [0.0; 3]);
        for a in 0..3 {
            for e in 0..3 {
                w[e] += t[a][a][e];
                z[a] += t[a][e][e];
            }
        }
        let a_nnn = t3(n, n, n);
        let (t_unn, t_nun) = (t3(u, n, n), t3(n, u, n));
        let (wn, zn, wu, zu) = (dot(w, n), dot(z, n), dot(w, u), dot(z, u));
        let (tx_nn, tn_xn) = (first_free(n, n), second_free(n, n));
        let (tn_xu, tu_xn, tx_un) = (second_free(n, u), second_free(u, n), first_free(u, n));
        let (c4, c5, c6) = (3.0 / r.powi(4), 1.0 / r.powi(5), 1.0 / r.powi(6));
        let mut f = [0.0; 3];
        for a in 0..3 {
            // u_c P_a G_acd = 3 / r^4 [(P.u) n + (u.n) P + (P.n) u - 5 (P.n)(u.n) n].
            let first = c4 * (pu * n[a] + un * p[a] + pn * u[a] - 5.0 * pn * un * n[a]);
            let second = c5
                * (3.0 * (dtu[a] + du[a] + tr * u[a])
                    - 15.0
                        * (udn * n[a]
                            + dn[a] * un
                            + ndn * u[a]
                            + tr * un * n[a]
                            + ndu * n[a]
                            + dtn[a] * un)
                    + 105.0 * ndn * un * n[a]);
            let third = c6
                * (-945.0 * a_nnn * un * n[a]
                    + 105.0
                        * ((2.0 * wn + zn) * un * n[a]
                            + (t_unn + 2.0 * t_nun) * n[a]
                            + (tx_nn[a] + 2.0 * tn_xn[a]) * un
                            + a_nnn * u[a])
                    - 15.0
                        * ((zn + 2.0 * wn) * u[a]
                            + 2.0 * (tn_xu[a] + tu_xn[a] + tx_un[a])
                            + (2.0 * w[a] + z[a]) * un
                            + (2.0 * wu + zu) * n[a]));
            f[a] = k * (first - second + 0.5 * third);
        }
        f
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::forces::dipole_pair_force;

    /// Seeded spheres in a cube of side `side`, radii 0.5-1.5 (a linear congruential
    /// generator: reproducible, no dependency).
    pub(crate) fn spheres(n: usize, side: f64, seed: u64) -> (Vec<[f64; 3]>, Vec<f64>) {
        let mut lcg = crate::linalg::Lcg::new(seed);
        let mut next = || lcg.uniform();
        let mut c = Vec::new();
        let mut r = Vec::new();
        for _ in 0..n {
            c.push([side * next(), side * next(), side * next()]);
            r.push(0.5 + next());
        }
        (c, r)
    }

    fn brute_gap(c: &[[f64; 3]], r: &[f64], i: usize, j: usize) -> f64 {
        norm(sub(c[j], c[i])) - r[i] - r[j]
    }

    #[test]
    fn nearest_and_within_match_every_pair_looked_at_one_by_one() {
        for (n, side, seed) in [
            (1usize, 5.0, 1u64),
            (2, 5.0, 2),
            (9, 3.0, 3),
            (1000, 60.0, 4),
        ] {
            let (c, r) = spheres(n, side, seed);
            let tree = SphereTree::new(&c, &r);
            let mut got = Vec::new();
            for i in 0..n {
                let mut best: Option<(usize, f64)> = None;
                for j in (0..n).filter(|&j| j != i) {
                    let g = brute_gap(&c, &r, i, j);
                    if best.is_none_or(|(_, b)| g < b) {
                        best = Some((j, g));
                    }
                }
                assert_eq!(tree.nearest(i), best, "sphere {i} of {n}");
                for reach in [0.0, 0.5, 3.0] {
                    let brute: Vec<usize> = (0..n)
                        .filter(|&j| j != i && brute_gap(&c, &r, i, j) < reach)
                        .collect();
                    tree.within(i, reach, &mut got);
                    assert_eq!(got, brute, "sphere {i} of {n}, reach {reach}");
                }
            }
        }
    }

    #[test]
    fn equal_gaps_give_the_lowest_index() {
        // Four equal spheres at the corners of a square, one at its centre.
        let c = [
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [-1.0, 0.0, 0.0],
            [0.0, -1.0, 0.0],
            [0.0; 3],
        ];
        let tree = SphereTree::new(&c, &[0.1; 5]);
        assert_eq!(tree.nearest(4).map(|(j, _)| j), Some(0));
    }

    fn direct(c: &[[f64; 3]], m: &[[f64; 3]], eps_c: f64) -> Vec<[f64; 3]> {
        (0..c.len())
            .map(|i| {
                (0..c.len()).filter(|&j| j != i).fold([0.0; 3], |f, j| {
                    add(f, dipole_pair_force(eps_c, m[j], c[j], m[i], c[i]))
                })
            })
            .collect()
    }

    #[test]
    fn a_distant_node_s_expansion_error_falls_as_the_cube_of_its_size_over_distance() {
        // Twelve dipoles in a cube of side 1 about the origin, a dipole at distance L,
        // against the sum one by one: with the moments to T the error falls 8x when L
        // doubles; with T left out 4x; with D left out too 2x. Checks every term and sign
        // of the expansion and of the moments' shift.
        let (c, _) = spheres(12, 1.0, 9);
        let (m, _) = spheres(12, 2.0, 10);
        let m: Vec<[f64; 3]> = m.iter().map(|x| sub(*x, [1.0; 3])).collect();
        let mut node = Moments::default();
        for j in 0..12 {
            let one = Moments {
                p: m[j],
                ..Default::default()
            };
            // About the cube's centre, which is 0.5 from the origin along each axis.
            node.add_shifted(&one, sub(c[j], [0.5; 3]));
        }
        let (u, dir) = ([0.3, -0.7, 0.4], [0.48, 0.6, 0.64]);
        let k = 1.0 / (4.0 * PI * crate::forces::EPS0 * 2.0);
        for (order, want) in [(3, 8.0), (2, 4.0), (1, 2.0)] {
            let mut cut = node;
            if order < 3 {
                cut.t = Default::default();
            }
            if order < 2 {
                cut.d = Default::default();
            }
            let errs: Vec<f64> = [16.0, 32.0, 64.0, 128.0]
                .iter()
                .map(|&l| {
                    let x = add(scale(l, dir), [0.5; 3]);
                    let exact = (0..12).fold([0.0; 3], |f, j| {
                        add(f, dipole_pair_force(2.0, m[j], c[j], u, x))
                    });
                    norm(sub(cut.force(k, [0.5; 3], u, x), exact)) / norm(exact)
                })
                .collect();
            for w in errs.windows(2) {
                let ratio = w[0] / w[1];
                assert!(
                    (0.85 * want..1.15 * want).contains(&ratio),
                    "order {order}: error ratio {ratio} (errors {errs:?})"
                );
            }
        }
    }

    #[test]
    fn the_barnes_hut_pair_sum_matches_every_pair_at_a_thousand_spheres() {
        // Errors against the sum one by one, of the largest pair force of all and of each
        // particle's sum of |F_ij| (its pair force before the contributions cancel).
        let (c, r) = spheres(1000, 60.0, 11);
        let tree = SphereTree::new(&c, &r);
        // Aligned moments (a uniform field) and random ones, scaled like a^3.
        let (rand, _) = spheres(1000, 2.0, 12);
        for moments in [
            r.iter()
                .map(|a| scale(a.powi(3), [0.0, 0.0, 1.0]))
                .collect::<Vec<_>>(),
            rand.iter()
                .zip(&r)
                .map(|(m, a)| scale(a.powi(3), sub(*m, [1.0; 3])))
                .collect(),
        ] {
            let exact = direct(&c, &moments, 80.0);
            let fmax = exact.iter().map(|f| norm(*f)).fold(0.0, f64::max);
            let magnitudes: Vec<f64> = (0..1000)
                .map(|i| {
                    (0..1000)
                        .filter(|&j| j != i)
                        .map(|j| norm(dipole_pair_force(80.0, moments[j], c[j], moments[i], c[i])))
                        .sum()
                })
                .collect();
            let mut every = vec![[0.0; 3]; 1000];
            tree.dipole_pair_forces(80.0, &moments, 0.0, &mut every);
            let mut bh = vec![[0.0; 3]; 1000];
            tree.dipole_pair_forces(80.0, &moments, PAIR_THETA, &mut bh);
            let (mut of_max, mut of_own) = (0.0f64, 0.0f64);
            for i in 0..1000 {
                // theta = 0: every pair, in the tree's order.
                assert!(
                    norm(sub(every[i], exact[i])) <= 1e-12 * magnitudes[i],
                    "particle {i}"
                );
                let e = norm(sub(bh[i], exact[i]));
                of_max = of_max.max(e / fmax);
                of_own = of_own.max(e / magnitudes[i]);
            }
            eprintln!("theta {PAIR_THETA}: {of_max:.2e} of the largest, {of_own:.2e} of its own");
            let rms = ((0..1000)
                .map(|i| norm(sub(bh[i], exact[i])).powi(2))
                .sum::<f64>()
                / exact.iter().map(|f| dot(*f, *f)).sum::<f64>())
            .sqrt();
            assert!(
                of_max < 1e-5 && of_own < 5e-3 && rms < 2e-5,
                "{of_max:e} {of_own:e} {rms:e}"
            );
        }
    }
}
