"""The discrete bending energy of a rotated vesicle on a fixed mesh: how strongly the grid
holds a shape at low Ca (docs/implicit.md, "Grid pinning at low Ca"; femvesicle/pinning.py
has the definitions and the calibration).

    .venv/bin/python benchmarks/grid_pinning.py [CONFIG] [--angles 0 30 3] [--set KEY=VALUE ...]
                                                [--meshes band uniform] [--Ca 0.3 0.1 0.035 0.01]

For each mesh (``band`` and ``uniform``: the config's mesh with ``mesh.refine`` set to each)
it prints Ca·E_b(θ), its spread, the largest slope and the pinning number P at each Ca with
its verdict (free: P < 2, pinned: P > 6.8, as in the calibration runs).
"""
from __future__ import annotations

import argparse

import numpy as np
from mpi4py import MPI

from femvesicle import config
from femvesicle.pinning import bending_landscape, pinning_number, torque_scale, verdict

DEFAULT = "configs/sweeps/v3_2d_log.toml"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", nargs="?", default=None,
                    help="config file (default: the v3_2d_log sweep's base with its [set])")
    ap.add_argument("--angles", nargs=3, type=float, default=(0.0, 30.0, 3.0), metavar=("FROM", "TO", "STEP"))
    ap.add_argument("--meshes", nargs="+", default=["band", "uniform"], choices=["band", "uniform"])
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    ap.add_argument("--Ca", nargs="+", type=float, default=[0.3, 0.1, 0.035, 0.01],
                    help="capillary numbers to print the slope against the torque for")
    args = ap.parse_args(argv)
    if args.config is None:
        from femvesicle.sweep import load_sweep, toml_value
        sw = load_sweep(DEFAULT)
        overrides = [f"{k}={toml_value(v)}" for k, v in sw.fixed.items()] + args.set
        cfg = config.load(sw.base, overrides)
    else:
        cfg = config.load(args.config, args.set)
    a0, a1, da = args.angles
    angles = np.arange(a0, a1 + 0.5 * da, da)
    rank0 = MPI.COMM_WORLD.rank == 0
    if rank0:
        print(f"eps = {cfg.interface.eps_phi}, h_membrane = {cfg.mesh.h_membrane}, "
              f"h_bulk = {cfg.mesh.h_bulk}, band = {cfg.mesh.band_width}, degree {cfg.mesh.degree}")
    for kind in args.meshes:
        land = bending_landscape(cfg.replace(mesh={"refine": kind}), angles)
        E = land["E"]
        if rank0:
            print(f"\n{kind} mesh ({land['cells']} cells), Ca·E_b(θ):")
            print("  θ      " + " ".join(f"{a:7.1f}" for a in angles))
            print("  Ca·E_b " + " ".join(f"{e:7.4f}" for e in E))
            print(f"  spread {E.max() - E.min():.4g} ({100 * (E.max() - E.min()) / E.mean():.2f} %), "
                  f"largest |d(Ca·E_b)/dθ| {land['slope']:.4g} per rad; torque scale T = 2μγ̇A = "
                  f"{torque_scale(cfg, land['area']):.3g}")
            for Ca in args.Ca:
                P = pinning_number(land, cfg, Ca)
                print(f"  Ca = {Ca:<6g} P = {P:6.3g}  ({verdict(P)})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
