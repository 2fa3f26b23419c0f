"""The same 2D shear run on a uniform mesh and on an adaptive one that follows the
membrane (issue "adaptivity": diagnostics within 1%; 3D uniform does not fit here).

    python demos/adaptive_vs_uniform_2d.py [--t-end 2] [--remesh-every 500] [--out runs/adaptive_vs_uniform]
    mpirun -n 2 python demos/adaptive_vs_uniform_2d.py

Case: configs/tank_treading_2d.toml (h = ε = 0.1, walls at y = ±2, x periodic).
Uniform: h_bulk = h_membrane (every cell at the membrane size). Adaptive: the default band
(6ε) with mesh.adapt = true, re-meshed on the band check and every ``--remesh-every``
steps (so the transfer runs even while the tilt stays inside the band). Prints DOFs,
seconds per step, the number of re-meshes and, per diagnostic, max_t |adaptive − uniform| / max_t |uniform|.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from mpi4py import MPI

from femvesicle import config
from femvesicle.io import read_csv
from femvesicle.run import run

HERE = Path(__file__).resolve().parent
COMPARE = ("theta_deg", "area", "reduced_volume", "volume", "E_bend", "E_line", "E_area", "E_total")


def _log_seconds(log: str) -> float:
    from datetime import datetime

    stamps = [datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f") for line in log.splitlines()
              if len(line) > 23 and line[:2] == "20"]
    return (stamps[-1] - stamps[0]).total_seconds()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(HERE.parent / "configs" / "tank_treading_2d.toml"))
    ap.add_argument("--t-end", type=float, default=2.0)
    ap.add_argument("--remesh-every", type=int, default=500)
    ap.add_argument("--out", default="runs/adaptive_vs_uniform")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--reuse", action="store_true", help="compare existing runs")
    args = ap.parse_args()
    comm = MPI.COMM_WORLD
    out = Path(args.out)
    base = [f"time.t_end={args.t_end}"] + list(args.overrides)
    cfg0 = config.load(args.config, base)
    h = cfg0.mesh.h_membrane
    cases = {
        "uniform": base + [f"mesh.h_bulk={h}"],  # the band ramp to h_bulk = h is flat
        "adaptive": base + ["mesh.adapt=true", f"mesh.remesh_every={args.remesh_every}"],
    }
    seconds = {}
    for name, over in cases.items():
        if not args.reuse:
            cfg = config.load(args.config, over)
            t0 = time.perf_counter()
            run(cfg, out=out / name, overwrite=True, quiet=True)
            steps = round(cfg.time.t_end / cfg.time.dt)
            seconds[name] = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX) / steps
    if comm.rank != 0:
        return
    d = {name: read_csv(out / name / "diagnostics.csv") for name in cases}
    u, a = d["uniform"], d["adaptive"]
    n = min(len(u["t"]), len(a["t"]))
    assert np.allclose(u["t"][:n], a["t"][:n]), "output times differ"
    for name in cases:
        log = (out / name / "run.log").read_text()
        if name not in seconds:  # --reuse: wall time between the log's first and last lines
            seconds[name] = _log_seconds(log) / round(cfg0.time.t_end / cfg0.time.dt)
        remeshes = log.count("INFO remesh (")
        dofs = [line for line in log.splitlines() if "INFO mesh:" in line][:1]
        per_step = f"{seconds[name]:.3f} s/step (incl. output, re-meshing), "
        print(f"{name}: {per_step}{remeshes} re-meshes; {dofs[0].split('INFO')[-1].strip() if dofs else ''}")
    print(f"t in [0, {u['t'][n - 1]:g}], {n} rows")
    for k in COMPARE:
        scale = np.abs(u[k][:n]).max()
        err = np.abs(a[k][:n] - u[k][:n]).max() / scale if scale > 0 else 0.0
        print(f"  {k:15s} max rel. difference {err:.2e}  (uniform end {u[k][n - 1]:.6g}, adaptive end {a[k][n - 1]:.6g})")


if __name__ == "__main__":
    main()
