"""Section 3.1 of the paper in 3D: phase separation on a fixed sphere (MODEL.md V1).

1. Random initial c at a_ld = 0.3 and 0.7, an ensemble of seeds: number of l_d
   domains and total perimeter ∫ζ_φζ_c against time (min / mean / max), CSV + PNG
   (the same analysis as demos/phase_separation_2d.py).
2. The symmetric patterns: 12 l_o domains (icosahedron) at a_lo = 0.64, which stay
   enclosed in l_d, and 6 l_o domains (octahedron) at a_lo = 0.65; pictures of the
   membrane (the φ = 0 isosurface) coloured by c at a few times (pyvista, offscreen).

    python demos/phase_separation_3d.py                 # --small (default)
    python demos/phase_separation_3d.py --preset eps005 --a-ld 0.3 --patterns 12   # issue 16: ε = 0.05,
    python demos/phase_separation_3d.py --preset eps005 --a-ld 0.7 --patterns 6    #   10 seeds (two processes)
    mpirun -n 64 python demos/phase_separation_3d.py --paper   # Ω = [−1.5, 1.5]³, ε = 0.02
    CI=1 python demos/phase_separation_3d.py            # seconds

κ_B = σ_S = 1, Cn/Pe_Γ = 0.12 (Cn = 0.12, Pe_Γ = 1).  The small preset is coarse
(ε = 0.1 on a unit sphere, h = ε): it shows the mechanics, not the paper's numbers.
"""
from __future__ import annotations

import argparse
import csv
import os
import sys
import time
from pathlib import Path

import numpy as np
from mpi4py import MPI

sys.path.insert(0, str(Path(__file__).resolve().parent))
from phase_separation_2d import (PRESETS, make_config, n_steps_for, print_summary, run_one,  # noqa: E402
                                 write_outputs)


def render(state, path: Path, title: str) -> None:
    """The φ = 0 isosurface coloured by c (serial only)."""
    import pyvista
    from dolfinx import plot

    pyvista.OFF_SCREEN = True
    topology, cell_types, geom = plot.create_vtk_mesh(state.V)
    grid = pyvista.UnstructuredGrid(topology, cell_types, geom)
    grid.point_data["phi"] = state.phi.x.array.real
    grid.point_data["c"] = state.c.x.array.real
    surf = grid.contour([0.0], scalars="phi")
    pl = pyvista.Plotter(off_screen=True, window_size=(600, 600))
    pl.add_mesh(surf, scalars="c", cmap="coolwarm", clim=(-1, 1), show_scalar_bar=False)  # the scalar bar crashes VTK 9.7 here (regex in libstdc++)
    pl.add_text(title, font_size=10)
    pl.camera_position = "iso"
    pl.screenshot(str(path))
    pl.close()


def patterns(preset: dict, out: Path, comm, n_steps: int, dt, which=(12, 6)) -> dict:
    """12 domains at a_lo = 0.64 and 6 at a_lo = 0.65 (those in ``which``); pictures at 4
    times; final counts."""
    result = {}
    for n_dom, a_lo in ((12, 0.64), (6, 0.65)):
        if n_dom not in which:
            continue
        cfg = make_config(3, preset, 1 - a_lo, 0, init="domains", n_domains=n_dom)
        shots = set(np.unique(np.geomspace(1, n_steps, 4).astype(int)).tolist()) | {0}

        def snapshot(s, row, n_dom=n_dom, a_lo=a_lo):
            if s.step in shots and comm.size == 1:
                render(s, out / f"pattern_{n_dom}_step{s.step:05d}.png",
                       f"{n_dom} l_o domains, a_lo = {a_lo}, t = {s.t:.3g}, n_lo = {row['n_lo']}, n_ld = {row['n_ld']}")

        rows, _ = run_one(cfg, {}, comm, n_steps=n_steps, dt=dt, snapshot=snapshot)
        result[n_dom] = rows
        if comm.rank == 0:
            with open(out / f"pattern_{n_dom}.csv", "w", newline="") as fh:  # the counts at every step
                w = csv.DictWriter(fh, fieldnames=list(rows[0]))
                w.writeheader()
                w.writerows(rows)
            r0, r = rows[0], rows[-1]
            print(f"  pattern {n_dom} (a_lo = {a_lo}): n_lo {r0['n_lo']} -> {r['n_lo']}, "
                  f"n_ld {r0['n_ld']} -> {r['n_ld']} at t = {r['t']:.3g} (band count: n_lo {r0['n_lo_band']} -> "
                  f"{r['n_lo_band']}, n_ld {r0['n_ld_band']} -> {r['n_ld_band']})", flush=True)
    return result


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--small", action="store_true", help="default")
    g.add_argument("--paper", action="store_true", help="the paper's Ω and ε (cluster)")
    g.add_argument("--preset", choices=sorted(PRESETS[3]), help="a preset by name (eps005: issue 16's ε = 0.05)")
    ap.add_argument("--seeds", type=int, default=None)
    ap.add_argument("--a-ld", type=float, nargs="+", default=[0.3, 0.7], help="the ensembles' a_ld (default 0.3 0.7)")
    ap.add_argument("--patterns", type=int, nargs="*", choices=(12, 6), default=[12, 6],
                    help="the symmetric patterns to run (none: --patterns with no value)")
    ap.add_argument("--skip-ensemble", action="store_true", help="only the symmetric patterns")
    ap.add_argument("--out", default="demos/output/phase_separation_3d")
    args = ap.parse_args(argv)
    name = args.preset or ("paper" if args.paper else ("ci" if "CI" in os.environ else "small"))
    preset = dict(PRESETS[3][name])
    if args.seeds:
        preset["seeds"] = args.seeds
    comm = MPI.COMM_WORLD
    out = Path(args.out)
    if comm.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    n_steps, dt = n_steps_for(preset)
    if comm.rank == 0:
        print(f"[3D {name}] eps = {preset['eps']}, h = {preset['h']}, {preset['seeds']} seeds, "
              f"t_end = {preset['t_end']}, {n_steps} steps, {comm.size} rank(s)", flush=True)
    t0 = time.time()
    patterns(preset, out, comm, n_steps, dt, which=args.patterns)
    if not args.skip_ensemble:
        mesh_cache, results = {}, {}
        for a_ld in args.a_ld:
            runs = []
            for seed in range(preset["seeds"]):
                rows, _ = run_one(make_config(3, preset, a_ld, seed), mesh_cache, comm, n_steps=n_steps, dt=dt)
                runs.append(rows)
                if comm.rank == 0:
                    r = rows[-1]
                    print(f"  a_ld {a_ld} seed {seed}: t = {r['t']:.3g}, n_ld = {r['n_ld']}, n_lo = {r['n_lo']} "
                          f"(band count {r['n_ld_band']}, {r['n_lo_band']}), perimeter {r['perimeter']:.4g}, "
                          f"drift of ∫ζc {abs(r['mass'] - rows[0]['mass']) / abs(rows[0]['mass']):.1e} "
                          f"({time.time() - t0:.0f} s)", flush=True)
            results[a_ld] = runs
        tag = "" if sorted(args.a_ld) == [0.3, 0.7] else "_ald" + "_".join(f"{a:.1f}" for a in args.a_ld)
        summary = write_outputs(out, 3, results, comm, tag=tag)
        if comm.rank == 0:
            print_summary(summary, (10 * preset["dt_max"], preset["t_end"]))
    if comm.rank == 0:
        print(f"wrote {out} ({time.time() - t0:.0f} s)")


if __name__ == "__main__":
    main(sys.argv[1:])
