"""DOLFINx/PETSc side of the peer comparison (issue 6): the same two sub-problems as depsim and
bench/peers/ngsolve_peer.py on the same structured mesh (nx x ny x nz hexahedra of the
1 x 0.5 x 1 mm box, six tetrahedra each: the same P2 node count), timed here; run under MPI
(`mpirun -n THREADS`: DOLFINx parallelises by processes), bench/peers/run.sh runs it beside
depsim. DOLFINx 0.5.2 and PETSc 3.18 from Debian (python3-dolfinx: there is no PyPI wheel).

(A) the P2 potential of the DEP cage (scenarios/cage.toml: +518 V on the x walls, -518 V on the
    z walls, z resp. x in [0.25, 0.75] mm, full depth) with one particle (a = 0.05 mm,
    eps_p = 1.5 at (0.35, 0.25, 0.40) mm, eps_c = 1, the permittivity a conditional at the
    quadrature points of degree 4, as NGSolve's bonus_intorder = 2): CG preconditioned by
    hypre BoomerAMG (its defaults, and the settings hypre recommends for 3D) and, separately,
    PETSc's GAMG, to relative residual 1e-8 (unpreconditioned norm, free rows: the Dirichlet
    rows' right-hand side is zero and the solution a correction to the Dirichlet values),
    everything after the mesh timed (spaces, forms, assembly, preconditioner, solve).
(B) one generalised Stokes solve alpha u - nu Laplace u + grad p = f, Taylor-Hood P2-P1, no-slip
    walls, alpha h^2 / nu = 10 (h = Lx/nx), the load of depsim's stokes::bench_force; as the
    issue describes its DOLFINx run: MINRES, Jacobi on the velocity block, the pressure block
    nu M_p^-1 + alpha L_p^-1 (Jacobi on the P1 mass matrix, BoomerAMG on the P1 Laplacian plus
    1e-6 / Lx^2 of the mass, as the NGSolve script), relative preconditioned residual 1e-8,
    cold (zero initial guess), set-up included; the velocity as one vector field and as three
    scalar fields (the faster: one scalar matrix for the three blocks).
Every variant is reported; bench/peers/run.sh compares depsim with the fastest.

The forms are compiled by FFCx just in time at their first use and cached (~/.cache/fenics);
bench/peers/run.sh takes the fastest of several runs, so the compile is not in the time.

Usage: mpirun -n THREADS python3 dolfinx_peer.py NX NY NZ  -> one JSON line on standard output.
"""

import json
import sys
import time

import numpy as np
import ufl
from mpi4py import MPI
from petsc4py import PETSc

import dolfinx
import dolfinx.fem.petsc
from dolfinx import fem, geometry, mesh

LX, LY, LZ = 1e-3, 0.5e-3, 1e-3
COMM = MPI.COMM_WORLD

# The potential's preconditioners: PETSc's defaults, and BoomerAMG with the settings hypre's
# documentation recommends for 3D problems (HMIS coarsening, extended+i interpolation, strong
# threshold 0.5, at most 4 interpolation entries a row, aggressive coarsening on the first level).
PC_OPTIONS = {
    "hypre": {},
    "hypre-3d": {"pc_hypre_boomeramg_coarsen_type": "HMIS",
                 "pc_hypre_boomeramg_interp_type": "ext+i",
                 "pc_hypre_boomeramg_strong_threshold": 0.5,
                 "pc_hypre_boomeramg_P_max": 4,
                 "pc_hypre_boomeramg_agg_nl": 1},
    "gamg": {},
}


def box_mesh(nx, ny, nz):
    return mesh.create_box(COMM, [np.array([0.0, 0.0, 0.0]), np.array([LX, LY, LZ])],
                           [nx, ny, nz], mesh.CellType.tetrahedron)


def probe(uh, msh, point):
    """uh at `point` (on whichever process owns it), broadcast to all."""
    pts = np.array([point])
    tree = geometry.BoundingBoxTree(msh, msh.topology.dim)
    cand = geometry.compute_collisions(tree, pts)
    cells = geometry.compute_colliding_cells(msh, cand, pts)
    vals = []
    if len(cells.links(0)) > 0:
        vals.append(float(uh.eval(pts, [cells.links(0)[0]])[0]))
    allv = [v for part in COMM.allgather(vals) for v in part]
    return allv[0] if allv else float("nan")


def potential(nx, ny, nz, pc_type):
    msh = box_mesh(nx, ny, nz)
    COMM.Barrier()
    t0 = time.perf_counter()
    V = fem.FunctionSpace(msh, ("Lagrange", 2))
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    xq = ufl.SpatialCoordinate(msh)
    c, a = (0.35e-3, 0.25e-3, 0.40e-3), 0.05e-3
    r2 = (xq[0] - c[0]) ** 2 + (xq[1] - c[1]) ** 2 + (xq[2] - c[2]) ** 2
    eps = ufl.conditional(ufl.lt(r2, a * a), 1.5, 1.0)
    dxq = ufl.dx(metadata={"quadrature_degree": 4})
    a_form = fem.form(eps * ufl.inner(ufl.grad(u), ufl.grad(v)) * dxq)
    L_form = fem.form(ufl.inner(fem.Constant(msh, PETSc.ScalarType(0.0)), v) * ufl.dx)
    tol = 1e-12 * LX

    def plus(x):
        return ((np.abs(x[0]) < tol) | (np.abs(x[0] - LX) < tol)) & \
            (x[2] >= 0.25e-3 - tol) & (x[2] <= 0.75e-3 + tol)

    def minus(x):
        return ((np.abs(x[2]) < tol) | (np.abs(x[2] - LZ) < tol)) & \
            (x[0] >= 0.25e-3 - tol) & (x[0] <= 0.75e-3 + tol)

    bcs = [fem.dirichletbc(PETSc.ScalarType(518.0), fem.locate_dofs_geometrical(V, plus), V),
           fem.dirichletbc(PETSc.ScalarType(-518.0), fem.locate_dofs_geometrical(V, minus), V)]
    A = fem.petsc.assemble_matrix(a_form, bcs=bcs)
    A.assemble()
    b = fem.petsc.assemble_vector(L_form)
    fem.petsc.apply_lifting(b, [a_form], bcs=[bcs])
    b.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
    fem.petsc.set_bc(b, bcs, scale=0.0)
    # The reduced system: Dirichlet rows of A are identity rows, their right-hand side zero
    # (scale 0 above), so
    # the residual (and rtol) counts the free rows only, as depsim's and NGSolve's; the
    # solution is the correction to g, the Dirichlet values.
    g = fem.Function(V)
    fem.petsc.set_bc(g.vector, bcs)
    ksp = PETSc.KSP().create(COMM)
    ksp.setOperators(A)
    ksp.setType("cg")
    ksp.setNormType(PETSc.KSP.NormType.UNPRECONDITIONED)
    ksp.setTolerances(rtol=1e-8, atol=0.0, max_it=1000)
    pc = ksp.getPC()
    opts = PETSc.Options()
    for key, value in PC_OPTIONS[pc_type].items():
        opts[key] = value
    pc.setType(pc_type.split("-")[0])
    if pc_type.startswith("hypre"):
        pc.setHYPREType("boomeramg")
    pc.setFromOptions()
    for key in PC_OPTIONS[pc_type]:
        opts.delValue(key)
    uh = fem.Function(V)
    ksp.setUp()
    t1 = time.perf_counter()
    ksp.solve(b, uh.vector)
    uh.vector.axpy(1.0, g.vector)
    uh.x.scatter_forward()
    COMM.Barrier()
    t2 = time.perf_counter()
    reason = ksp.getConvergedReason()
    return {"dofs": V.dofmap.index_map.size_global, "preconditioner": pc_type,
            "iterations": ksp.getIterationNumber(), "converged_reason": reason,
            "setup_s": t1 - t0, "solve_s": t2 - t1, "total_s": t2 - t0,
            "phi_at_0.2_0.25_0.7_mm": probe(uh, msh, (0.2e-3, 0.25e-3, 0.7e-3))}


class PressurePC:
    """z = nu M_p^-1 r (Jacobi) + alpha L_p^-1 r (one BoomerAMG V-cycle)."""

    def __init__(self, mp, lp, nu, alpha):
        self.dinv = mp.getDiagonal()
        self.dinv.reciprocal()
        self.dinv.scale(nu)
        self.amg = PETSc.PC().create(COMM)
        self.amg.setOperators(lp)
        self.amg.setType("hypre")
        self.amg.setHYPREType("boomeramg")
        self.amg.setUp()
        self.alpha = alpha
        self.work = lp.createVecLeft()

    def apply(self, pc, x, y):
        self.amg.apply(x, self.work)
        y.pointwiseMult(self.dinv, x)
        y.axpy(self.alpha, self.work)


def stokes_start(nx, ny, nz):
    """(B)'s mesh, h, nu and alpha (alpha h^2 / nu = 10), and the start of its clock."""
    msh = box_mesh(nx, ny, nz)
    h = LX / nx
    nu = 1e-3
    alpha = 10.0 * nu / (h * h)
    COMM.Barrier()
    return msh, h, nu, alpha, time.perf_counter()


def stokes(nx, ny, nz):
    """(B) with the velocity as one vector P2 field (3 x 3 blocks per node pair)."""
    msh, h, nu, alpha, t0 = stokes_start(nx, ny, nz)
    cell = msh.ufl_cell()
    V = fem.FunctionSpace(msh, ufl.VectorElement("Lagrange", cell, 2))
    Q = fem.FunctionSpace(msh, ufl.FiniteElement("Lagrange", cell, 1))
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    p, q = ufl.TrialFunction(Q), ufl.TestFunction(Q)
    dx = ufl.dx
    a00 = alpha * ufl.inner(u, v) * dx + nu * ufl.inner(ufl.grad(u), ufl.grad(v)) * dx
    a = fem.form([[a00, -ufl.inner(p, ufl.div(v)) * dx],
                  [-ufl.inner(ufl.div(u), q) * dx, None]])
    xq = ufl.SpatialCoordinate(msh)
    ax, by, cz = ufl.pi * xq[0] / LX, ufl.pi * xq[1] / LY, ufl.pi * xq[2] / LZ
    f = 1e3 * ufl.as_vector((ufl.sin(ax) * ufl.cos(by) * ufl.sin(cz),
                             ufl.cos(2 * ax) * ufl.sin(cz),
                             ufl.cos(ax + 0.5 * by) * ufl.cos(2 * cz)))
    # The load at quadrature degree 4 (FFCx would pick 8 for the sines).
    dx4 = ufl.dx(metadata={"quadrature_degree": 4})
    L = fem.form([ufl.inner(f, v) * dx4,
                  ufl.inner(fem.Constant(msh, PETSc.ScalarType(0.0)), q) * dx])
    mp_form = fem.form(ufl.inner(p, q) * dx)
    lp_form = fem.form(ufl.inner(ufl.grad(p), ufl.grad(q)) * dx
                       + 1e-6 / (LX * LX) * ufl.inner(p, q) * dx)
    msh.topology.create_connectivity(msh.topology.dim - 1, msh.topology.dim)
    facets = mesh.locate_entities_boundary(msh, msh.topology.dim - 1,
                                           lambda x: np.full(x.shape[1], True))
    bc = fem.dirichletbc(np.zeros(3, dtype=PETSc.ScalarType),
                         fem.locate_dofs_topological(V, msh.topology.dim - 1, facets), V)
    bcs = [bc]
    A = fem.petsc.assemble_matrix_nest(a, bcs=bcs)
    A.assemble()
    Mp = fem.petsc.assemble_matrix(mp_form)
    Mp.assemble()
    # The preconditioner's matrix shares A's velocity block (not assembled twice).
    P = PETSc.Mat().createNest([[A.getNestSubMatrix(0, 0), None], [None, Mp]], comm=COMM)
    P.assemble()
    Lp = fem.petsc.assemble_matrix(lp_form)
    Lp.assemble()
    b = fem.petsc.assemble_vector_nest(L)
    fem.petsc.apply_lifting_nest(b, a, bcs=bcs)
    for sub in b.getNestSubVecs():
        sub.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
    fem.petsc.set_bc_nest(b, fem.bcs_by_block(fem.extract_function_spaces(L), bcs))
    uh, ph = fem.Function(V), fem.Function(Q)
    x = PETSc.Vec().createNest([uh.vector, ph.vector])
    iss = P.getNestISs()[0]
    return minres_solve(A, P, b, x, [("u", iss[0])], ("p", iss[1]),
                        PressurePC(Mp, Lp, nu, alpha), t0, V, Q, alpha * h * h / nu)


def stokes_scalar(nx, ny, nz):
    """(B) with the velocity as three scalar P2 fields (as the issue's DOLFINx run: "Jacobi on
    the three scalar velocity blocks"): one scalar matrix alpha M + nu K stored once and used
    for all three diagonal blocks of a 4 x 4 MatNest, B_i and B_i^T per component. The vector
    form of `stokes` stores the 3 x 3 coupling of every node pair (zeros included) and moves
    about three times the bytes per product."""
    msh, h, nu, alpha, t0 = stokes_start(nx, ny, nz)
    V = fem.FunctionSpace(msh, ("Lagrange", 2))
    Q = fem.FunctionSpace(msh, ("Lagrange", 1))
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    p, q = ufl.TrialFunction(Q), ufl.TestFunction(Q)
    dx = ufl.dx
    a_form = fem.form(alpha * u * v * dx + nu * ufl.inner(ufl.grad(u), ufl.grad(v)) * dx)
    b_forms = [fem.form(-u.dx(i) * q * dx) for i in range(3)]
    bt_forms = [fem.form(-p * v.dx(i) * dx) for i in range(3)]
    xq = ufl.SpatialCoordinate(msh)
    ax, by, cz = ufl.pi * xq[0] / LX, ufl.pi * xq[1] / LY, ufl.pi * xq[2] / LZ
    f = [1e3 * ufl.sin(ax) * ufl.cos(by) * ufl.sin(cz), 1e3 * ufl.cos(2 * ax) * ufl.sin(cz),
         1e3 * ufl.cos(ax + 0.5 * by) * ufl.cos(2 * cz)]
    dx4 = ufl.dx(metadata={"quadrature_degree": 4})
    l_forms = [fem.form(fi * v * dx4) for fi in f]
    mp_form = fem.form(p * q * dx)
    lp_form = fem.form(ufl.inner(ufl.grad(p), ufl.grad(q)) * dx + 1e-6 / (LX * LX) * p * q * dx)
    msh.topology.create_connectivity(msh.topology.dim - 1, msh.topology.dim)
    facets = mesh.locate_entities_boundary(msh, msh.topology.dim - 1,
                                           lambda x: np.full(x.shape[1], True))
    bcs = [fem.dirichletbc(PETSc.ScalarType(0.0),
                           fem.locate_dofs_topological(V, msh.topology.dim - 1, facets), V)]

    def assembled(form, with_bcs=True):
        m = fem.petsc.assemble_matrix(form, bcs=bcs if with_bcs else [])
        m.assemble()
        return m

    A = assembled(a_form)
    B = [assembled(fm) for fm in b_forms]
    BT = [assembled(fm) for fm in bt_forms]
    Mp = assembled(mp_form, False)
    Lp = assembled(lp_form, False)
    K = PETSc.Mat().createNest([[A, None, None, BT[0]], [None, A, None, BT[1]],
                                [None, None, A, BT[2]], [B[0], B[1], B[2], None]], comm=COMM)
    K.assemble()
    P = PETSc.Mat().createNest([[A, None, None, None], [None, A, None, None],
                                [None, None, A, None], [None, None, None, Mp]], comm=COMM)
    P.assemble()
    uh = [fem.Function(V) for _ in range(3)]
    ph = fem.Function(Q)
    rhs = []
    for lf in l_forms:
        bi = fem.petsc.assemble_vector(lf)
        bi.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
        fem.petsc.set_bc(bi, bcs)
        rhs.append(bi)
    bp = ph.vector.duplicate()
    bp.set(0.0)
    b = PETSc.Vec().createNest(rhs + [bp], comm=COMM)
    x = PETSc.Vec().createNest([w.vector for w in uh] + [ph.vector], comm=COMM)
    iss = P.getNestISs()[0]
    return minres_solve(K, P, b, x, [(f"u{c}", iss[c]) for c in range(3)], ("p", iss[3]),
                        PressurePC(Mp, Lp, nu, alpha), t0, V, Q, alpha * h * h / nu)


def minres_solve(K, P, b, x, velocity_splits, pressure_split, pressure_pc, t0, V, Q, ratio):
    """MINRES on K x = b, additive fieldsplit: Jacobi on each velocity split, `pressure_pc` on
    the pressure; the JSON row of (B), timed from t0 (set-up) and around the solve."""
    ksp = PETSc.KSP().create(COMM)
    ksp.setOperators(K, P)
    ksp.setType("minres")
    ksp.setTolerances(rtol=1e-8, atol=0.0, max_it=5000)
    pc = ksp.getPC()
    pc.setType("fieldsplit")
    pc.setFieldSplitType(PETSc.PC.CompositeType.ADDITIVE)
    pc.setFieldSplitIS(*velocity_splits, pressure_split)
    subs = pc.getFieldSplitSubKSP()
    for sub in subs[:-1]:
        sub.setType("preonly")
        sub.getPC().setType("jacobi")
    subs[-1].setType("preonly")
    subs[-1].getPC().setType("python")
    subs[-1].getPC().setPythonContext(pressure_pc)
    t1 = time.perf_counter()
    ksp.solve(b, x)
    COMM.Barrier()
    t2 = time.perf_counter()
    ndofs = V.dofmap.index_map.size_global * 3 + Q.dofmap.index_map.size_global
    return {"dofs": ndofs, "alpha_h2_over_nu": ratio,
            "iterations": ksp.getIterationNumber(), "converged_reason": ksp.getConvergedReason(),
            "setup_s": t1 - t0, "solve_s": t2 - t1, "total_s": t2 - t0}


def main():
    nx, ny, nz = (int(a) for a in sys.argv[1:4])
    pa = {pc: potential(nx, ny, nz, pc) for pc in PC_OPTIONS}
    st = {"vector": stokes(nx, ny, nz), "scalar": stokes_scalar(nx, ny, nz)}
    if COMM.rank == 0:
        print(json.dumps({"cells": [nx, ny, nz], "processes": COMM.size,
                          "dolfinx": dolfinx.__version__,
                          "petsc": ".".join(str(v) for v in PETSc.Sys.getVersion()),
                          "potential": pa, "stokes": st}))


if __name__ == "__main__":
    main()
