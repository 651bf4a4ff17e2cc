//! The field on MPI ranks, each rank on its slab: E, grad|E|^2 (and an AC field's imaginary
//! parts and its twist curl(Re E x Im E); with particles in two halves, E exchanged between
//! them, [`SlabField::recover_parts`]) recovered by the serial recovery
//! (`FieldSolution::recover`, `recover_complex`, with particles `recover_with_e`,
//! `recover_complex_with_e`) on the rank's field mesh
//! ([`Slab::field_mesh`]: its local cells and the cell above), from its potential and the two
//! planes above its ghosts that the rank above sends ([`Slab::field_halo`]). At the nodes of
//! its owned cells that is the serial recovery of the whole mesh to rounding (the slab's
//! coordinates are shifted: `slab::tests`), and a point's field comes from the rank owning
//! its cell, located on the global mesh, so that the interpolation is the serial
//! `FieldSolution::at`'s. No rank holds more than its slab: what the point-dipole force
//! reads (the field at the particles' centres, [`SlabField::at_points`]) is all-reduced, 16
//! numbers a point.

use crate::potential::{HaloBuffers, PhasorPotential, SlabComm};
use crate::slab::Slab;
use depsim::electrostatics::{FieldSolution, PointField};
use depsim::fem::Sphere;
use depsim::forces::CentreField;
use depsim::mesh::Mesh;

/// E at a point of a Maxwell-stress surface, and an AC field's Im E there.
pub type SurfaceE = ([f64; 3], Option<[f64; 3]>);

/// One rank's part of the particle-free field.
pub struct SlabField {
    /// The rank's slab.
    pub slab: Slab,
    /// The global mesh's lines.
    pub global: Mesh,
    /// The field on the rank's field mesh (valid at the nodes of its owned cells).
    pub field: FieldSolution,
    /// The field mesh's node at each node of the rank's owned mesh ([`Slab::owned_mesh`]).
    owned: Vec<usize>,
}

/// Numbers a point takes in [`SlabField::at_points`]' all-reduction: whether the rank holds
/// it, phi, E, |E|, grad|E|^2, Im phi, Im E, the twist.
const PER_POINT: usize = 16;

impl SlabField {
    /// Recover the field of the solved potential `pp` (its real part, and an AC field's
    /// imaginary part) on every rank's slab (collective: one exchange a part). With `spheres`
    /// (the particles of a real potential solved with them, global coordinates) in two halves
    /// as `FieldSolution::recover` does it: E averaged on each side of their surfaces, three
    /// more exchanges completing E beside the cuts ([`Slab::field_e_halo`]), then grad|E|^2.
    pub fn recover(pp: &PhasorPotential, spheres: &[Sphere], comm: &mut SlabComm) -> SlabField {
        let dp = &pp.parts[0];
        let parts: Vec<&[f64]> = pp.parts.iter().map(|p| &p.phi[..]).collect();
        Self::recover_parts(&dp.slab, &dp.global, dp.offset, &parts, spheres, comm)
    }

    /// [`SlabField::recover`] of the potential's parts `parts` at the local nodes of `slab`
    /// (the real part, and an AC field's imaginary part; the local mesh starting at
    /// `offset` along the slab's axis) with `spheres` (global coordinates) in it: also a
    /// complex potential solved with its particles, both parts' E completed beside the cuts.
    pub fn recover_parts(
        slab: &Slab,
        global: &Mesh,
        offset: f64,
        parts: &[&[f64]],
        spheres: &[Sphere],
        comm: &mut SlabComm,
    ) -> SlabField {
        let slab = slab.clone();
        let parts: Vec<Vec<f64>> = parts
            .iter()
            .map(|p| on_field_mesh(&slab, p, comm))
            .collect();
        let mesh = slab.field_mesh(global);
        let moved = slab.local_spheres(offset, spheres);
        // E averaged on each side of the particles' surfaces, completed beside the cuts by
        // three more exchanges a part.
        let mut averaged_e = |phi: &[f64]| {
            let e = FieldSolution::recover_e_averaged(&mesh, phi, &moved);
            complete_e(&slab, e, comm)
        };
        let field = match &parts[..] {
            [re, im] if !spheres.is_empty() => {
                let e = [averaged_e(re), averaged_e(im)];
                FieldSolution::recover_complex_with_e(&mesh, [re, im], &moved, e)
            }
            [re, im] => FieldSolution::recover_complex(&mesh, re, im, &[]),
            [re] if !spheres.is_empty() => {
                let e = averaged_e(re);
                FieldSolution::recover_with_e(&mesh, re, &moved, e)
            }
            parts => FieldSolution::recover(&mesh, &parts[0], &[]),
        };
        Self::of(slab, global, field)
    }

    /// The rank's part of a field recovered on its field mesh.
    fn of(slab: Slab, global: &Mesh, field: FieldSolution) -> SlabField {
        let map = slab.field_nodes_of_local();
        let owned = slab.owned_mesh_nodes().iter().map(|&l| map[l]).collect();
        SlabField {
            slab,
            global: global.clone(),
            field,
            owned,
        }
    }

    /// E (no grad|E|^2) of a real potential `phi` (the local nodes of `slab`, its mesh
    /// starting at `offset`) solved with `spheres` (global coordinates), in and around the
    /// balls `(centre, radius)` only (global coordinates): the serial
    /// `FieldSolution::recover_e_near` on the rank's field mesh, completed beside the cuts
    /// (NaN away from the balls). What the surface rule of the Maxwell stress samples
    /// ([`SlabField::surface_e`]). Collective.
    pub fn recover_e_near(
        slab: &Slab,
        global: &Mesh,
        offset: f64,
        phi: &[f64],
        spheres: &[Sphere],
        balls: &[([f64; 3], f64)],
        comm: &mut SlabComm,
    ) -> SlabField {
        let slab = slab.clone();
        let phi = on_field_mesh(&slab, phi, comm);
        let mesh = slab.field_mesh(global);
        let moved = slab.local_spheres(offset, spheres);
        let moved_balls: Vec<([f64; 3], f64)> = balls
            .iter()
            .map(|&(mut c, r)| {
                c[slab.axis] -= offset;
                (c, r)
            })
            .collect();
        let mut field = FieldSolution::recover_e_near(&mesh, &phi, &moved, &moved_balls);
        field.e = complete_e(&slab, std::mem::take(&mut field.e), comm);
        Self::of(slab, global, field)
    }

    /// The recovered E, and an AC field's Im E, at each point of `xs` from the rank owning
    /// its cell (collective: one all-reduction, seven numbers a point), by the serial
    /// surface rule's interpolation (`FieldSolution::interpolate_nodes`); None for a point
    /// outside the box.
    pub fn surface_e(&self, xs: &[[f64; 3]], comm: &mut SlabComm) -> Vec<Option<SurfaceE>> {
        const PER: usize = 7;
        let complex = self.is_complex();
        let mut flat = vec![0.0; PER * xs.len()];
        for (v, &x) in flat.chunks_exact_mut(PER).zip(xs) {
            let Some(loc) = self.global.locate(x) else {
                continue;
            };
            if !self.slab.cells.contains(&loc.cell[self.slab.axis]) {
                continue;
            }
            let cell = self.slab.field_cell(loc.cell);
            let nodes = self.field.mesh.tet_nodes(cell, loc.tet);
            v[0] = 1.0;
            let e = FieldSolution::interpolate_nodes(&self.field.e, &nodes, loc.bary);
            v[1..4].copy_from_slice(&e);
            if complex {
                let ei = FieldSolution::interpolate_nodes(&self.field.e_im, &nodes, loc.bary);
                v[4..7].copy_from_slice(&ei);
            }
        }
        comm.sum(&mut flat);
        let v3 = |v: &[f64]| [v[0], v[1], v[2]];
        flat.chunks_exact(PER)
            .map(|v| (v[0] == 1.0).then(|| (v3(&v[1..4]), complex.then(|| v3(&v[4..7])))))
            .collect()
    }

    /// Whether the field is an AC one.
    pub fn is_complex(&self) -> bool {
        self.field.is_complex()
    }

    /// The field at the global point `x` if this rank owns the cell holding it (a point on a
    /// plane between two slabs goes to the upper one, as `Mesh::locate` does).
    pub fn sample(&self, x: [f64; 3]) -> Option<CentreField> {
        let loc = self.global.locate(x)?;
        if !self.slab.cells.contains(&loc.cell[self.slab.axis]) {
            return None;
        }
        let cell = self.slab.field_cell(loc.cell);
        let nodes = self.field.mesh.tet_nodes(cell, loc.tet);
        Some(CentreField::sample_in(&self.field, x, &nodes, loc.bary))
    }

    /// The field at each point of `xs` on every rank (collective: one all-reduction), each
    /// from the rank owning its cell; None for a point outside the box.
    pub fn at_points(&self, xs: &[[f64; 3]], comm: &mut SlabComm) -> Vec<Option<CentreField>> {
        let mut flat = vec![0.0; PER_POINT * xs.len()];
        for (v, &x) in flat.chunks_exact_mut(PER_POINT).zip(xs) {
            if let Some(c) = self.sample(x) {
                let f = &c.field;
                v[0] = 1.0;
                v[1] = f.phi;
                v[2..5].copy_from_slice(&f.e);
                v[5] = f.abs_e;
                v[6..9].copy_from_slice(&f.grad_e2);
                v[9] = f.phi_im.unwrap_or(0.0);
                v[10..13].copy_from_slice(&f.e_im.unwrap_or([0.0; 3]));
                v[13..16].copy_from_slice(&c.twist.unwrap_or([0.0; 3]));
            }
        }
        comm.sum(&mut flat);
        let complex = self.is_complex();
        let v3 = |v: &[f64]| [v[0], v[1], v[2]];
        flat.chunks_exact(PER_POINT)
            .zip(xs)
            .map(|(v, &x)| {
                (v[0] == 1.0).then(|| CentreField {
                    field: PointField {
                        point: x,
                        phi: v[1],
                        e: v3(&v[2..5]),
                        abs_e: v[5],
                        grad_e2: v3(&v[6..9]),
                        phi_im: complex.then_some(v[9]),
                        e_im: complex.then(|| v3(&v[10..13])),
                    },
                    twist: complex.then(|| v3(&v[13..16])),
                })
            })
            .collect()
    }

    /// `values` (a nodal field of [`SlabField::field`]) at the nodes of the rank's owned mesh
    /// ([`Slab::owned_mesh`], in its numbering): the rank's piece of the output.
    pub fn on_owned_mesh<T: Copy>(&self, values: &[T]) -> Vec<T> {
        self.owned.iter().map(|&f| values[f]).collect()
    }
}

/// `values` at the local nodes of `slab` on its field mesh, the two planes above its ghosts
/// from the rank above ([`Slab::field_halo`]; collective: one exchange).
fn on_field_mesh(slab: &Slab, values: &[f64], comm: &mut SlabComm) -> Vec<f64> {
    let map = slab.field_nodes_of_local();
    let n: usize = slab.field_dims().iter().product();
    let mut x = vec![0.0; n];
    for (l, &f) in map.iter().enumerate() {
        x[f] = values[l];
    }
    comm.exchange(&slab.field_halo(), &mut x, &mut HaloBuffers::default());
    x
}

/// E at the field mesh's nodes, recovered on each rank's field mesh, completed beside the
/// cuts from the rank whose recovery there is whole ([`Slab::field_e_halo`]; collective:
/// three exchanges).
fn complete_e(slab: &Slab, e: Vec<[f64; 3]>, comm: &mut SlabComm) -> Vec<[f64; 3]> {
    let halo = slab.field_e_halo();
    let mut buf = HaloBuffers::default();
    let mut e_k = vec![0.0; e.len()];
    let mut complete = e;
    for k in 0..3 {
        for (x, v) in e_k.iter_mut().zip(&complete) {
            *x = v[k];
        }
        comm.exchange(&halo, &mut e_k, &mut buf);
        for (v, x) in complete.iter_mut().zip(&e_k) {
            v[k] = *x;
        }
    }
    complete
}
