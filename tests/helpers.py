"""Shared test set-up: a vesicle on a band mesh from config overrides."""
from mpi4py import MPI

from femvesicle import config
from femvesicle.diagnostics import Diagnostics
from femvesicle.initial import initial_state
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
    import numpy as np

    from femvesicle import geometry
    from femvesicle.initial import phi_profile, set_omega
    from femvesicle.state import State
    from test_membrane import band_mesh

    dim, eps = cfg.mesh.dim, cfg.interface.eps_phi
    msh = band_mesh(comm, lo, hi, cfg.mesh.h_membrane, max(h_bulk, cfg.mesh.h_membrane),
                    band_eps * eps, geometry.gmsh_distance_expr(cfg.vesicle, dim))
    st = State.on_mesh(msh, degree=degree)
    st.phi.interpolate(lambda x: phi_profile(geometry.signed_distance(x, cfg.vesicle, dim), eps))
    st.phi.x.scatter_forward()
    st.c.x.array[:] = -1.0
    set_omega(st, cfg, method=omega)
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
    """Every column of two diagnostics tables within rtol × max|b[k]| (floor 1e-12)."""
    import numpy as np

    for k in columns if columns is not None else a:
        scale = max(np.abs(b[k]).max(), 1e-12)
        assert np.abs(a[k] - b[k]).max() <= rtol * scale, (k, a[k], b[k])
