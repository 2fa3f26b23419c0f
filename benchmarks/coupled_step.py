"""Seconds per coupled step, split by sub-step, with DOFs and Krylov iterations.

    python benchmarks/coupled_step.py [--dim 2|3] [--steps N] [--h H] [--mu-ratio R]
                                      [--boundary walls_periodic] [--fluid direct]
    python benchmarks/coupled_step.py --config configs/sec32_d070_small.toml [--steps N]
    mpirun -n 2 python benchmarks/coupled_step.py --dim 3

Prints one table (rank 0). Times are wall-clock maxima over ranks, averaged over
the steps after the first (which includes JIT, first factorizations and AMG set-ups);
"KSP its" is the mean over all steps. The last line gives the ũ matrix assemblies
and preconditioner builds (several with --mu-ratio ≠ 1: the lagged preconditioner).
Other users' processes on the machine inflate the times: compare runs made together.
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
    ap.add_argument("--mu-ratio", type=float, default=None, help="physics.mu_ratio (viscosity contrast)")
    ap.add_argument("--boundary", default=None, help="physics.boundary")
    ap.add_argument("--fluid", default=None, help="solver.fluid (iterative or direct)")
    ap.add_argument("--config", default=None, help="a TOML config instead of the built-in set-up "
                    "(--dim and --h are then ignored)")
    args = ap.parse_args()
    quiet_jit_logging()
    comm = MPI.COMM_WORLD
    if args.config:
        over = []
    else:
        h = args.h or (0.025 if args.dim == 2 else 0.1)
        over = [f"mesh.dim={args.dim}", f"mesh.h_membrane={h}", "physics.flow='shear'", "time.dt=0.0005"]
        if args.dim == 3:
            over += ["mesh.half_lengths=[1.6,1.2,1.2]", "mesh.h_bulk=0.4", "mesh.band_width=0.15"]
    if args.iterative:
        over += ["solver.membrane='iterative'", "solver.composition='iterative'"]
    if args.mu_ratio is not None:
        over += [f"physics.mu_ratio={args.mu_ratio}"]
    if args.boundary:
        over += [f"physics.boundary='{args.boundary}'"]
    if args.fluid:
        over += [f"solver.fluid='{args.fluid}'"]
    cfg = config.load(args.config, overrides=over)
    h, dim = cfg.mesh.h_membrane, cfg.mesh.dim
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
        fl = steps.fluid
        for k, system in (("velocity", fl.velocity), ("pressure", fl.pressure), ("update", fl.update),
                          ("inextensibility", steps.inextensibility.system),
                          ("composition", steps.composition.system)):
            its[k].append(system.last.iterations)
    ndof = {"phase field (P%d)" % cfg.mesh.degree: st.V.dofmap.index_map.size_global,
            "u (P2 vector)": st.Vu.dofmap.index_map.size_global * st.dim,
            "p (P1)": st.Vp.dofmap.index_map.size_global}
    if comm.rank == 0:
        print(f"coupled step, {dim}D, {comm.size} rank(s), h_membrane {h}, "
              f"{mesh.topology.index_map(dim).size_global} cells; {cfg.physics.boundary}, "
              f"mu_ratio {cfg.physics.mu_ratio:g}, solver.fluid {cfg.solver.fluid}")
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
        fl = steps.fluid
        print(f"  velocity matrix: {fl.velocity.assemblies} assemblies, "
              f"{fl.velocity.lag.setups} preconditioner builds in {args.steps} steps")


if __name__ == "__main__":
    main()
