"""The implicitly coupled membrane–flow step (solver.coupling = "implicit", docs/coupled.md).

Backward Euler in (u, p, φ, ω, g, λ)ⁿ⁺¹ on P2ᵈ × P1 × Pk⁴ (Taylor–Hood for u, p;
k = mesh.degree), solved as one nonlinear system per step by Newton's method with
the exact Jacobian (``ufl.derivative`` of ``coupled_residual``). c, ω_c (the
composition step follows), b̃ⁿ and the explicit penalty tension are from tⁿ. The
momentum equation is multiplied by Re (viscous units: p̂ = Re p, λ̂ = Re λ):

    Re (u − uⁿ)/Δt + Re ∇·(uⁿ⊗uⁿ) = ∇·(μ(φ)D(u)) − ∇p̂ + ∇·(ζ(φ)P(φ)λ̂) − φ∇g − ζ(φ)cⁿ∇ω_cⁿ
    ∇·u = 0
    (φ − φⁿ)/Δt + ∇·(φu) = (1/Pe) ∇·(m(φ)∇g)
    ω = η (f'(φ)/ε − εΔφ)
    g = (b̃ⁿ + τ) ω + δE_bend/δφ − η ε ∇b̃ⁿ·∇φ        (as Step 1, at φ = φⁿ⁺¹)
    ξ ε_φ² ∇·(φ²∇λ̂) + ζ(φ) P(φ):∇u = 0

and, with the area multiplier, τ = τⁿ_pen + τ_S with S(φⁿ⁺¹) = S₀ (one more scalar
unknown, a Schur step in each Newton iteration, femvesicle/coupled.py).

The transport ∇·(φu) tested with ψ and the force −φ∇g (= g∇φ − ∇(φg): the paper's
g∇φ up to a pressure gradient) tested with v are one form T(u; ψ) = ∫∇·(φu)ψ with
its arguments exchanged: testing the φ row with g and the momentum with Δt·u cancels
them exactly, at the same φⁿ⁺¹, whatever Δt (the discrete energy law in
docs/coupled.md). The λ̂ row is the transpose of λ̂'s momentum term minus
C = ξε²∫φ²∇λ̂·∇w, so λ̂ only dissipates (∫ζPλ̂:∇u = λ̂ᵀCλ̂ ≥ 0). ∫φ is conserved
exactly (ψ = 1: ∫∇·(φu) = ∮φu·n = 0 on walls and periodic faces).

Weak residual, tests (v, q, ψ, χ, r, w), v = 0 on Dirichlet walls::

    ∫ Re (u − uⁿ)·v/Δt − Re (uⁿ⊗uⁿ):∇v + μ D(u):D(v) − p̂ ∇·v + λ̂ ζ P:∇v − ∇·(φv) g
        + ζ cⁿ ∇ω_cⁿ·v − q ∇·u
    + ∫ (φ − φⁿ) ψ + Δt ∇·(φu) ψ + Δt/Pe m(φ) ∇g·∇ψ  [− box_shear inflow]
    + ∫ ω χ − η (f'(φ) χ/ε + ε ∇φ·∇χ)
    + ∫ g r − (b̃ⁿ + τ) ω r − bending_variation(φ; ω, r) + η ε ∇b̃ⁿ·∇φ r
    + ∫ ζ P:∇u w − ξ ε² φ² ∇λ̂·∇w = 0
"""
from __future__ import annotations

import ufl

from femvesicle.forms import energy as E
from femvesicle.forms.fluid import D, P
from femvesicle.forms.membrane import bending_variation, inflow_correction

#: The unknowns, in the order of the mixed space (and of the fieldsplit names).
FIELDS = ("u", "p", "phi", "omega", "g", "lam")


def mixed_element(mesh, degree: int = 1) -> ufl.MixedElement:
    """P2ᵈ × P1 × Pk × Pk × Pk × Pk for (u, p, φ, ω, g, λ), k = degree."""
    cell = mesh.ufl_cell()
    Pk = ufl.FiniteElement("Lagrange", cell, degree)
    return ufl.MixedElement([ufl.VectorElement("Lagrange", cell, 2), ufl.FiniteElement("Lagrange", cell, 1),
                             Pk, Pk, Pk, Pk])


def transport(phi, u, psi):
    """T(u; ψ) = ∇·(φu) ψ: the φ transport by u, and (as −T(v; g)) the force on the fluid."""
    return ufl.div(phi * u) * psi


def coupled_residual(W, w, s, b_n, tau, dt, phys, eps, qdeg: int | None = None, u_inflow=None):
    """The residual F(w; tests) of the fully implicit coupled step on W (``mixed_element``):
    backward Euler in (u, p, φ, ω, g, λ), with φ at tⁿ⁺¹ everywhere (geometry of the
    coupling terms, f', f'', ζ, P, μ, m); c, ω_c, b̃ and τ from the step's start.

    Args:
        w: the unknown (a Function on W; its split gives u, p̂, φ, ω, g, λ̂).
        s: the State (φⁿ, cⁿ, ω_cⁿ, uⁿ are read from it).
        b_n, tau: b̃ⁿ projected to Pk and the tension τ (a Constant: the penalty's and
            the area multiplier's).
        dt: Δt (fem.Constant).
        phys: PhysicsConfig (Re, Pe, Ca, κ_B, mu_ratio, xi).
        eps: ε_φ.
        qdeg: quadrature degree (None: UFL's estimate).
        u_inflow: the wall velocity on in/outflow faces (box_shear), or None.
    """
    u, p, phi, om, g, lam = ufl.split(w)
    v, q, psi, chi, r, wl = ufl.TestFunctions(W)
    mesh = W.mesh
    dx = ufl.dx(domain=mesh, metadata={} if qdeg is None else {"quadrature_degree": qdeg})
    inner, grad, div = ufl.inner, ufl.grad, ufl.div
    Re, eta = phys.Re, E.ETA
    z, Pn = E.zeta(phi, eps), P(phi)
    # membrane rows (the φ row times Δt)
    F = ((phi - s.phi) * psi + dt * transport(phi, u, psi) + dt / phys.Pe * E.mobility(phi) * inner(grad(g), grad(psi))
         + om * chi - E.omega_rhs(phi, chi, eps, eta)
         + g * r - (b_n + tau) * om * r - bending_variation(phi, om, s.c, r, phys, eps, eta)
         + eta * eps * inner(grad(b_n), grad(phi)) * r) * dx
    if u_inflow is not None:
        F -= inflow_correction(u_inflow, s.phi, psi, dt)
    # momentum (× Re), continuity, local inextensibility
    F += (Re / dt * inner(u - s.u, v) - Re * inner(ufl.outer(s.u, s.u), grad(v))
          + E.mu(phi, phys.mu_ratio) * inner(D(u), D(v)) - p * div(v)
          + lam * z * inner(Pn, grad(v)) - transport(phi, v, g) + z * s.c * inner(grad(s.omega_c), v)
          - q * div(u)
          + z * inner(Pn, grad(u)) * wl - phys.xi * eps**2 * phi**2 * inner(grad(lam), grad(wl))) * dx
    return F


def area_column(W, w):
    """−∂F/∂τ = ∫ ω r: the g-row column of the area tension τ at the iterate w (the
    response x₁ to it, J x₁ = −∂F/∂τ, is the change of w per unit δτ)."""
    r = ufl.TestFunctions(W)[FIELDS.index("g")]
    return ufl.split(w)[FIELDS.index("omega")] * r * ufl.dx(domain=W.mesh)


def area_functional(dphi, phi_k, eps, mesh):
    """ℓ(δφ) = ∫ ω_S δφ = δS[δφ] at φᵏ: the linearized area is S(φᵏ) + ℓ(δφ)."""
    return E.omega_rhs(phi_k, dphi, eps) * ufl.dx(domain=mesh)
