"""The discrete bending energy of a rotated vesicle on a fixed mesh: how strongly the grid
holds a shape at low Ca (docs/implicit.md, "Grid pinning at low Ca").

    .venv/bin/python benchmarks/grid_pinning.py [CONFIG] [--angles 0 30 3] [--set KEY=VALUE ...]
                                                [--meshes band uniform]

The continuous energy of a rigidly rotated membrane does not depend on the angle θ; the
discrete one does. For each mesh (built once, round the config's vesicle at angle 0:
``band`` and ``uniform`` are the config's mesh with ``mesh.refine`` set to each) the
script puts the initial profile φ at angle θ on it, takes ω as the L² projection of
η(f'(φ_h)/ε − εΔφ_h) (the discrete ω of the membrane step; ``set_omega(..., "projection")``)
and prints

    E_b(θ) = (1/Ca) ∫ κ(c) ω²/(2ε)          (homogeneous: κ = 1)

with its spread max − min over θ and the largest slope |dE_b/dθ| per radian (central
differences), against the shear's torque scale T = 2 μ γ̇ A (A the enclosed area; the
viscous torque on a rigid body of area A in unit shear, up to a shape factor of order
one): the pinning number P = max|dE_b/dθ| / T. The slope scales with 1/Ca, T does not.
Calibrated on the 2D V3 analogue's homogeneous control (docs/implicit.md): every run with
P ≤ 2 (measured 0.23–1.97) reached the tank-treading angle (≈ 20°), every run with P ≥ 6.9
(6.9–10.7) stopped short of it (at 0.3°–9.5°). The analytic profile is not the discrete equilibrium, so P is an
indicator to compare meshes with, not a force balance.
"""
from __future__ import annotations

import argparse

import numpy as np
import ufl
from mpi4py import MPI

from femvesicle import config
from femvesicle.initial import initial_state, set_omega, set_phi
from femvesicle.meshes.box import mesh_from_config
from femvesicle.state import integrate

DEFAULT = "configs/sweeps/v3_2d_log.toml"
#: P below which every calibration run rotated freely, above which every one was held (the
#: lowest held run had P = 6.90, rounded down).
P_FREE, P_PINNED = 2.0, 6.8


def landscape(cfg, angles):
    """E_b(θ)·Ca (the Ca-free part) for θ in ``angles`` on the mesh of ``cfg``; the enclosed
    area at θ = cfg's angle."""
    msh, _, ft = mesh_from_config(MPI.COMM_WORLD, cfg)
    state = initial_state(msh, ft, cfg)
    eps = cfg.interface.eps_phi
    area = integrate(state.comm, 0.5 * (1 + state.phi) * ufl.dx)
    n_cells = msh.topology.index_map(msh.topology.dim).size_global
    out = []
    for a in angles:
        c = cfg.replace(vesicle={"angle_deg": float(a)})
        set_phi(state, c)
        set_omega(state, c, method="projection")
        out.append(integrate(state.comm, state.omega**2 / (2 * eps) * ufl.dx))
    return np.array(out), area, n_cells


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
    cfg = cfg.replace(vesicle={"angle_deg": 0.0}, mesh={"adapt": False})
    a0, a1, da = args.angles
    angles = np.arange(a0, a1 + 0.5 * da, da)
    rank0 = MPI.COMM_WORLD.rank == 0
    if rank0:
        print(f"eps = {cfg.interface.eps_phi}, h_membrane = {cfg.mesh.h_membrane}, "
              f"h_bulk = {cfg.mesh.h_bulk}, band = {cfg.mesh.band_width}, degree {cfg.mesh.degree}")
    for kind in args.meshes:
        c = cfg.replace(mesh={"refine": kind})
        E, area, n_cells = landscape(c, angles)
        slope = np.abs(np.gradient(E, np.radians(angles)))
        torque = 2 * cfg.physics.mu_ratio * cfg.physics.gamma * area
        if rank0:
            print(f"\n{kind} mesh ({n_cells} cells), Ca·E_b(θ):")
            print("  θ      " + " ".join(f"{a:7.1f}" for a in angles))
            print("  Ca·E_b " + " ".join(f"{e:7.4f}" for e in E))
            print(f"  spread {E.max() - E.min():.4g} ({100 * (E.max() - E.min()) / E.mean():.2f} %), "
                  f"largest |d(Ca·E_b)/dθ| {slope.max():.4g} per rad; torque scale T = 2μγ̇A = {torque:.3g}")
            for Ca in args.Ca:
                P = slope.max() / (Ca * torque)
                verdict = "free" if P < P_FREE else ("pinned" if P > P_PINNED else "in between")
                print(f"  Ca = {Ca:<6g} P = {P:6.3g}  ({verdict})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
