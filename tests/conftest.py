import gc
import logging

import pytest
from mpi4py import MPI

# FFCx's JIT logs every compiler call on the root logger.
from femvesicle.io import quiet_jit_logging

quiet_jit_logging()


@pytest.fixture(autouse=True)
def _collective_teardown():
    """As in dolfinx's own suite: collect PETSc objects and synchronize after each test."""
    yield
    gc.collect()
    MPI.COMM_WORLD.barrier()


@pytest.fixture
def comm():
    return MPI.COMM_WORLD


@pytest.fixture
def shared_tmp(tmp_path_factory):
    """A folder that is the same on every rank (rank 0 makes it)."""
    c = MPI.COMM_WORLD
    path = str(tmp_path_factory.mktemp("run")) if c.rank == 0 else None
    import pathlib

    return pathlib.Path(c.bcast(path, root=0))
