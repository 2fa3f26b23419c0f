"""The composition step (c, ω_c) by the monolithic multigrid (solver.composition = "mg",
femvesicle.precond.MembraneMG) against MUMPS: FGMRES iterations and seconds on the first
step from the default initial state, over meshes and Δt (docs/composition.md, "Solvers").

    .venv/bin/python benchmarks/composition_mg.py [--dim 2|3] [--h H ...] [--eps EPS] [--dt DT ...] [--rtol R]

The meshes and the initial state are those of benchmarks/membrane_pc.py (Ca = 36). Printed:
dofs, levels, iterations, seconds of each solver, and max |c_mg − c_direct| / max |c_direct|.
"""
from __future__ import annotations

import argparse
import time

import ufl
from mpi4py import MPI

from membrane_pc import config_for, phi_rel_diff
from femvesicle import precond
from femvesicle.composition import CompositionStep
from femvesicle.initial import initial_state
from femvesicle.io import quiet_jit_logging
from femvesicle.meshes.box import mesh_from_config
from femvesicle.solvers import field_index_sets


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dim", type=int, default=2)
    ap.add_argument("--h", type=float, nargs="+", default=None)
    ap.add_argument("--eps", type=float, default=None, help="eps_phi = eps_c (2D 0.05, 3D 0.1)")
    ap.add_argument("--dt", type=float, nargs="+", default=[1e-3, 1e-2])
    ap.add_argument("--rtol", type=float, default=1e-10)
    a = ap.parse_args()
    quiet_jit_logging()
    comm = MPI.COMM_WORLD
    eps = a.eps or (0.05 if a.dim == 2 else 0.1)
    hs = a.h or ([0.05, 0.025, 0.0125] if a.dim == 2 else [0.1, 0.07, 0.05])
    if comm.rank == 0:
        print(f"{a.dim}D, eps = {eps}, FGMRES rtol {a.rtol:g}, {comm.size} rank(s)")
        print(f"{'h':>7} {'dt':>7} {'dofs':>8} {'levels':>6} {'its':>5} {'mg s':>6} {'direct s':>8} {'c rel diff':>10}")
    for h in hs:
        for dt in a.dt:
            cfg = config_for(a.dim, h, eps, dt, 36.0, 1)
            mesh, _, ft = mesh_from_config(comm, cfg)
            st = initial_state(mesh, ft, cfg)
            step = CompositionStep(st, cfg)
            step.assemble(dt)
            s = step.system
            comm.barrier()
            t0 = time.perf_counter()
            s.solve("composition step (direct)")
            t_direct = time.perf_counter() - t0
            x_direct = s.x.copy()
            mg = precond.MembraneMG(step.space, ufl.TrialFunctions(step.W)[0], ufl.TestFunctions(step.W)[0],
                                    "bench_cmg_hierarchy_")
            ksp = precond._inner_ksp(comm, "bench_cmg_", s.A, precond.MG)
            mg.configure(ksp)
            ksp.setTolerances(rtol=a.rtol, atol=1e-14, max_it=300)
            x = s.A.createVecRight()
            comm.barrier()
            t0 = time.perf_counter()
            ksp.solve(s.b, x)
            t_mg = time.perf_counter() - t0
            rel = phi_rel_diff(x, x_direct, field_index_sets(step.W)[0])  # of c here
            its = ksp.getIterationNumber() if ksp.getConvergedReason() > 0 else f"fail({ksp.getConvergedReason()})"
            if comm.rank == 0:
                print(f"{h:7.4g} {dt:7.1e} {s.A.getSize()[0]:8d} {mg.levels:6d} {its!s:>5} {t_mg:6.2f} "
                      f"{t_direct:8.2f} {rel:10.1e}", flush=True)
            for obj in (ksp, x, x_direct):
                obj.destroy()
            mg.destroy()
            step.destroy()


if __name__ == "__main__":
    main()
