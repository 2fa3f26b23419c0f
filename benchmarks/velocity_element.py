"""The velocity element of the implicit coupled step: Taylor–Hood P2–P1 against the stabilized
equal-order P1–P1 (mesh.velocity_degree; docs/implicit.md, "The P1–P1 velocity").

    .venv/bin/python benchmarks/velocity_element.py [--dim 2|3] [--h H ...] [--eps EPS] [--dt DT]

For each h and each velocity degree: the first Newton Jacobian of the shear box of
benchmarks/coupled_blocks.py (walls_periodic), factored by MUMPS twice (analysis + numeric,
then the numeric factorization alone) and solved once. Prints the dofs, the nonzeros, the
seconds, MUMPS's flops (RINFOG(3)), the entries of the factors (INFOG(29)), the memory
MUMPS used (INFOG(22), MB), the true relative residual, and the ratios P2 / P1 of the same run.
Serial.
"""
from __future__ import annotations

import argparse
import sys
import time

from mpi4py import MPI
from petsc4py import PETSc

from coupled_blocks import first_jacobian


def factor(A, b) -> dict:
    """MUMPS LU of A: set-up, refactorization and one solve timed; the counters MUMPS reports."""
    ksp = PETSc.KSP().create(A.getComm())
    ksp.setOperators(A)
    ksp.setType("preonly")
    pc = ksp.getPC()
    pc.setType("lu")
    pc.setFactorSolverType("mumps")
    pc.setFactorSetUpSolverType()
    F = pc.getFactorMatrix()
    F.setMumpsIcntl(14, 400)
    t0 = time.perf_counter()
    ksp.setUp()
    t_setup = time.perf_counter() - t0
    A.assemble()  # same values, a new state: the next set-up refactors (numeric phase only)
    x = b.duplicate()
    t0 = time.perf_counter()
    ksp.setOperators(A)
    ksp.setUp()
    t_refactor = time.perf_counter() - t0
    t0 = time.perf_counter()
    ksp.solve(b, x)
    t_solve = time.perf_counter() - t0
    if ksp.getConvergedReason() <= 0:
        raise RuntimeError(f"MUMPS failed: KSP reason {ksp.getConvergedReason()}, INFOG(1) {F.getMumpsInfog(1)}")
    r = b.duplicate()
    A.mult(x, r)
    r.axpy(-1.0, b)
    out = {"setup": t_setup, "refactor": t_refactor, "solve": t_solve, "flops": F.getMumpsRinfog(3),
           "entries": F.getMumpsInfog(29), "mb": F.getMumpsInfog(22), "res": r.norm() / b.norm()}
    ksp.destroy()
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dim", type=int, default=2)
    ap.add_argument("--h", type=float, nargs="+", default=None, help="h_membrane (2D 0.025, 3D 0.2)")
    ap.add_argument("--eps", type=float, default=None, help="eps_phi = eps_c (2D 0.05, 3D 0.1)")
    ap.add_argument("--dt", type=float, default=0.008)
    a = ap.parse_args()
    comm = MPI.COMM_WORLD
    if comm.size > 1:
        sys.exit("serial only")
    eps = a.eps or (0.05 if a.dim == 2 else 0.1)
    for h in a.h or [0.025 if a.dim == 2 else 0.2]:
        rows = {}
        for vdeg in (2, 1):
            _, step = first_jacobian(comm, a.dim, h, eps, a.dt, velocity_degree=vdeg)
            A, b = step.system.A, step.system.b
            rows[vdeg] = r = {"dofs": A.getSize()[0], "nnz": int(A.getInfo()["nz_used"]), **factor(A, b)}
            print(f"{a.dim}D h = {h}, eps = {eps}, u in P{vdeg}: {r['dofs']} dofs, {r['nnz']} nonzeros; MUMPS "
                  f"set-up {r['setup']:.2f} s, refactorization {r['refactor']:.2f} s, solve {r['solve']:.3f} s, "
                  f"{r['flops']:.3g} flops, {r['entries']:.3g} entries, {r['mb']} MB, residual {r['res']:.1e}",
                  flush=True)
            step.destroy()
        q = {k: rows[2][k] / rows[1][k] for k in ("dofs", "nnz", "setup", "refactor", "solve", "flops", "entries", "mb")}
        print("  P2 / P1: " + ", ".join(f"{k} {v:.2f}" for k, v in q.items()), flush=True)


if __name__ == "__main__":
    main()
