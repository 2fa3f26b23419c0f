"""Scalar diagnostics, one CSV row per output time (MODEL.md "Diagnostics").

Every energy is the integral of the corresponding term in forms/energy.py, the
same terms the split steps differentiate, so what is plotted is what is modelled.

- volume V = ∫(1+φ)/2, area S = ∫ζ_φ, reduced volume v = 3V/(4π(S/4π)^{3/2})
  (3D) or 4πV/S² (2D);
- theta_deg: angle of the long axis (leading eigenvector of the gyration tensor
  of (1+φ)/2) from the flow direction x, in the shear plane x–y (2D) / x–z (3D),
  in [−90, 90] (NaN when the shape is isotropic in that plane);
- a_ld = ∫ζ_φ(1+c)/2 / ∫ζ_φ; perimeter = ∫ζ_φ ζ_c;
- E_bend = (1/Ca)∫κ(c)ω²/(2ε_φ), E_surf, E_line, E_area, E_kin = Re∫½|u|²,
  E_total their sum; E_bend_sharp = ∫κ(c)ω²/(2ε_φ η) (Helfrich units: 8πκ for
  a sphere);
- ld_angle_deg: angle of the l_d centroid ∫ζ_φ(1+c)/2 x / ∫ζ_φ(1+c)/2 about the
  vesicle centroid, in the shear plane, from x toward y (2D) / z (3D), in (−180, 180]
  (NaN when the l_d phase is absent or centred): a passive l_d patch marks membrane
  material, so its steady decrease at a steady theta_deg is tank treading;
- surface_divergence = (∫ζ_φ (P:∇u)² / ∫ζ_φ)^½, the RMS rate of membrane stretching
  (P:∇u = ∇_Γ·u, forms.inextensibility), which local inextensibility (λ) suppresses;
- n_ld_domains, n_lo_domains: connected components of c > 0 / c < 0 among the
  nodes of V (P1: mesh vertices; P2: vertices and edge midpoints) on the membrane
  (|φ| < band), gathered on rank 0 (the volumetric count; it merges domains thinner
  than the band);
- the surface columns (femvesicle.surface.SURFACE_COLUMNS, docs/regimes.md): domains,
  rings and the l_d position counted on the membrane surface φ_h = 0 itself.
"""
from __future__ import annotations

import math

import numpy as np
import ufl

from dolfinx import fem
from mpi4py import MPI

from femvesicle.forms import energy as E
from femvesicle.forms.inextensibility import surface_divergence
from femvesicle.surface import SURFACE_COLUMNS, surface_columns

COLUMNS = ("t", "volume", "area", "reduced_volume", "theta_deg", "a_ld", "perimeter",
           "E_bend", "E_surf", "E_line", "E_area", "E_kin", "E_total",
           "n_ld_domains", "n_lo_domains", "E_bend_sharp", "ld_angle_deg",
           "surface_divergence") + SURFACE_COLUMNS


def reduced_volume(V: float, S: float, dim: int) -> float:
    if dim == 3:
        return 3 * V / (4 * math.pi * (S / (4 * math.pi)) ** 1.5)
    return 4 * math.pi * V / S**2


def inclination_deg(G: np.ndarray, dim: int) -> float:
    """Angle (degrees, [−90, 90]) of the leading eigenvector of the gyration tensor G
    restricted to the shear plane, measured from x toward y (2D) / z (3D)."""
    j = 1 if dim == 2 else 2
    sub = np.array([[G[0, 0], G[0, j]], [G[j, 0], G[j, j]]])
    w, vec = np.linalg.eigh(sub)
    if w[1] - w[0] <= 1e-3 * (w[1] + w[0]):  # mesh noise on a circle is ~1e-4
        return float("nan")  # isotropic in the shear plane (circle, sphere): no long axis
    v = vec[:, np.argmax(w)]
    th = math.degrees(math.atan2(v[1], v[0]))
    if th > 90:
        th -= 180
    elif th <= -90:
        th += 180
    return th


def count_domains(state, sign: int, band: float = 0.8, min_size: int = 1) -> int:
    """Number of connected components of {sign·c > 0} among the nodes with |φ| < band.

    Nodes are the dofs of the State's V: the mesh vertices for P1; vertices and edge
    midpoints for P2 (``mesh.degree = 2``). Two are joined when they share a cell. Each rank sends
    its owned qualifying dofs and the qualifying edges of its cells (global
    numbering) to rank 0, which labels the graph; the count is broadcast.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    V, comm = state.V, state.comm
    imap = V.dofmap.index_map
    n_own = imap.size_local
    n_loc = n_own + imap.num_ghosts
    glob = imap.local_to_global(np.arange(n_loc, dtype=np.int32))
    ok = (np.abs(state.phi.x.array[:n_loc]) < band) & (sign * state.c.x.array[:n_loc] > 0)
    cells = V.dofmap.list.array.reshape(-1, V.dofmap.dof_layout.num_dofs)
    k = cells.shape[1]
    pairs = np.array([(i, j) for i in range(k) for j in range(i + 1, k)])
    e = cells[:, pairs].reshape(-1, 2)
    e = e[ok[e[:, 0]] & ok[e[:, 1]]]
    nodes = glob[np.flatnonzero(ok[:n_own])]
    edges = glob[e]
    all_nodes = comm.gather(nodes, root=0)
    all_edges = comm.gather(edges, root=0)
    count = 0
    if comm.rank == 0:
        nodes = np.concatenate(all_nodes)
        edges = np.concatenate(all_edges) if all_edges else np.zeros((0, 2), dtype=np.int64)
        if nodes.size:
            uniq, inv = np.unique(np.concatenate([nodes, edges.ravel()]), return_inverse=True)
            ei = inv[nodes.size:].reshape(-1, 2)
            n = uniq.size
            g = coo_matrix((np.ones(len(ei)), (ei[:, 0], ei[:, 1])), shape=(n, n))
            _, labels = connected_components(g, directed=False)
            sizes = np.bincount(labels)
            count = int((sizes >= min_size).sum())
    return comm.bcast(count, root=0)


def ld_angle_deg(q: dict, m: np.ndarray, Vol: float, S: float, dim: int) -> float:
    """Angle (degrees, (−180, 180]) of the l_d centroid about the vesicle centroid m."""
    j = 1 if dim == 2 else 2
    if q["ld"] <= 1e-6 * S:
        return float("nan")
    r = np.array([q[f"ld{a}"] / q["ld"] - m[a] for a in range(dim)])
    size = (Vol if dim == 2 else Vol ** (2 / 3)) ** 0.5
    if math.hypot(r[0], r[j]) <= 1e-3 * size:  # symmetric patterns (two caps, rings)
        return float("nan")
    return math.degrees(math.atan2(r[j], r[0]))


class Diagnostics:
    """Compiles the diagnostic integrals once for a State; ``row(state)`` evaluates them."""

    def __init__(self, state, cfg):
        self.cfg = cfg
        self.dim = state.dim
        self.comm = state.comm
        p, i = cfg.physics, cfg.interface
        phi, c, omega, u = state.phi, state.c, state.omega, state.u
        x = ufl.SpatialCoordinate(state.mesh)
        H = (1 + phi) / 2
        z = E.zeta(phi, i.eps_phi)
        dx = ufl.dx(domain=state.mesh)
        e = E.terms(phi, omega, c, u, p, i.eps_phi, i.eps_c)
        forms = {
            "volume": H * dx,
            "area": e["S"] * dx,
            "ld": z * (1 + c) / 2 * dx,
            "perimeter": E.perimeter_density(phi, c, i.eps_phi, i.eps_c, p) * dx,
            "E_bend": e["bending"] * dx,
            "E_bend_sharp": e["bending_sharp"] * dx,
            "E_surf": e["surface"] * dx,
            "E_line": e["line"] * dx,
            "E_kin": e["kinetic"] * dx,
            "div_s2": z * surface_divergence(u, phi) ** 2 * dx,
        }
        for a in range(self.dim):
            forms[f"m{a}"] = H * x[a] * dx
            forms[f"ld{a}"] = z * (1 + c) / 2 * x[a] * dx
            for b in range(a, self.dim):
                forms[f"M{a}{b}"] = H * x[a] * x[b] * dx
        self._forms = {k: fem.form(f) for k, f in forms.items()}

    def integrals(self) -> dict[str, float]:
        names = list(self._forms)
        local = np.array([fem.assemble_scalar(self._forms[k]) for k in names])
        glob = np.zeros_like(local)
        self.comm.Allreduce(local, glob, op=MPI.SUM)
        return dict(zip(names, glob))

    def row(self, state) -> dict[str, float]:
        q = self.integrals()
        d, p = self.dim, self.cfg.physics
        Vol, S = q["volume"], q["area"]
        m = np.array([q[f"m{a}"] for a in range(d)]) / Vol
        G = np.empty((d, d))
        for a in range(d):
            for b in range(a, d):
                G[a, b] = G[b, a] = q[f"M{a}{b}"] / Vol - m[a] * m[b]
        S0 = state.S0 if math.isfinite(state.S0) else S
        E_area = E.area_penalty(S, S0, p.M_s)
        row = {
            "t": state.t,
            "volume": Vol,
            "area": S,
            "reduced_volume": reduced_volume(Vol, S, d),
            "theta_deg": inclination_deg(G, d),
            "a_ld": q["ld"] / S,
            "perimeter": q["perimeter"],
            "E_bend": q["E_bend"],
            "E_surf": q["E_surf"],
            "E_line": q["E_line"],
            "E_area": E_area,
            "E_kin": q["E_kin"],
            "E_total": q["E_bend"] + q["E_surf"] + q["E_line"] + E_area + q["E_kin"],
            "n_ld_domains": count_domains(state, +1),
            "n_lo_domains": count_domains(state, -1),
            "E_bend_sharp": q["E_bend_sharp"],
            "ld_angle_deg": ld_angle_deg(q, m, Vol, S, d),
            "surface_divergence": math.sqrt(max(q["div_s2"], 0.0) / S),
        }
        row.update(surface_columns(state, moments=(m, G)))  # domains on the membrane surface
        return row
