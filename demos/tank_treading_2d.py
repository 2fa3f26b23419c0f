"""Single-component 2D vesicle in shear: tank treading, and its change under mesh and
ε refinement (MODEL.md sharp-interface reference; issue "fluid and coupling").

    python demos/tank_treading_2d.py [--levels base h eps] [--t-end 3] [--out runs/tank_treading]
    mpirun -n 2 python demos/tank_treading_2d.py --levels base

configs/tank_treading_2d.toml: reduced area 0.9 (ellipse 1 × 0.585), μ_in = μ_out,
κ_B = σ_S = 1 (mechanically one component), a small passive l_d cap (a_ld = 0.2,
Cn = 0.01) that marks membrane material. Levels:

    base  h = ε = 0.1          (the configuration's coarse level)
    h     h = 0.07, ε = 0.1    (mesh refinement at fixed ε)
    eps   h = ε = 0.07         (ε refinement at fixed h/ε)

For each: steady θ (mean, drift, spread over the last third of the run), the rate of
the marker relative to the long axis (tank treading: negative, clockwise; a circle's
membrane turns at γ/2), the reduced area and the area change. Prints a table and
writes theta.png beside the runs.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from mpi4py import MPI

from femvesicle import analysis, config
from femvesicle.io import read_csv
from femvesicle.run import run

HERE = Path(__file__).resolve().parent
LEVELS = {
    "base": [],
    "h": ["mesh.h_membrane=0.07"],
    "eps": ["mesh.h_membrane=0.07", "interface.eps_phi=0.07", "interface.eps_c=0.07"],
}


def summarize(d: dict, t_end: float) -> dict:
    return analysis.tank_treading(d, t_from=t_end * 2 / 3)


def plot(curves: dict, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    for name, d in curves.items():
        ax[0].plot(d["t"], d["theta_deg"], label=name)
        rel = analysis.unwrap_deg(d["ld_angle_deg"] - d["theta_deg"])
        ax[1].plot(d["t"], rel, label=name)
    ax[0].set_xlabel("t (shear times)")
    ax[0].set_ylabel("inclination θ (deg)")
    ax[1].set_xlabel("t")
    ax[1].set_ylabel("marker angle − θ (deg)")
    for a in ax:
        a.legend()
    fig.tight_layout()
    fig.savefig(png, dpi=120)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(HERE.parent / "configs" / "tank_treading_2d.toml"))
    ap.add_argument("--levels", nargs="+", default=list(LEVELS), choices=list(LEVELS))
    ap.add_argument("--t-end", type=float, default=None, help="default: the configuration's")
    ap.add_argument("--out", default="runs/tank_treading")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--reuse", action="store_true", help="summarize existing runs, do not run")
    args = ap.parse_args()
    comm = MPI.COMM_WORLD
    out = Path(args.out)
    curves, rows = {}, {}
    for name in args.levels:
        over = LEVELS[name] + list(args.overrides)
        if args.t_end is not None:
            over.append(f"time.t_end={args.t_end}")
        cfg = config.load(args.config, over)
        if not args.reuse:
            run(cfg, out=out / name, overwrite=True, quiet=True)
        if comm.rank == 0:
            d = read_csv(out / name / "diagnostics.csv")
            curves[name], rows[name] = d, summarize(d, cfg.time.t_end)
            r = rows[name]
            print(f"{name:5s} h = {cfg.mesh.h_membrane:g}, eps = {cfg.interface.eps_phi:g}: "
                  f"theta = {r['theta_mean']:.2f} deg (drift {r['theta_drift']:+.2f} deg/t, spread "
                  f"{r['theta_spread']:.2f}) over t >= {r['t_from']:.2f}; marker rate "
                  f"{r['material_rate']:+.3f} rad/t; reduced area {r['reduced_volume_end']:.4f}; "
                  f"max |S/S0 - 1| {r['area_change_max']:.2e}", flush=True)
    if comm.rank == 0 and curves:
        plot(curves, out / "theta.png")
        print(f"wrote {out / 'theta.png'}")


if __name__ == "__main__":
    main()
