"""Shared test set-up: configs, band meshes, vesicle states, and checks used by several test modules."""
import gmsh
import numpy as np
from dolfinx.io import gmshio
from mpi4py import MPI

from femvesicle import config
from femvesicle.diagnostics import Diagnostics
from femvesicle.initial import initial_state, set_reference_area
from femvesicle.meshes.box import mesh_from_config


def setup(overrides, comm=MPI.COMM_WORLD):
    """(cfg, state, diagnostics row at t = 0) for config overrides."""
    cfg = config.load(overrides=overrides)
    mesh, _, facets = mesh_from_config(comm, cfg)
    state = initial_state(mesh, facets, cfg)
    return cfg, state, Diagnostics(state, cfg).row(state)


def symmetric_state(comm, cfg, lo, hi, degree=1, band_eps=6.0, h_bulk=0.2, omega="projection"):
    """State of P``degree`` fields on a gmsh band mesh of the box [lo, hi] (a mirror-symmetric
    piece of the vesicle, e.g. a quadrant or octant: the no-flux conditions are the mirror
    conditions): φ = tanh(−d/(√2ε)), c = −1 (l_o), u = 0, and ω the L² projection of
    η(f'(φ)/ε − εΔφ) (``omega="projection"``) or the analytic profile's (``"profile"``)."""
    from femvesicle import geometry
    from femvesicle.initial import phi_profile, set_omega
    from femvesicle.state import State

    dim, eps = cfg.mesh.dim, cfg.interface.eps_phi
    msh = band_mesh(comm, lo, hi, cfg.mesh.h_membrane, max(h_bulk, cfg.mesh.h_membrane),
                    band_eps * eps, geometry.gmsh_distance_expr(cfg.vesicle, dim))
    st = State.on_mesh(msh, degree=degree)
    st.phi.interpolate(lambda x: phi_profile(geometry.signed_distance(x, cfg.vesicle, dim), eps))
    st.phi.x.scatter_forward()
    st.c.x.array[:] = -1.0
    set_omega(st, cfg, method=omega)
    set_reference_area(st, cfg)
    return st


def run_on_all_ranks_and_one(cfg, folder):
    """Run cfg on COMM_WORLD into folder/all_ranks and on rank 0 alone (COMM_SELF) into
    folder/one_rank (``folder`` the same on every rank); returns both diagnostics CSVs."""
    from femvesicle.io import read_csv
    from femvesicle.run import run

    comm = MPI.COMM_WORLD
    run(cfg, out=folder / "all_ranks", quiet=True)
    if comm.rank == 0:
        run(cfg, out=folder / "one_rank", quiet=True, comm=MPI.COMM_SELF)
    comm.barrier()
    return read_csv(folder / "all_ranks" / "diagnostics.csv"), read_csv(folder / "one_rank" / "diagnostics.csv")


def assert_same_columns(a, b, rtol, columns=None):
    """Every column of two diagnostics tables within rtol × max|b[k]| (floor 1e-12); NaN
    (an undefined diagnostic, e.g. ld_planarity in 2D) must be NaN in both."""
    for k in columns if columns is not None else a:
        nan = np.isnan(b[k])
        assert (np.isnan(a[k]) == nan).all(), (k, a[k], b[k])
        if nan.all():
            continue
        scale = max(np.abs(b[k][~nan]).max(), 1e-12)
        assert np.abs(a[k][~nan] - b[k][~nan]).max() <= rtol * scale, (k, a[k], b[k])


def fluid_cfg(cfg, boundary, pressure_update=None):
    """cfg with physics.boundary (and solver.pressure_update) set: the fluid steps read them."""
    solver = {} if pressure_update is None else {"pressure_update": pressure_update}
    return cfg.replace(physics={"boundary": boundary}, solver=solver)


def band_mesh(comm, lo, hi, h, h_bulk, band, dist_expr):
    """gmsh box [lo, hi] with cell size h where the MathEval |distance| is below band."""
    dim = len(lo)
    err = None
    if comm.rank == 0:
        try:
            gmsh.initialize(readConfigFiles=False)
            for k, v in (("General.Terminal", 0), ("Mesh.MeshSizeFromPoints", 0),
                         ("Mesh.MeshSizeFromCurvature", 0), ("Mesh.MeshSizeExtendFromBoundary", 0),
                         ("Mesh.Algorithm", 6), ("Mesh.Algorithm3D", 1)):
                gmsh.option.setNumber(k, v)
            occ = gmsh.model.occ
            if dim == 2:
                occ.addRectangle(lo[0], lo[1], 0.0, hi[0] - lo[0], hi[1] - lo[1])
            else:
                occ.addBox(*lo, *(b - a for a, b in zip(lo, hi)))
            occ.synchronize()
            gmsh.model.addPhysicalGroup(dim, [t for _, t in gmsh.model.getEntities(dim)], 1)
            fld = gmsh.model.mesh.field
            d = fld.add("MathEval")
            fld.setString(d, "F", dist_expr)
            t = fld.add("Threshold")
            for key, val in (("InField", d), ("SizeMin", h), ("SizeMax", h_bulk),
                             ("DistMin", band), ("DistMax", band + 4 * h_bulk)):
                fld.setNumber(t, key, val)
            fld.setAsBackgroundMesh(t)
            gmsh.model.mesh.generate(dim)
        except Exception as e:  # noqa: BLE001 - must reach the other ranks
            err = str(e)
    err = comm.bcast(err, root=0)  # an exception on rank 0 alone would hang the others
    if err:
        raise RuntimeError(err)
    try:
        msh, _, _ = gmshio.model_to_mesh(gmsh.model, comm, 0, gdim=dim)
    finally:
        if comm.rank == 0:
            gmsh.finalize()
    return msh


def membrane_cfg(dim, shape, axes=None, radius=1.0, eps=0.05, h=0.025, physics=None, dt=1e-3):
    """A config for membrane tests on meshes built by the test (the config box is only validated)."""
    ves = {"shape": shape, "radius": radius}
    if axes is not None:
        ves["axes"] = list(axes)
    return config.from_dict({
        "mesh": {"dim": dim, "h_membrane": h, "h_bulk": max(h, 0.2), "half_lengths": [2.0] * dim},
        "vesicle": ves,
        "interface": {"eps_phi": eps, "eps_c": eps},
        "physics": physics or {},
        "time": {"dt": dt},
    })


def check_relaxation(energies, rel_phi=1e-10):
    """F non-increasing at every step, ∫φ conserved; returns the S/S₀ − 1 history."""
    F = np.array([e["total"] for e in energies])
    dF = np.diff(F)
    # round-off of F (~1e2) is ~1e-13: "non-increasing" up to 1e-12 relative
    assert dF.max() <= 1e-12 * abs(F[0]), f"F increased at step {int(dF.argmax())}: dF = {dF.max():.3e}"
    assert F[-1] < F[0]
    I = np.array([e["phi_integral"] for e in energies])
    assert np.abs(I - I[0]).max() <= rel_phi * abs(I[0])
    return np.array([e["S"] for e in energies])


def periodic_mismatch(f, axis, L=1.0):
    """max |f(x on the + face) − f(matching point on the − face)| over matched dofs (all ranks)."""
    V = f.function_space
    bs = V.dofmap.index_map_bs
    n = V.dofmap.index_map.size_local
    X = V.tabulate_dof_coordinates()[:n]
    vals = f.x.array[: n * bs].reshape(n, bs)
    X = np.concatenate(MPI.COMM_WORLD.allgather(X))
    vals = np.concatenate(MPI.COMM_WORLD.allgather(vals))
    plus = np.where(np.isclose(X[:, axis], L))[0]
    minus = np.where(np.isclose(X[:, axis], -L))[0]
    key = lambda i: tuple(np.round(np.delete(X[i], axis), 9))  # noqa: E731
    lookup = {key(i): i for i in minus}
    worst, matched = 0.0, 0
    for i in plus:
        j = lookup.get(key(i))
        if j is not None:
            matched += 1
            worst = max(worst, float(np.abs(vals[i] - vals[j]).max()))
    assert matched == len(plus) > 0
    return worst


