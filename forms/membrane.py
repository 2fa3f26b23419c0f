"""Step 1 of the split-step scheme: the membrane (φ, ω, g)ⁿ⁺¹ (MODEL.md, "Step 1").

One linear system on Pk × Pk × Pk (k = ``mesh.degree``, 1 or 2), with f' and f'' linearized about φⁿ by a
first-order Taylor expansion, and everything that depends on c, ω_c, u and on
the area S taken at tⁿ:

    (φⁿ⁺¹ − φⁿ)/Δt + ∇·(φⁿ uⁿ) = (1/Pe) ∇·( m(φⁿ) ∇gⁿ⁺¹ )
    gⁿ⁺¹ = bⁿ ωⁿ⁺¹ + (1/Ca)[ κ(cⁿ) η f''(φⁿ)/ε² ωⁿ⁺¹ − η Δ(κ(cⁿ) ωⁿ⁺¹) ] − η ε ∇bⁿ·∇φⁿ
    ωⁿ⁺¹ = η [ (f'(φⁿ) + f''(φⁿ)(φⁿ⁺¹ − φⁿ))/ε − ε Δφⁿ⁺¹ ]
    bⁿ   = −ω_cⁿ cⁿ + Cn ζ_c(cⁿ) + M_s (S(φⁿ) − S₀)/S₀ + Cs σ(cⁿ)

Every derivative here comes from forms/energy.py: f', f'' from ``f``, the bending
term of g from ``bending_density`` (``bending_variation``), the tensions from
``tension_density`` and ``area_tension``.

(ε = ε_φ, η = η_φ).  bⁿ splits into a field and a number,

    bⁿ = b̃ⁿ + τⁿ,   b̃ⁿ = −ω_cⁿ cⁿ + Cn ζ_c(cⁿ) + Cs σ(cⁿ),   τⁿ = M_s (S(φⁿ) − S₀)/S₀,

b̃ⁿ contains |∇cⁿ|² (in ζ_c), so it is L²-projected to Pk (``b_expression``)
before ∇bⁿ = ∇b̃ⁿ is taken; τⁿ is a ``fem.Constant`` (the constant is exact in
Pk, so b̃ₕ + τ is the projection of bⁿ).  Δt is a ``fem.Constant`` too: the
forms compile once and only the constants and coefficients change per step.

Weak form, tests (v, q, r) for the (φ, ω, g) rows, no-flux natural BCs
(m∇g·n = 0, ∇φ·n = 0, ∇(κω)·n = 0), the φ row multiplied by Δt:

    ∫ φ v + Δt/Pe ∫ m(φⁿ) ∇g·∇v                    = ∫ φⁿ v − Δt ∫ ∇·(φⁿuⁿ) v
    ∫ ω q − η ∫ [ f''(φⁿ) φ q/ε + ε ∇φ·∇q ]        = η ∫ (f'(φⁿ) − f''(φⁿ) φⁿ) q/ε
    ∫ g r − ∫ bⁿ ω r − (1/Ca) ∫ [ κ η f''(φⁿ)/ε² ω r + η ∇(κω)·∇r ]
                                                   = − η ε ∫ (∇b̃ⁿ·∇φⁿ) r

The advection term is kept in divergence form (not integrated by parts), as
the scheme writes it; with ∇·u = 0 and φ = −1 on the walls its integral is
−∫u·n = 0, so ∫φ is conserved.
"""
from __future__ import annotations

import ufl

from femvesicle.forms import energy as E
from femvesicle.forms.energy import ETA, fprime, fsecond, mobility


def mixed_element(mesh, degree: int = 1) -> ufl.MixedElement:
    """Pk × Pk × Pk for (φ, ω, g), k = degree (the State's ``V``)."""
    Pk = ufl.FiniteElement("Lagrange", mesh.ufl_cell(), degree)
    return ufl.MixedElement([Pk, Pk, Pk])


def quadrature_degree(degree: int) -> int | None:
    """Quadrature of the membrane forms: UFL's estimate for P1 (as before); for P2, 4k = 8.

    UFL estimates 10 for P2 (m(φⁿ)∇g·∇v is of degree 4k + 2k − 2): degree 8 is
    exact for every mass-type term with one nonlinear coefficient of degree 2k
    and under-integrates only the quartic mobility and f''(φⁿ)·κ products."""
    return None if degree == 1 else 4 * degree


def b_expression(c, omega_c, phys, eps_c):
    """b̃ⁿ = −ω_cⁿ cⁿ + Cs σ(cⁿ) + Cn ζ_c(cⁿ): bⁿ without the area-penalty tension τⁿ.

    Cs σ + Cn ζ_c is ∂/∂ζ_φ of the surface and line energies (``energy.tension_density``);
    −ω_c c is the change of the composition energy when φ moves at fixed ζ_φ c (the
    conserved quantity). Uniform c = ±1 with ω_c = 0 gives the constant Cs σ(±1)."""
    return -omega_c * c + E.tension_density(c, phys, eps_c)


def membrane_form(W, phi_n, c_n, u_n, b_n, tau, dt, phys, eps, eta=ETA, qdeg: int | None = None,
                  inflow: bool = False, phi_in: float = -1.0):
    """Bilinear and linear forms (a, L) of Step 1 on the mixed space W = Pk³.

    Args:
        W: mixed space (φ, ω, g).
        phi_n, c_n: φⁿ, cⁿ (Pk functions).
        u_n: uⁿ (vector function; zero in no-flow runs).
        b_n: b̃ⁿ projected to Pk (see ``b_expression``).
        tau: τⁿ = M_s (S(φⁿ) − S₀)/S₀ as a fem.Constant.
        dt: Δt as a fem.Constant.
        phys: PhysicsConfig (Pe, Ca, κ_B).
        eps: ε_φ.
        qdeg: quadrature degree (None: UFL's estimate; see ``quadrature_degree``).
        inflow: the box has in- and outflow faces (box_shear: u = (γy, 0) on x = ±L):
            the transport takes the upwind value φ_in there, ∫∇·(φⁿuⁿ)v +
            ∫_∂Ω min(uⁿ·n, 0)(φ_in − φⁿ) v ds. Without it the inflow value is free and
            explicit Galerkin transport is unstable there (docs/coupled.md).
        phi_in: φ of the fluid flowing in (−1: outside the vesicle).

    Returns (a, L) as UFL forms; see the module docstring for the equations.
    """
    v = ufl.TestFunctions(W)[0]
    dx = ufl.dx(domain=W.mesh, metadata={} if qdeg is None else {"quadrature_degree": qdeg})
    a, L = cahn_hilliard_rows(ufl.TrialFunctions(W), ufl.TestFunctions(W), phi_n, c_n, b_n, tau, dt,
                              phys, eps, eta, dx)
    # + ∇·(φⁿuⁿ), explicit, times Δt
    L -= dt * ufl.div(phi_n * u_n) * v * dx
    if inflow:
        L += inflow_correction(u_n, phi_n, v, dt, phi_in)
    return a, L


def cahn_hilliard_rows(trials, tests, phi_n, c_n, b_n, tau, dt, phys, eps, eta, dx):
    """(a, L) of the three rows of Step 1 without the transport term (shared by the
    split and the coupled steps); the φ row is multiplied by Δt:

        ∫ φ v + Δt/Pe ∫ m(φⁿ) ∇g·∇v                 = ∫ φⁿ v
        ∫ ω q − η ∫ [ f''(φⁿ) φ q/ε + ε ∇φ·∇q ]     = η ∫ (f'(φⁿ) − f''(φⁿ) φⁿ) q/ε
        ∫ g r − ∫ (b̃ⁿ + τ) ω r − bending_variation = − η ε ∫ (∇b̃ⁿ·∇φⁿ) r
    """
    (phi, om, g), (v, q, r) = trials, tests
    grad, inner = ufl.grad, ufl.inner
    m = mobility(phi_n)
    f1, f2 = fprime(phi_n), fsecond(phi_n)
    b = b_n + tau

    # (φ − φⁿ)/Δt = (1/Pe) ∇·(m ∇g), times Δt
    a_phi = phi * v * dx + dt / phys.Pe * m * inner(grad(g), grad(v)) * dx
    L_phi = phi_n * v * dx
    # ω = η[(f'(φⁿ) + f''(φⁿ)(φ − φⁿ))/ε − εΔφ]
    a_om = om * q * dx - eta * (f2 * phi * q / eps + eps * inner(grad(phi), grad(q))) * dx
    L_om = eta * (f1 - f2 * phi_n) * q / eps * dx
    # g = b ω + δE_bend/δφ (through ω, with κ(cⁿ)) − η ε ∇b·∇φⁿ
    a_g = (g * r - b * om * r - bending_variation(phi_n, om, c_n, r, phys, eps, eta)) * dx
    L_g = -eta * eps * inner(grad(b_n), grad(phi_n)) * r * dx
    return a_phi + a_om + a_g, L_phi + L_om + L_g


def inflow_correction(u_b, phi_n, v, dt, phi_in: float = -1.0):
    """The upwind inflow term of the transport, times Δt, on the right-hand side:

        − Δt ∫_∂Ω min(u_b·n, 0)(φ_in − φⁿ) v ds

    u_b: the velocity on the boundary (box_shear: the wall velocity). Where fluid
    enters (u_b·n < 0) the transport then carries φ_in instead of the free φⁿ."""
    n = ufl.FacetNormal(phi_n.ufl_function_space().mesh)
    return -dt * ufl.min_value(ufl.dot(u_b, n), 0.0) * (phi_in - phi_n) * v * ufl.ds


def bending_variation(phi_n, om, c_n, r, phys, eps, eta=ETA):
    """The bending energy's δ/δφ through ω, tested with r, linearized about φⁿ:

        η ∫ ( f''(φⁿ) r X/ε + ε ∇r·∇X ),   X = ∂e_bend/∂ω = κ(cⁿ) ω/(ε Ca)

    i.e. (1/Ca)[κ η f''(φⁿ) ω/ε² − η Δ(κω)] in strong form. X comes from the
    bending law (``energy.bending_density``) by UFL differentiation."""
    X = E.d(lambda w: E.bending_density(w, c_n, phys, eps), om)
    return E.omega_variation(phi_n, X, r, eps, eta)
