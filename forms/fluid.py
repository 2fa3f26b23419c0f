"""Step 3 of the split-step scheme: the fluid, incremental pressure-correction projection
(MODEL.md "Step 3"; paper appendix, "Temporary velocity prediction", "Pressure
correction", "Velocity and pressure update").  Taylor–Hood: P2 velocity, P1 pressure.

    (ũ − uⁿ)/Δt + ∇·(uⁿ⊗uⁿ) = (1/Re) ∇·(μ(φⁿ⁺¹) D(ũ)) − ∇pⁿ + (1/Re) Fⁿ
                               + ∇·(ζⁿ⁺¹ Pⁿ λⁿ)   [+ f, an optional body force]
    Fⁿ = gⁿ⁺¹ ∇φⁿ⁺¹ − ζⁿ⁺¹ cⁿ⁺¹ ∇ω_cⁿ⁺¹
    Δp̃ = ∇·ũ / Δt,      uⁿ⁺¹ = ũ − Δt ∇p̃,      pⁿ⁺¹ = pⁿ + p̃

with D(u) = (∇u + ∇uᵀ)/2 (no factor 2, as the paper), ζ = ζ_φ(φⁿ⁺¹) from
forms.energy, μ(φ) from forms.energy, P = I − n⊗n and n = −∇φ/|∇φ|_δ,
|∇φ|_δ = sqrt(|∇φ|² + δ²).  ρ = 1 (ρ_in = ρ_out).

Weak forms (v, q tests; v = 0 where u is Dirichlet, periodic faces cancel):

    ũ:   ∫ ũ·v/Δt + (1/Re) ∫ μ D(ũ):D(v)
           = ∫ uⁿ·v/Δt + ∫ (uⁿ⊗uⁿ):∇v − ∫ ∇pⁿ·v + (1/Re) ∫ Fⁿ·v
             − ∫ ζ λⁿ Pⁿ:∇v + ∫ f·v
    p̃:   ∫ ∇p̃·∇q = −(1/Δt) ∫ (∇·ũ) q                 (∂p̃/∂n = 0: pure Neumann)
    uⁿ⁺¹: ∫ uⁿ⁺¹·v = ∫ ũ·v − Δt ∫ ∇p̃·v               (an L² projection, P2)

Advection. ∇·(uⁿ⊗uⁿ) is explicit (as the paper) and written in its conservative
weak form −∫(uⁿ⊗uⁿ):∇v, integrated by parts: the boundary term ∮(uⁿ·n)(uⁿ·v)
vanishes because v = 0 on Dirichlet faces and cancels between periodic faces. This
is the paper's divergence form exactly (no ∇·u = 0 assumed, unlike the convective or
skew-symmetric forms, which differ from it by (∇·uⁿ)uⁿ terms), it needs no
derivative of uⁿ, and being explicit it leaves the ũ matrix symmetric positive
definite (CG + AMG) and independent of uⁿ. An explicit skew-symmetric form would not
buy energy stability anyway (that needs the advecting velocity implicit). With
Re = 3·10⁻⁴ the term is O(Re) against the viscous one and no CFL-type restriction
arises: the explicit-advection limit is Δt ≲ 2/(Re|u|²).

The pressure gradient ∇pⁿ and the correction ∇p̃ are used in strong form (P1 is
continuous, so ∇p ∈ L²); with v = 0 on the walls this equals ∫pⁿ∇·v.

The membrane terms. ∇·(ζPλ) is integrated by parts to −∫ζλP:∇v (boundary term:
v = 0 on Dirichlet faces, periodic faces cancel, and ζ ≈ 0 at the box boundary).
D(ũ) is symmetric, so μD(ũ):∇v = μD(ũ):D(v) and the viscous matrix is symmetric.
"""
from __future__ import annotations

import ufl

from femvesicle.forms.energy import ETA, mu, zeta

#: default δ in |∇φ|_δ = sqrt(|∇φ|² + δ²). On the membrane |∇φ| ≈ 1/(√2 ε_φ) ≈ 14 for
#: ε_φ = 0.05, so δ = 10⁻³ changes n there by < 10⁻⁸; where φ ≡ ±1 it gives n = 0, P = I
#: (multiplied by ζ = 0) instead of 0/0.
DELTA_N = 1e-3


def D(u):
    """Rate of strain D(u) = (∇u + ∇uᵀ)/2 (the paper's, without the factor 2)."""
    return ufl.sym(ufl.grad(u))


def normal(phi, delta=DELTA_N):
    """n = −∇φ / sqrt(|∇φ|² + δ²): the membrane normal, from the inside (φ = +1) outward."""
    grad_phi = ufl.grad(phi)
    return -grad_phi / ufl.sqrt(ufl.inner(grad_phi, grad_phi) + delta**2)


def P(phi, delta=DELTA_N):
    """P = I − n⊗n, the projection onto the membrane's tangent plane (n = ``normal``)."""
    n = normal(phi, delta)
    return ufl.Identity(len(n)) - ufl.outer(n, n)


def F(phi, g, c, omega_c, eps_phi, eta=ETA):
    """Fⁿ = gⁿ⁺¹ ∇φⁿ⁺¹ − ζⁿ⁺¹ cⁿ⁺¹ ∇ω_cⁿ⁺¹, the membrane force (multiplied by 1/Re)."""
    return g * ufl.grad(phi) - zeta(phi, eps_phi, eta) * c * ufl.grad(omega_c)


def tentative_velocity(Vu, u_n, p_n, phi, g, c, omega_c, lam_n, phi_P, dt, phys, eps_phi,
                       delta=DELTA_N, source=None, eta=ETA):
    """(a, L) of the tentative velocity ũ (module docstring):

        ∫ ũ·v/Δt + (1/Re) ∫ μ(φⁿ⁺¹) D(ũ):D(v)
          = ∫ uⁿ·v/Δt + ∫ (uⁿ⊗uⁿ):∇v − ∫ ∇pⁿ·v + (1/Re) ∫ Fⁿ·v − ∫ ζⁿ⁺¹ λⁿ Pⁿ:∇v + ∫ f·v

    Args:
        Vu: P2 vector space.
        u_n, p_n: uⁿ, pⁿ.
        phi, g, c, omega_c: φⁿ⁺¹, gⁿ⁺¹, cⁿ⁺¹, ω_cⁿ⁺¹ (after Steps 1 and 2).
        lam_n: λⁿ (from Step 4 of the previous step).
        phi_P: the φ that Pⁿ is built from (φⁿ: the one λⁿ was computed with).
        dt: Δt (a fem.Constant).
        phys: PhysicsConfig (Re, mu_ratio).
        eps_phi: ε_φ.
        delta: δ of |∇φ|_δ.
        source: optional body force f (a UFL vector; manufactured solutions), unscaled.

    a depends on φⁿ⁺¹ only through μ: it is constant when mu_ratio = 1.
    """
    u, v = ufl.TrialFunction(Vu), ufl.TestFunction(Vu)
    dx = ufl.dx(domain=Vu.mesh)
    inner, grad = ufl.inner, ufl.grad
    Re = phys.Re
    a = inner(u, v) / dt * dx + (1.0 / Re) * mu(phi, phys.mu_ratio) * inner(D(u), D(v)) * dx
    rhs = (inner(u_n, v) / dt
           + inner(ufl.outer(u_n, u_n), grad(v))
           - inner(grad(p_n), v)
           + (1.0 / Re) * inner(F(phi, g, c, omega_c, eps_phi, eta), v)
           - zeta(phi, eps_phi, eta) * lam_n * inner(P(phi_P, delta), grad(v)))
    if source is not None:
        rhs = rhs + inner(source, v)
    return a, rhs * dx


def pressure_correction(V, u_tilde, dt):
    """(a, L) of the pressure increment p̃: Δp̃ = ∇·ũ/Δt, ∂p̃/∂n = 0,

        ∫ ∇p̃·∇q = −(1/Δt) ∫ (∇·ũ) q.

    a (the P1 Laplacian) is constant; it is singular (constants) unless p is pinned.
    """
    p, q = ufl.TrialFunction(V), ufl.TestFunction(V)
    dx = ufl.dx(domain=V.mesh)
    a = ufl.inner(ufl.grad(p), ufl.grad(q)) * dx
    L = -ufl.div(u_tilde) * q / dt * dx
    return a, L


def velocity_update(Vu, u_tilde, p_tilde, dt):
    """(a, L) of uⁿ⁺¹ = ũ − Δt ∇p̃ as an L² projection onto P2:

        ∫ uⁿ⁺¹·v = ∫ ũ·v − Δt ∫ ∇p̃·v.

    a (the P2 vector mass matrix) is constant.
    """
    u, v = ufl.TrialFunction(Vu), ufl.TestFunction(Vu)
    dx = ufl.dx(domain=Vu.mesh)
    a = ufl.inner(u, v) * dx
    L = ufl.inner(u_tilde - dt * ufl.grad(p_tilde), v) * dx
    return a, L
