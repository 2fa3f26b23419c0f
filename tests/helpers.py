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
