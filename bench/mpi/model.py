#!/usr/bin/env python3
"""The model of docs/SCALING.md: the time of one distributed potential solve on P ranks (and,
at the end, of one particle-free flow step of `depsim run`).

    T(P) = N_it(P) * (t_compute + t_halo + t_reduce + t_coarse)

t_compute: the owned rows' bytes of one iteration over the rank's memory bandwidth. One
iteration of the two-level CG is 3 products with A (12 bytes per stored entry, 27.7 entries a
row, + 16 bytes a row: 349 bytes a row, docs/BENCHMARKS.md "Hardware limits"), one V-cycle of
the rank's block (R_VC products' worth, measured: the V-cycle's seconds over a product's on one
rank), two coarse restrictions and interpolations (R_C products' worth each) and about 20
vector sweeps of 8 bytes (CG's updates and dots, the preconditioner's
combinations): (3 + 2 R_C + R_VC) * 349 + 160 bytes a node (one rank: (1 + R_VC) * 349 + 160).
t_halo: 3 exchanges an iteration, each two shifts in turn (2 planes up, 1 down): 2 alpha +
3 * plane * 8 / beta.
t_reduce: 2 all-reductions of 1-2 numbers and 2 of the coarse vector (n_c numbers), each
2 log2(P) (alpha + bytes / beta) (recursive doubling).
t_coarse: two coarse solves an iteration: up to DENSE_MAX vertices on every rank, a dense
triangular pair, 4 n_c^2 flops at 1 GFLOP/s (a memory-bound triangular solve); above, rank 0's
sparse factor, modelled as 50 n_c log2 n_c flops each way at 1 GFLOP/s, its solution
broadcast (one more reduction-sized message of the coarse vector).

Usage: bench/mpi/model.py   (prints the check against this machine and the predictions).
"""
import math

ROW_BYTES = 349.0  # one product with A, per row
R_C = 0.6  # one coarse restriction + interpolation, in products (measured: 0.4-0.8)
VEC_BYTES = 160.0  # vector sweeps of one iteration, per node
DENSE_MAX = 1000  # the most coarse vertices factored dense (depsim_mpi COARSE_MAX_VERTICES)


def step_bytes_per_node(r_vc, products):
    return (products + r_vc) * ROW_BYTES + VEC_BYTES


def solve_time(n_nodes, plane, ranks, iterations, bw_rank, alpha, beta, n_coarse, r_vc,
               coarse_flops=1e9):
    owned = n_nodes / ranks
    # One rank: the serial preconditioner, one product an iteration; more: three, and two
    # coarse restrictions and interpolations of R_C products' worth each (measured).
    products = 1.0 if ranks == 1 else 3.0 + 2 * R_C
    t_compute = owned * step_bytes_per_node(r_vc, products) / bw_rank
    t_halo = 3 * (2 * alpha + 3 * plane * 8 / beta) if ranks > 1 else 0.0
    lg = math.ceil(math.log2(ranks)) if ranks > 1 else 0
    t_reduce = 2 * 2 * lg * (alpha + 16 / beta) + 2 * 2 * lg * (alpha + 8 * n_coarse / beta)
    if ranks == 1:
        t_coarse = 0.0
    elif n_coarse <= DENSE_MAX:
        t_coarse = 2 * 4 * n_coarse**2 / coarse_flops
    else:
        t_coarse = 2 * 2 * 50 * n_coarse * math.log2(n_coarse) / coarse_flops
        t_reduce += 2 * lg * (alpha + 8 * n_coarse / beta)
    per_it = t_compute + t_halo + t_reduce + t_coarse
    return iterations * per_it, dict(compute=t_compute, halo=t_halo, reduce=t_reduce,
                                     coarse=t_coarse, per_iteration=per_it)


def show(label, total, parts, unit="solve"):
    print(f"{label}: {total:.3f} s per {unit}; per iteration "
          + ", ".join(f"{k} {1e3 * v:.3f} ms" for k, v in parts.items()))


if __name__ == "__main__":
    # The measured inputs (docs/SCALING.md): the V-cycle is R_VC products on one rank.
    R_VC = 5.4
    # This machine: 64x32x64 cage, 1,081,665 nodes, plane 129 x 65; one rank alone at the
    # product's measured 16.6 GB/s; two ranks each at half the two-thread triad.
    n, plane = 1_081_665, 129 * 65
    # The coarse grid of every 2nd line (18,513 vertices; measured 10 / 13 / 13 iterations),
    # and of every 8th (405, dense; 21 / 24 / 26).
    for n_c, runs in [(33 * 17 * 33, [(1, 6), (2, 10), (4, 13), (8, 13)]),
                      (405, [(2, 21), (4, 24), (8, 26)])]:
        for ranks, its in runs:
            bw = {1: 16.6e9, 2: 10.5e9, 4: 5.2e9, 8: 2.6e9}[ranks]
            total, parts = solve_time(n, plane, ranks, its, bw, 1e-6, 5e9, n_c, R_VC)
            show(f"this VM, {ranks} ranks on 2 cores, n_c = {n_c}", total, parts)
    # The 4 mm channel: 1024 x 128 x 96 cells (2049 x 257 x 193 = 1.02e8 P2 nodes), cut along
    # its length; 64 ranks a node of 300 GB/s (4.7 GB/s a rank), 100 Gb/s InfiniBand
    # (beta 12.5 GB/s, alpha 1.5 us).
    n, plane = 2049 * 257 * 193, 257 * 193
    for ranks, its, n_coarse in [(64, 34, 129 * 17 * 13), (512, 41, 513 * 17 * 13)]:
        # A coarse grid with 2 coarse cells per slab, solved by rank 0's sparse factor.
        total, parts = solve_time(n, plane, ranks, its, 4.7e9, 1.5e-6, 12.5e9, n_coarse, R_VC)
        show(f"4 mm channel, {ranks} ranks, {its} iterations, n_c = {n_coarse}", total, parts)

    # The particle-free flow step of `depsim run` (bench/mpi/flow.sh), per step:
    #   T(P) = N_it(P) * (owned(P) * t_node * f_cores + t_halo + t_reduce + t_coarse)
    # t_node: one rank's Stokes seconds a step per GMRES iteration per node (measured, it
    # carries the step's fixed parts: the load, the residuals); f_cores: the slowdown of one
    # core beside another busy one (the serial binary's 1 -> 2 thread speed-up S2 on the same
    # mesh: f = 2 / S2). An iteration exchanges the velocity 4 times (the operator, the 3
    # products of the degree-4 polynomial; 3 components, each 2 planes up and 1 down) and the
    # pressure 4 times (the operator, the preconditioner's B^T, the two products of the
    # two-level Laplacian inverse; one vertex plane each way), and all-reduces 2 short vectors
    # (Gram-Schmidt) and 2 coarse vectors.
    def flow_step(owned, plane2, plane1, ranks, its, t_node, f_cores, alpha, beta, n_coarse):
        compute = owned * t_node * f_cores
        if ranks == 1:
            return its * compute, dict(compute=compute)
        halo = 12 * (2 * alpha + 3 * plane2 * 8 / beta) + 4 * (2 * alpha + 2 * plane1 * 8 / beta)
        lg = math.ceil(math.log2(ranks))
        reduce = 2 * lg * (2 * (alpha + 8 * 20 / beta) + 2 * (alpha + 8 * n_coarse / beta))
        coarse = 2 * 4 * n_coarse**2 / 1e9
        per = compute + halo + reduce + coarse
        return its * per, dict(compute=compute, halo=halo, reduce=reduce, coarse=coarse,
                               per_iteration=per)

    # This machine, the channel at 64x16x16 (140,481 nodes, cut along x: planes 33 x 33 and
    # 17 x 17): one rank 0.570 s of Stokes a step at 85 / 5 iterations; serial 1 -> 2 threads
    # 0.506 -> 0.276 s of Stokes a step (S2 = 1.83); the larger rank of 2 owns 70,785 nodes.
    t_node = 0.570 / (85 / 5) / 140_481
    for ranks, owned, its in [(1, 140_481, 85 / 5), (2, 70_785, 86 / 5)]:
        total, parts = flow_step(owned, 33 * 33, 17 * 17, ranks, its, t_node,
                                 1.0 if ranks == 1 else 2 / 1.83, 1e-6, 5e9, 17 * 5 * 5)
        show(f"flow step, this VM, {ranks} ranks on 2 cores", total, parts, "step")
    # The 4 mm channel (above) a step: the same bytes a node and iteration, at 4.7 GB/s a rank
    # instead of this machine's 16.6 (t_node scaled by 16.6 / 4.7), the iterations of this
    # mesh (17 a step; at 10^8 nodes not measured), the present dense coarse grid (<= 1000).
    for ranks in (64, 512):
        total, parts = flow_step(2049 * 257 * 193 / ranks, 257 * 193, 129 * 97, ranks, 17,
                                 t_node * 16.6 / 4.7, 1.0, 1.5e-6, 12.5e9, 1000)
        show(f"flow step, 4 mm channel, {ranks} ranks, 17 iterations", total, parts, "step")
