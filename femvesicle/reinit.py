"""Reinitialization of the profile tails of φ (``interface.reinit_every``, docs/implicit.md).

The degenerate mobility m(φ) = (1 − φ²)² of the paper vanishes where |φ| → 1, so the
exponential tails of the profile, φ ± 1 ~ 2e^{−√2 d/ε}, are only advected: in steady
tank treading the outer shear flow draws them out at the tips into long streaks (the
φ = −0.99 level set reached the box ends by t = 4, ε = 0.1). Nothing relaxes them; they
carry ω ≠ 0, so E_bend grows (+7 % per shear time on tank_treading_2d), they pull mass
out of the vesicle (the area of φ > 0 fell by 0.9 % over t = 8) and they bias the
(1 + φ)/2-weighted gyration tensor (θ fell by 0.5° per shear time while the φ = 0
contour kept its angle to 0.3°). Refining the mesh at fixed ε does not change it
(h = ε/2: the same E_bend at t = 2.5), so it is the diffuse model, not the
discretization.

``reinitialize_tails`` replaces the tails by the equilibrium profile of the current
membrane and leaves the membrane itself alone:

    φ ← (1 − w) φ + w tanh(−s d/(√2 ε)),   w = smoothstep(|φ|; φ₁, φ₂)

with d the distance to the φ = 0 crossings (adapt.MembraneDistance), s = sign(φ),
(φ₁, φ₂) = (0.9, 0.97): the core |φ| < 0.9, where the membrane and its curvature are,
is untouched. ∫φ and ∫ζ_φ c are then restored exactly (transfer.restore_conservation,
a correction in the membrane layer), as after a re-mesh: what a streak took out of the
vesicle goes back into its membrane layer. The free energy is not guaranteed to fall: on
an equilibrium profile (coarse 2D ellipse, ε = 0.1) one reset moved φ by ≤ 1.9·10⁻³ and
the surface energy ∫ζ_φ by +4.5·10⁻⁵ relative (the discrete φ = 0 set's distance is not
the analytic one); the energy law of docs/implicit.md holds between resets.
"""
from __future__ import annotations

import math

import numpy as np
from mpi4py import MPI

from femvesicle.transfer import conserved, restore_conservation

#: |φ| below PHI_CORE is left alone; above PHI_TAIL φ is the equilibrium profile.
PHI_CORE, PHI_TAIL = 0.9, 0.97


def _smoothstep(x, a, b):
    s = np.clip((x - a) / (b - a), 0.0, 1.0)
    return s * s * (3 - 2 * s)


def reinitialize_tails(state, cfg) -> dict:
    """Reset the tails of state.phi to the equilibrium profile of its φ = 0 set (module
    docstring); returns the largest change of φ and the conservation restoration. Collective."""
    from femvesicle.adapt import MembraneDistance

    eps = cfg.interface.eps_phi
    before = conserved(state, eps)
    phi = state.phi
    dist = MembraneDistance(phi)
    X = phi.function_space.tabulate_dof_coordinates()
    d = dist(X)
    f = phi.x.array
    eq = np.sign(f) * np.tanh(d / (math.sqrt(2.0) * eps))  # +1 inside, −1 outside
    w = _smoothstep(np.abs(f), PHI_CORE, PHI_TAIL)
    new = (1 - w) * f + w * eq
    change = float(np.abs(new - f).max()) if f.size else 0.0
    phi.x.array[:] = new
    phi.x.scatter_forward()
    res = restore_conservation(state, before, eps)
    return {"max_change": state.comm.allreduce(change, op=MPI.MAX), **res}
