"""Body-fitted NGSolve reference for electric (DEP) forces on dielectric spheres in the DEP cage.

Independent of depsim: the spheres are a separate material in a curved (isoparametric) tetrahedral
mesh that follows their surfaces, the electrode edges are mesh edges with local refinement, and the
force is the liquid's Maxwell stress integrated in the weighted-volume ("eggshell") form.

Problem (lengths in mm, eps0 = 1, so forces come out in units of eps0 V^2):
  box [0,1] x [0,0.5] x [0,1]; div(eps grad phi) = 0, eps = eps_c = 1 in the liquid, eps_p in each
  sphere; phi = +1 on x = 0 and x = 1 for z in [0.25, 0.75] ("plus"), phi = -1 on z = 0 and z = 1
  for x in [0.25, 0.75] ("minus"), full depth in y; every other wall part is insulating (Neumann).
Force on a sphere (centre c, radius a): F = -int_liquid T . grad g dV, T = E E^T - |E|^2 I / 2,
  E = -grad phi, g(r) = 1 at r <= a, 0 at r >= r2, dg/ds = -252 s^2 (1 - s)^6, s = (r - a)/(r2 - a)
  (C2 at the fitted sphere surface, C6 at r2, which cuts through elements); the ball r < r2 stays
  in the liquid, off the walls, the electrode-edge lines and the other spheres. Torque about c:
  -int (x - c) x (T grad g) dV (~0 for a DC dielectric sphere).
Mesh: the box is glued from 9 sub-boxes cut at x, z = 0.25, 0.75, so the electrode edges are mesh
  edges; maxh 0.02 along them, then netgen's hp refinement towards them (4 geometric levels,
  factor 0.2); global maxh 0.1, sphere surface a/3, the stress shell a/2 (tight cases: the C
  shell's thickness), wall gaps refined (see make_mesh); curved elements of order 4.
Solve: H1 order 4 (Dirichlet on the electrodes), static condensation, sparse Cholesky up to
  450k dofs, else CG + BDDC to 1e-10 relative.
Variants per case: A order 4 (the reference); B order 3, same mesh; C order 4, same solution as
  A, second stress radius; D order 4, coarser edge refinement (2 hp levels); D0 order 4, no hp
  levels at all (for information: what an edge left unrefined costs).

Usage: python ngsolve_forces.py [--cases 4,1,2] [--only-a | --variants-only] [--out forces.json]
  (--only-a: A and C; --variants-only: B, D, D0 for cases whose A is in the file)
  Progress goes to stderr, results are merged case by case into the JSON file.
One thread throughout (SetNumThreads(1), no TaskManager).
"""

import argparse
import json
import math
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import ngsolve as ngs
from ngsolve.krylovspace import CGSolver
from ngsolve import (H1, BilinearForm, CoefficientFunction, GridFunction, IfPos, Integrate,
                     Mesh, grad, sqrt, x, y, z, dx)
from netgen.meshing import MeshingParameters, Pnt as MPnt
from netgen.occ import Box, Glue, OCCGeometry, Pnt, Sphere, X, Y, Z

ngs.SetNumThreads(1)

LX, LY, LZ = 1.0, 0.5, 1.0
CUTS = (0.25, 0.75)
# The eight electrode-edge lines, as (x, z) in the xz plane (they run along y).
EDGE_LINES = [(0.0, 0.25), (0.0, 0.75), (1.0, 0.25), (1.0, 0.75),
              (0.25, 0.0), (0.75, 0.0), (0.25, 1.0), (0.75, 1.0)]

# Mesh parameters (mm).
MESH_A = {
    "global_maxh": 0.1,
    "grading": 0.3,
    "sphere_h_fac": 1.0 / 3.0,  # sphere surface maxh = a * sphere_h_fac
    "shell_h_fac": 0.5,         # maxh in the stress shell a < r < r2 (+ margin): a * shell_h_fac
    "edge_maxh": 0.02,          # maxh along the eight electrode-edge lines
    "hp_levels": 4,             # geometric (hp) refinement towards the electrode edges: levels
    "hp_factor": 0.2,           # ... and the ratio of successive layers
}
MESH_D = dict(MESH_A, hp_levels=2)          # variant D: coarser edge refinement
MESH_D0 = dict(MESH_A, hp_levels=0)         # extra: no geometric edge refinement at all
GEOM_ORDER = 4                # curved elements
DIRECT_MAX_DOFS = 450000      # sparse Cholesky up to this many dofs (~4 GiB), else CG + BDDC
TOL = 1e-10                   # CG relative tolerance
TIGHT_GAP = 0.5               # wall gaps under TIGHT_GAP * a get the fine gap mesh

CASES = [
    (1, "a=0.05 eps_p=1.5 (0.35,0.25,0.40): start of fig. 9 path, far from walls",
     [((0.35, 0.25, 0.40), 0.05, 1.5)]),
    (2, "a=0.05 eps_p=1.5 (0.20,0.25,0.15)", [((0.20, 0.25, 0.15), 0.05, 1.5)]),
    (3, "a=0.05 eps_p=1.5 (0.13,0.25,0.20)", [((0.13, 0.25, 0.20), 0.05, 1.5)]),
    (4, "a=0.05 eps_p=1.5 (0.104,0.25,0.206): the hint, (-9.63e-3, 0, 8.50e-3)",
     [((0.104, 0.25, 0.206), 0.05, 1.5)]),
    (5, "a=0.05 eps_p=1.5 (0.09,0.25,0.22)", [((0.09, 0.25, 0.22), 0.05, 1.5)]),
    (6, "a=0.05 eps_p=1.5 (0.065,0.25,0.25): gap 0.3a to x=0, level with the electrode edge",
     [((0.065, 0.25, 0.25), 0.05, 1.5)]),
    (7, "a=0.05 eps_p=1.5 (0.20,0.25,0.065): gap 0.3a to z=0, beside the edge x=0.25",
     [((0.20, 0.25, 0.065), 0.05, 1.5)]),
    (8, "a=0.05 eps_p=1.5 (0.25,0.25,0.10): gap 1a to z=0, above the edge x=0.25",
     [((0.25, 0.25, 0.10), 0.05, 1.5)]),
    (9, "a=0.05 eps_p=1.5 (0.30,0.25,0.20): gap 3a to z=0", [((0.30, 0.25, 0.20), 0.05, 1.5)]),
    (10, "a=0.05 eps_p=0.5 (0.104,0.25,0.206): negative DEP", [((0.104, 0.25, 0.206), 0.05, 0.5)]),
    (11, "a=0.05 eps_p=0.5 (0.20,0.25,0.08): negative DEP, gap 0.6a to z=0",
     [((0.20, 0.25, 0.08), 0.05, 0.5)]),
    (12, "a=0.05 eps_p=1.5 (0.104,0.10,0.206): near x=0 and y=0 (gap 1a to y=0)",
     [((0.104, 0.10, 0.206), 0.05, 1.5)]),
    (13, "a=0.1 eps_p=1.5 (0.25,0.25,0.75): start of fig. 10 path", [((0.25, 0.25, 0.75), 0.1, 1.5)]),
    (14, "a=0.1 eps_p=1.5 (0.13,0.25,0.76): gap 0.3a to x=0 at the edge z=0.75",
     [((0.13, 0.25, 0.76), 0.1, 1.5)]),
    (15, "a=0.1 eps_p=1.5 (0.20,0.25,0.82)", [((0.20, 0.25, 0.82), 0.1, 1.5)]),
    (16, "pair a=0.05 eps_p=1.5 (0.10,0.25,0.20) and (0.10,0.25,0.325): gap 0.5a, 1a to x=0",
     [((0.10, 0.25, 0.20), 0.05, 1.5), ((0.10, 0.25, 0.325), 0.05, 1.5)]),
    (17, "a=0.05 eps_p=1.5 (0.40,0.25,0.30): gap >= 2a everywhere", [((0.40, 0.25, 0.30), 0.05, 1.5)]),
    (18, "pair a=0.05 eps_p=0.025 (polystyrene in water) (0.2028,0.26,0.4609) and "
         "(0.3128,0.26,0.4609): negative DEP, gap 0.2a along the field",
     [((0.2028, 0.26, 0.4609), 0.05, 0.025), ((0.3128, 0.26, 0.4609), 0.05, 0.025)]),
]


def log(*a):
    print(*a, file=sys.stderr, flush=True)


def clearance(spheres, i):
    """Largest r2 for sphere i: distance to walls, electrode-edge lines and other spheres."""
    (cx, cy, cz), a, _ = spheres[i]
    d = min(cx, LX - cx, cy, LY - cy, cz, LZ - cz)
    for ex, ez in EDGE_LINES:
        d = min(d, math.hypot(cx - ex, cz - ez))
    for j, (cj, aj, _) in enumerate(spheres):
        if j != i:
            d = min(d, math.dist((cx, cy, cz), cj) - aj)
    return d


def stress_radii(spheres, i):
    """(r2 for A/B/D, r2 for C): 85 % and 55 % of the way from a to the clearance, the clearance
    capped at 3a (a larger ball only costs mesh); 60 % and 35 % where the clearance is tight
    (d - a under 0.45a: the ball must keep off a wall or an edge line that is close)."""
    a = spheres[i][1]
    d = min(clearance(spheres, i), 3 * a)
    if d - a < 0.45 * a:
        return a + 0.6 * (d - a), a + 0.35 * (d - a)
    return a + 0.85 * (d - a), a + 0.55 * (d - a)


def geometry(spheres, edge_maxh):
    sph = [Sphere(Pnt(*c), a) for c, a, _ in spheres]
    parts = []
    xs = (0.0,) + CUTS + (LX,)
    zs = (0.0,) + CUTS + (LZ,)
    for i in range(3):
        for k in range(3):
            b = Box(Pnt(xs[i], 0, zs[k]), Pnt(xs[i + 1], LY, zs[k + 1]))
            for f in b.faces:
                f.name = "wall"
            mid_z = k == 1
            mid_x = i == 1
            if i == 0:
                b.faces.Min(X).name = "plus" if mid_z else "wall"
            if i == 2:
                b.faces.Max(X).name = "plus" if mid_z else "wall"
            if k == 0:
                b.faces.Min(Z).name = "minus" if mid_x else "wall"
            if k == 2:
                b.faces.Max(Z).name = "minus" if mid_x else "wall"
            b.mat("liquid")
            piece = b
            for s in sph:
                piece = piece - s
            piece.mat("liquid")
            parts.append(piece)
            for n, s in enumerate(sph):
                inter = b * s
                if inter.solids and inter.mass > 1e-14:
                    inter.mat(f"particle{n}")
                    for f in inter.faces:
                        if f.name is None or f.name == "":
                            f.name = f"sphere{n}"
                    parts.append(inter)
    shape = Glue(parts)
    if edge_maxh is not None:
        cnt = 0
        for e in shape.edges:
            p, q = e.bounding_box  # (e.start segfaults on the sphere's degenerate pole edges)
            p, q = tuple(p), tuple(q)
            if abs(p[0] - q[0]) < 1e-6 and abs(p[2] - q[2]) < 1e-6 and abs(p[1] - q[1]) > 1e-6:
                if any(abs(p[0] - ex) < 1e-6 and abs(p[2] - ez) < 1e-6 for ex, ez in EDGE_LINES):
                    e.maxh = edge_maxh
                    cnt += 1
                    e.hpref = 1
        assert cnt >= 8, cnt  # (the explorer lists shared edges once per face)
    return shape


def make_mesh(spheres, P):
    shape = geometry(spheres, P["edge_maxh"])
    for f in shape.faces:
        if f.name is not None and f.name.startswith("sphere"):
            n = int(f.name[6:])
            f.maxh = spheres[n][1] * P["sphere_h_fac"]
    mp = MeshingParameters(maxh=P["global_maxh"], grading=P["grading"])
    for i, ((cx, cy, cz), a, _) in enumerate(spheres):
        r2, r2c = stress_radii(spheres, i)
        hs = a * P["shell_h_fac"]
        if clearance(spheres, i) - a < 0.45 * a:
            # Tight case: the shells are thin; keep the elements no thicker than the C shell.
            hs = min(hs, r2c - a)
        # Shell a < r < r2 (and a little beyond) at most hs: points on a few spherical layers.
        nlay = max(2, int(math.ceil((r2 - a) / hs)) + 1)
        for l in range(nlay + 1):
            r = a + (r2 + 0.5 * hs - a) * l / nlay
            nth = max(4, int(math.ceil(math.pi * r / hs)))
            for it in range(nth + 1):
                th = math.pi * it / nth
                nph = max(1, int(math.ceil(2 * math.pi * r * math.sin(th) / hs)))
                for ip in range(nph):
                    ph = 2 * math.pi * ip / nph
                    px = cx + r * math.sin(th) * math.cos(ph)
                    py = cy + r * math.sin(th) * math.sin(ph)
                    pz = cz + r * math.cos(th)
                    if 0 <= px <= LX and 0 <= py <= LY and 0 <= pz <= LZ:
                        mp.RestrictH(px, py, pz, hs)
        # Gaps to the walls. Under TIGHT_GAP * a: h = gap / 4 (at least 0.002) on a grid of that
        # spacing filling the slab between the wall and the sphere over a disk of radius
        # 0.8a + gap around the closest point. Under 2a: h = min(a * sphere_h_fac,
        # gap / 2 + a / 10) at points on the wall patch, mid-gap and the sphere's closest point.
        c = (cx, cy, cz)
        for axis, (lo, hi) in enumerate(((0, LX), (0, LY), (0, LZ))):
            o = [ax for ax in range(3) if ax != axis]
            for wall in (lo, hi):
                gap = abs(c[axis] - wall) - a
                side = math.copysign(1.0, c[axis] - wall)
                if gap < TIGHT_GAP * a:
                    h = max(gap / 4, 0.002)
                    lat = 0.8 * a + gap
                    nl = int(math.ceil(lat / h))
                    nt = int(math.ceil(gap / h))
                    for u in range(-nl, nl + 1):
                        for v in range(-nl, nl + 1):
                            du, dv = u * h, v * h
                            if du * du + dv * dv > lat * lat:
                                continue
                            for t in range(nt + 2):
                                p = list(c)
                                p[axis] = wall + side * min(t * h, gap + h)
                                p[o[0]] += du
                                p[o[1]] += dv
                                if 0 <= p[0] <= LX and 0 <= p[1] <= LY and 0 <= p[2] <= LZ:
                                    mp.RestrictH(p[0], p[1], p[2], h)
                elif gap < 2 * a:
                    h = max(min(a * P["sphere_h_fac"], 0.5 * gap + 0.1 * a), 0.003)
                    n = 6
                    for u in range(-n, n + 1):
                        for v in range(-n, n + 1):
                            du, dv = 1.2 * a * u / n, 1.2 * a * v / n
                            if du * du + dv * dv > (1.2 * a) ** 2:
                                continue
                            for t in (0.0, 0.5, 1.0):
                                p = list(c)
                                p[axis] = wall + side * t * gap
                                p[o[0]] += du
                                p[o[1]] += dv
                                if 0 <= p[0] <= LX and 0 <= p[1] <= LY and 0 <= p[2] <= LZ:
                                    mp.RestrictH(p[0], p[1], p[2], h)
    ngmesh = OCCGeometry(shape).GenerateMesh(mp)
    mesh = Mesh(ngmesh)
    if P["hp_levels"]:
        mesh.RefineHP(levels=P["hp_levels"], factor=P["hp_factor"])
    mesh.Curve(GEOM_ORDER)
    return mesh


def solve(mesh, spheres, order):
    fes = H1(mesh, order=order, dirichlet="plus|minus")
    u, v = fes.TnT()
    epsd = {"liquid": 1.0}
    for n, (_, _, ep) in enumerate(spheres):
        epsd[f"particle{n}"] = ep
    eps = mesh.MaterialCF(epsd, default=1.0)
    a = BilinearForm(fes, condense=True)
    a += eps * grad(u) * grad(v) * dx
    gfu = GridFunction(fes)
    gfu.Set(mesh.BoundaryCF({"plus": 1.0, "minus": -1.0}, default=0.0),
            definedon=mesh.Boundaries("plus|minus"))
    pre = ngs.Preconditioner(a, "bddc") if fes.ndof > DIRECT_MAX_DOFS else None
    a.Assemble()
    # Static condensation, then sparse Cholesky of the Schur complement (exact; CG + BDDC needs
    # hundreds of iterations on the anisotropic hp layers at the electrode edges).
    r = gfu.vec.CreateVector()
    r.data = -a.mat * gfu.vec
    r.data += a.harmonic_extension_trans * r
    du = gfu.vec.CreateVector()
    if fes.ndof <= DIRECT_MAX_DOFS:
        inv = a.mat.Inverse(fes.FreeDofs(True), inverse="sparsecholesky")
        du.data = inv * r
    else:
        # Too big for the memory budget: CG + BDDC (wire-basket coarse space) to TOL relative.
        inv = CGSolver(a.mat, pre.mat, tol=TOL, maxiter=5000)
        du.data = inv * r
        log(f"    CG + BDDC: {inv.iterations} iterations")
    du.data += a.harmonic_extension * du
    du.data += a.inner_solve * r
    gfu.vec.data += du
    del inv
    return gfu, fes.ndof


def force_torque(mesh, gfu, spheres, i, r2, intorder=6):
    (cx, cy, cz), a, _ = spheres[i]
    E = -grad(gfu)
    rx, ry, rz = x - cx, y - cy, z - cz
    r = sqrt(rx * rx + ry * ry + rz * rz)
    s = (r - a) / (r2 - a)
    # dg/dr = -252 s^2 (1 - s)^6 / (r2 - a) for 0 < s < 1: g is C2 at r = a (the fitted sphere
    # surface, which no liquid element crosses) and C6 at r = r2 (which cuts through elements:
    # the smoother g is there, the less the quadrature sees of the cut).
    dg = IfPos(s, IfPos(1 - s, -252 * s * s * (1 - s) ** 6 / (r2 - a), 0), 0)
    gg = CoefficientFunction((dg * rx / r, dg * ry / r, dg * rz / r))
    E2 = E * E
    Tg = E * (E * gg) - 0.5 * E2 * gg
    tq = CoefficientFunction((ry * Tg[2] - rz * Tg[1], rz * Tg[0] - rx * Tg[2], rx * Tg[1] - ry * Tg[0]))
    both = CoefficientFunction((-Tg, -tq)).Compile()
    order = 2 * (gfu.space.globalorder - 1) + intorder
    vals = Integrate(both, mesh, ngs.VOL, order=order, definedon=mesh.Materials("liquid"))
    F, Tq = list(vals[:3]), list(vals[3:])
    return F, Tq


def rel(fx, fa):
    num = math.sqrt(sum((p - q) ** 2 for p, q in zip(fx, fa)))
    den = math.sqrt(sum(q * q for q in fa))
    return num / den


def forces_on(mesh, gfu, spheres, radii):
    return [force_torque(mesh, gfu, spheres, i, radii[i])[0] for i in range(len(spheres))]


def stage_a(num, note, spheres):
    """Variant A (the reference) and C (same solution, second stress radius)."""
    t0 = time.time()
    log(f"case {num}: {note}")
    mesh = make_mesh(spheres, MESH_A)
    log(f"  mesh A: {mesh.ne} elements, {mesh.nv} vertices, {time.time() - t0:.1f} s")
    ts = time.time()
    gfu, ndof = solve(mesh, spheres, 4)
    log(f"  solve A (order 4): {ndof} dofs, {time.time() - ts:.1f} s")
    FA, TA, FC = [], [], []
    for i in range(len(spheres)):
        r2a, r2c = stress_radii(spheres, i)
        F, T = force_torque(mesh, gfu, spheres, i, r2a)
        F2, _ = force_torque(mesh, gfu, spheres, i, r2c)
        FA.append(F)
        TA.append(T)
        FC.append(F2)
        log(f"  sphere {i}: r2 = {r2a:.4f} F_A = {fmt(F)} T_A = {fmt(T)}; r2 = {r2c:.4f} F_C = {fmt(F2)}")
    out = {"name": f"case {num}", "note": note,
           "spheres": [{"center": list(c), "radius": a, "eps_p": ep} for c, a, ep in spheres],
           "force": FA, "torque": TA, "dofs": ndof,
           "stress_radius": [stress_radii(spheres, i)[0] for i in range(len(spheres))],
           "stress_radius2": [stress_radii(spheres, i)[1] for i in range(len(spheres))],
           "force_radius2": FC,
           "convergence": {"radius2": max(rel(FC[i], FA[i]) for i in range(len(spheres)))},
           "seconds": round(time.time() - t0, 1)}
    log(f"  A+C: {out['seconds']} s, radius2 rel {out['convergence']['radius2']:.2e}")
    return out


def stage_variants(out, spheres, skip_d0=False, save=None):
    """Variants B (order 3, mesh A), D (coarser edge refinement) and D0 (none) for a stage-A result."""
    t0 = time.time()
    FA = out["force"]
    radii = out["stress_radius"]
    conv = out["convergence"]
    n = len(spheres)
    mesh = make_mesh(spheres, MESH_A)
    gfu, ndof3 = solve(mesh, spheres, 3)
    FB = forces_on(mesh, gfu, spheres, radii)
    del gfu, mesh
    conv["order3"] = max(rel(FB[i], FA[i]) for i in range(n))
    out["force_order3"] = FB
    log(f"  B (order 3): {ndof3} dofs, F_B = {fmt(FB[0])}, rel {conv['order3']:.2e}, {time.time() - t0:.1f} s")
    if save:
        save(out)
    todo = [("no_edge_refinement", MESH_D, f"D (hp levels {MESH_D['hp_levels']})")]
    if not skip_d0:
        todo.append(("no_hp_refinement_at_all", MESH_D0, "D0 (no hp levels)"))
    for key, P, label in todo:
        mesh = make_mesh(spheres, P)
        gfu, nd = solve(mesh, spheres, 4)
        FD = forces_on(mesh, gfu, spheres, radii)
        del gfu, mesh
        # D0 is not one of the three required convergence figures: kept apart.
        cv = conv if key == "no_edge_refinement" else out.setdefault("convergence_extra", {})
        cv[key] = max(rel(FD[i], FA[i]) for i in range(n))
        out["force_" + key] = FD
        out["dofs_" + key] = nd
        log(f"  {label}: {nd} dofs, F = {fmt(FD[0])}, rel {cv[key]:.2e}, {time.time() - t0:.1f} s")
        if save:
            save(out)
    out["seconds_variants"] = round(time.time() - t0, 1)
    out["seconds"] = round(out["seconds"] + out["seconds_variants"], 1)
    return out


def fmt(v):
    return "(" + ", ".join(f"{c:+.6e}" for c in v) + ")"


METHOD = ("NGSolve 6.2.2608 (netgen OCC), body-fitted: box glued from sub-boxes cut at x, z = 0.25, "
          "0.75 so the electrode edges are mesh edges (maxh 0.02 mm along them, then netgen hp "
          "refinement towards them: 4 geometric levels, factor 0.2); spheres a separate material; "
          "global maxh 0.1, sphere surface a/3, stress shell a/2 (cases with clearance - a < 0.45a: "
          "wall gap gap/4, shell r2' - a); curved elements of order 4; H1 order 4, static "
          "condensation + sparse Cholesky (<= 450k dofs) or CG + BDDC to 1e-10; force = "
          "-int_liquid T . grad g dV, T = E E^T - |E|^2 I/2 (eps0 = eps_c = 1), g radial, 1 at "
          "r = a, 0 for r >= r2, dg/ds = -252 s^2 (1-s)^6, s = (r-a)/(r2-a); torque about the "
          "centre the same way. convergence: order3 = order 3 on the same mesh; radius2 = same "
          "solution, second r2; no_edge_refinement = order 4 with 2 instead of 4 hp levels "
          "(coarser edge refinement); convergence_extra.no_hp_refinement_at_all = 0 hp levels "
          "(where computed); each |F_X - F_A| / |F_A|, the larger over the spheres of a case")


def load(path):
    if os.path.exists(path):
        with open(path) as fh:
            return json.load(fh)
    return {"units": "eps0 V^2 (V = 1 V, eps_c = 1, lengths in mm)", "method": METHOD, "cases": []}


def store(path, data, res):
    data["method"] = METHOD
    cases = [c for c in data["cases"] if c["name"] != res["name"]]
    cases.append(res)
    cases.sort(key=lambda c: int(c["name"].split()[1]))
    data["cases"] = cases
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(data, fh, indent=1)
    os.replace(tmp, path)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", default="", help="comma-separated case numbers (default: all)")
    ap.add_argument("--only-a", action="store_true", help="variants A and C only")
    ap.add_argument("--variants-only", action="store_true",
                    help="B, D (and D0) for cases whose A is already in the JSON file")
    ap.add_argument("--skip-d0", action="store_true", help="leave out the extra variant D0")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)),
                                                  "forces.json"))
    args = ap.parse_args()
    want = [int(c) for c in args.cases.split(",") if c] or [c[0] for c in CASES]
    bynum = {c[0]: c for c in CASES}
    t0 = time.time()
    for num in want:
        _, note, spheres = bynum[num]
        if args.variants_only:
            res = next((c for c in load(args.out)["cases"] if c["name"] == f"case {num}"), None)
            if res is None:
                log(f"case {num}: no A result in {args.out}, skipped")
                continue
            log(f"case {num}: variants")
        else:
            res = stage_a(num, note, spheres)
            store(args.out, load(args.out), res)
        if not args.only_a:
            res = stage_variants(res, spheres, args.skip_d0,
                                 lambda r: store(args.out, load(args.out), r))
            store(args.out, load(args.out), res)
        log(f"  [{time.time() - t0:.0f} s so far]")


if __name__ == "__main__":
    main()
