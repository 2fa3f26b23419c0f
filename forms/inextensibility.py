"""Step 4 of the split-step scheme: the local inextensibility multiplier λⁿ⁺¹
(MODEL.md "Step 4"; paper appendix, "Local inextensibility correction"):

    ξ ε_φ² ∇·( (φⁿ⁺¹)² ∇λⁿ⁺¹ ) + ζⁿ⁺¹ Pⁿ⁺¹ : ∇uⁿ⁺¹ = 0

with ζ = ζ_φ(φⁿ⁺¹) (forms.energy), P = I − n⊗n built from φⁿ⁺¹ (forms.fluid.P),
and uⁿ⁺¹ the velocity just projected in Step 3 (the paper writes ∇uⁿ; MODEL.md
takes the fresh uⁿ⁺¹).  Weak form, no-flux boundary ((φ)²∇λ·n_b = 0, natural;
periodic faces cancel), multiplied by −1 so the matrix is positive semidefinite:

    ξ ε_φ² ∫ (φⁿ⁺¹)² ∇λ·∇q = ∫ ζⁿ⁺¹ (Pⁿ⁺¹:∇uⁿ⁺¹) q        for all q ∈ P1.

Pure Neumann: λ is fixed up to a constant. The matrix's null space is the
constants (φ² > 0 almost everywhere). The problem is solvable only if the source
has zero integral, ∫ζ P:∇u = 0, which in the sharp limit is ∫_Γ ∇_Γ·u dS = dS/dt = 0
(no change of the total membrane area); a divergence-free u does not guarantee it.
The step therefore solves with the source's mean removed, ζP:∇u − ⟨ζP:∇u⟩
(the load vector of the constant mean is subtracted, which is mesh-independent,
unlike removing the l² mean of the vector), leaves the global area to the area
penalty M_s, and shifts λ to zero mean, ∫λ = 0.

Sign. Where the membrane is stretched (P:∇u > 0), ∇·(φ²∇λ) < 0: λ has a
maximum there, a positive tension, and its force ∇·(ζPλ) in Step 3 pulls the
membrane back.
"""
from __future__ import annotations

import ufl

from femvesicle.forms.energy import ETA, zeta
from femvesicle.forms.fluid import DELTA_N, P


def surface_divergence(u, phi, delta=DELTA_N):
    """P:∇u = ∇_Γ·u, the surface divergence of u extended off the membrane."""
    return ufl.inner(P(phi, delta), ufl.grad(u))


def inextensibility(V, phi, u, xi, eps_phi, delta=DELTA_N, eta=ETA):
    """(a, L) of λⁿ⁺¹ (module docstring):

        a = ξ ε_φ² ∫ φ² ∇λ·∇q,     L = ∫ ζ_φ(φ) (P(φ):∇u) q.

    Args:
        V: P1 scalar space.
        phi: φⁿ⁺¹.
        u: uⁿ⁺¹ (P2 vector).
        xi: ξ; eps_phi: ε_φ; delta: δ of |∇φ|_δ in P.
    """
    lam, q = ufl.TrialFunction(V), ufl.TestFunction(V)
    dx = ufl.dx(domain=V.mesh)
    a = xi * eps_phi**2 * phi**2 * ufl.inner(ufl.grad(lam), ufl.grad(q)) * dx
    L = zeta(phi, eps_phi, eta) * surface_divergence(u, phi, delta) * q * dx
    return a, L
