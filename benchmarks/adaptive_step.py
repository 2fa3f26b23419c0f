"""Seconds per coupled step on a uniform mesh and on the adaptive (gmsh band) mesh with
the same membrane cell size, with DOFs, and the speed-up on several ranks.

    .venv/bin/python benchmarks/adaptive_step.py [--dim 2 3] [--steps 4]
    .venv/bin/python benchmarks/adaptive_step.py --json serial.json
    mpirun -n 2 .venv/bin/python benchmarks/adaptive_step.py --compare serial.json

Cases (both run as in ``femvesicle run``: stepper.Coupled, walls_periodic, rotational
pressure, direct fluid solver in 2D and the default iterative one in 3D):

- 2D: configs/tank_treading_2d.toml at h = ε/2 = 0.05 (h_bulk 0.25, band 6ε), the case
  of demos/adaptive_vs_uniform_2d.py;
- 3D: ellipsoid 1 × 0.7 × 0.7 in [−1.6, 1.6] × [−1.2, 1.2]², h = 0.1 = 2ε, h_bulk 0.4,
  band 0.15 (a uniform 3D mesh at the paper's h does not fit here).

"uniform" is h_bulk = h_membrane (gmsh's uniform box at that size), "adaptive" the band
mesh a re-mesh builds. Seconds per step are the mean over the steps after the first
(JIT, factorizations, AMG set-up), wall-clock maxima over ranks. Machines shared with
other jobs inflate the times; compare numbers printed by one run. The speed-up uses a
separate 1-rank run's timings (``--json`` / ``--compare``).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from mpi4py import MPI

from femvesicle import config
from femvesicle.initial import initial_state
from femvesicle.io import quiet_jit_logging
from femvesicle.meshes.box import mesh_from_config
from femvesicle.stepper import Coupled

ROOT = Path(__file__).resolve().parent.parent
CASES = {
    2: (ROOT / "configs" / "tank_treading_2d.toml", ["mesh.h_membrane=0.05"]),
    3: (None, ["mesh.dim=3", "vesicle.shape='ellipsoid'", "vesicle.axes=[1.0,0.7,0.7]",
               "mesh.half_lengths=[1.6,1.2,1.2]", "mesh.h_membrane=0.1", "mesh.h_bulk=0.4",
               "mesh.band_width=0.15", "physics.flow='shear'", "physics.boundary='walls_periodic'",
               "solver.pressure_update='rotational'", "time.dt=0.0005"]),
}


def measure(cfg, steps: int, comm) -> dict:
    """DOFs and seconds per coupled step (after the first) of cfg's mesh."""
    t0 = time.perf_counter()
    mesh, _, ft = mesh_from_config(comm, cfg)
    st = initial_state(mesh, ft, cfg)
    t_mesh = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)
    coupled = Coupled(st, cfg)
    times = []
    for _ in range(steps):
        comm.barrier()
        t0 = time.perf_counter()
        coupled.advance(cfg.time.dt)
        times.append(comm.allreduce(time.perf_counter() - t0, op=MPI.MAX))
    if not st.all_finite():
        raise RuntimeError("non-finite fields in the benchmark run")
    return {"P1": st.V.dofmap.index_map.size_global,
            "P2_vector": st.Vu.dofmap.index_map.size_global * st.dim,
            "cells": mesh.topology.index_map(st.dim).size_global,
            "seconds_mesh_and_state": t_mesh, "first_step": times[0],
            "s_per_step": float(np.mean(times[1:])) if len(times) > 1 else times[0]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dim", type=int, nargs="+", default=[2, 3], choices=[2, 3])
    ap.add_argument("--steps", type=int, default=4, help="steps per mesh (the first is not averaged)")
    ap.add_argument("--json", help="write the results here (rank 0)")
    ap.add_argument("--compare", help="results of a 1-rank run (--json) to print speed-ups against")
    a = ap.parse_args()
    if a.steps < 2:
        ap.error("--steps must be >= 2 (the first step is not averaged)")
    quiet_jit_logging()
    comm = MPI.COMM_WORLD
    ref = None
    if a.compare:
        with open(a.compare) as fh:
            ref = json.load(fh)
    out = {}
    for dim in a.dim:
        path, over = CASES[dim]
        cfg0 = config.load(path, over)
        h = cfg0.mesh.h_membrane
        for name, extra in (("uniform", [f"mesh.h_bulk={h}"]), ("adaptive", [])):
            r = measure(config.load(path, over + extra), a.steps, comm)
            out[f"{dim}D {name}"] = r
            if comm.rank == 0:
                print(f"{dim}D {name:8s} ({comm.size} rank(s)), h_membrane {h:g}: {r['P1']:8d} P1, "
                      f"{r['P2_vector']:9d} P2-vector dofs, {r['cells']:8d} cells; "
                      f"{r['s_per_step']:.3f} s/step (first {r['first_step']:.2f} s, mesh + state "
                      f"{r['seconds_mesh_and_state']:.2f} s)", flush=True)
        u, ad = out[f"{dim}D uniform"], out[f"{dim}D adaptive"]
        if comm.rank == 0:
            print(f"{dim}D uniform / adaptive: P1 dofs {u['P1'] / ad['P1']:.2f}x, P2-vector "
                  f"{u['P2_vector'] / ad['P2_vector']:.2f}x, s/step {u['s_per_step'] / ad['s_per_step']:.2f}x",
                  flush=True)
    if ref is not None and comm.rank == 0:
        for k, r in out.items():
            if k in ref:
                print(f"speed-up {k}: {ref[k]['s_per_step']:.3f} s/step on 1 rank -> "
                      f"{r['s_per_step']:.3f} on {comm.size}: {ref[k]['s_per_step'] / r['s_per_step']:.2f}x")
    if a.json and comm.rank == 0:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
