"""femvesicle.solvers: the retry policy of a failed MUMPS factorization."""
from __future__ import annotations

from petsc4py import PETSc

from femvesicle import solvers


def test_mumps_workspace_retries_are_capped():
    """Each failed factorization doubles ICNTL(14), up to MUMPS_WORKSPACE_MAX and no further
    (unbounded, four failures took a 2D run to 1600 % and 16 GB, killed by the OOM killer)."""
    prefix, opts = "test_workspace_", PETSc.Options()
    opts.setValue(prefix + "mat_mumps_icntl_14", 200)
    try:
        assert solvers._raise_workspace(prefix) == 400
        assert solvers._raise_workspace(prefix) == solvers.MUMPS_WORKSPACE_MAX == 800
        assert solvers._raise_workspace(prefix) is None
        assert opts.getInt(prefix + "mat_mumps_icntl_14") == 800
        opts.setValue(prefix + "mat_mumps_icntl_14", 500)
        assert solvers._raise_workspace(prefix) == 800  # clamped, not 1000
    finally:
        opts.delValue(prefix + "mat_mumps_icntl_14")
