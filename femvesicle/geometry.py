"""Vesicle geometry: signed distance to the initial membrane (negative inside).

Circle/sphere: exact.  Ellipse/ellipsoid: exact distance to the closest point,
found per point from the Lagrange condition p_i = a_i² y_i / (a_i² + t) with
Σ (a_i y_i / (a_i² + t))² = 1, solved for the root t > −min a_i² by
safeguarded Newton (vectorized over points).
"""
from __future__ import annotations

import math

import numpy as np


def rotation(dim: int, angle_deg: float) -> np.ndarray:
    """Rotation by angle_deg in the shear plane: x toward y (2D) or x toward z (3D)."""
    th = math.radians(angle_deg)
    R = np.eye(dim)
    j = 1 if dim == 2 else 2
    R[0, 0] = R[j, j] = math.cos(th)
    R[0, j], R[j, 0] = -math.sin(th), math.sin(th)
    return R


def semi_axes(vesicle, dim: int) -> np.ndarray:
    if vesicle.shape in ("circle", "sphere"):
        return np.full(dim, vesicle.radius)
    return np.asarray(vesicle.axes[:dim], dtype=float)


def body_coordinates(x: np.ndarray, vesicle, dim: int) -> np.ndarray:
    """Points (dim, N) in the vesicle's body frame: centred, long axis d1 along the first coordinate."""
    y = x[:dim] - np.asarray(vesicle.center[:dim], dtype=float)[:, None]
    return rotation(dim, vesicle.angle_deg).T @ y


def ellipsoid_distance(y: np.ndarray, a: np.ndarray, iters: int = 80, cutoff: float | None = None) -> np.ndarray:
    """Signed distance of body-frame points y (dim, N) to the ellipsoid with semi-axes a.

    With ``cutoff``, points provably farther than it (min a·|ρ − 1| > cutoff, ρ² = Σy²/a²,
    a lower bound of the distance) get that lower bound instead of the exact value:
    callers that only need the distance near the membrane skip the Newton solve."""
    a = np.asarray(a, dtype=float)[:, None]
    if np.allclose(a, a[0]):
        return np.linalg.norm(y, axis=0) - a[0, 0]
    if cutoff is not None:
        rho = np.sqrt(((y / a) ** 2).sum(axis=0))
        lb = a.min() * (rho - 1)
        near = np.abs(lb) <= cutoff
        out = lb.copy()
        out[near] = ellipsoid_distance(y[:, near], a[:, 0], iters)
        return out
    a2, amin2 = a**2, (a**2).min()
    rho = np.sqrt(((y / a) ** 2).sum(axis=0))

    def F(t, y=y):
        return ((a * y / (a2 + t)) ** 2).sum(axis=0) - 1

    # No root above −min a² (F there <= 0): y lies (nearly) on the plane of the smallest
    # axes, inside, and the closest point has t = −min a² (Eberly's degenerate case).
    deg = (F(-amin2 * (1 - 1e-12)) <= 0) & (rho < 1)
    t = np.zeros(y.shape[1])
    act = np.flatnonzero(~deg)
    ya = y[:, act]
    lo = np.full(act.size, -amin2 * (1 - 1e-12))
    hi = np.maximum(np.linalg.norm(ya, axis=0) * a.max(), 1e-14)  # F(hi) <= 0
    ta = np.where(rho[act] >= 1, 0.0, 0.5 * lo)
    for _ in range(iters):
        Ft = F(ta, ya)
        if np.abs(Ft).max(initial=0.0) < 1e-13:  # safeguarded Newton converged everywhere
            break
        lo = np.where(Ft > 0, ta, lo)
        hi = np.where(Ft <= 0, ta, hi)
        dF = (-2 * (a * ya) ** 2 / (a2 + ta) ** 3).sum(axis=0)
        with np.errstate(divide="ignore", invalid="ignore"):
            tn = ta - Ft / dF
        bad = ~np.isfinite(tn) | (tn <= lo) | (tn >= hi)
        ta = np.where(bad, 0.5 * (lo + hi), tn)
    t[act] = ta
    p = a2 * y / (a2 + t)
    if deg.any():
        yd = y[:, deg]
        small = np.isclose(a2[:, 0], amin2)
        pd = np.zeros_like(yd)
        pd[~small] = a2[~small] * yd[~small] / (a2[~small] - amin2)
        r2 = np.maximum(amin2 * (1 - ((pd[~small] / a[~small]) ** 2).sum(axis=0)), 0.0)
        ys = yd[small]
        n = np.linalg.norm(ys, axis=0)
        dirs = np.where(n > 1e-14, ys / np.where(n > 0, n, 1), np.eye(small.sum())[:, :1])
        pd[small] = np.sqrt(r2) * dirs
        p[:, deg] = pd
    r = np.sqrt(((p / a) ** 2).sum(axis=0))
    p = p / np.where(r > 0, r, 1.0)
    d = np.linalg.norm(y - p, axis=0)
    return np.where(rho < 1, -d, d)


def signed_distance(x: np.ndarray, vesicle, dim: int, cutoff: float | None = None) -> np.ndarray:
    """Signed distance (negative inside) of points x (3, N) or (dim, N) to the initial membrane
    (exact within ``cutoff`` of it, a lower bound beyond: see ellipsoid_distance)."""
    return ellipsoid_distance(body_coordinates(x, vesicle, dim), semi_axes(vesicle, dim), cutoff=cutoff)


def gmsh_distance(x: np.ndarray, vesicle, dim: int) -> np.ndarray:
    """The estimate of |distance| that :func:`gmsh_distance_expr` hands gmsh, on points x
    (3, N) or (dim, N): |ρ − 1| ρ / (|∇ρ²|/2), ρ² = Σ (x_j/a_j)² in body coordinates. Exact
    for a sphere and along the axes. Off the tips of a slender ellipsoid it reads less than the
    distance (down to 0.6 of it for axes (1, 0.25, 0.25)), inside more, so gmsh refines a
    wider shell round the tips (meshes.box.estimate_size corrects for it)."""
    xb = body_coordinates(x, vesicle, dim)[:dim]
    a = np.asarray(semi_axes(vesicle, dim), dtype=float)[:dim, None]
    rho = np.sqrt(((xb / a) ** 2).sum(axis=0))
    grad = np.sqrt(((xb / a**2) ** 2).sum(axis=0))
    return np.abs(rho - 1) * rho / np.maximum(grad, 1e-12)


def gmsh_distance_expr(vesicle, dim: int) -> str:
    """|distance| to the membrane as a gmsh MathEval expression (first-order estimate
    |ρ − 1| ρ / |∇ρ²|/2, exact for a sphere, accurate near the surface of an ellipsoid)."""
    R = rotation(dim, vesicle.angle_deg)
    a = semi_axes(vesicle, dim)
    names = ("x", "y", "z")[:dim]
    ctr = vesicle.center
    shifted = [f"({n}-({ctr[k]!r}))" for k, n in enumerate(names)]
    # body coordinate j = sum_k R[k, j] * shifted_k
    body = ["(" + "+".join(f"({R[k, j]!r})*{shifted[k]}" for k in range(dim)) + ")" for j in range(dim)]
    rho = "Sqrt(" + "+".join(f"({body[j]}/{a[j]!r})^2" for j in range(dim)) + ")"
    grad = "Sqrt(" + "+".join(f"({body[j]}/{a[j]**2!r})^2" for j in range(dim)) + ")"
    return f"Abs({rho}-1)*{rho}/Max({grad},1e-12)"
