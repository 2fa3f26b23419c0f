"""Grid pinning: how strongly a fixed mesh holds a membrane at one angle (docs/implicit.md,
"Grid pinning at low Ca").

The continuous bending energy of a rigidly rotated membrane does not depend on the angle θ;
the discrete one does, by an amount that scales with 1/Ca while the shear's torque does not.
:func:`bending_landscape` puts the initial profile φ at angles θ on one fixed mesh (built
round the config's vesicle at angle 0), takes ω as the L² projection of η(f'(φ_h)/ε − εΔφ_h)
(``set_omega(..., "projection")``) and returns

    Ca·E_b(θ) = ∫ ω²/(2ε)                       (κ = 1: the homogeneous membrane)

The pinning number

    P = max_θ |d E_b/dθ| / T,    T = 2 μ γ̇ A     (A the enclosed area, or volume in 3D)

compares its roughness with the viscous torque scale on a rigid body of that size in unit
shear. It is an indicator to rank meshes with, not a force balance (the analytic profile is
not the discrete equilibrium). Calibrated on the 2D V3 analogue's homogeneous control: every
run with P <= 1.97 reached the tank-treading angle (about 20°), every run with P >= 6.90
stopped short of it (0.3°–9.5°).
"""
from __future__ import annotations

import numpy as np
import ufl
from mpi4py import MPI

#: P below which every calibration run rotated freely, above which every one was held (the
#: lowest held run had P = 6.90, rounded down).
P_FREE, P_PINNED = 2.0, 6.8


def bending_landscape(cfg, angles, comm=MPI.COMM_WORLD) -> dict:
    """Ca·E_b(θ) for θ (degrees) in ``angles`` on the mesh of ``cfg`` built with its vesicle at
    angle 0. Returns {"angles", "E" (array), "area", "cells", "slope" (max |dE/dθ| per
    radian, central differences)} (collective)."""
    from femvesicle.initial import initial_state, set_omega, set_phi
    from femvesicle.meshes.box import mesh_from_config
    from femvesicle.state import integrate

    angles = np.asarray(angles, dtype=float)
    if angles.size < 3 or np.any(np.diff(angles) <= 0):
        raise ValueError(f"angles must be at least 3 increasing values, got {angles.tolist()}")
    cfg = cfg.replace(vesicle={"angle_deg": 0.0}, mesh={"adapt": False})
    msh, _, ft = mesh_from_config(comm, cfg)
    state = initial_state(msh, ft, cfg)
    eps = cfg.interface.eps_phi
    area = integrate(state.comm, 0.5 * (1 + state.phi) * ufl.dx)
    E = []
    for a in angles:
        c = cfg.replace(vesicle={"angle_deg": float(a)})
        set_phi(state, c)
        set_omega(state, c, method="projection")
        E.append(integrate(state.comm, state.omega**2 / (2 * eps) * ufl.dx))
    E = np.array(E)
    return {"angles": angles, "E": E, "area": area,
            "cells": msh.topology.index_map(msh.topology.dim).size_global,
            "slope": float(np.abs(np.gradient(E, np.radians(angles))).max())}


def torque_scale(cfg, area: float) -> float:
    """T = 2 μ γ̇ A: the viscous torque scale on a rigid body of area (volume) A in the shear."""
    return 2.0 * cfg.physics.mu_ratio * cfg.physics.gamma * area


def pinning_number(landscape: dict, cfg, Ca: float | None = None) -> float:
    """P = max|dE_b/dθ| / T at ``Ca`` (default: the config's)."""
    Ca = cfg.physics.Ca if Ca is None else Ca
    return landscape["slope"] / (Ca * torque_scale(cfg, landscape["area"]))


def verdict(P: float) -> str:
    return "free" if P < P_FREE else ("pinned" if P > P_PINNED else "in between")


__all__ = ["bending_landscape", "pinning_number", "torque_scale", "verdict", "P_FREE", "P_PINNED"]
