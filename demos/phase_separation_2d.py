"""Section 3.1 of the paper in 2D: phase separation on a fixed circle (MODEL.md V1).

Random initial c (each vertex +1 with probability a_ld, else −1) at a_ld = 0.3
and 0.7, an ensemble of seeds each; the membrane is held (u ≡ 0), κ_B = σ_S = 1,
Cn/Pe_Γ = 0.12 (Cn = 0.12, Pe_Γ = 1: with κ_B = σ_S = 1 only the ratio enters).
Writes, per a_ld, the number of l_d domains and the total perimeter ∫ζ_φζ_c
against time (ensemble min / mean / max) as CSV and PNG, and the log-log slope
of the mean domain size L = S/n against time over the coarsening regime.

    python demos/phase_separation_2d.py                 # --small (default), minutes
    python demos/phase_separation_2d.py --paper         # Ω = [−1.5, 1.5]², ε = 0.02 (cluster, mpirun)
    CI=1 python demos/phase_separation_2d.py            # seconds

Time steps grow geometrically from dt0 to dt_max: the random start relaxes on
the mesh scale (rates ~1e6), the coarsening is slow.
"""
from __future__ import annotations

import argparse
import csv
import os
import sys
import time
from pathlib import Path

import numpy as np
import ufl
from dolfinx import fem
from mpi4py import MPI

from femvesicle import config
from femvesicle.composition import run_fixed_membrane
from femvesicle.diagnostics import count_domains
from femvesicle.forms import energy as E
from femvesicle.initial import initial_state
from femvesicle.meshes.box import mesh_from_config
from femvesicle.surface import surface_domains

#: Configurations per dimension: ε_φ = ε_c, h_membrane, h_bulk, half box L, ensemble size,
#: t_end and the growing time step dt0 → dt_max.
PRESETS = {
    2: {
        "small": dict(eps=0.04, h=0.02, h_bulk=0.25, L=1.5, seeds=10, t_end=2.0, dt0=1e-5, dt_max=1e-2),
        "paper": dict(eps=0.02, h=0.01, h_bulk=0.2, L=1.5, seeds=10, t_end=5.0, dt0=1e-6, dt_max=5e-3),
        "ci": dict(eps=0.05, h=0.025, h_bulk=0.25, L=1.5, seeds=2, t_end=0.05, dt0=1e-5, dt_max=5e-3),
    },
    3: {
        "small": dict(eps=0.1, h=0.1, h_bulk=0.4, L=1.5, seeds=3, t_end=1.0, dt0=1e-4, dt_max=2e-2),
        "paper": dict(eps=0.02, h=0.0234, h_bulk=0.2, L=1.5, seeds=10, t_end=2.0, dt0=1e-6, dt_max=2e-3),
        "ci": dict(eps=0.12, h=0.2, h_bulk=0.5, L=1.5, seeds=1, t_end=0.006, dt0=1e-3, dt_max=2e-3),
        # issue 16's ε = 0.05 ensemble, h = 1.5 ε: ~38k P1 dofs, ~2 s a step with the multigrid
        # composition solver (MUMPS: ~10 s)
        "eps005": dict(eps=0.05, h=0.075, h_bulk=0.4, L=1.5, seeds=10, t_end=1.0, dt0=1e-4, dt_max=1e-2,
                       composition="mg"),
    },
}


def make_config(dim: int, preset: dict, a_ld: float, seed: int, init: str = "random", n_domains: int = 6):
    eps = preset["eps"]
    return config.from_dict({
        "mesh": {"dim": dim, "half_lengths": [preset["L"]] * dim, "h_membrane": preset["h"],
                 "h_bulk": preset["h_bulk"], "band_width": 4 * eps},
        "vesicle": {"shape": "circle" if dim == 2 else "sphere", "radius": 1.0},
        "composition": {"init": init, "a_ld": a_ld, "seed": seed, "n_domains": n_domains},
        "physics": {"Cn": 0.12, "Pe_Gamma": 1.0, "kappa_B": 1.0, "sigma_S": 1.0, "fix_membrane": True},
        "interface": {"eps_phi": eps, "eps_c": eps},
        "time": {"dt": preset["dt0"], "t_end": preset["t_end"]},
        "solver": {"composition": preset.get("composition", "direct")},
    })


def n_steps_for(preset: dict, rate: float = 1.1) -> tuple[int, callable]:
    """Number of steps and the step-size schedule dt(k) = min(dt0 rate^k, dt_max) reaching t_end."""
    dt0, dt_max, t_end = preset["dt0"], preset["dt_max"], preset["t_end"]

    def dt(k):
        return min(dt0 * rate**k, dt_max)

    t, k = 0.0, 0
    while t < t_end - 1e-12:
        k += 1
        t += dt(k)
    return k, dt


def run_one(cfg, mesh_cache: dict, comm=MPI.COMM_WORLD, n_steps=None, dt=None, snapshot=None):
    """One fixed-membrane run, a row per step (t, perimeter, E_line, area, mass, n_ld, n_lo,
    n_ld_band, n_lo_band); snapshot(state, row) after each row if given.  Returns (rows, state).

    n_ld, n_lo are counted on the membrane surface φ_h = 0 (femvesicle.surface, domains of
    at least surface.MIN_FRACTION of its area); n_ld_band, n_lo_band are the older count on
    the volumetric band |φ| < 0.9, kept for comparison: where domains are thin against the
    band it merges and splits them (issue 14, docs/regimes.md)."""
    key = (cfg.mesh, cfg.vesicle)
    if key not in mesh_cache:
        mesh_cache[key] = mesh_from_config(comm, cfg)
    mesh, _, facets = mesh_cache[key]
    state = initial_state(mesh, facets, cfg)
    i = cfg.interface
    forms = {
        "perimeter": fem.form(E.perimeter_density(state.phi, state.c, i.eps_phi, i.eps_c, cfg.physics) * ufl.dx),
        "E_line": fem.form(E.line_density(state.phi, state.c, cfg.physics, i.eps_phi, i.eps_c) * ufl.dx),
        "area": fem.form(E.zeta(state.phi, i.eps_phi) * ufl.dx),
        "mass": fem.form(E.zeta(state.phi, i.eps_phi) * state.c * ufl.dx),
    }
    rows = []

    def record(s, step=None):
        row = {"t": s.t}
        for k, f in forms.items():
            row[k] = comm.allreduce(fem.assemble_scalar(f), op=MPI.SUM)
        dom = surface_domains(s)
        row["n_ld"], row["n_lo"] = dom.n_ld, dom.n_lo
        row["n_ld_band"] = count_domains(s, +1, band=0.9)
        row["n_lo_band"] = count_domains(s, -1, band=0.9)
        rows.append(row)
        if snapshot is not None:
            snapshot(s, row)

    record(state)
    run_fixed_membrane(state, cfg, n_steps, dt=dt, callback=record)
    return rows, state


def ensemble_stats(runs: list[list[dict]], key: str):
    """(t, min, mean, max) of one column over runs sampled at the same steps."""
    n = min(len(r) for r in runs)
    t = np.array([runs[0][k]["t"] for k in range(n)])
    v = np.array([[r[k][key] for k in range(n)] for r in runs])
    return t, v.min(axis=0), v.mean(axis=0), v.max(axis=0)


def coarsening_slope(t, size, t_min, t_max):
    """Least-squares slope of log(size) against log(t) for t_min <= t <= t_max."""
    sel = (t >= t_min) & (t <= t_max) & (size > 0) & np.isfinite(size)
    if sel.sum() < 3:
        return float("nan")
    return float(np.polyfit(np.log(t[sel]), np.log(size[sel]), 1)[0])


def write_outputs(out: Path, dim: int, results: dict, comm=MPI.COMM_WORLD, tag: str = "") -> dict:
    """CSV per a_ld (ensemble statistics) and one PNG (``domains_{dim}d{tag}.png``); returns
    the summary numbers."""
    summary = {}
    if comm.rank != 0:
        return summary
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(2, len(results), figsize=(5 * len(results), 7), squeeze=False)
    for j, (a_ld, runs) in enumerate(sorted(results.items())):
        t, nmin, nmean, nmax = ensemble_stats(runs, "n_ld")
        _, pmin, pmean, pmax = ensemble_stats(runs, "perimeter")
        _, _, area, _ = ensemble_stats(runs, "area")
        _, _, nlo, _ = ensemble_stats(runs, "n_lo")
        _, _, nld_band, _ = ensemble_stats(runs, "n_ld_band")
        with open(out / f"domains_{dim}d_ald{a_ld:.1f}.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["t", "n_ld_min", "n_ld_mean", "n_ld_max", "perimeter_min", "perimeter_mean",
                        "perimeter_max", "n_lo_mean", "area", "n_ld_band_mean"])
            for k in range(t.size):
                w.writerow([f"{t[k]:.6g}", int(nmin[k]), f"{nmean[k]:.4g}", int(nmax[k]), f"{pmin[k]:.6g}",
                            f"{pmean[k]:.6g}", f"{pmax[k]:.6g}", f"{nlo[k]:.4g}", f"{area[k]:.6g}",
                            f"{nld_band[k]:.4g}"])
        for ax, (lo, mid, hi, name) in zip(axes[:, j], [(nmin, nmean, nmax, "number of l_d domains"),
                                                        (pmin, pmean, pmax, "total perimeter ∫ζ_φζ_c")]):
            ax.plot(t[1:], mid[1:], "b-", label="mean")
            ax.plot(t[1:], lo[1:], "g-", label="min")
            ax.plot(t[1:], hi[1:], "r-", label="max")
            ax.set_xscale("log")
            ax.set_xlabel("t")
            ax.set_ylabel(name)
            ax.set_title(f"{dim}D, a_ld = {a_ld:.1f}, {len(runs)} seeds")
            ax.legend()
        # Mean domain size: membrane area per interface, S / perimeter (2D: length per
        # interface point), and S / number of l_d domains.
        size_p = area / pmean
        size_n = area / np.maximum(nmean, 1e-300)
        summary[a_ld] = {"t": t, "n_mean": nmean, "n_min": nmin, "n_max": nmax, "p_mean": pmean,
                         "size_p": size_p, "size_n": size_n}
    fig.tight_layout()
    fig.savefig(out / f"domains_{dim}d{tag}.png", dpi=120)
    plt.close(fig)
    return summary


def print_summary(summary: dict, t_fit: tuple[float, float]):
    for a_ld, s in sorted(summary.items()):
        t = s["t"]
        print(f"a_ld = {a_ld:.1f}")
        print("        t   n_ld min/mean/max   perimeter(mean)")
        idx = np.unique(np.geomspace(1, t.size - 1, 14).astype(int))
        for k in idx:
            print(f"  {t[k]:9.4g}   {int(s['n_min'][k]):3d} {s['n_mean'][k]:6.2f} {int(s['n_max'][k]):3d}   {s['p_mean'][k]:9.4f}")
        sp = coarsening_slope(t, s["size_p"], *t_fit)
        sn = coarsening_slope(t, s["size_n"], *t_fit)
        print(f"  log-log slope of S/perimeter vs t on [{t_fit[0]:g}, {t_fit[1]:g}]: {sp:.3f};"
              f" of S/n_ld: {sn:.3f}")


def main(dim: int = 2, argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--small", action="store_true", help="default: runs here in minutes")
    g.add_argument("--paper", action="store_true", help="the paper's Ω and ε (cluster)")
    ap.add_argument("--seeds", type=int, default=None, help="ensemble size (default: preset)")
    ap.add_argument("--out", default=f"demos/output/phase_separation_{dim}d")
    args = ap.parse_args(argv)
    name = "paper" if args.paper else ("ci" if "CI" in os.environ else "small")
    preset = dict(PRESETS[dim][name])
    if args.seeds:
        preset["seeds"] = args.seeds
    comm = MPI.COMM_WORLD
    n_steps, dt = n_steps_for(preset)
    if comm.rank == 0:
        print(f"[{dim}D {name}] eps = {preset['eps']}, h = {preset['h']}, {preset['seeds']} seeds, "
              f"t_end = {preset['t_end']}, {n_steps} steps, {comm.size} rank(s)", flush=True)
    mesh_cache = {}
    results = {}
    t0 = time.time()
    for a_ld in (0.3, 0.7):
        runs = []
        for seed in range(preset["seeds"]):
            cfg = make_config(dim, preset, a_ld, seed)
            rows, _ = run_one(cfg, mesh_cache, comm, n_steps=n_steps, dt=dt)
            runs.append(rows)
            if comm.rank == 0:
                r = rows[-1]
                print(f"  a_ld {a_ld} seed {seed}: t = {r['t']:.3g}, n_ld = {r['n_ld']}, n_lo = {r['n_lo']}, "
                      f"perimeter {r['perimeter']:.4g}, drift of ∫ζc {abs(r['mass'] - rows[0]['mass']) / abs(rows[0]['mass']):.1e}"
                      f" ({time.time() - t0:.0f} s)", flush=True)
        results[a_ld] = runs
    summary = write_outputs(Path(args.out), dim, results, comm)
    if comm.rank == 0:
        print_summary(summary, (10 * preset["dt_max"], preset["t_end"]))
        print(f"wrote {args.out}/domains_{dim}d.png and CSV ({time.time() - t0:.0f} s)")
    return results


if __name__ == "__main__":
    main(2, sys.argv[1:])
