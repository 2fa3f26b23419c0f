"""Step 1 in a run: a MembraneStep advanced a few times (assembly included) with each
solver, so that set-ups reused between steps count as in a run (docs/implicit.md, "The
membrane block by monolithic multigrid", "Per step in a run").

    .venv/bin/python benchmarks/membrane_steps.py [--dim 3] [--h 0.07 0.05] [--eps 0.1]
        [--dt 1e-2] [--Ca 36] [--steps 3] [--solvers mg direct]

Meshes and initial state: those of benchmarks/membrane_pc.py. Printed per solver and mesh:
the step's set-up seconds, then seconds and Krylov iterations of every step.
"""
from __future__ import annotations

import argparse
import time

from mpi4py import MPI

from membrane_pc import config_for
from femvesicle.initial import initial_state
from femvesicle.io import quiet_jit_logging
from femvesicle.membrane import MembraneStep
from femvesicle.meshes.box import mesh_from_config


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dim", type=int, default=3)
    ap.add_argument("--h", type=float, nargs="+", default=[0.07, 0.05])
    ap.add_argument("--eps", type=float, default=0.1)
    ap.add_argument("--dt", type=float, default=1e-2)
    ap.add_argument("--Ca", type=float, default=36.0)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--solvers", nargs="+", default=["mg", "direct"],
                    choices=("direct", "iterative", "block", "mg"))
    a = ap.parse_args()
    quiet_jit_logging()
    comm = MPI.COMM_WORLD
    for mode in a.solvers:
        for h in a.h:
            cfg = config_for(a.dim, h, a.eps, a.dt, a.Ca, 1).replace(solver={"membrane": mode})
            mesh, _, ft = mesh_from_config(comm, cfg)
            st = initial_state(mesh, ft, cfg)
            t0 = time.perf_counter()
            step = MembraneStep(st, cfg)
            t_build = time.perf_counter() - t0
            out = []
            for _ in range(a.steps):
                rec = step.advance(a.dt)
                out.append(f"{rec.seconds:.2f} s / {rec.iterations}")
            dofs = step.system.A.getSize()[0]
            if comm.rank == 0:
                print(f"{mode:>8} {a.dim}D h = {h:g}, {dofs} dofs, {comm.size} rank(s): set-up {t_build:.2f} s; "
                      f"steps (s / its): {', '.join(out)}", flush=True)
            step.destroy()


if __name__ == "__main__":
    main()
