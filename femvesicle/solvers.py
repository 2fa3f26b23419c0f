"""PETSc KSP set-up shared by the split steps: an options prefix per step, user
options override the defaults, and a converged reason <= 0 is an error."""
from __future__ import annotations

from petsc4py import PETSc


class SolverError(RuntimeError):
    """A linear solve did not converge (PETSc converged reason <= 0) or produced NaN."""


REASONS = {v: k for k, v in vars(PETSc.KSP.ConvergedReason).items() if isinstance(v, int)}

#: MUMPS LU; icntl_14 raises the workspace (three-field systems failed to factor
#: without it, PLATFORM.md), icntl_24 detects null pivots.
DIRECT = {
    "ksp_type": "preonly",
    "pc_type": "lu",
    "pc_factor_mat_solver_type": "mumps",
    "mat_mumps_icntl_14": 200,
    "mat_mumps_icntl_24": 1,
}


def has_mumps() -> bool:
    return PETSc.Sys.hasExternalPackage("mumps")


#: (prefix, key) -> value string of every option make_ksp set as a default.
_DEFAULTED: dict[tuple[str, str], str] = {}


def make_ksp(comm, prefix: str, defaults: dict, A: PETSc.Mat | None = None) -> PETSc.KSP:
    """A KSP with options prefix ``prefix``; ``defaults`` are set only where the user
    gave no ``-<prefix>option`` on the command line or in PETSC_OPTIONS.

    The defaults stay in PETSc's options database (MUMPS and fieldsplit read theirs
    only when the preconditioner is set up), but they are remembered as ours: a
    later KSP with the same prefix replaces them, and drops those it does not set,
    instead of mistaking them for user options."""
    opts = PETSc.Options()
    for pk, value in list(_DEFAULTED.items()):
        if pk[0] != prefix:
            continue
        if opts.getString(pk[0] + pk[1], None) != value:
            del _DEFAULTED[pk]  # the user set it since: theirs now
        elif pk[1] not in defaults:
            opts.delValue(pk[0] + pk[1])
            del _DEFAULTED[pk]
    for key, value in defaults.items():
        if (prefix, key) in _DEFAULTED or not opts.hasName(prefix + key):
            opts.setValue(prefix + key, value)
            _DEFAULTED[(prefix, key)] = opts.getString(prefix + key)
    ksp = PETSc.KSP().create(comm)
    ksp.setOptionsPrefix(prefix)
    if A is not None:
        ksp.setOperators(A)
    ksp.setFromOptions()
    return ksp


def solve(ksp: PETSc.KSP, b: PETSc.Vec, x: PETSc.Vec, what: str) -> int:
    """Solve and check: raise SolverError on a non-positive converged reason or NaN."""
    ksp.solve(b, x)
    reason = ksp.getConvergedReason()
    if reason <= 0:
        raise SolverError(
            f"{what}: KSP '{ksp.getOptionsPrefix()}' did not converge "
            f"(reason {reason} {REASONS.get(reason, '')}, {ksp.getIterationNumber()} iterations); "
            f"tune it with -{ksp.getOptionsPrefix()}ksp_type/-pc_type or reduce time.dt")
    norm = x.norm()
    if norm != norm:  # NaN
        raise SolverError(f"{what}: KSP '{ksp.getOptionsPrefix()}' returned NaN")
    return ksp.getIterationNumber()
