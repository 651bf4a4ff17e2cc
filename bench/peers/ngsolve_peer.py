"""NGSolve side of the peer comparison (issue 6): the same two sub-problems as depsim on the
same structured mesh (nx x ny x nz hexahedra of the 1 x 0.5 x 1 mm box, six tetrahedra each,
so the same P2 node count), timed here; bench/peers/run.sh runs depsim beside it.

(A) the P2 potential of the DEP cage (scenarios/cage.toml: +518 V on the x walls, -518 V on the
    z walls, z resp. x in [0.25, 0.75] mm, full depth) with one particle (a = 0.05 mm,
    eps_p = 1.5 at (0.35, 0.25, 0.40) mm, eps_c = 1): CG + h1amg to relative residual 1e-8,
    everything after the mesh timed (space, forms, preconditioner, assembly, solve).
(B) one generalised Stokes solve alpha u - nu Laplace u + grad p = f, Taylor-Hood P2-P1, no-slip
    walls, alpha h^2 / nu = 10 (h = Lx/nx), the load of depsim's stokes::bench_force: MINRES with
    Jacobi on the velocity block and nu M_p^-1 + alpha L_p^-1 (h1amg for L_p, Jacobi for M_p)
    for the pressure, to relative residual 1e-8, cold (zero initial guess), set-up included.

Usage: python ngsolve_peer.py NX NY NZ THREADS  -> one JSON line on standard output.
"""

import json
import sys
import time

from netgen.meshing import FaceDescriptor
from ngsolve import (H1, BilinearForm, BlockMatrix, BlockVector, CoefficientFunction,
                     GridFunction, IfPos, InnerProduct, LinearForm, Mesh, Preconditioner,
                     SetNumThreads, TaskManager, VectorH1, cos, div, dx, grad, sin, x, y, z)
from ngsolve import solvers
from ngsolve.krylovspace import CGSolver, MinResSolver
from ngsolve.meshes import MakeStructured3DMesh
import math

LX, LY, LZ = 1e-3, 0.5e-3, 1e-3


def box_mesh(nx, ny, nz):
    return MakeStructured3DMesh(hexes=False, nx=nx, ny=ny, nz=nz,
                                mapping=lambda a, b, c: (a * LX, b * LY, c * LZ))


def cage_mesh(nx, ny, nz):
    """The box with its electrode patches as boundary regions "plus" and "minus"."""
    mesh = box_mesh(nx, ny, nz)
    ng = mesh.ngmesh
    plus = ng.Add(FaceDescriptor(surfnr=7, domin=1, bc=7))
    minus = ng.Add(FaceDescriptor(surfnr=8, domin=1, bc=8))
    ng.SetBCName(plus - 1, "plus")
    ng.SetBCName(minus - 1, "minus")
    tol = 1e-12
    for el in ng.Elements2D():
        pts = [ng[v].p for v in el.vertices]
        xs = [p[0] for p in pts]
        zs = [p[2] for p in pts]
        on_x = all(abs(v) < tol for v in xs) or all(abs(v - LX) < tol for v in xs)
        on_z = all(abs(v) < tol for v in zs) or all(abs(v - LZ) < tol for v in zs)
        if on_x and all(0.25e-3 - tol <= v <= 0.75e-3 + tol for v in zs):
            el.index = plus
        elif on_z and all(0.25e-3 - tol <= v <= 0.75e-3 + tol for v in xs):
            el.index = minus
    return Mesh(ng)


def potential(nx, ny, nz):
    mesh = cage_mesh(nx, ny, nz)
    t0 = time.perf_counter()
    fes = H1(mesh, order=2, dirichlet="plus|minus")
    u, v = fes.TnT()
    c, a = (0.35e-3, 0.25e-3, 0.40e-3), 0.05e-3
    r2 = (x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2
    eps = IfPos(r2 - a * a, 1.0, 1.5)
    form = BilinearForm(eps * grad(u) * grad(v) * dx(bonus_intorder=2))
    pre = Preconditioner(form, "h1amg")
    form.Assemble()
    gfu = GridFunction(fes)
    gfu.Set(CoefficientFunction(518.0), definedon=mesh.Boundaries("plus"))
    g2 = GridFunction(fes)
    g2.Set(CoefficientFunction(-518.0), definedon=mesh.Boundaries("minus"))
    gfu.vec.data += g2.vec
    rhs = gfu.vec.CreateVector()
    rhs.data = -form.mat * gfu.vec
    # Free rows only (the preconditioner projects on the free dofs).
    du = gfu.vec.CreateVector()
    t1 = time.perf_counter()
    inv = CGSolver(mat=form.mat, pre=pre.mat, tol=1e-8, maxiter=500)
    du.data = inv * rhs
    t2 = time.perf_counter()
    gfu.vec.data += du
    probe = gfu(mesh(0.2e-3, 0.25e-3, 0.7e-3))
    return {"dofs": fes.ndof, "iterations": inv.iterations, "setup_s": t1 - t0,
            "solve_s": t2 - t1, "total_s": t2 - t0, "phi_at_0.2_0.25_0.7_mm": probe}


def stokes(nx, ny, nz):
    mesh = box_mesh(nx, ny, nz)
    h = LX / nx
    nu = 1e-3
    alpha = 10.0 * nu / (h * h)
    t0 = time.perf_counter()
    V = VectorH1(mesh, order=2, dirichlet="back|left|front|right|bottom|top")
    Q = H1(mesh, order=1)
    u, v = V.TnT()
    p, q = Q.TnT()
    A = BilinearForm(alpha * InnerProduct(u, v) * dx + nu * InnerProduct(grad(u), grad(v)) * dx)
    B = BilinearForm(trialspace=V, testspace=Q)
    B += -div(u) * q * dx
    Mp = BilinearForm(p * q * dx)
    Lp = BilinearForm(grad(p) * grad(q) * dx + 1e-6 / (LX * LX) * p * q * dx)
    preL = Preconditioner(Lp, "h1amg")
    for f in (A, B, Mp, Lp):
        f.Assemble()
    a_, b_, c_ = math.pi * x / LX, math.pi * y / LY, math.pi * z / LZ
    force = 1e3 * CoefficientFunction((sin(a_) * cos(b_) * sin(c_), cos(2 * a_) * sin(c_),
                                       cos(a_ + 0.5 * b_) * cos(2 * c_)))
    F = LinearForm(InnerProduct(force, v) * dx).Assemble()
    G = LinearForm(Q)
    G.Assemble()
    K = BlockMatrix([[A.mat, B.mat.T], [B.mat, None]])
    preA = A.mat.CreateSmoother(V.FreeDofs())
    preS = nu * Mp.mat.CreateSmoother() + alpha * preL.mat
    P = BlockMatrix([[preA, None], [None, preS]])
    rhs = BlockVector([F.vec, G.vec])
    sol = BlockVector([GridFunction(V).vec, GridFunction(Q).vec])
    t1 = time.perf_counter()
    inv = MinResSolver(mat=K, pre=P, tol=1e-8, maxiter=3000)
    sol.data = inv * rhs
    t2 = time.perf_counter()
    return {"dofs": V.ndof + Q.ndof, "alpha_h2_over_nu": alpha * h * h / nu,
            "iterations": inv.iterations,
            "setup_s": t1 - t0, "solve_s": t2 - t1, "total_s": t2 - t0}


def main():
    nx, ny, nz, threads = (int(a) for a in sys.argv[1:5])
    SetNumThreads(threads)
    with TaskManager():
        pa = potential(nx, ny, nz)
        st = stokes(nx, ny, nz)
    print(json.dumps({"cells": [nx, ny, nz], "threads": threads, "potential": pa, "stokes": st}))


if __name__ == "__main__":
    main()
