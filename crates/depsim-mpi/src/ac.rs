//! The complex (AC) potential with lossy particles on MPI ranks ([`DistributedAcPotential`]),
//! each rank holding its slab: the serial solver's conjugate block system
//! (`depsim::electrostatics::ac`: x = Re phi, y = -Im phi, `[K', -K''; K'', K'] [x; y] =
//! [f; g]`) assembled on the rank's local mesh (`AcAssembly`: its owned rows are the global
//! system's), solved by restarted GMRES on the owned rows with the serial PRESB preconditioner
//! (h = C (f + g), y = C (g - K'' h), x = h - y), its inner solves C ~ (K' + K'')^{-1} the
//! distributed potential's preconditioner of the symmetric positive definite K' + K''
//! ([`DistributedPotential`] set up from it: on one rank the serial V-cycle, on more the
//! block V-cycle balanced with the coarse grid). The products exchange the ghosts of both
//! halves first; GMRES orthogonalises by classical Gram-Schmidt (the products with the basis
//! and the norm in one all-reduction, repeated once where the norm fell below 1e-4 of what
//! it was, as the distributed Stokes step's), where the serial solver uses modified
//! Gram-Schmidt: the iterates differ within the solve's tolerance.

use crate::potential::{
    owned_dot, DistributedPotential, LocalSystem, PhiRuns, SlabComm, SolveInfo,
};
use crate::slab::Slab;
use depsim::dielectric::Complex;
use depsim::electrostatics::ac::{self, AcAssembly, AcElectrode, AcSystem, LossySphere};
use depsim::electrostatics::{scenario_mesh, PotentialOptions, SetupTimes};
use depsim::linalg::gmres::{cycle, Arnoldi, GmresError, Hessenberg};
use depsim::scenario::Scenario;
use std::ops::Range;
use std::time::Instant;

/// Krylov vectors per GMRES cycle (the serial solver's default restart).
const RESTART: usize = 40;

/// One rank's part of the complex potential with the particles.
pub struct DistributedAcPotential {
    /// K' + K'' on the slabs: the halo, the owned runs, the preconditioner C; its slab and
    /// meshes are this potential's.
    pub sum: DistributedPotential,
    sys: AcSystem,
    asm: AcAssembly,
    /// The particles as the matrix has them (device coordinates).
    pub spheres: Vec<LossySphere>,
    /// Real and imaginary part of the potential at the local nodes (ghosts current after a
    /// solve).
    pub phi_re: Vec<f64>,
    /// See `phi_re`.
    pub phi_im: Vec<f64>,
    /// The solver's options.
    pub options: PotentialOptions,
    /// The GMRES iterate, its basis (`RESTART + 1` vectors of both halves), `M^{-1} v`, and
    /// the preconditioner's work vectors, kept between solves.
    x: Vec<f64>,
    basis: Vec<Vec<f64>>,
    z: Vec<f64>,
    scratch: [Vec<f64>; 3],
    hs: Hessenberg,
    /// Seconds of this rank's set-up.
    pub setup_seconds: f64,
}

/// The particles in a slab's local coordinates (shifted by `offset` along its axis).
fn local_spheres(slab: &Slab, offset: f64, spheres: &[LossySphere]) -> Vec<LossySphere> {
    spheres
        .iter()
        .map(|s| {
            let mut s = *s;
            s.center[slab.axis] -= offset;
            s
        })
        .collect()
}

impl DistributedAcPotential {
    /// Set up this rank's part of the complex potential of `sc` with its particles at their
    /// positions there (the liquid's and each particle's complex permittivity at the
    /// scenario's frequency, as `AcElectrostatics::for_scenario`). Collective.
    pub fn for_scenario(
        sc: &Scenario,
        options: PotentialOptions,
        comm: &mut SlabComm,
    ) -> Result<Self, String> {
        let t = Instant::now();
        let (rank, size) = comm.rank_size();
        let f = sc.field.frequency;
        ac::check_frequency(f).map_err(|e| e.to_string())?;
        let eps_c = ac::relative_complex(sc.fluid.permittivity, sc.fluid.conductivity, f);
        ac::check_liquid(eps_c).map_err(|e| e.to_string())?;
        let centres: Vec<[f64; 3]> = sc.particles.iter().map(|p| p.center).collect();
        let spheres = ac::scenario_lossy_spheres(sc, &centres);
        ac::check_spheres(&spheres).map_err(|e| e.to_string())?;
        let electrodes = ac::scenario_ac_electrodes(sc).map_err(|e| e.to_string())?;
        let global = scenario_mesh(sc).map_err(|e| e.to_string())?;
        let slab = Slab::new(global.cells(), size, rank)?;
        let mesh = slab.local_mesh(&global);
        let offset = slab.offset(&global);
        // Each electrode this rank's mesh meets, with its phase.
        let local: Vec<AcElectrode> = electrodes
            .iter()
            .flat_map(|e| {
                slab.local_electrodes(offset, std::slice::from_ref(&e.patch))
                    .into_iter()
                    .map(|patch| AcElectrode {
                        patch,
                        phase_deg: e.phase_deg,
                    })
            })
            .collect();
        let (bx, by) = ac::phasor_dirichlet(&mesh, &local, &|_| Complex::new(f64::NAN, f64::NAN));
        let mut fixed = [bx.count() as f64];
        comm.sum(&mut fixed);
        if fixed[0] == 0.0 {
            return Err("electrodes: no mesh node lies on any electrode".into());
        }
        let moved = local_spheres(&slab, offset, &spheres);
        let mut setup = SetupTimes::default();
        let (asm, sys) = AcAssembly::new(&mesh, eps_c, bx, by, &moved, &options, &mut setup);
        let a = sys.sum();
        let n = mesh.n_p2();
        let local = LocalSystem {
            slab,
            global,
            mesh,
            offset,
            a,
            b: vec![0.0; n],
            bc: asm.bc_x.clone(),
        };
        let sum = DistributedPotential::from_system(local, options.clone(), eps_c.re, comm)?;
        let (phi_re, phi_im) = asm.electrode_potential();
        Ok(DistributedAcPotential {
            sum,
            sys,
            asm,
            spheres,
            phi_re,
            phi_im,
            options,
            x: Vec::new(),
            basis: Vec::new(),
            z: Vec::new(),
            scratch: Default::default(),
            hs: Hessenberg::new(RESTART),
            setup_seconds: t.elapsed().as_secs_f64(),
        })
    }

    /// Move the particles to `spheres` (device coordinates, the same media), as the serial
    /// `AcElectrostatics::set_particles` on the local mesh: the rows of K' and K'' of every
    /// local node of the cells the previous or the new spheres touch gathered again and
    /// re-eliminated, those of K' + K'' in the preconditioner's block and its fine level
    /// updated (its coarse levels and the coarse grid as the set-up's, unless
    /// `rebuild_coarse_on_update`). No local correction: the next warm solve starts from the
    /// last potential. Returns the local rows changed. Collective.
    pub fn set_particles(
        &mut self,
        spheres: &[LossySphere],
        comm: &mut SlabComm,
    ) -> Result<usize, String> {
        ac::check_spheres(spheres).map_err(|e| e.to_string())?;
        let moved = local_spheres(&self.sum.slab, self.sum.offset, spheres);
        let rows = self
            .asm
            .move_particles(&self.sum.mesh, &moved, &self.options, &mut self.sys);
        self.sys.sum_rows(&rows, &mut self.sum.matrix_mut().vals);
        let local = self.sum.rows_changed(&rows);
        // The move itself has no collective: whether it failed anywhere is agreed on first.
        if comm.max(f64::from(u8::from(local.is_err()))) > 0.0 {
            return Err(local
                .err()
                .unwrap_or_else(|| "failed on another rank".into()));
        }
        if self.options.rebuild_coarse_on_update {
            self.sum.rebuild_coarse(comm)?;
        }
        self.spheres = spheres.to_vec();
        Ok(rows.len())
    }

    /// Solve to `options.rtol` relative to the free rows' right-hand side (`warm_rtol` for a
    /// warm start where set), from the current potential where `warm`, else from zero off
    /// the electrodes: the serial solver's stopping rule, on the owned rows of all ranks.
    /// Collective.
    pub fn solve(&mut self, comm: &mut SlabComm, warm: bool) -> Result<SolveInfo, String> {
        let t = Instant::now();
        let n = self.sum.mesh.n_p2();
        if self.basis.len() != RESTART + 1 || self.z.len() != 2 * n {
            self.x = vec![0.0; 2 * n];
            self.basis = vec![vec![0.0; 2 * n]; RESTART + 1];
            self.z = vec![0.0; 2 * n];
            self.scratch = std::array::from_fn(|_| vec![0.0; n]);
        }
        let fixed = &self.sys.fixed;
        let x = &mut self.x;
        for i in 0..n {
            let keep = warm || fixed[i];
            x[i] = if keep { self.phi_re[i] } else { 0.0 };
            x[n + i] = if keep { -self.phi_im[i] } else { 0.0 };
        }
        let runs: Vec<Range<usize>> = self.sum.owned_runs().to_vec();
        let b = &self.sys.b;
        let mut norm = [0.0];
        for r in &runs {
            for i in r.clone().filter(|&i| !fixed[i]) {
                norm[0] += b[i] * b[i] + b[n + i] * b[n + i];
            }
        }
        comm.sum(&mut norm);
        let bnorm = if norm[0] > 0.0 { norm[0].sqrt() } else { 1.0 };
        let rtol = match (warm, self.options.warm_rtol) {
            (true, Some(r)) => r,
            _ => self.options.rtol,
        };
        let tol = rtol * bnorm;
        let max_iter = self.options.max_iter;
        let mut k = Krylov {
            sum: &mut self.sum,
            sys: &self.sys,
            comm,
            runs: &runs,
            n,
            x,
            v: &mut self.basis,
            z: &mut self.z,
            scratch: &mut self.scratch,
        };
        let mut iterations = 0;
        let residual = loop {
            let c = cycle(&mut k, &mut self.hs, tol, max_iter.saturating_sub(iterations))
                .map_err(|e| match e.after(iterations) {
                    GmresError::NotFinite { iteration } => format!(
                        "complex potential solve failed in distributed GMRES: not finite at iteration {iteration}"
                    ),
                    e => format!("complex potential solve failed in distributed GMRES: {e}"),
                })?;
            if c.initial <= tol {
                break c.initial;
            }
            if c.iterations == 0 {
                return Err(format!(
                    "complex potential solve failed in distributed GMRES: no convergence in \
                     {iterations} iterations (relative residual {:.3e}, tolerance {rtol:.1e})",
                    c.initial / bnorm
                ));
            }
            iterations += c.iterations;
        };
        let (xr, xi) = self.x.split_at_mut(n);
        self.sum.exchange(comm, xr);
        self.sum.exchange(comm, xi);
        self.phi_re.copy_from_slice(xr);
        for (p, y) in self.phi_im.iter_mut().zip(xi.iter()) {
            *p = -y;
        }
        Ok(SolveInfo {
            iterations,
            residual: residual / bnorm,
            seconds: t.elapsed().as_secs_f64(),
        })
    }

    /// The real and the imaginary part at the owned nodes in runs of consecutive global
    /// nodes ([`DistributedPotential::owned_runs_of`]): this rank's rows of "phi" and
    /// "phi_im" of a checkpoint.
    pub fn owned_phi_runs(&self) -> [PhiRuns; 2] {
        [&self.phi_re, &self.phi_im].map(|v| self.sum.owned_runs_of(v))
    }
}

/// The distributed GMRES of the block system: the operator, PRESB and the owned inner
/// product over both halves.
struct Krylov<'a> {
    sum: &'a mut DistributedPotential,
    sys: &'a AcSystem,
    comm: &'a mut SlabComm,
    runs: &'a [Range<usize>],
    n: usize,
    x: &'a mut [f64],
    v: &'a mut [Vec<f64>],
    z: &'a mut [f64],
    scratch: &'a mut [Vec<f64>; 3],
}

/// `sum a_i b_i` over the owned entries of both halves (this rank's part).
fn dot2(runs: &[Range<usize>], n: usize, a: &[f64], b: &[f64]) -> f64 {
    let (ar, ai) = a.split_at(n);
    let (br, bi) = b.split_at(n);
    owned_dot(runs, ar, br) + owned_dot(runs, ai, bi)
}

/// Apply `f` to every owned index of both halves (`i` and `n + i` for `i` in `runs`).
fn each_owned(runs: &[Range<usize>], n: usize, mut f: impl FnMut(usize)) {
    for r in runs {
        for i in r.clone() {
            f(i);
            f(n + i);
        }
    }
}

impl Krylov<'_> {
    /// `y = [K', -K''; K'', K'] x` on the owned rows, the ghosts of both halves of `x`
    /// brought up to date first.
    fn product(
        sum: &mut DistributedPotential,
        sys: &AcSystem,
        comm: &mut SlabComm,
        runs: &[Range<usize>],
        x: &mut [f64],
        y: &mut [f64],
    ) {
        let n = sys.kr.nrows;
        let (xr, xi) = x.split_at_mut(n);
        sum.exchange(comm, xr);
        sum.exchange(comm, xi);
        let (yr, yi) = y.split_at_mut(n);
        for r in runs {
            for i in r.clone() {
                (yr[i], yi[i]) = ac::block_row(&sys.kr, &sys.ks, i, xr, xi);
            }
        }
    }

    /// PRESB, `z = M^{-1} r` on the owned rows: h = C (f + g), zi = C (g - K'' h), zr = h - zi.
    /// `r` holds zeros at the ghosts (what C reads of them).
    fn precondition(&mut self, r: &[f64]) {
        let n = self.n;
        let [s, h, t] = &mut *self.scratch;
        let (f, g) = r.split_at(n);
        for run in self.runs {
            for i in run.clone() {
                s[i] = f[i] + g[i];
            }
        }
        self.sum.precondition(self.comm, s, h);
        self.sum.exchange(self.comm, h);
        let ks = &self.sys.ks;
        for run in self.runs {
            for i in run.clone() {
                let (lo, hi) = (ks.row_ptr[i], ks.row_ptr[i + 1]);
                t[i] = ks.col_idx[lo..hi]
                    .iter()
                    .zip(&ks.vals[lo..hi])
                    .map(|(&c, &v)| v * h[c as usize])
                    .sum::<f64>();
                s[i] = g[i] - t[i];
            }
        }
        let (zr, zi) = self.z.split_at_mut(n);
        self.sum.precondition(self.comm, s, zi);
        for run in self.runs {
            for i in run.clone() {
                zr[i] = h[i] - zi[i];
            }
        }
    }
}

impl Arnoldi for Krylov<'_> {
    fn start(&mut self) -> Result<f64, GmresError> {
        let r = &mut self.v[0];
        Self::product(self.sum, self.sys, self.comm, self.runs, self.x, r);
        let b = &self.sys.b;
        each_owned(self.runs, self.n, |i| r[i] = b[i] - r[i]);
        let mut s = [dot2(self.runs, self.n, r, r)];
        self.comm.sum(&mut s);
        let beta = s[0].sqrt();
        if !beta.is_finite() {
            return Err(GmresError::NotFinite { iteration: 0 });
        }
        Ok(beta)
    }

    fn normalize_start(&mut self, beta: f64) {
        let v = &mut self.v[0];
        each_owned(self.runs, self.n, |i| v[i] /= beta);
    }

    fn extend(&mut self, k: usize, h: &mut [f64]) -> Result<f64, GmresError> {
        let vk = std::mem::take(&mut self.v[k]);
        self.precondition(&vk);
        self.v[k] = vk;
        let (basis, rest) = self.v.split_at_mut(k + 1);
        let w = &mut rest[0];
        Self::product(self.sum, self.sys, self.comm, self.runs, self.z, w);
        let (runs, n) = (self.runs, self.n);
        // Classical Gram-Schmidt: the products with the basis and the norm of w in one
        // all-reduction, the new norm in a second; once more where the norm fell below 1e-4
        // of what it was.
        let mut before = f64::INFINITY;
        let mut hn = 0.0;
        for pass in 0..2 {
            let mut c: Vec<f64> = basis
                .iter()
                .map(|vi| dot2(runs, n, w, vi))
                .chain([dot2(runs, n, w, w)])
                .collect();
            self.comm.sum(&mut c);
            let ww = c.pop().expect("the norm");
            if pass == 0 {
                before = ww.sqrt();
            }
            for (vi, (hi, &ci)) in basis.iter().zip(h.iter_mut().zip(&c)) {
                *hi += ci;
                each_owned(runs, n, |j| w[j] -= ci * vi[j]);
            }
            let mut s = [dot2(runs, n, w, w)];
            self.comm.sum(&mut s);
            hn = s[0].sqrt();
            if hn >= 1e-4 * before {
                break;
            }
        }
        if !hn.is_finite() {
            return Err(GmresError::NotFinite { iteration: k + 1 });
        }
        if hn > 0.0 {
            each_owned(runs, n, |j| w[j] /= hn);
        }
        Ok(hn)
    }

    fn correct(&mut self, y: &[f64]) {
        // t = V y in the first basis vector not used by y (zeros at the ghosts), then
        // x += M^{-1} t.
        let (runs, n) = (self.runs, self.n);
        let mut t = std::mem::take(&mut self.v[y.len()]);
        t.fill(0.0);
        for (vi, &yi) in self.v[..y.len()].iter().zip(y) {
            each_owned(runs, n, |j| t[j] += yi * vi[j]);
        }
        self.precondition(&t);
        self.v[y.len()] = t;
        let (x, z) = (&mut *self.x, &*self.z);
        each_owned(runs, n, |j| x[j] += z[j]);
    }
}
