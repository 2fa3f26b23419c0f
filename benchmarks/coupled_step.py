"""Seconds per coupled step, split by sub-step, with DOFs and Krylov iterations.

    python benchmarks/coupled_step.py [--dim 2|3] [--steps N] [--h H]
    mpirun -n 2 python benchmarks/coupled_step.py --dim 3

Prints one table (rank 0). Times are wall-clock maxima over ranks, averaged over
the steps after the first (which includes JIT and first factorizations).
"""
from __future__ import annotations

import argparse
import time

import numpy as np
from mpi4py import MPI

from femvesicle import config
from femvesicle.initial import initial_state
from femvesicle.io import quiet_jit_logging
from femvesicle.meshes.box import mesh_from_config
from femvesicle.stepper import Coupled


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dim", type=int, default=2)
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--h", type=float, default=None)
    ap.add_argument("--iterative", action="store_true", help="iterative membrane/composition solvers")
    args = ap.parse_args()
    quiet_jit_logging()
    comm = MPI.COMM_WORLD
    h = args.h or (0.025 if args.dim == 2 else 0.1)
    over = [f"mesh.dim={args.dim}", f"mesh.h_membrane={h}", "physics.flow='shear'", "time.dt=0.0005"]
    if args.dim == 3:
        over += ["mesh.half_lengths=[1.6,1.2,1.2]", "mesh.h_bulk=0.4", "mesh.band_width=0.15"]
    if args.iterative:
        over += ["solver.membrane='iterative'", "solver.composition='iterative'"]
    cfg = config.load(overrides=over)
    mesh, _, ft = mesh_from_config(comm, cfg)
    st = initial_state(mesh, ft, cfg)
    steps = Coupled(st, cfg)
    parts = {
        "membrane": lambda: steps.membrane.advance(cfg.time.dt),
        "composition": lambda: steps.composition.advance(cfg.time.dt),
        "velocity": lambda: steps.fluid.tentative_velocity(cfg.time.dt),
        "pressure": lambda: steps.fluid.pressure_correction(cfg.time.dt),
        "update": lambda: steps.fluid.velocity_update(cfg.time.dt),
        "inextensibility": lambda: steps.inextensibility.advance(),
    }
    times = {k: [] for k in parts}
    its = {k: [] for k in parts}
    for n in range(args.steps):
        for k, f in parts.items():
            comm.barrier()
            t0 = time.perf_counter()
            f()
            times[k].append(comm.allreduce(time.perf_counter() - t0, op=MPI.MAX))
        steps.fluid.phi_P.x.array[:] = st.phi.x.array
        its["velocity"].append(steps.fluid.iterations["velocity"])
        its["pressure"].append(steps.fluid.iterations["pressure"])
        its["update"].append(steps.fluid.iterations["update"])
        its["inextensibility"].append(steps.inextensibility.iterations)
        its["composition"].append(steps.composition.iterations)
    ndof = {"phase field (P%d)" % cfg.mesh.degree: st.V.dofmap.index_map.size_global,
            "u (P2 vector)": st.Vu.dofmap.index_map.size_global * st.dim,
            "p (P1)": st.Vp.dofmap.index_map.size_global}
    if comm.rank == 0:
        print(f"coupled step, {args.dim}D, {comm.size} rank(s), h_membrane {h}, "
              f"{mesh.topology.index_map(args.dim).size_global} cells")
        for k, v in ndof.items():
            print(f"  dofs {k:22s} {v}")
        total = 0.0
        print(f"  {'sub-step':16s} {'s/step':>9s} {'KSP its':>8s}")
        for k in parts:
            s = float(np.mean(times[k][1:])) if len(times[k]) > 1 else times[k][0]
            total += s
            it = f"{np.mean(its[k]):.1f}" if its[k] else "direct"
            print(f"  {k:16s} {s:9.4f} {it:>8s}")
        print(f"  {'total':16s} {total:9.4f}")


if __name__ == "__main__":
    main()
