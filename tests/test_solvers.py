"""femvesicle.solvers: the retry policy of a failed MUMPS factorization; PETSc options defaults."""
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


def test_options_defaults_are_ours_until_the_user_sets_them():
    """make_ksp / set_default: a default is set where the user gave nothing; a later make_ksp of
    the same prefix replaces ours and drops those it does not set; a user's value, given before
    or after ours, is never touched."""
    from mpi4py import MPI

    make_ksp, set_default = solvers.make_ksp, solvers.set_default
    opts, pre = PETSc.Options(), "test_defaults_"
    keys = ("ksp_type", "ksp_max_it", "pc_type", "ksp_rtol")
    try:
        opts.setValue(pre + "ksp_rtol", "1e-3")  # the user's, before
        k = make_ksp(MPI.COMM_WORLD, pre, {"ksp_type": "gmres", "ksp_max_it": 7, "ksp_rtol": 1e-9})
        assert k.getType() == "gmres" and k.getTolerances()[0] == 1e-3 and k.getTolerances()[3] == 7
        set_default(pre, "pc_type", "jacobi")
        assert opts.getString(pre + "pc_type") == "jacobi"
        opts.setValue(pre + "pc_type", "none")  # the user's, after ours
        set_default(pre, "pc_type", "jacobi")
        assert opts.getString(pre + "pc_type") == "none"
        k.destroy()
        k = make_ksp(MPI.COMM_WORLD, pre, {"ksp_type": "cg"})
        assert k.getType() == "cg"
        assert not opts.hasName(pre + "ksp_max_it")  # ours, not set again: dropped
        assert opts.getString(pre + "pc_type") == "none" and opts.getString(pre + "ksp_rtol") == "1e-3"
        k.destroy()
    finally:
        for key in keys:
            opts.delValue(pre + key)
