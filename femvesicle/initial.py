"""Initial states: the membrane φ from a signed distance, the composition c.

φ = tanh(−d/(√2 ε_φ)) (the equilibrium profile of f, default) or the paper's
wider tanh(−d/(2√2 ε_φ)) (``vesicle.profile = "paper"``), d the signed
distance to the circle/ellipse/sphere/ellipsoid (femvesicle.geometry).

c (``composition.init``):

- ``uniform``: c ≡ 2 a_ld − 1.
- ``random``: each mesh vertex independently +1 with probability a_ld, else −1
  (MODEL.md V1). The numbers are drawn over the mesh's *input* node numbering,
  so the field is identical for any number of MPI ranks. With ``mesh.degree = 2``
  the P2 field is the interpolant of that P1 vertex field (``random_c``).
- ``caps``: c = tanh((x₁ − x*)/(√2 ε_c)) (one l_d cap at the +x tip) or
  tanh((|x₁| − x*)/(√2 ε_c)) (caps at both tips), x₁ the body-frame long-axis
  coordinate, x* found by bisection so that ∫ζ_φ (1+c)/2 / ∫ζ_φ = a_ld.
- ``domains``: N l_o domains (c = −1) centred on symmetric directions (3D:
  octahedron N = 6, icosahedron N = 12; 2D: N equally spaced angles) of angular
  radius α, found by bisection so that the l_o fraction is 1 − a_ld.
"""
from __future__ import annotations

import math

import numpy as np
import ufl
from dolfinx import fem

from femvesicle import geometry
from femvesicle.forms.energy import ETA, omega_rhs, zeta
from femvesicle.state import State, integrate, solve_mass

SQRT2 = math.sqrt(2.0)


def phi_profile(d: np.ndarray, eps: float, profile: str = "equilibrium") -> np.ndarray:
    """φ(d) for signed distance d (negative inside): +1 inside, −1 outside."""
    width = SQRT2 * eps if profile == "equilibrium" else 2 * SQRT2 * eps
    return np.tanh(-d / width)


def set_phi(state: State, cfg) -> None:
    dim = state.dim
    v, eps = cfg.vesicle, cfg.interface.eps_phi
    far = 40 * SQRT2 * eps  # tanh saturates to ±1 in double precision well before
    state.phi.interpolate(lambda x: phi_profile(geometry.signed_distance(x, v, dim, far), eps, v.profile))
    state.phi.x.scatter_forward()


def omega_profile(x: np.ndarray, cfg, dim: int, h: float = 1e-4) -> np.ndarray:
    """ω = η (f'(φ)/ε − εΔφ) of the initial profile φ = tanh(−d/w), evaluated exactly:
    Δφ = φ''(d)|∇d|² + φ'(d)Δd with |∇d| = 1 and Δd (the level set's total curvature)
    by central differences of the exact distance.  For the equilibrium profile the
    first two terms cancel and ω = −ηεφ'(d)Δd."""
    v, eps = cfg.vesicle, cfg.interface.eps_phi
    w = SQRT2 * eps if v.profile == "equilibrium" else 2 * SQRT2 * eps
    far = 20 * w  # beyond, φ' and ω vanish in double precision
    d = geometry.signed_distance(x, v, dim, far)
    lap = np.zeros_like(d)
    for k in range(dim):
        e = np.zeros((x.shape[0], 1))
        e[k] = h
        lap += geometry.signed_distance(x + e, v, dim, far) + geometry.signed_distance(x - e, v, dim, far) - 2 * d
    lap = np.clip(lap / h**2, -1 / eps, 1 / eps)  # the medial axis is a kink; φ' ≈ 0 there
    phi = np.tanh(-d / w)
    dphi = -(1 - phi**2) / w  # dφ/dd
    d2phi = -2 * phi * (1 - phi**2) / w**2  # d²φ/dd²
    return ETA * ((phi**3 - phi) / eps - eps * (d2phi + dphi * lap))


def set_omega(state: State, cfg, method: str = "profile") -> None:
    """Initial ω: ``"profile"`` evaluates ω of the analytic profile (omega_profile);
    ``"projection"`` is the L² projection of η(f'(φ_h)/ε − εΔφ_h) of the interpolated
    φ_h, Δφ integrated by parts — on unstructured P1 meshes its L² norm does not
    converge (docs/choices.md), so it is not the default."""
    if method == "profile":
        state.omega.interpolate(lambda x: omega_profile(x, cfg, state.dim))
        state.omega.x.scatter_forward()
        return
    v = ufl.TestFunction(state.V)
    solve_mass(omega_rhs(state.phi, v, cfg.interface.eps_phi, ETA), state.V, state.omega, "projection of omega")


# ---------------------------------------------------------------- composition
def dof_input_indices(V: fem.FunctionSpace) -> np.ndarray:
    """For each local P1 dof (owned and ghost), the mesh input (gmsh) node index:
    a numbering independent of the MPI partition."""
    mesh = V.mesh
    gdofs = mesh.geometry.dofmap.array
    vdofs = V.dofmap.list.array
    n = V.dofmap.index_map.size_local + V.dofmap.index_map.num_ghosts
    out = np.full(n, -1, dtype=np.int64)
    out[vdofs] = np.asarray(mesh.geometry.input_global_indices, dtype=np.int64)[gdofs]
    assert (out >= 0).all()
    return out


def random_c(V: fem.FunctionSpace, a_ld: float, seed: int) -> np.ndarray:
    """±1 per mesh vertex, +1 with probability a_ld; identical for any number of ranks.

    The numbers are drawn per mesh input node (``dof_input_indices`` of P1).  For a
    P2 space V the vertex field is interpolated: the P2 field *is* the P1 field
    (vertex dofs ±1, edge-midpoint dofs the mean of their two vertices, 0 on an
    edge joining l_o and l_d), so it stays in [−1, 1] and is rank-independent
    too.  Returns the values of V's local (owned and ghost) dofs."""
    degree = V.ufl_element().degree()
    V1 = V if degree == 1 else fem.FunctionSpace(V.mesh, ("Lagrange", 1))
    idx = dof_input_indices(V1)
    n_global = V.mesh.comm.allreduce(int(idx.max()) + 1 if idx.size else 0, op=_max())
    draws = np.random.default_rng(seed).random(n_global)
    vals = np.where(draws[idx] < a_ld, 1.0, -1.0)
    if degree == 1:
        return vals
    c1, c = fem.Function(V1), fem.Function(V)
    c1.x.array[:] = vals
    c.interpolate(c1)
    return np.rint(c.x.array)  # exactly −1, 0, +1 (the interpolation leaves round-off)


def _max():
    from mpi4py import MPI

    return MPI.MAX


def _bisect(fraction_of, target: float, lo: float, hi: float, decreasing: bool, tol: float = 1e-10) -> float:
    """Root of fraction_of(s) = target on [lo, hi] for a monotone fraction_of."""
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        above = fraction_of(mid) > target
        if above == decreasing:
            lo = mid
        else:
            hi = mid
        if hi - lo < tol:
            break
    return 0.5 * (lo + hi)


class _Fraction:
    """∫ζ_φ (1+c)/2 / ∫ζ_φ with forms compiled once (c updated in place)."""

    def __init__(self, state: State, cfg):
        z = zeta(state.phi, cfg.interface.eps_phi)
        self.c = state.c
        self.comm = state.comm
        self.num = fem.form(z * (1 + self.c) / 2 * ufl.dx)
        self.S = integrate(self.comm, z * ufl.dx)

    def __call__(self) -> float:
        from mpi4py import MPI

        return self.comm.allreduce(fem.assemble_scalar(self.num), op=MPI.SUM) / self.S


def symmetric_directions(n: int, dim: int) -> np.ndarray:
    """Unit directions (n, dim): 2D equally spaced; 3D octahedron (6) or icosahedron (12)."""
    if dim == 2:
        a = 2 * np.pi * np.arange(n) / n
        return np.stack([np.cos(a), np.sin(a)], axis=1)
    if n == 6:
        return np.vstack([np.eye(3), -np.eye(3)])
    if n == 12:
        g = (1 + math.sqrt(5)) / 2
        pts = []
        for s1 in (-1, 1):
            for s2 in (-1, 1):
                pts += [(0, s1, s2 * g), (s1, s2 * g, 0), (s2 * g, 0, s1)]
        pts = np.array(pts, dtype=float)
        return pts / np.linalg.norm(pts, axis=1)[:, None]
    raise ValueError(f"symmetric domains in 3D need n = 6 or 12, got {n}")


def set_c(state: State, cfg) -> None:
    comp, dim = cfg.composition, state.dim
    eps_c = cfg.interface.eps_c
    if comp.init == "uniform":
        state.c.x.array[:] = 2 * comp.a_ld - 1
    elif comp.init == "random":
        state.c.x.array[:] = random_c(state.V, comp.a_ld, comp.seed)
    else:
        X = state.V.tabulate_dof_coordinates()[:, :dim].T
        y = geometry.body_coordinates(X, cfg.vesicle, dim)
        a = geometry.semi_axes(cfg.vesicle, dim)
        frac = _Fraction(state, cfg)
        w = SQRT2 * eps_c
        if comp.init == "caps":
            s = y[0] if comp.caps == 1 else np.abs(y[0])

            def fraction_of(xcut):
                state.c.x.array[:] = np.tanh((s - xcut) / w)
                return frac()

            lo = -a[0] if comp.caps == 1 else 0.0
            xcut = _bisect(fraction_of, comp.a_ld, lo - 4 * w, a[0] + 4 * w, decreasing=True)
            state.c.x.array[:] = np.tanh((s - xcut) / w)
        else:  # domains
            dirs = symmetric_directions(comp.n_domains, dim)
            yh = y / a[:, None]
            yh = yh / np.maximum(np.linalg.norm(yh, axis=0), 1e-14)
            ang = np.arccos(np.clip(dirs @ yh, -1.0, 1.0)).min(axis=0)  # angle to nearest centre
            r_eff = float(np.mean(a))

            def fraction_of(alpha):
                state.c.x.array[:] = np.tanh((ang - alpha) * r_eff / w)
                return frac()

            # l_d fraction grows as the l_o domains shrink (alpha down).
            alpha = _bisect(fraction_of, comp.a_ld, 0.0, math.pi, decreasing=True)
            state.c.x.array[:] = np.tanh((ang - alpha) * r_eff / w)
    state.c.x.scatter_forward()


def set_u(state: State, cfg) -> None:
    """u at t = 0: the undisturbed linear shear (γy, 0) / (γz, 0, 0) when
    physics.flow = "shear", else rest."""
    state.u.x.array[:] = 0.0
    if cfg.physics.flow == "shear":
        j, g = state.dim - 1, cfg.physics.gamma
        state.u.interpolate(lambda x: np.vstack([g * x[j]] + [np.zeros_like(x[0])] * (state.dim - 1)))
    state.u.x.scatter_forward()


def set_reference_area(state: State, cfg) -> None:
    """S₀ = ∫ζ_φ of the State's φ: the area the penalty M_s and the area constraint hold."""
    state.S0 = integrate(state.comm, zeta(state.phi, cfg.interface.eps_phi) * ufl.dx)


def initial_state(mesh, facet_tags, cfg) -> State:
    """State at t = 0 with fields of degree ``cfg.mesh.degree``: φ, ω (analytic
    profile, ``set_omega``), c, S₀ = ∫ζ_φ; velocity and the rest zero."""
    state = State.on_mesh(mesh, facet_tags, degree=cfg.mesh.degree, velocity_degree=cfg.mesh.velocity_degree)
    set_phi(state, cfg)
    set_omega(state, cfg)
    set_c(state, cfg)
    set_u(state, cfg)
    set_reference_area(state, cfg)
    return state


__all__ = ["initial_state", "set_reference_area", "set_phi", "set_omega", "set_c", "random_c", "phi_profile",
           "symmetric_directions", "dof_input_indices"]
