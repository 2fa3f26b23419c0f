"""Wall seconds per unit of simulated shear time: the split scheme against the implicit coupling.

    .venv/bin/python benchmarks/shear_time.py [--cases 2d-ca36 2d-ca0.05 3d-small] [--window T0 T1]
                                              [--schemes split implicit] [--json out.json]
                                              [--coupled anderson iterative] [--set KEY=VALUE ...]

Cases (issue 11, "Cost of a shear time"):

- ``2d-ca36``: configs/shear_2d.toml at ε = 0.05, h_membrane = ε/2 (Ca = 36);
- ``2d-ca0.05``: the same at Ca = 0.05;
- ``3d-small``: configs/sec32_d070_small.toml (the small 3D section 3.2 case).

The split scheme runs at a fixed Δt below its stability limits (``SPLIT_DT``: the
capillary limit 0.5 h/Cs at Ca = 36, and the largest Δt that kept the bending
force stable at Ca = 0.05); the implicit one with ``time.dt = "auto"`` (default
tol). Each run starts at t = 0; the seconds and steps are counted over the window
[T0, T1] of simulated time (default [0.2, 0.6]: after the start-up, where Δt of
the implicit scheme has grown), so set-up, JIT and the first factorizations are
not in the numbers. The split scheme's Δt is fixed, so its steps per shear time are
exactly 1/Δt: it is timed over ``--split-steps`` steps after 10 warm-up steps
(a full window at Δt = 5·10⁻⁵ would be 12,000 steps). One process per run, serially, on whatever else the machine is
doing: compare the two schemes of one case, run in one invocation. ``--coupled``
lists the solver.coupled modes the implicit scheme is timed with (default: anderson,
the default of solver.coupled; "iterative" is the Newton–GMRES of earlier versions).
"""
from __future__ import annotations

import argparse
import json
import time

from mpi4py import MPI

from femvesicle import config
from femvesicle.initial import initial_state
from femvesicle.meshes.box import mesh_from_config
from femvesicle.run import make_stepper
from femvesicle.timestep import StepControl

FINE_2D = ["interface.eps_phi=0.05", "interface.eps_c=0.05", "mesh.h_membrane=0.025"]
CASES = {
    "2d-ca36": ("configs/shear_2d.toml", FINE_2D),
    "2d-ca0.05": ("configs/shear_2d.toml", FINE_2D + ["physics.Ca=0.05"]),
    "3d-small": ("configs/sec32_d070_small.toml", []),
}
#: fixed Δt of the split scheme per case (its stability limits, docs/coupled.md)
SPLIT_DT = {"2d-ca36": 4e-4, "2d-ca0.05": 5e-5, "3d-small": 1e-3}


def measure(case: str, scheme: str, window: tuple[float, float], split_steps: int = 100,
            coupled: str = "anderson", extra: tuple[str, ...] = ()) -> dict:
    path, over = CASES[case]
    over = over + list(extra)
    if scheme == "split":  # fixed Δt: the cost per step is all there is to measure
        window = (10 * SPLIT_DT[case], (10 + split_steps) * SPLIT_DT[case])
    over = over + ["physics.flow='shear'", f"time.t_end={window[1]}"]
    if scheme == "implicit":
        over += ["solver.coupling='implicit'", "time.dt='auto'", f"solver.coupled='{coupled}'"]
    else:
        over += ["solver.coupling='split'", f"time.dt={SPLIT_DT[case]}"]
    cfg = config.load(path, over)
    comm = MPI.COMM_WORLD
    mesh, _, ft = mesh_from_config(comm, cfg)
    state = initial_state(mesh, ft, cfg)
    stepper = make_stepper(state, cfg)
    ctrl = StepControl(state, cfg)
    ctrl.start()
    t, steps, seconds, rejected = 0.0, 0, 0.0, 0
    while t < window[1] - 1e-12:
        dt = min(ctrl.dt, window[1] - t)
        comm.barrier()
        t0 = time.perf_counter()
        rec, reason = ctrl.attempt(stepper, dt)
        elapsed = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)
        if reason is None:
            t += dt
            state.t, state.step = t, state.step + 1
        if t > window[0] + 0.5 * dt:  # steps ending after the window starts
            seconds += elapsed
            steps += reason is None
            rejected += reason is not None
    span = window[1] - max(window[0], 0.0)
    dofs = {"P1": state.Vp.dofmap.index_map.size_global,
            "system": getattr(stepper, "W", None) and stepper.W.dofmap.index_map.size_global}
    if scheme == "implicit":
        scheme = f"implicit/{coupled}"
    return {"case": case, "scheme": scheme, "seconds_per_shear_time": seconds / span,
            "steps_per_shear_time": steps / span, "rejected": rejected, "dofs": dofs, "ranks": comm.size,
            "set": list(extra)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", nargs="+", default=["2d-ca36", "2d-ca0.05"], choices=list(CASES))
    ap.add_argument("--schemes", nargs="+", default=["split", "implicit"], choices=["split", "implicit"])
    ap.add_argument("--window", nargs=2, type=float, default=[0.2, 0.6])
    ap.add_argument("--split-steps", type=int, default=100)
    ap.add_argument("--coupled", nargs="+", default=["anderson"], choices=["anderson", "iterative", "direct"])
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE",
                    help="config overrides for every run, as femvesicle run --set (e.g. time.tol=0.01)")
    ap.add_argument("--json")
    a = ap.parse_args()
    out = []
    for case in a.cases:
        runs = [(s, m) for s in a.schemes for m in (a.coupled if s == "implicit" else [None])]
        for scheme, mode in runs:
            r = measure(case, scheme, tuple(a.window), a.split_steps, coupled=mode or "anderson",
                        extra=tuple(a.set))
            out.append(r)
            if MPI.COMM_WORLD.rank == 0:
                print(f"{case:10s} {r['scheme']:18s} {r['seconds_per_shear_time']:9.1f} s per shear time, "
                      f"{r['steps_per_shear_time']:7.1f} steps per shear time, {r['rejected']} rejected, "
                      f"dofs {r['dofs']}", flush=True)
    if a.json and MPI.COMM_WORLD.rank == 0:
        json.dump(out, open(a.json, "w"), indent=1)


if __name__ == "__main__":
    main()
