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
