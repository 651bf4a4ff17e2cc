//! The shell force on a refined patch of cells around one particle: the box of cells the
//! shell and a margin cover, each cell split `factor` times along every axis, the potential
//! with the particles (and without them) solved on it with the coarse solution as Dirichlet
//! data on the patch faces inside the box and the device's electrodes (or insulation) on the
//! faces that lie in a wall; the shell of [`super::shell`] then sits on the fine cells.
//!
//! The patch sees the coarse solution through its boundary, where the particle's own
//! disturbance has decayed, and the coarse solution sees the patch through the defect
//! correction ([`PatchForces`]); the particle's cut cells, the gap to a wall or a neighbour and
//! the electrode edge's singular field are resolved `factor` times finer. A particle gets a
//! patch only where the coarse cells do not resolve it ([`PatchOptions::room_small`],
//! [`PatchOptions::room_large`]); elsewhere the shell on the coarse cells is as accurate
//! (docs/VALIDATION.md, forces near walls and electrode edges).

use super::shell::{self, EdgeLine, ShellGeometry, ShellOptions, ShellRule};
use super::ForceError;
use crate::electrostatics::{ElectrodePatch, Electrostatics, PotentialOptions};
use crate::fem::{self, Sphere};
use crate::mesh::{AxisLines, Mesh};
use crate::neighbours::SphereTree;
use crate::scenario::Wall;
use rayon::prelude::*;

/// The room, in coarse cells, a kept box must still leave around the shell.
const KEEP_MARGIN: f64 = 0.25;

/// A particle with a patch keeps it until its surface is this many coarse cells more than the
/// room that gets it one ([`PatchOptions::room_small`], [`PatchOptions::room_large`]) from
/// every electrode edge, wall and other particle.
const ROOM_KEEP: f64 = 0.35;

/// The smallest gap \[m\] from the surface of a particle (centre `c`, radius `a`) to an
/// electrode edge (its centre `edge_distance` from the nearest), a wall of the box `size` or
/// the nearest other particle (`nearest`: that gap, `None` for a lone particle;
/// [`SphereTree::nearest`]).
pub fn surface_gap(
    c: [f64; 3],
    a: f64,
    nearest: Option<f64>,
    size: [f64; 3],
    edge_distance: f64,
) -> f64 {
    let mut gap = edge_distance - a;
    for k in 0..3 {
        gap = gap.min(c[k] - a).min(size[k] - c[k] - a);
    }
    match nearest {
        Some(g) => gap.min(g),
        None => gap,
    }
}

/// How the patch is built.
#[derive(Clone, Debug, serde::Serialize)]
pub struct PatchOptions {
    /// Fine cells per coarse cell along each axis.
    pub factor: usize,
    /// Coarse cells between the shell's outer radius and the patch faces inside the box when
    /// it is built (it is kept while a quarter of a cell is left).
    pub margin: f64,
    /// Recursion depth of the sub-tetrahedra in the fine cells a particle cuts.
    pub cut_depth: u32,
    /// Relative residual of the patch solves from the last step's patch potential.
    pub warm_rtol: f64,
    /// The shell on the fine cells (in fine cells h).
    pub shell: ShellOptions,
    /// Small particles: fewer coarse cells per radius than this.
    pub below_cells: f64,
    /// A small particle gets a patch while its surface is closer than this many coarse cells
    /// to an electrode edge, a wall or another particle (measured at 1.6 cells per radius:
    /// the shell on the coarse cells is within 0.5-0.7 % of the references 4.8-6.4 cells from
    /// the walls, 3.2 % at 3.2 cells, up to 37 % closer; the patch 0.26-2.97 % everywhere).
    pub room_small: f64,
    /// A larger particle gets one while closer than this many coarse cells (the references
    /// check the shell down to 0.96 cells of the mesh it lies on, within 0.5-2.8 % at 3.2
    /// cells per radius; at a = 3.2 cells a particle resting against a wall at the collision
    /// barrier's range is 0.5 cells from it).
    pub room_large: f64,
    /// The shell on the coarse cells of a particle without a patch ([`MstMethod::Shell`]'s).
    ///
    /// [`MstMethod::Shell`]: super::MstMethod::Shell
    pub coarse_shell: ShellOptions,
}

impl Default for PatchOptions {
    fn default() -> Self {
        PatchOptions {
            factor: 2,
            margin: 0.75,
            cut_depth: 2,
            warm_rtol: 1e-6,
            shell: ShellOptions {
                rule_points: 3,
                ..ShellOptions::default()
            },
            below_cells: 2.5,
            room_small: 4.0,
            room_large: 0.9,
            coarse_shell: ShellOptions::default(),
        }
    }
}

/// A box of coarse cells `lo[k] .. hi[k]` (exclusive) and its refined mesh, in coordinates
/// relative to `origin` (the box's lower corner).
pub struct Patch {
    /// First coarse cell of the box along each axis.
    pub lo: [usize; 3],
    /// One past the last coarse cell of the box along each axis.
    pub hi: [usize; 3],
    /// The box's lower corner in the device's coordinates (m).
    pub origin: [f64; 3],
    /// The refined mesh of the box, relative to `origin`.
    pub mesh: Mesh,
}

impl Patch {
    /// The coarse cells within `reach` of `center` along each axis, refined `factor` times.
    pub fn around(coarse: &Mesh, center: [f64; 3], reach: f64, factor: usize) -> Patch {
        let (lo, hi) = Self::cells_around(coarse, center, reach);
        Self::from_cells(coarse, lo, hi, factor)
    }

    /// The coarse cells `lo .. hi` within `reach` of `center` along each axis.
    pub fn cells_around(coarse: &Mesh, center: [f64; 3], reach: f64) -> ([usize; 3], [usize; 3]) {
        let cells = coarse.cells();
        let (mut lo, mut hi) = ([0usize; 3], [0usize; 3]);
        for k in 0..3 {
            let ax = &coarse.axes[k];
            let len = ax.length();
            lo[k] = ax.locate((center[k] - reach).max(0.0)).map_or(0, |l| l.0);
            hi[k] = if center[k] + reach >= len {
                cells[k]
            } else {
                ax.locate(center[k] + reach).map_or(cells[k], |l| l.0 + 1)
            };
        }
        (lo, hi)
    }

    /// The coarse cells `lo[k] .. hi[k]`, refined `factor` times.
    pub fn from_cells(coarse: &Mesh, lo: [usize; 3], hi: [usize; 3], factor: usize) -> Patch {
        let mut axes = vec![];
        let mut origin = [0.0; 3];
        for k in 0..3 {
            let ax = &coarse.axes[k];
            origin[k] = ax.lines[lo[k]];
            let mut lines = Vec::with_capacity((hi[k] - lo[k]) * factor + 1);
            for i in lo[k]..hi[k] {
                let (x0, x1) = (ax.lines[i], ax.lines[i + 1]);
                for j in 0..factor {
                    lines.push(x0 + (x1 - x0) * j as f64 / factor as f64 - origin[k]);
                }
            }
            lines.push(ax.lines[hi[k]] - origin[k]);
            lines[0] = 0.0;
            axes.push(AxisLines::from_lines(lines).expect("refined coarse lines increase"));
        }
        let [x, y, z]: [AxisLines; 3] = axes.try_into().expect("three axes");
        Patch {
            lo,
            hi,
            origin,
            mesh: Mesh::new([x, y, z]),
        }
    }

    /// Whether the patch face on `wall`'s side lies in that wall of the box.
    fn in_wall(&self, coarse: &Mesh, wall: Wall) -> bool {
        let a = wall.axis();
        if wall.is_upper() {
            self.hi[a] == coarse.cells()[a]
        } else {
            self.lo[a] == 0
        }
    }

    /// The patch's Dirichlet faces: the device's electrodes clipped to the faces in a wall
    /// (with their voltages), and every face inside the box as one patch of NaN voltage
    /// (its values from the coarse solution: [`Electrostatics::new_with_dirichlet`]).
    pub fn electrodes(&self, coarse: &Mesh, device: &[ElectrodePatch]) -> Vec<ElectrodePatch> {
        let size = self.mesh.size();
        let mut out = vec![];
        for wall in Wall::ALL {
            if self.in_wall(coarse, wall) {
                for e in device.iter().filter(|e| e.wall == wall) {
                    let mut ext = [[0.0; 2]; 3];
                    let mut empty = false;
                    for k in wall.tangential_axes() {
                        let lo = (e.extent[k][0] - self.origin[k]).max(0.0);
                        let hi = (e.extent[k][1] - self.origin[k]).min(size[k]);
                        empty |= hi < lo;
                        ext[k] = [lo, hi];
                    }
                    if !empty {
                        out.push(ElectrodePatch {
                            wall,
                            extent: ext,
                            voltage: e.voltage,
                        });
                    }
                }
            }
        }
        for wall in Wall::ALL {
            if !self.in_wall(coarse, wall) {
                let mut ext = [[0.0; 2]; 3];
                for k in wall.tangential_axes() {
                    ext[k] = [0.0, size[k]];
                }
                out.push(ElectrodePatch {
                    wall,
                    extent: ext,
                    voltage: f64::NAN,
                });
            }
        }
        out
    }

    /// A point of the box's coordinates in the device's.
    pub fn to_global(&self, x: [f64; 3]) -> [f64; 3] {
        [
            x[0] + self.origin[0],
            x[1] + self.origin[1],
            x[2] + self.origin[2],
        ]
    }

    fn to_local(&self, x: [f64; 3]) -> [f64; 3] {
        [
            x[0] - self.origin[0],
            x[1] - self.origin[1],
            x[2] - self.origin[2],
        ]
    }

    /// A shell in the device's coordinates moved into the box's (its centre and its
    /// neighbours').
    pub fn shell_in(&self, g: &ShellGeometry) -> ShellGeometry {
        let mut local = g.clone();
        local.center = self.to_local(g.center);
        for nb in &mut local.neighbours {
            nb.center = self.to_local(nb.center);
        }
        local
    }
}

/// Where a point lies on the mesh (the nearest point of the box for a point a round-off
/// outside it): where [`interpolate_at`] reads.
pub fn locate_clamped(mesh: &Mesh, x: [f64; 3]) -> crate::mesh::Location {
    let size = mesh.size();
    let x = [0, 1, 2].map(|k| x[k].clamp(0.0, size[k]));
    mesh.locate(x).expect("clamped point lies in the box")
}

/// The P2 interpolant at `loc` of nodal values given by `value(node)` (a vector's, or one
/// held in pieces: an MPI rank's local values of the cells it owns).
pub fn interpolate_at(
    mesh: &Mesh,
    loc: &crate::mesh::Location,
    value: impl Fn(usize) -> f64,
) -> f64 {
    let nodes = mesh.tet_nodes(loc.cell, loc.tet);
    let w = fem::p2_values(loc.bary);
    (0..10).map(|a| w[a] * value(nodes[a])).sum()
}

/// The P2 interpolant of nodal values at a point of the mesh ([`locate_clamped`]).
fn interpolate(mesh: &Mesh, v: &[f64], x: [f64; 3]) -> f64 {
    interpolate_at(mesh, &locate_clamped(mesh, x), |n| v[n])
}

impl Patch {
    /// The coarse P2 nodes whose equations lie wholly in the patch (inside it, or on its
    /// faces in a wall), each with the fine P2 node at the same point.
    pub fn interior_nodes(&self, coarse: &Mesh, factor: usize) -> Vec<(usize, usize)> {
        let mut range = [(0usize, 0usize); 3];
        for (k, r) in range.iter_mut().enumerate() {
            let (lo, hi) = (2 * self.lo[k], 2 * self.hi[k]);
            let lower_wall = self.lo[k] == 0;
            let upper_wall = self.hi[k] == coarse.cells()[k];
            *r = (
                if lower_wall { lo } else { lo + 1 },
                if upper_wall { hi } else { hi - 1 },
            );
        }
        let mut out = vec![];
        for pz in range[2].0..=range[2].1 {
            for py in range[1].0..=range[1].1 {
                for px in range[0].0..=range[0].1 {
                    let p = [px, py, pz];
                    let q = [0, 1, 2].map(|k| (p[k] - 2 * self.lo[k]) * factor);
                    out.push((coarse.p2_index(p), self.mesh.p2_index(q)));
                }
            }
        }
        out
    }
}

/// One particle's patch: its box, the solver on it (set up without particles, so that its
/// state depends only on the box and the current particles, not on the history), and the
/// particle-free potential on it.
struct PatchState {
    patch: Patch,
    solver: Electrostatics,
    free_phi: Vec<f64>,
    /// [`Patch::interior_nodes`], for the defects.
    interior: Vec<(usize, usize)>,
}

/// Where a particle's stress shell lies in [`PatchForces`]: on the coarse cells, or on a patch
/// box solved by this process or by another one (MPI ranks: the rank owning the particle's
/// centre when the box was built, [`CoarsePotential::solves_here`]), of which the others keep
/// the box alone.
enum Slot {
    Coarse,
    Here(Box<PatchState>),
    Elsewhere { lo: [usize; 3], hi: [usize; 3] },
}

impl Slot {
    /// The patch box (coarse cells lo, hi), if the particle has one.
    fn bounds(&self) -> Option<([usize; 3], [usize; 3])> {
        match self {
            Slot::Coarse => None,
            Slot::Here(st) => Some((st.patch.lo, st.patch.hi)),
            Slot::Elsewhere { lo, hi } => Some((*lo, *hi)),
        }
    }

    /// The patch solved by this process.
    fn here(&self) -> Option<&PatchState> {
        match self {
            Slot::Here(st) => Some(st),
            _ => None,
        }
    }
}

/// The refined-patch shell force of every particle, with local defect correction (Hackbusch,
/// Computing 33:271, 1984): the patches are solved with the coarse potential as boundary data,
/// and the coarse potential with the particles re-solved with the patches' defects as sources
/// on the coarse nodes inside them, so that outside the patches it sees the particles as the
/// fine patches resolve them; the patches are then solved again from it. The particle-free
/// potential is not corrected (its patch solve changes the force by at most 0.2 % of the
/// corrected one in the validation cases, docs/VALIDATION.md).
pub struct PatchForces {
    /// The options of the patches.
    pub options: PatchOptions,
    rule: ShellRule,
    coarse_rule: ShellRule,
    device: Vec<ElectrodePatch>,
    edges: Vec<EdgeLine>,
    slots: Vec<Slot>,
    /// Fine nodes and CG iterations of the last call's solves, boxes built.
    pub last: PatchStats,
}

/// What the last [`PatchForces::compute`] did.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct PatchStats {
    /// Fine nodes of the patch solves.
    pub fine_nodes: usize,
    /// CG iterations of the patch solves.
    pub patch_iterations: usize,
    /// CG iterations of the coarse corrections.
    pub coarse_iterations: usize,
    /// Patch boxes built (rather than reused).
    pub boxes_built: usize,
}

/// The force, torque and shell of one particle from [`PatchForces::compute`].
#[derive(Clone, Debug)]
pub struct PatchResult {
    /// Maxwell-stress force (N).
    pub force: [f64; 3],
    /// Maxwell-stress torque about the centre (N m).
    pub torque: [f64; 3],
    /// The shell (in the device's coordinates).
    pub shell: ShellGeometry,
    /// The width of the cells the shell lies on at the particle (fine, or coarse for a
    /// particle without a patch) \[m\].
    pub h_fine: f64,
}

impl PatchForces {
    /// The patch stage for the electrodes `device` with their edges `edges`.
    pub fn new(
        device: Vec<ElectrodePatch>,
        edges: Vec<EdgeLine>,
        options: PatchOptions,
    ) -> Result<Self, ForceError> {
        if !(1..=4).contains(&options.factor) {
            return Err(ForceError(format!(
                "patch refinement factor {}: allowed 1..=4",
                options.factor
            )));
        }
        if !(options.margin.is_finite() && options.margin >= 0.0) {
            return Err(ForceError(format!(
                "patch margin {} cells: must be a finite number >= 0",
                options.margin
            )));
        }
        let rule = ShellRule::new(options.shell.rule_points)?;
        let coarse_rule = ShellRule::new(options.coarse_shell.rule_points)?;
        Ok(PatchForces {
            options,
            rule,
            coarse_rule,
            device,
            edges,
            slots: vec![],
            last: PatchStats::default(),
        })
    }

    /// The patches of a scenario's device (its electrodes and their edge lines).
    pub fn for_scenario(
        sc: &crate::scenario::Scenario,
        options: PatchOptions,
    ) -> Result<Self, ForceError> {
        let device = crate::electrostatics::scenario_electrodes(sc)
            .map_err(|e| ForceError(e.to_string()))?;
        Self::new(device, shell::electrode_edges(sc), options)
    }

    /// Forces and torques [N, N m] on the particles of `coarse` (solved with them at their
    /// current positions; its potential is corrected here, and its source term set to the
    /// patches' defects). `free_phi`: the particle-free potential on the same coarse mesh.
    /// `mode`: how many defect corrections ([`Correction`]; one converges the validation
    /// cases to 0.1 %).
    pub fn compute(
        &mut self,
        coarse: &mut Electrostatics,
        free_phi: &[f64],
        mode: Correction,
    ) -> Result<Vec<PatchResult>, ForceError> {
        self.compute_on(
            &mut SerialCoarse {
                es: coarse,
                free_phi,
            },
            mode,
        )
    }

    /// [`PatchForces::compute`] on any [`CoarsePotential`]: the serial solver's, or one held
    /// in pieces (MPI ranks). Every call on `coarse` is made in the same order whatever it
    /// holds, so that ranks running this together meet in their collectives.
    pub fn compute_on(
        &mut self,
        coarse: &mut dyn CoarsePotential,
        mode: Correction,
    ) -> Result<Vec<PatchResult>, ForceError> {
        let err = |e: crate::electrostatics::FieldError| ForceError(format!("patch: {e}"));
        let spheres = coarse.spheres().to_vec();
        let eps_c = coarse.eps_c();
        let mesh = coarse.device_mesh().clone();
        let centers: Vec<[f64; 3]> = spheres.iter().map(|s| s.center).collect();
        let radii: Vec<f64> = spheres.iter().map(|s| s.radius).collect();
        let tree = SphereTree::new(&centers, &radii);
        let n = spheres.len();
        self.slots.resize_with(n, || Slot::Coarse);
        self.last = PatchStats::default();
        let mut shells = Vec::with_capacity(n);
        let mut to_build = vec![];
        for (i, &c) in centers.iter().enumerate() {
            let kept = self.slots[i].bounds().is_some();
            let (g, hc, hf) = match self.place(&mesh, &tree, (&centers, &radii), i, kept) {
                Placement::Coarse { shell, h } => {
                    // Resolved on the coarse cells: the shell there.
                    self.slots[i] = Slot::Coarse;
                    shells.push((shell, h));
                    continue;
                }
                Placement::Patch {
                    shell,
                    h_coarse,
                    h_fine,
                } => (shell, h_coarse, h_fine),
            };
            // The box is kept while it holds the shell and a quarter of a cell around it (so
            // that it is rebuilt every half cell of motion or so, not at every cell line).
            let needed = Patch::cells_around(&mesh, c, g.r2 + KEEP_MARGIN * hc);
            let keep = self.slots[i].bounds().is_some_and(|(lo, hi)| {
                (0..3).all(|k| lo[k] <= needed.0[k] && needed.1[k] <= hi[k])
            });
            if !keep {
                let reach = g.r2 + self.options.margin.max(KEEP_MARGIN) * hc;
                let patch = Patch::around(&mesh, c, reach, self.options.factor);
                self.slots[i] = Slot::Elsewhere {
                    lo: patch.lo,
                    hi: patch.hi,
                };
                if coarse.solves_here(c) {
                    to_build.push((i, patch));
                }
                self.last.boxes_built += 1;
            }
            shells.push((g, hf));
        }
        // The new boxes of this process, their boundary data at once.
        let (ids, patches): (Vec<usize>, Vec<Patch>) = to_build.into_iter().unzip();
        for (i, st) in ids.into_iter().zip(self.build_all(patches, coarse)?) {
            self.slots[i] = Slot::Here(Box::new(st));
        }
        // Lagged: the coarse potential was solved with the last call's defects as its source;
        // the patches are solved once from it and the new defects left for the next call.
        let lagged = mode == Correction::Lagged && coarse.has_source();
        let iterations = match mode {
            Correction::Iterate(n) => n,
            Correction::Lagged if lagged => 0,
            Correction::Lagged => 1,
        };
        let patched = self.slots.iter().any(|s| s.bounds().is_some());
        if !patched && coarse.has_source() {
            // The last patched particle left its patch: its defects go with it.
            coarse.set_defects(&[]);
            let info = coarse.resolve().map_err(err)?;
            self.last.coarse_iterations += info.iterations;
        }
        for it in 0..=iterations {
            if !patched {
                break;
            }
            // Every patch's boundary data from the coarse potential at once, then the patches
            // side by side (each solve is independent of the others, so the bits do not
            // depend on the threads).
            let mut points = vec![];
            let mut counts = vec![];
            for st in self.slots.iter().filter_map(Slot::here) {
                let p = st.solver.data_points();
                counts.push(p.len());
                points.extend(p.into_iter().map(|x| st.patch.to_global(x)));
            }
            let values = coarse.values_at(false, &points);
            let mut data = Vec::with_capacity(counts.len());
            let mut at = 0;
            for k in counts {
                data.push(&values[at..at + k]);
                at += k;
            }
            let patches: Vec<&mut PatchState> = self
                .slots
                .iter_mut()
                .filter_map(|s| match s {
                    Slot::Here(st) => Some(&mut **st),
                    _ => None,
                })
                .collect();
            let solved: Result<Vec<_>, _> = patches
                .into_par_iter()
                .zip(data)
                .map(|(st, v)| solve_patch(st, v, &spheres).map(|r| (r, st.patch.mesh.n_p2())))
                .collect();
            for (its, n) in agreed(coarse, solved)? {
                self.last.patch_iterations += its;
                self.last.fine_nodes += n;
            }
            let last = it == iterations;
            // Lagged: the defects of the last solve are the next call's source.
            if !last || mode == Correction::Lagged {
                self.set_defects(coarse);
            }
            if !last {
                let info = coarse.resolve().map_err(err)?;
                self.last.coarse_iterations += info.iterations;
            }
        }
        let on_coarse: Vec<ShellGeometry> = self
            .slots
            .iter()
            .zip(&shells)
            .filter(|(s, _)| matches!(s, Slot::Coarse))
            .map(|(_, (g, _))| g.clone())
            .collect();
        let mut coarse_forces = coarse
            .coarse_shell_forces(&on_coarse, &self.coarse_rule)?
            .into_iter();
        let rule = &self.rule;
        let fine: Result<Vec<Option<ForceTorque>>, ForceError> = self
            .slots
            .par_iter()
            .zip(&shells)
            .map(|(s, (g, _))| {
                s.here()
                    .map(|st| {
                        let (m, phi) = (&st.patch.mesh, &st.solver.phi);
                        let local = st.patch.shell_in(g);
                        shell::shell_force_real(m, phi, &st.free_phi, eps_c, &local, rule)
                    })
                    .transpose()
            })
            .collect();
        let fine = agreed(coarse, fine)?;
        // The patches' forces and statistics from the processes that solved them (zeros
        // elsewhere), summed.
        let mut shared = vec![0.0; 6 * n + 2];
        for (k, f) in fine.iter().enumerate() {
            if let Some((force, torque)) = f {
                shared[6 * k..6 * k + 3].copy_from_slice(force);
                shared[6 * k + 3..6 * k + 6].copy_from_slice(torque);
            }
        }
        shared[6 * n] = self.last.patch_iterations as f64;
        shared[6 * n + 1] = self.last.fine_nodes as f64;
        coarse.sum_over_processes(&mut shared);
        self.last.patch_iterations = shared[6 * n] as usize;
        self.last.fine_nodes = shared[6 * n + 1] as usize;
        let out = self
            .slots
            .iter()
            .zip(shells)
            .enumerate()
            .map(|(k, (s, (g, hf)))| {
                let (force, torque) = match s {
                    Slot::Coarse => coarse_forces
                        .next()
                        .expect("one coarse shell force a particle without a patch"),
                    _ => {
                        let v = &shared[6 * k..6 * k + 6];
                        ([v[0], v[1], v[2]], [v[3], v[4], v[5]])
                    }
                };
                PatchResult {
                    force,
                    torque,
                    shell: g,
                    h_fine: hf,
                }
            })
            .collect();
        Ok(out)
    }
}

/// `r` if it is `Ok` on every process, else an error on all of them (this process's, or
/// that another failed), so that none goes on to a collective call alone.
fn agreed<T>(coarse: &mut dyn CoarsePotential, r: Result<T, ForceError>) -> Result<T, ForceError> {
    if coarse.any_failed(r.is_err()) {
        return Err(r
            .err()
            .unwrap_or_else(|| ForceError("patch: failed on another process".into())));
    }
    r
}

/// A force \[N\] and a torque \[N m\].
pub type ForceTorque = ([f64; 3], [f64; 3]);

/// The coarse potential [`PatchForces::compute_on`] reads and corrects: what the patches need
/// of it, so that it may be held whole (the serial solver, [`PatchForces::compute`]) or in
/// pieces (MPI ranks, each call then collective).
pub trait CoarsePotential {
    /// The coarse mesh (the whole device's lines).
    fn device_mesh(&self) -> &Mesh;
    /// The particles the coarse potential is solved with.
    fn spheres(&self) -> &[Sphere];
    /// The liquid's relative permittivity.
    fn eps_c(&self) -> f64;
    /// The coarse solver's options (a patch's solver starts from them).
    fn options(&self) -> &PotentialOptions;
    /// Whether a source (the patches' defects) is in the coarse equations.
    fn has_source(&self) -> bool;
    /// The P2 interpolant of the coarse potential with the particles (`free`: of the
    /// particle-free one) at the points `xs` (device coordinates; a point a round-off outside
    /// the box at its nearest point of the box).
    fn values_at(&mut self, free: bool, xs: &[[f64; 3]]) -> Vec<f64>;
    /// Replace the source by the defects of `fine` (coarse free node, value; a later pair's
    /// value where a node repeats): the coarse residual, without a source, of the coarse
    /// potential with those values put in at those nodes, negated there (empty: no source).
    fn set_defects(&mut self, fine: &[(usize, f64)]);
    /// Solve the coarse potential again, from its current values.
    fn resolve(&mut self) -> Result<crate::linalg::cg::CgInfo, crate::electrostatics::FieldError>;
    /// The shell force and torque of the coarse potential on each of `shells` (on the coarse
    /// cells, device coordinates) by the rule `rule`.
    fn coarse_shell_forces(
        &mut self,
        shells: &[ShellGeometry],
        rule: &ShellRule,
    ) -> Result<Vec<ForceTorque>, ForceError>;
    /// Whether this process solves the patch of a particle centred at `x` (a potential held
    /// in pieces: the one process owning the cell there; a whole one: always).
    fn solves_here(&self, _x: [f64; 3]) -> bool {
        true
    }
    /// Every process's patch defects in particle order, from this process's (particle, its
    /// pairs), in particle order (a whole potential: its own).
    fn all_defects(&mut self, mine: Vec<(usize, Vec<(usize, f64)>)>) -> Vec<(usize, f64)> {
        mine.into_iter().flat_map(|(_, d)| d).collect()
    }
    /// `v` summed over the processes, element by element (each holds its patches' values and
    /// zeros elsewhere; a whole potential: `v` as it is).
    fn sum_over_processes(&mut self, _v: &mut [f64]) {}
    /// Whether any process failed (`failed`: this one).
    fn any_failed(&mut self, failed: bool) -> bool {
        failed
    }
}

/// The serial solver's potential and the particle-free one on the same mesh.
struct SerialCoarse<'a> {
    es: &'a mut Electrostatics,
    free_phi: &'a [f64],
}

impl CoarsePotential for SerialCoarse<'_> {
    fn device_mesh(&self) -> &Mesh {
        &self.es.mesh
    }

    fn spheres(&self) -> &[Sphere] {
        &self.es.spheres
    }

    fn eps_c(&self) -> f64 {
        self.es.eps_c
    }

    fn options(&self) -> &PotentialOptions {
        &self.es.options
    }

    fn has_source(&self) -> bool {
        !self.es.source().is_empty()
    }

    fn values_at(&mut self, free: bool, xs: &[[f64; 3]]) -> Vec<f64> {
        let v = if free { self.free_phi } else { &self.es.phi };
        let mesh = &self.es.mesh;
        xs.par_iter().map(|&x| interpolate(mesh, v, x)).collect()
    }

    fn set_defects(&mut self, fine: &[(usize, f64)]) {
        let coarse = &mut *self.es;
        coarse.set_source(vec![]);
        if fine.is_empty() {
            return;
        }
        let mut psi = coarse.phi.clone();
        let mut nodes = vec![];
        for &(c, v) in fine {
            if !coarse.is_fixed(c) {
                psi[c] = v;
                nodes.push(c);
            }
        }
        nodes.sort_unstable();
        nodes.dedup();
        let r = coarse.residual_at(&psi, &nodes);
        coarse.set_source(nodes.into_iter().zip(r).map(|(i, v)| (i, -v)).collect());
    }

    fn resolve(&mut self) -> Result<crate::linalg::cg::CgInfo, crate::electrostatics::FieldError> {
        self.es.solve(true)
    }

    fn coarse_shell_forces(
        &mut self,
        shells: &[ShellGeometry],
        rule: &ShellRule,
    ) -> Result<Vec<ForceTorque>, ForceError> {
        let (mesh, phi, eps_c) = (&self.es.mesh, &self.es.phi, self.es.eps_c);
        shells
            .par_iter()
            .map(|g| shell::shell_force_real(mesh, phi, self.free_phi, eps_c, g, rule))
            .collect()
    }
}

impl PatchForces {
    /// Where particle `i`'s stress shell lies: on the coarse cells where they resolve its
    /// room to the walls, the electrode edges and the other particles (`kept`: it had a patch,
    /// which it keeps to [`ROOM_KEEP`] cells more, so that a particle hovering at the
    /// threshold does not switch back and forth), else on a refined patch.
    fn place(
        &self,
        mesh: &Mesh,
        tree: &SphereTree,
        (centers, radii): (&[[f64; 3]], &[f64]),
        i: usize,
        kept: bool,
    ) -> Placement {
        let c = centers[i];
        let hc = mesh.min_cell_width_near(c);
        let g = shell::place_shell(tree, i, hc, &self.edges, &self.options.coarse_shell);
        let nearest = tree.nearest(i).map(|(_, g)| g);
        let room = surface_gap(c, radii[i], nearest, mesh.size(), g.edge_distance) / hc;
        let mut limit = if radii[i] / hc < self.options.below_cells {
            self.options.room_small
        } else {
            self.options.room_large
        };
        if kept {
            limit += ROOM_KEEP;
        }
        if room >= limit {
            return Placement::Coarse { shell: g, h: hc };
        }
        let hf = hc / self.options.factor as f64;
        Placement::Patch {
            shell: shell::place_shell(tree, i, hf, &self.edges, &self.options.shell),
            h_coarse: hc,
            h_fine: hf,
        }
    }
}

/// Where [`PatchForces`] puts a particle's stress shell.
#[derive(Clone, Debug)]
enum Placement {
    /// On the coarse cells (of width `h` at the particle).
    Coarse {
        /// The shell, in the device's coordinates.
        shell: ShellGeometry,
        /// The cell width at the particle \[m\].
        h: f64,
    },
    /// On a patch of cells refined from `h_coarse` to `h_fine`.
    Patch {
        /// The shell on the fine cells, in the device's coordinates.
        shell: ShellGeometry,
        /// The coarse cells' width at the particle \[m\].
        h_coarse: f64,
        /// The patch's cell width \[m\].
        h_fine: f64,
    },
}

impl PatchForces {
    /// The coarse source: the coarse residual of the coarse potential with the fine values
    /// put in at the coarse nodes inside each patch (a later patch's where two overlap),
    /// negated (the defect the coarse equations there must carry to reproduce the patches).
    fn set_defects(&self, coarse: &mut dyn CoarsePotential) {
        let mine = self
            .slots
            .iter()
            .enumerate()
            .filter_map(|(i, s)| {
                s.here().map(|st| {
                    let d = st.interior.iter().map(|&(c, q)| (c, st.solver.phi[q]));
                    (i, d.collect())
                })
            })
            .collect();
        let fine = coarse.all_defects(mine);
        coarse.set_defects(&fine);
    }

    /// Every particle's box (coarse cells lo, hi) and fine potential: with the coarse potential
    /// and its source, what the next [`PatchForces::compute`] starts from (checkpoints). Of a
    /// whole potential: every patch is solved here ([`PatchForces::snapshot_here`] for pieces).
    pub fn snapshot(&self) -> Vec<Option<PatchSnapshot>> {
        let mut snap: Vec<Option<PatchSnapshot>> = vec![None; self.slots.len()];
        for (i, s) in self.snapshot_here() {
            snap[i] = Some(s);
        }
        debug_assert!(
            !self
                .slots
                .iter()
                .any(|s| matches!(s, Slot::Elsewhere { .. })),
            "a snapshot of patches solved elsewhere"
        );
        snap
    }

    /// The boxes and fine potentials of the patches this process solves, by particle.
    pub fn snapshot_here(&self) -> Vec<(usize, PatchSnapshot)> {
        self.slots
            .iter()
            .enumerate()
            .filter_map(|(i, s)| {
                s.here()
                    .map(|s| (i, (s.patch.lo, s.patch.hi, s.solver.phi.clone())))
            })
            .collect()
    }

    /// Rebuild the boxes of a [`PatchForces::snapshot`] on `coarse` (the particle-free
    /// potential `free_phi`), each with its fine potential.
    pub fn restore(
        &mut self,
        coarse: &mut Electrostatics,
        free_phi: &[f64],
        snapshot: Vec<Option<PatchSnapshot>>,
    ) -> Result<(), ForceError> {
        self.restore_on(
            &mut SerialCoarse {
                es: coarse,
                free_phi,
            },
            snapshot,
        )
    }

    /// [`PatchForces::restore`] on any coarse potential (the patches' faces take the
    /// particle-free coarse potential's values from it); a potential in pieces builds on
    /// each process the boxes of the particles it solves ([`CoarsePotential::solves_here`]
    /// at their centres now). Collective.
    pub fn restore_on(
        &mut self,
        coarse: &mut dyn CoarsePotential,
        snapshot: Vec<Option<PatchSnapshot>>,
    ) -> Result<(), ForceError> {
        let mesh = coarse.device_mesh().clone();
        let cells = mesh.cells();
        let centers: Vec<[f64; 3]> = coarse.spheres().iter().map(|s| s.center).collect();
        self.slots.clear();
        let mut to_build = vec![];
        for (i, s) in snapshot.into_iter().enumerate() {
            let Some((lo, hi, phi)) = s else {
                self.slots.push(Slot::Coarse);
                continue;
            };
            if (0..3).any(|k| !(lo[k] < hi[k] && hi[k] <= cells[k])) {
                return Err(ForceError(format!(
                    "patch box {lo:?}..{hi:?} does not fit the mesh's {cells:?} cells"
                )));
            }
            self.slots.push(Slot::Elsewhere { lo, hi });
            if centers.get(i).is_none_or(|&c| coarse.solves_here(c)) {
                let patch = Patch::from_cells(&mesh, lo, hi, self.options.factor);
                to_build.push((i, patch, phi));
            }
        }
        let (saved, patches): (Vec<_>, Vec<_>) = to_build
            .into_iter()
            .map(|(i, patch, phi)| ((i, phi), patch))
            .unzip();
        let states = self.build_all(patches, coarse)?;
        let mut sizes = Ok(());
        for ((i, phi), mut st) in saved.into_iter().zip(states) {
            if phi.len() != st.solver.phi.len() {
                sizes = Err(ForceError(format!(
                    "patch potential of {} values for {} nodes",
                    phi.len(),
                    st.solver.phi.len()
                )));
                break;
            }
            st.solver.set_potential(&phi);
            self.slots[i] = Slot::Here(Box::new(st));
        }
        agreed(coarse, sizes)
    }

    /// The solvers on `patches` (this process's new boxes), each set up without particles,
    /// and their particle-free potentials: the boundary data of all of them in one call.
    fn build_all(
        &self,
        patches: Vec<Patch>,
        coarse: &mut dyn CoarsePotential,
    ) -> Result<Vec<PatchState>, ForceError> {
        let mesh = coarse.device_mesh().clone();
        let electrodes: Vec<Vec<ElectrodePatch>> = patches
            .iter()
            .map(|p| p.electrodes(&mesh, &self.device))
            .collect();
        // The faces inside the device take the particle-free coarse potential.
        let mut points = vec![];
        let mut counts = vec![];
        for (patch, pe) in patches.iter().zip(&electrodes) {
            let p = crate::electrostatics::data_points(&patch.mesh, pe);
            counts.push(p.len());
            points.extend(p.into_iter().map(|x| patch.to_global(x)));
        }
        let values = coarse.values_at(true, &points);
        let mut at = 0;
        let built = patches
            .into_iter()
            .zip(&electrodes)
            .zip(counts)
            .map(|((patch, pe), k)| {
                at += k;
                self.build(patch, pe, &values[at - k..at], coarse)
            })
            .collect();
        agreed(coarse, built)
    }

    /// The solver on a box with the electrodes `pe` and the boundary data `values` at its
    /// data points, set up without particles, and its particle-free potential.
    fn build(
        &self,
        patch: Patch,
        pe: &[ElectrodePatch],
        values: &[f64],
        coarse: &dyn CoarsePotential,
    ) -> Result<PatchState, ForceError> {
        let err = |e: crate::electrostatics::FieldError| ForceError(format!("patch: {e}"));
        let mesh = coarse.device_mesh();
        let mut potential = coarse.options().clone();
        potential.local_margin = None;
        potential.rebuild_coarse_on_update = false;
        potential.cut_depth = self.options.cut_depth;
        potential.warm_rtol = Some(self.options.warm_rtol);
        let mut solver = Electrostatics::new_with_data_values(
            patch.mesh.clone(),
            coarse.eps_c(),
            pe,
            values,
            &[],
            potential,
        )
        .map_err(err)?;
        solver.solve(false).map_err(err)?;
        let free_phi = solver.phi.clone();
        let interior = patch.interior_nodes(mesh, self.options.factor);
        Ok(PatchState {
            patch,
            solver,
            free_phi,
            interior,
        })
    }
}

/// One particle's box (coarse cells lo, hi) and fine potential, for a checkpoint.
pub type PatchSnapshot = ([usize; 3], [usize; 3], Vec<f64>);

/// How the coarse potential is corrected by the patches' defects.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Correction {
    /// `n` corrections (coarse re-solve, patches re-solved) before the forces.
    Iterate(usize),
    /// The time loop's: the coarse potential comes solved with the last step's defects as its
    /// source, the patches are solved once from it, and the new defects are set as the source
    /// of the next solve (one full correction when there is no source yet).
    Lagged,
}

/// Solve one patch with the particles that reach into it and the coarse potential's values
/// at its data points (`Electrostatics::data_points`, in order) as boundary data, from its
/// last potential (the particle-free one on a new box); returns the CG iterations.
fn solve_patch(st: &mut PatchState, data: &[f64], spheres: &[Sphere]) -> Result<usize, ForceError> {
    let err = |e: crate::electrostatics::FieldError| ForceError(format!("patch: {e}"));
    let p = &st.patch;
    let size = p.mesh.size();
    let inside: Vec<Sphere> = spheres
        .iter()
        .filter(|s| {
            let (d2, _) = fem::box_distances2([0.0; 3], size, p.to_local(s.center));
            d2 < s.radius * s.radius
        })
        .map(|s| Sphere {
            center: p.to_local(s.center),
            ..*s
        })
        .collect();
    st.solver.set_particles(&inside).map_err(err)?;
    st.solver.set_boundary_values(data);
    let info = st.solver.solve(true).map_err(err)?;
    Ok(info.iterations)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The refined lines hold the coarse ones, the origin is the box's corner, and every
    /// coarse node inside the patch has its fine twin at the same point.
    #[test]
    fn a_patch_refines_its_cells_and_maps_coarse_nodes_onto_fine_ones() {
        let sc = crate::scenario::Scenario::from_toml_str(include_str!(
            "../../../../scenarios/paper/fig9_mst.toml"
        ))
        .unwrap();
        let coarse = crate::electrostatics::scenario_mesh(&sc).unwrap();
        let c = [0.104e-3, 0.25e-3, 0.206e-3];
        let p = Patch::around(&coarse, c, 0.1e-3, 2);
        assert_eq!(p.lo[0], 0, "the box reaches the wall x-");
        for k in 0..3 {
            assert_eq!(p.mesh.cells()[k], 2 * (p.hi[k] - p.lo[k]));
            assert_eq!(p.origin[k], coarse.axes[k].lines[p.lo[k]]);
            let len = coarse.axes[k].lines[p.hi[k]] - p.origin[k];
            assert!((p.mesh.size()[k] - len).abs() < 1e-15);
        }
        let pairs = p.interior_nodes(&coarse, 2);
        assert!(!pairs.is_empty());
        for (cn, fnode) in pairs {
            let (x, y) = (coarse.p2_point(cn), p.mesh.p2_point(fnode));
            for k in 0..3 {
                assert!((x[k] - (y[k] + p.origin[k])).abs() < 1e-15, "{x:?} {y:?}");
            }
        }
        // The face in the wall x- carries the part of the left electrode inside the box
        // (z from 0.25 mm up); the five faces inside the box take the coarse potential.
        let pe = p.electrodes(
            &coarse,
            &crate::electrostatics::scenario_electrodes(&sc).unwrap(),
        );
        let data: Vec<_> = pe.iter().filter(|e| e.voltage.is_nan()).collect();
        assert_eq!(data.len(), 5);
        let left: Vec<_> = pe.iter().filter(|e| e.wall == Wall::XMinus).collect();
        assert_eq!(left.len(), 1);
        let device = crate::electrostatics::scenario_electrodes(&sc).unwrap();
        let z0 = device
            .iter()
            .find(|e| e.wall == Wall::XMinus)
            .unwrap()
            .extent[2][0];
        assert!(z0 > p.origin[2] && z0 < p.origin[2] + p.mesh.size()[2]);
        assert!((left[0].extent[2][0] - (z0 - p.origin[2])).abs() < 1e-15);
        assert_eq!(left[0].extent[2][1], p.mesh.size()[2]);
        assert_eq!(left[0].voltage, 518.0);
    }

    /// The local defect correction converges in one step: at the position (fig. 9's
    /// sphere 1.08 a from wall x-, next to the lower edge of the left electrode, paper's mesh)
    /// the force after one correction is the force after three to 9.2e-5 (two: 2.9e-5), while
    /// the patch solved once from the uncorrected coarse potential is 6.5e-3 off.
    #[test]
    fn one_defect_correction_gives_the_converged_patch_force() {
        use crate::electrostatics::PotentialOptions;
        let mut sc = crate::scenario::Scenario::from_toml_str(include_str!(
            "../../../../scenarios/paper/fig9_mst.toml"
        ))
        .unwrap();
        sc.particles[0].center = [0.104e-3, 0.25e-3, 0.206e-3];
        let mut free = sc.clone();
        free.particles.clear();
        let mut es0 = Electrostatics::for_scenario(&free, PotentialOptions::default()).unwrap();
        es0.solve(false).unwrap();
        let force = |n: usize| {
            let mut es = Electrostatics::for_scenario(&sc, PotentialOptions::default()).unwrap();
            es.solve(false).unwrap();
            let mut pf = PatchForces::for_scenario(&sc, PatchOptions::default()).unwrap();
            let r = pf
                .compute(&mut es, &es0.phi, Correction::Iterate(n))
                .unwrap();
            assert!(pf.snapshot()[0].is_some(), "the particle has a patch");
            r[0].force
        };
        let f: Vec<[f64; 3]> = (0..4).map(force).collect();
        let d = |a: [f64; 3], b: [f64; 3]| {
            crate::linalg::vec3::norm(crate::linalg::vec3::sub(a, b)) / crate::linalg::vec3::norm(b)
        };
        assert!(
            d(f[1], f[3]) < 1e-3,
            "one against three corrections {}",
            d(f[1], f[3])
        );
        assert!(
            d(f[0], f[3]) > 10.0 * d(f[1], f[3]),
            "without a correction {}",
            d(f[0], f[3])
        );
    }

    /// Which particles get a patch: one of 3 cells per radius far from everything does not;
    /// half a cell from a wall it does, keeps it at 1.1 cells and gives it up at 1.5.
    #[test]
    fn a_particle_gets_a_patch_when_the_coarse_cells_do_not_resolve_its_gap() {
        use crate::electrostatics::{scenario_spheres, PotentialOptions};
        let mut sc = crate::scenario::Scenario::from_toml_str(include_str!(
            "../../../../scenarios/cage.toml"
        ))
        .unwrap();
        sc.domain.cells = [24, 12, 24];
        let h = 1e-3 / 24.0;
        let a = 3.0 * h;
        sc.particles.truncate(1);
        sc.particles[0].radius = a;
        sc.particles[0].center = [0.5e-3, 0.25e-3, 0.5e-3];
        let mut free = sc.clone();
        free.particles.clear();
        let mut es0 = Electrostatics::for_scenario(&free, PotentialOptions::default()).unwrap();
        es0.solve(false).unwrap();
        let mut es = Electrostatics::for_scenario(&sc, PotentialOptions::default()).unwrap();
        let mut pf = PatchForces::for_scenario(&sc, PatchOptions::default()).unwrap();
        let mut patched_at = |x: f64| {
            sc.particles[0].center[0] = x;
            es.set_particles(&scenario_spheres(&sc)).unwrap();
            es.solve(false).unwrap();
            let r = pf
                .compute(&mut es, &es0.phi, Correction::Iterate(1))
                .unwrap();
            assert!(r[0].force.iter().all(|f| f.is_finite()));
            pf.snapshot()[0].is_some()
        };
        assert!(!patched_at(0.5e-3), "far from everything");
        assert!(patched_at(a + 0.5 * h), "half a cell from the wall");
        assert!(patched_at(a + 1.1 * h), "kept at 1.1 cells");
        assert!(!patched_at(a + 1.5 * h), "given up at 1.5 cells");
    }
}
