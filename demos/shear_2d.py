"""2D two-component vesicle in shear (2D analogue of the paper's section 3.2).

    python demos/shear_2d.py [--config configs/shear_2d.toml] [--out runs/shear_2d] [--set k=v ...]
    CI=1 python demos/shear_2d.py      # a few steps only

Runs the implicit coupled step with Δt = auto (configs/shear_2d.toml, docs/implicit.md),
plots θ(t) and the energies to PNG beside the run's diagnostics.csv and fields.xdmf,
and ends by writing the run's HTML report (femvesicle.report) and printing its path.
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path

from mpi4py import MPI

from femvesicle import config
from femvesicle.io import read_csv
from femvesicle.run import run

HERE = Path(__file__).resolve().parent


def plot(csv: Path, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = read_csv(csv)
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    ax[0].plot(d["t"], d["theta_deg"], "k-")
    ax[0].set_xlabel("t (shear times)")
    ax[0].set_ylabel("inclination θ (deg)")
    for k in ("E_bend", "E_line", "E_area", "E_kin"):
        ax[1].plot(d["t"], d[k], label=k)
    ax[1].plot(d["t"], d["E_surf"] - d["E_surf"][0], label="E_surf − E_surf(0)")
    ax[1].set_xlabel("t")
    ax[1].legend()
    ax[1].set_title("energies")
    fig.tight_layout()
    fig.savefig(png, dpi=120)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(HERE.parent / "configs" / "shear_2d.toml"))
    ap.add_argument("--out", default="runs/shear_2d")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = ap.parse_args()
    over = list(args.overrides)
    if "CI" in os.environ:
        over += ["time.t_end=0.05", "output.interval=0.01"]
    cfg = config.load(args.config, over)
    res = run(cfg, out=args.out, overwrite=True)
    if MPI.COMM_WORLD.rank == 0:
        plot(res.out / "diagnostics.csv", res.out / "theta_energies.png")
        print(f"wrote {res.out / 'theta_energies.png'}")
        from femvesicle.report import write_report

        print(f"report: {write_report(res.out)}")


if __name__ == "__main__":
    main()
