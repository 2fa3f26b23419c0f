"""A tumbling 2D vesicle whose fine mesh band follows it (issue "adaptivity": a tumbling
or strongly deforming case keeps the membrane inside the fine band, band check logged).

    python demos/tumbling_2d.py [--t-end 10] [--out runs/tumbling_2d]
    mpirun -n 2 python demos/tumbling_2d.py

configs/tumbling_2d.toml: the tank-treading ellipse (1 × 0.585) with μ_in/μ_out = 30,
started at 45°, mesh.adapt on a 3ε band. Prints the inclination θ (unwrapped: a
tumbling vesicle turns on through 0° and −90°), its mean rate, the re-meshes and the
band checks from run.log (largest membrane cell over h at the outputs, and right after
each re-mesh; the limit is 1.5), and writes tumbling.png (θ and the band checks).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from mpi4py import MPI

from femvesicle import analysis, config
from femvesicle.io import read_csv
from femvesicle.run import run

HERE = Path(__file__).resolve().parent


def band_checks(log_text: str) -> dict:
    """Band-check sizes (largest membrane cell / h_membrane) from a run.log: at each
    output (t, size, re-meshed at once?) and right after each re-mesh (t, size)."""
    out = {"outputs": [], "after_remesh": []}
    for line in log_text.splitlines():
        if "band check" not in line:
            continue
        t = float(line.split(" t = ")[1].split(":")[0])
        size = float(line.split("up to ")[1].split(" h_membrane")[0])
        if "after re-meshing" in line:
            out["after_remesh"].append((t, size))
        else:
            out["outputs"].append((t, size, line.endswith("re-meshing now")))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(HERE.parent / "configs" / "tumbling_2d.toml"))
    ap.add_argument("--t-end", type=float, default=None, help="default: the configuration's")
    ap.add_argument("--out", default="runs/tumbling_2d")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--reuse", action="store_true", help="summarize an existing run")
    args = ap.parse_args()
    over = list(args.overrides) + ([f"time.t_end={args.t_end}"] if args.t_end is not None else [])
    cfg = config.load(args.config, over)
    out = Path(args.out)
    if not args.reuse:
        run(cfg, out=out, overwrite=True, quiet=True)
    if MPI.COMM_WORLD.rank != 0:
        return
    d = read_csv(out / "diagnostics.csv")
    theta = analysis.unwrap_axis_deg(d["theta_deg"])
    checks = band_checks((out / "run.log").read_text())
    outs = np.array([s for _, s, now in checks["outputs"] if not now])
    fired = [(t, s) for t, s, now in checks["outputs"] if now]
    after = np.array([s for _, s in checks["after_remesh"]])
    print(f"theta: {theta[0]:.1f} -> {theta[-1]:.1f} deg over t in [0, {d['t'][-1]:g}] "
          f"(mean rate {np.radians(theta[-1] - theta[0]) / d['t'][-1]:+.3f} rad/t; "
          f"{'tumbling: turned past -90 deg' if theta.min() < -90 else 'not past -90 deg'})")
    print(f"re-meshes: {len(after)}; band checks at {len(checks['outputs'])} outputs: largest "
          f"{outs.max() if outs.size else float('nan'):.2f} h (limit 1.5) where no re-mesh followed; "
          f"{len(fired)} outputs re-meshed at once {['%.2f h at t = %g' % (s, t) for t, s in fired]}; "
          f"after each re-mesh at most {after.max() if after.size else float('nan'):.2f} h")
    print(f"area change max {np.abs(d['area'] / d['area'][0] - 1).max():.2e}, reduced area "
          f"{d['reduced_volume'][0]:.4f} -> {d['reduced_volume'][-1]:.4f}")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    ax[0].plot(d["t"], theta)
    ax[0].set_xlabel("t (shear times)")
    ax[0].set_ylabel("inclination θ, unwrapped (deg)")
    t_o = [t for t, _, _ in checks["outputs"]]
    ax[1].plot(t_o, [s for _, s, _ in checks["outputs"]], ".", label="at outputs")
    if checks["after_remesh"]:
        ax[1].plot(*zip(*checks["after_remesh"]), "x", label="after re-meshing")
    ax[1].axhline(1.5, color="k", lw=0.8, ls="--", label="limit")
    ax[1].set_xlabel("t")
    ax[1].set_ylabel("largest membrane cell / h_membrane")
    ax[1].legend()
    fig.tight_layout()
    fig.savefig(out / "tumbling.png", dpi=120)
    print(f"wrote {out / 'tumbling.png'}")


if __name__ == "__main__":
    main()
