"""physics.boundary = "walls_periodic" for the phase fields (MODEL.md "Boundary conditions").

φ, ω, g (membrane step) and c, ω_c (composition step) are periodic across the
non-wall faces (x in 2D; x and y in 3D) with dolfinx_mpc, and the fluid step runs
on the periodic gmsh box (meshes/box.py ``periodic=True``). Vesicles here *cross*
the periodic faces, which config validation would refuse ("must fit the box"), so
the states are built directly. Numbers quoted were measured on this machine and
are collected in docs/fluid.md ("Periodic runs").
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import ufl
from dolfinx import fem
from dolfinx import mesh as dmesh
from mpi4py import MPI

from femvesicle import config, geometry
from femvesicle.boundary import BoundaryError
from femvesicle.composition import CompositionStep
from femvesicle.fluid import FluidStep
from femvesicle.forms import energy as E
from femvesicle.meshes import box
from femvesicle.membrane import MembraneEnergy, MembraneStep
from femvesicle.initial import set_reference_area
from femvesicle.state import State

from helpers import fluid_cfg, periodic_mismatch

COMM = MPI.COMM_WORLD
SQ2 = math.sqrt(2.0)
FIELDS = ("phi", "omega", "g", "c", "omega_c")


def make_cfg(dim=2, eps=0.1, h=0.05, boundary="walls_periodic", solver="direct", **physics):
    """A validated config. Its box and vesicle only pass validation (which wants the vesicle
    inside the box): the meshes and states are built below."""
    return config.from_dict({
        "mesh": {"dim": dim, "half_lengths": [2.0] * dim, "h_membrane": h, "h_bulk": max(h, 0.05),
                 "band_width": 3 * eps},
        "vesicle": {"shape": "ellipse" if dim == 2 else "sphere", "axes": [0.6, 0.35][:dim] if dim == 2 else None,
                    "radius": 0.3},
        "interface": {"eps_phi": eps, "eps_c": eps},
        "physics": {"boundary": boundary, "Cn": 0.2, **physics},
        "solver": {"membrane": solver, "composition": solver},
        "time": {"dt": 1e-3},
    })


def images(vesicle, center, periods):
    """The vesicle centred at ``center`` and its periodic images one period away along ``periods``."""
    out = []
    dim = len(center)
    shifts = [np.zeros(dim)]
    for ax, P in periods.items():
        shifts = [s + k * P * np.eye(dim)[ax] for s in shifts for k in (-1, 0, 1)]
    for s in shifts:
        out.append(dataclasses.replace(vesicle, center=tuple(np.asarray(center) + s)))
    return out


def periodic_state(msh, cfg, vesicle, center, periods, c_of_x):
    """φ = tanh(−d/(√2ε)) with d the distance to the nearest periodic image, c = c_of_x(x), u = 0."""
    dim, eps = msh.geometry.dim, cfg.interface.eps_phi
    ves = images(vesicle, center, periods)
    st = State.on_mesh(msh)
    st.phi.interpolate(lambda x: np.tanh(-np.min([geometry.signed_distance(x, v, dim) for v in ves],
                                                 axis=0) / (SQ2 * eps)))
    st.c.interpolate(c_of_x)
    st.phi.x.scatter_forward()
    st.c.x.scatter_forward()
    set_reference_area(st, cfg)
    return st


def cap_c(eps, y0=0.15, axis=1):
    """c = tanh((x_axis − y0)/(√2ε)): an l_d cap on the upper side, constant along the periodic x."""
    return lambda x: np.tanh((x[axis] - y0) / (SQ2 * eps))


def run_split(st, cfg, n_steps, dt=1e-3):
    """n_steps of membrane then composition (no flow); ω starts as the (periodic) projection of ω(φ).
    Returns per-step diagnostics: MembraneEnergy terms and zc = ∫ζ_φ c."""
    mem, comp = MembraneStep(st, cfg), CompositionStep(st, cfg)
    energy = MembraneEnergy(st, cfg, space=mem.scalar_space)
    energy()
    st.omega.x.array[:] = energy.omega.x.array
    zc = fem.form(E.zeta(st.phi, cfg.interface.eps_phi) * st.c * ufl.dx)

    def row():
        r = energy()
        r["zc"] = COMM.allreduce(fem.assemble_scalar(zc), op=MPI.SUM)
        return r

    rows = [row()]
    for _ in range(n_steps):
        mem.advance(dt)
        comp.advance(dt)
        rows.append(row())
    return rows, mem, comp


def owned(f):
    """(dof coordinates, values) of the owned dofs of a scalar function, gathered on every rank."""
    V = f.function_space
    n = V.dofmap.index_map.size_local
    X = np.concatenate(COMM.allgather(V.tabulate_dof_coordinates()[:n]))
    return X, np.concatenate(COMM.allgather(f.x.array[:n]))


def shift_mismatch(f0, f1, shift, L, N):
    """max |f1(x) − f0(x − shift)| on an N × N structured [−L, L]² (x wrapped periodically)."""
    h = 2 * L / N
    X0, v0 = owned(f0)
    X1, v1 = owned(f1)
    G = np.full((N, N + 1), np.nan)
    G[np.rint((X0[:, 0] + L) / h).astype(int) % N, np.rint((X0[:, 1] + L) / h).astype(int)] = v0
    i = np.rint((X1[:, 0] - shift + L) / h).astype(int) % N
    j = np.rint((X1[:, 1] + L) / h).astype(int)
    assert not np.isnan(G[i, j]).any()
    return float(np.abs(G[i, j] - v1).max()), float(np.abs(v1).max())


def rel_drift(rows, key):
    v = np.array([r[key] for r in rows])
    return float(np.abs(v - v[0]).max() / abs(v[0]))


# ---------------------------------------------------------------- 2D, structured: shift invariance
N2 = 40  # [−1, 1]², h = 0.05: a shift by L = 1 is 20 cells, the mesh maps onto itself


@pytest.mark.mpi
def test_vesicle_across_the_periodic_face_relaxes_as_the_centred_one():
    """An ellipse centred on the periodic face x = ±1 (half of it on each side) relaxes
    exactly as the same ellipse centred in the box: the shift by L maps the structured
    mesh onto itself, so with periodic φ, ω, g, c, ω_c both are the same discrete problem
    on the cylinder and agree to round-off. Without the constraints (box_shear: no-flux
    at x = ±1) the crossing one does not."""
    L, n_steps = 1.0, 6
    cfg = make_cfg()
    msh = dmesh.create_rectangle(COMM, [[-L, -L], [L, L]], [N2, N2])
    out = {}
    for cx in (0.0, L):
        st = periodic_state(msh, cfg, cfg.vesicle, (cx, 0.0), {0: 2 * L}, cap_c(0.1))
        rows, mem, comp = run_split(st, cfg, n_steps)
        assert mem.space.mpc is not None and comp.space.mpc is not None
        out[cx] = st, rows
    (st0, rows0), (st1, rows1) = out[0.0], out[L]
    for key in ("total", "bending", "line", "surface", "S", "phi_integral", "zc"):
        a, b = np.array([r[key] for r in rows0]), np.array([r[key] for r in rows1])
        assert np.abs(a - b).max() <= 1e-10 * np.abs(a).max(), key  # measured <= 1.3e-14
    assert rows1[-1]["total"] < rows1[0]["total"]
    for rows in (rows0, rows1):  # measured <= 7e-15
        assert rel_drift(rows, "phi_integral") < 1e-10
        assert rel_drift(rows, "zc") < 1e-10
    # Serially the two runs are the same system up to a permutation: measured relative
    # <= 1e-11 (g). On several ranks the shifted vesicle lands in other partitions, so MUMPS
    # orders and sums differently; round-off (1e-16) amplified by the sixth-order system's
    # condition number (~(L/h)^6 ~ 1e8 here) gave up to 1.6e-10 relative (g, 2 ranks).
    rtol = 1e-10 if COMM.size == 1 else 1e-8
    for name in FIELDS:
        d, scale = shift_mismatch(getattr(st0, name), getattr(st1, name), L, L, N2)
        assert d <= rtol * scale, (name, d, scale)
        assert periodic_mismatch(getattr(st1, name), 0, L) <= 1e-12 * scale, name

    # Control: no-flux at x = ±1 cuts the crossing vesicle (bending differs by 5e-4 relative).
    st = periodic_state(msh, cfg, cfg.vesicle, (L, 0.0), {0: 2 * L}, cap_c(0.1))
    rows, mem, _ = run_split(st, cfg.replace(physics={"boundary": "box_shear"}), n_steps)
    assert mem.space.mpc is None
    assert abs(rows[-1]["bending"] - rows1[-1]["bending"]) > 1e-4 * rows1[-1]["bending"]


def test_iterative_solvers_with_periodic_constraints():
    """GMRES + lagged MUMPS (solver = "iterative") on the MPC systems gives the direct result."""
    L = 1.0
    msh = dmesh.create_rectangle(COMM, [[-L, -L], [L, L]], [N2, N2])
    res = {}
    for solver in ("direct", "iterative"):
        cfg = make_cfg(solver=solver)
        st = periodic_state(msh, cfg, cfg.vesicle, (L, 0.0), {0: 2 * L}, cap_c(0.1))
        rows, mem, comp = run_split(st, cfg, 4)
        res[solver] = st, rows, mem
    (sd, rd, _), (si, ri, mi) = res["direct"], res["iterative"]
    assert mi.system.lag.setups < 4
    assert abs(rd[-1]["total"] - ri[-1]["total"]) < 1e-8 * abs(rd[-1]["total"])
    assert rel_drift(ri, "phi_integral") < 1e-10 and rel_drift(ri, "zc") < 1e-10
    for name in FIELDS:
        a, b = getattr(sd, name).x.array, getattr(si, name).x.array
        assert np.abs(a - b).max() <= 1e-7 * max(1.0, np.abs(a).max()), name


# ---------------------------------------------------------------- gmsh periodic meshes
@pytest.mark.mpi
def test_gmsh_periodic_band_mesh_2d():
    """The gmsh band mesh with matching x faces (periodic=True) refined around a vesicle
    that crosses x = ±1: conservation and periodic fields, 1 and 2 ranks."""
    L, eps = 1.0, 0.1
    cfg = make_cfg(eps=eps)
    ves = images(cfg.vesicle, (L, 0.0), {0: 2 * L})
    expr = "Min(" + ",".join(geometry.gmsh_distance_expr(v, 2) for v in ves) + ")"
    msh, _, _ = box.build_box_mesh(COMM, 2, (L, L), 0.05, 0.2, 3 * eps, expr, periodic=True)
    st = periodic_state(msh, cfg, cfg.vesicle, (L, 0.0), {0: 2 * L}, cap_c(eps))
    rows, mem, comp = run_split(st, cfg, 5)
    assert mem.space.mpc.interpolated_slaves == 0 and comp.space.mpc.interpolated_slaves == 0
    assert rel_drift(rows, "phi_integral") < 1e-10  # measured 4.5e-15
    assert rel_drift(rows, "zc") < 1e-10
    assert rows[-1]["total"] < rows[0]["total"]
    for name in FIELDS:
        f = getattr(st, name)
        scale = COMM.allreduce(float(np.abs(f.x.array).max()), op=MPI.MAX)
        assert periodic_mismatch(f, 0, L) <= 1e-12 * scale, name


@pytest.mark.mpi
def test_sphere_across_the_periodic_edge_3d():
    """A sphere centred on the x+y+ edge (a quarter in each corner of the x-y periodic
    box) on the periodic gmsh box: the edge constraint (x+y+ ↦ x−y−) and the faces;
    ∫φ and ∫ζc conserved, every field periodic in x and y."""
    L, eps, h = (0.7, 0.7, 0.5), 0.2, 0.14  # 7.7k tets; 2 s (1 rank), 5 s (2 ranks)
    cfg = make_cfg(dim=3, eps=eps, h=h)
    msh, _, _ = box.build_box_mesh(COMM, 3, L, h, h, 0.1, refine="uniform", periodic=True)
    sphere = dataclasses.replace(cfg.vesicle, radius=0.4)
    st = periodic_state(msh, cfg, sphere, (L[0], L[1], 0.0), {0: 2 * L[0], 1: 2 * L[1]},
                        cap_c(eps, 0.1, axis=2))
    rows, mem, comp = run_split(st, cfg, 3)
    assert rel_drift(rows, "phi_integral") < 1e-10
    assert rel_drift(rows, "zc") < 1e-10
    assert mem.space.mpc.interpolated_slaves == 0  # matching faces: one master per slave
    for name in FIELDS:  # measured <= 1.6e-13 absolute (g)
        f = getattr(st, name)
        scale = COMM.allreduce(float(np.abs(f.x.array).max()), op=MPI.MAX)
        for ax in (0, 1):
            assert periodic_mismatch(f, ax, L[ax]) <= 1e-12 * scale, (name, ax)


@pytest.mark.mpi
def test_couette_3d_on_the_periodic_gmsh_box():
    """FluidStep walls_periodic on the periodic gmsh box (coarse, h = 0.5): Couette is a
    fixed point (3 steps, paper parameters), u and p periodic. On the same box without
    periodic=True the faces do not match and periodic_mpc refuses (BoundaryError)."""
    cfg = config.load(overrides=["physics.flow='shear'", "mesh.dim=3", "physics.boundary='walls_periodic'"])

    def shear(x):
        return np.vstack([x[2], 0 * x[0], 0 * x[0]])

    for periodic in (True, False):
        msh, _, ft = box.build_box_mesh(COMM, 3, (1.0,) * 3, 0.5, 0.5, 0.1, refine="uniform",
                                        periodic=periodic)
        st = State.on_mesh(msh, ft)
        st.phi.x.array[:] = -1.0
        if not periodic:
            with pytest.raises(BoundaryError, match="periodic faces do not match"):
                FluidStep(st, fluid_cfg(cfg, "walls_periodic"))
            continue
        fl = FluidStep(st, fluid_cfg(cfg, "walls_periodic"))
        st.u.interpolate(shear)
        exact = fem.Function(st.Vu)
        exact.interpolate(shear)
        for _ in range(3):
            fl.advance(1e-3)
        err = math.sqrt(COMM.allreduce(fem.assemble_scalar(fem.form(ufl.inner(st.u - exact, st.u - exact) * ufl.dx)),
                                       op=MPI.SUM))
        assert err < 1e-9, err  # measured 8.1e-11 (1 rank), 1.3e-10 (2 ranks)
        assert COMM.allreduce(float(np.abs(st.p.x.array).max()), op=MPI.MAX) < 1e-6
        for ax in (0, 1):
            assert periodic_mismatch(st.u, ax) < 1e-12
            assert periodic_mismatch(st.p, ax) < 1e-12
        fl.destroy()
