"""Long runs that survive (issue 13): checkpoints in the run loop, ``femvesicle run --resume``,
signals, failures, corrupt checkpoints, a full disk, the size guard and the 3D defaults.

The kill-and-resume tests run ``femvesicle`` in subprocesses (``mpirun -n 2`` for the resume on
two ranks): they are serial tests, not marked ``mpi``. The random moment of each kill is drawn
from a seeded generator (the seed is in the assertion messages); the kill comes at a random
time after a random number of rows, so mid-step, mid-output or mid-checkpoint alike."""
import os
import random
import re
import shutil
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from mpi4py import MPI

from femvesicle import checkpoint as ck
from femvesicle import config
from femvesicle.diagnostics import COLUMNS
from femvesicle.io import read_csv

ROOT = Path(__file__).parents[1]
EXE = str(ROOT / ".venv" / "bin" / "femvesicle") if (ROOT / ".venv" / "bin" / "femvesicle").exists() else None
COARSE = ["mesh.h_membrane=0.1", "interface.eps_phi=0.1", "interface.eps_c=0.1", "mesh.h_bulk=0.25"]
#: cheaper still, for the CI versions of the flow cases (h = 2 eps, the coarsest allowed)
COARSER = ["mesh.h_membrane=0.2", "interface.eps_phi=0.1", "interface.eps_c=0.1", "mesh.h_bulk=0.4",
           "mesh.half_lengths=[1.7,1.7]"]
CASES = {
    # no flow: membrane and composition steps, fixed dt
    "noflow": COARSE + ["time.dt=0.002", "time.t_end=0.2", "output.every=5", "output.checkpoint_every=7"],
    # the main new path: implicit coupling, adaptive dt, shear in the periodic box
    "implicit_auto": COARSER + ["physics.flow='shear'", "physics.boundary='walls_periodic'",
                                "solver.coupling='implicit'", "time.dt='auto'", "time.t_end=0.04",
                                "output.interval=0.005", "output.checkpoint_every=4"],
    # the split scheme with a fixed dt (iterative fluid: lagged AMG, previous-velocity guess)
    "split_fixed": COARSER + ["physics.flow='shear'", "physics.boundary='walls_periodic'",
                              "solver.pressure_update='rotational'", "time.dt=0.002", "time.t_end=0.05",
                              "output.every=3", "output.checkpoint_every=4"],
    # re-meshed on a schedule: checkpoints before and after re-meshes
    "remesh": COARSE + ["mesh.adapt=true", "mesh.remesh_every=6", "time.dt=0.005", "time.t_end=0.12",
                        "output.every=2", "output.checkpoint_every=4"],
}
#: the brief's coarse config for the flow cases (slower: marked slow)
SLOW_CASES = {
    "implicit_auto_coarse": COARSE + [o for o in CASES["implicit_auto"][len(COARSER):] if "t_end" not in o]
    + ["time.t_end=0.02"],
    "split_fixed_coarse": COARSE + CASES["split_fixed"][len(COARSER):],
}

needs_exe = pytest.mark.skipif(EXE is None or MPI.COMM_WORLD.size > 1,
                               reason="subprocess tests: serial, with .venv/bin/femvesicle")


def env():
    e = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1", OMP_NUM_THREADS="1",
             PYTHONFAULTHANDLER="1")  # a crash in a run prints its stack
    e.pop("PETSC_OPTIONS", None)
    return e


def cmd(args, ranks=1):
    base = [EXE] + list(args)
    return base if ranks == 1 else ["mpirun", "-n", str(ranks), "--oversubscribe"] + base


def femvesicle(args, ranks=1, timeout=300, extra_env=None):
    """Run the CLI; returns the CompletedProcess (stdout, stderr as text)."""
    return subprocess.run(cmd(args, ranks), capture_output=True, text=True, timeout=timeout,
                          env=dict(env(), **(extra_env or {})), cwd=ROOT)


def failure(r, out: Path) -> str:
    """Everything a failed run left: exit code, stdout, stderr and the tail of its run.log."""
    log = out / "run.log"
    tail = "\n".join(log.read_text().splitlines()[-30:]) if log.is_file() else "(no run.log)"
    return (f"exit {r.returncode}\n--- stdout\n{r.stdout}\n--- stderr\n{r.stderr}\n"
            f"--- {log} (tail)\n{tail}")


def sets(overrides):
    out = []
    for o in overrides:
        out += ["--set", o]
    return out


def csv_rows(path: Path) -> int:
    try:
        return max(0, len(path.read_text().splitlines()) - 1)
    except FileNotFoundError:
        return 0


def start_and_kill(args, out: Path, rng, min_rows: int, max_rows: int, sig=signal.SIGKILL, ranks=1):
    """Start ``femvesicle run ARGS --out OUT``, wait until it has written a random number of rows
    in [min_rows, max_rows] and a checkpoint, then wait a random fraction (at most 0.6 s) of the
    time a row has taken so far, and send ``sig``: the kill lands inside the next row's interval,
    however fast the machine. Returns (returncode, rows at the kill, stderr)."""
    target = rng.randint(min_rows, max_rows)
    fraction = rng.uniform(0.0, 1.0)
    p = subprocess.Popen(cmd(list(args) + ["--out", str(out), "--quiet"], ranks), env=env(), cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    t_first = None  # when the first row appeared (the set-up before it is not a row's time)
    while p.poll() is None and time.time() - t0 < 240:
        rows = csv_rows(out / "diagnostics.csv")
        if rows >= 1 and t_first is None:
            t_first = time.time()
        if rows >= target and ck.list_checkpoints(out / "checkpoints"):
            break
        time.sleep(0.01)
    per_row = (time.time() - t_first) / max(1, rows - 1) if t_first is not None else 0.0
    time.sleep(fraction * min(0.6, per_row))
    rows = csv_rows(out / "diagnostics.csv")
    if p.poll() is None:
        if ranks == 1:
            p.send_signal(sig)
        else:  # as a batch system does: every rank gets the signal
            for pid in _children(p.pid):
                os.kill(pid, sig)
    _, err = p.communicate(timeout=240)
    return p.returncode, rows, err


def _children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout.split()
    return [int(x) for x in out]


def _discontinuous_columns() -> tuple:
    """Columns that are discontinuous functions of the fields (femvesicle.surface: counts and
    fractions of cells on the discrete membrane surface, whose membership flips with round-off):
    compared for presence, not to a tolerance."""
    try:
        from femvesicle.surface import SURFACE_COLUMNS
    except ImportError:
        return ()
    return tuple(SURFACE_COLUMNS)


def same_diagnostics(a: Path, b: Path, rtol: float, what: str = "") -> float:
    """Both diagnostics.csv have the same rows (t equal) and every column within rtol × its
    scale (max |column|, floor 1e-12); NaNs in the same places. Returns the largest relative
    difference. (The discontinuous surface columns are only checked to be there.)"""
    da, db = read_csv(a / "diagnostics.csv"), read_csv(b / "diagnostics.csv")
    assert tuple(da) == tuple(db) == COLUMNS
    assert len(da["t"]) == len(db["t"]), f"{what}: {len(da['t'])} rows vs {len(db['t'])}"
    np.testing.assert_allclose(da["t"], db["t"], rtol=1e-14, atol=0, err_msg=what)
    worst = 0.0
    for k in (c for c in COLUMNS if c not in _discontinuous_columns()):
        x, y = da[k], db[k]
        assert np.array_equal(np.isnan(x), np.isnan(y)), (what, k)
        ok = ~np.isnan(x)
        scale = max(float(np.abs(y[ok]).max(initial=0.0)), 1e-12)
        d = float(np.abs(x[ok] - y[ok]).max(initial=0.0)) / scale
        worst = max(worst, d)
        assert d <= rtol, f"{what}: column {k} differs by {d:.3g} (relative) > {rtol:g}"
    return worst


def xdmf_times(folder: Path) -> list[float]:
    """Output times of the field series over fields.xdmf, fields_001.xdmf, ... in order; every
    file's HDF5 readable, each file's fields at the same times."""
    import h5py

    files = sorted(folder.glob("fields*.xdmf"), key=lambda p: (p.name != "fields.xdmf", p.name))
    times = []
    for f in files:
        xml = f.read_text()
        per_field = {}
        for name, body in re.findall(r'<Grid Name="(\w+)" GridType="Collection" CollectionType="Temporal">(.*?)'
                                     r'</Grid>\s*</Grid>', xml, flags=re.S):
            per_field[name] = [float(v) for v in re.findall(r'<Time Value="([^"]+)"', body)]
        assert per_field, f"{f.name}: no time series"
        series = list(per_field.values())
        assert all(s == series[0] for s in series), f"{f.name}: fields at different times"
        with h5py.File(f.with_suffix(".h5"), "r") as h5:  # a killed writer leaves it unreadable
            for ref in re.findall(r"\.h5:(\S+)</DataItem>", xml):
                assert h5[ref].shape[0] > 0
        times += series[0]
    return times


def check_series(folder: Path) -> None:
    """The field series has one entry per diagnostics row: no duplicate, no missing time."""
    t = list(read_csv(folder / "diagnostics.csv")["t"])
    assert xdmf_times(folder) == pytest.approx(t, rel=1e-15, abs=1e-15)


@pytest.fixture(scope="module")
def unbroken(tmp_path_factory):
    """The unbroken 1-rank run of a case, made once per module."""
    made, failed = {}, {}
    base = tmp_path_factory.mktemp("unbroken")

    def get(name, overrides):
        # a failed reference run fails every test that needs it with its own message
        assert name not in failed, f"the unbroken run {name!r} failed: {failed.get(name)}"
        if name not in made:
            out = base / name
            r = femvesicle(["run", *sets(overrides), "--out", str(out), "--quiet"])
            if r.returncode != 0:
                failed[name] = failure(r, out)
            assert r.returncode == 0, failed.get(name)
            made[name] = out
        return made[name]

    return get


def kill_and_resume(tmp_path, unbroken, name, overrides, seed, ranks_resume=(1,)):
    """Kill a run of ``overrides`` with SIGKILL at a random moment, resume it (on each rank count
    in ``ranks_resume``, from a copy of the killed folder) and compare with the unbroken run.
    Returns {ranks: (folder, worst relative difference)}."""
    rng = random.Random(seed)
    ref = unbroken(name, overrides)
    n_rows = csv_rows(ref / "diagnostics.csv")
    killed = tmp_path / "killed"
    rc, rows, err = start_and_kill(["run", *sets(overrides)], killed, rng, 2, max(2, n_rows - 3))
    assert rc == -signal.SIGKILL, f"seed {seed}: the run ended before the kill (rc {rc}): {err}"
    assert ck.list_checkpoints(killed / "checkpoints"), f"seed {seed}: no checkpoint before the kill"
    out = {}
    for ranks in ranks_resume:
        folder = tmp_path / f"resumed_{ranks}"
        shutil.copytree(killed, folder)
        r = femvesicle(["run", "--resume", str(folder), "--quiet"], ranks=ranks)
        assert r.returncode == 0, f"seed {seed}, {ranks} rank(s): {r.stderr}"
        log = (folder / "run.log").read_text()
        assert re.search(r"--resume .*: from checkpoints/checkpoint_\d{8}\.h5 \(step \d+, t = ", log), log
        check_series(folder)
        out[ranks] = folder
    return ref, rows, out


# ---------------------------------------------------------------- kill and resume
@needs_exe
@pytest.mark.parametrize("name", list(CASES))
def test_kill_and_resume_same_rank_count(tmp_path, unbroken, name):
    """SIGKILL at a random moment, resume on the same (one) rank: the diagnostics agree with the
    unbroken run to 1e-12 (in fact bitwise: the restored mesh is the original one), the field
    series has no duplicate and no missing time."""
    seed = 1000 + list(CASES).index(name)
    ref, rows, out = kill_and_resume(tmp_path, unbroken, name, CASES[name], seed)
    worst = same_diagnostics(out[1], ref, 1e-12, f"{name}, seed {seed}, killed at {rows} rows")
    print(f"{name}: killed at {rows} rows, resumed on 1 rank: largest relative difference {worst:.3g}")
    check_series(ref)


@needs_exe
@pytest.mark.parametrize("name", list(CASES))
def test_kill_and_resume_on_two_ranks(tmp_path, unbroken, name):
    """Killed on one rank, resumed on two (mpirun): the diagnostics agree with the unbroken
    one-rank run to 1e-8; the Δt controller's history carries over (the same number of rows,
    the same output times)."""
    seed = 2000 + list(CASES).index(name)
    ref, rows, out = kill_and_resume(tmp_path, unbroken, name, CASES[name], seed, ranks_resume=(2,))
    worst = same_diagnostics(out[2], ref, 1e-8, f"{name} on 2 ranks, seed {seed}, killed at {rows} rows")
    print(f"{name}: killed at {rows} rows, resumed on 2 ranks: largest relative difference {worst:.3g}")
    assert "continuing on 2 rank(s)" in (out[2] / "run.log").read_text()


@needs_exe
@pytest.mark.slow
@pytest.mark.parametrize("ranks", [1, 2])
@pytest.mark.parametrize("name", list(SLOW_CASES))
def test_kill_and_resume_coarse_flow_cases(tmp_path, unbroken, name, ranks):
    """The flow cases on the brief's coarse mesh (h = eps = 0.1): same rank count to 1e-12,
    two ranks after one to 1e-8."""
    seed = 3000 + 10 * list(SLOW_CASES).index(name) + ranks
    ref, rows, out = kill_and_resume(tmp_path, unbroken, name, SLOW_CASES[name], seed, ranks_resume=(ranks,))
    worst = same_diagnostics(out[ranks], ref, 1e-12 if ranks == 1 else 1e-8, f"{name} on {ranks}, seed {seed}")
    print(f"{name}: killed at {rows} rows, resumed on {ranks} rank(s): largest relative difference {worst:.3g}")


# ---------------------------------------------------------------- signals
NOCK = [o for o in CASES["noflow"] if not o.startswith("output.checkpoint_every")]


@needs_exe
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGUSR1], ids=lambda s: s.name)
def test_signal_writes_checkpoint_and_exits_4(tmp_path, unbroken, sig):
    """A signal (checkpoints otherwise off) finishes the step, writes a checkpoint, exits with 4
    and a message; the resumed run ends as the unbroken one (1e-12)."""
    rng = random.Random(4000 + sig)
    out = tmp_path / "run"
    p = subprocess.Popen(cmd(["run", *sets(NOCK), "--out", str(out), "--quiet"]), env=env(), cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    target = rng.randint(2, 12)
    while p.poll() is None and csv_rows(out / "diagnostics.csv") < target:
        time.sleep(0.02)
    time.sleep(rng.uniform(0, 0.3))
    p.send_signal(sig)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 4, err
    assert f"interrupted by {sig.name} after step" in err and "femvesicle run --resume" in err, err
    cps = ck.list_checkpoints(out / "checkpoints")
    assert len(cps) == 1, cps
    info = ck.checkpoint_info(cps[0], MPI.COMM_SELF)
    assert info["meta"]["reason"] == sig.name and info["step"] == info["meta"]["loop"]["k"] > 0
    assert f"{sig.name} received: stopping after step {info['step']}" in (out / "run.log").read_text()
    r = femvesicle(["run", "--resume", str(out), "--quiet"])
    assert r.returncode == 0, r.stderr
    same_diagnostics(out, unbroken("noflow_nock", NOCK), 1e-12, sig.name)
    check_series(out)


@needs_exe
def test_sigint_during_mesh_build_exits_4(tmp_path):
    """A Ctrl-C while gmsh is imported or meshing (importing gmsh sets SIGINT to SIG_DFL, which
    killed the run with -2 and no checkpoint) stops the run after step 0 with a checkpoint and
    exit 4, at any moment after the handler is installed."""
    rng = random.Random(4100)
    tested = 0
    for i in range(3):
        out = tmp_path / f"run{i}"
        p = subprocess.Popen(cmd(["run", *sets(NOCK), "--out", str(out), "--quiet"]), env=env(), cwd=ROOT,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        log = out / "run.log"
        while p.poll() is None and not (log.exists() and "size estimate" in log.read_text()):
            time.sleep(0.005)
        time.sleep(rng.uniform(0.02, 0.4))  # gmsh's import and the build take ~0.5 s here
        if csv_rows(out / "diagnostics.csv") > 0:
            continue  # the build was over: not the case under test
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=120)
        assert p.returncode == 4, f"rc {p.returncode}: {err}"
        assert "interrupted by SIGINT after step 0" in err, err
        assert len(ck.list_checkpoints(out / "checkpoints")) == 1
        tested += 1
    assert tested, "every build was over before the signal: nothing tested"


@needs_exe
def test_sigterm_to_one_rank_stops_all(tmp_path, unbroken):
    """On two ranks a SIGTERM that reaches one rank only is agreed by all (allreduce after each
    step): one checkpoint, exit 4 through mpirun; resumed on two ranks it agrees with the
    unbroken one-rank run to 1e-8."""
    out = tmp_path / "run"
    p = subprocess.Popen(cmd(["run", *sets(NOCK), "--out", str(out), "--quiet"], ranks=2), env=env(), cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    while p.poll() is None and csv_rows(out / "diagnostics.csv") < 4:
        time.sleep(0.02)
    ranks = _children(p.pid)
    assert len(ranks) == 2
    os.kill(ranks[-1], signal.SIGTERM)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 4, err
    assert len(ck.list_checkpoints(out / "checkpoints")) == 1
    r = femvesicle(["run", "--resume", str(out), "--quiet"], ranks=2)
    assert r.returncode == 0, r.stderr
    same_diagnostics(out, unbroken("noflow_nock", NOCK), 1e-8, "SIGTERM on one of two ranks")
    check_series(out)


# ---------------------------------------------------------------- failures
@needs_exe
def test_solver_failure_checkpoints_last_good_state(tmp_path, unbroken):
    """A linear solve that fails (PETSc options make the membrane KSP give up) stops the run with
    exit 3 and a checkpoint of the last good state; resumed without them, the run ends as the
    unbroken one."""
    out = tmp_path / "run"
    bad = {"PETSC_OPTIONS": "-membrane_ksp_type gmres -membrane_pc_type none -membrane_ksp_max_it 2"}
    r = femvesicle(["run", *sets(CASES["noflow"]), "--out", str(out), "--quiet"], extra_env=bad)
    assert r.returncode == 3, r.stderr
    assert "solver failed" in r.stderr and "the last good state (step 0, t = 0)" in r.stderr, r.stderr
    assert [p.name for p in ck.list_checkpoints(out / "checkpoints")] == ["checkpoint_00000000.h5"]
    assert csv_rows(out / "diagnostics.csv") == 1
    r = femvesicle(["run", "--resume", str(out), "--quiet"])
    assert r.returncode == 0, r.stderr
    same_diagnostics(out, unbroken("noflow", CASES["noflow"]), 1e-12, "after a solver failure")


SMALL = COARSE + ["time.dt=0.01", "output.every=2", "output.checkpoint_every=3"]


@pytest.mark.mpi
@pytest.mark.parametrize("how", ["raise", "nan"])
def test_failure_mid_step_checkpoint_is_the_last_good_state(shared_tmp, monkeypatch, how):
    """A step that fails after it changed the State (the membrane step solved, then an error; or
    NaN in the fields): the checkpoint holds the State before that step, and a resume from it
    ends as the unbroken run."""
    from femvesicle import stepper
    from femvesicle.run import resume, run
    from femvesicle.solvers import SolverError

    cfg = config.load(overrides=SMALL + ["time.t_end=0.08"])
    ref = run(cfg, out=shared_tmp / "ref", quiet=True)
    real, calls = stepper.NoFlow.advance, {"n": 0}

    def failing(self, dt):
        rec = real(self, dt)
        calls["n"] += 1
        if calls["n"] == 5:
            if how == "raise":
                raise SolverError("injected failure")
            self.state.phi.x.array[0] = np.nan
        return rec

    monkeypatch.setattr(stepper.NoFlow, "advance", failing)
    with pytest.raises(SolverError, match=r"the last good state \(step 4, t = 0.04\) is in .*checkpoint_00000004"):
        run(cfg, out=shared_tmp / "fail", quiet=True)
    monkeypatch.undo()
    r = ck.load_latest(shared_tmp / "fail" / "checkpoints", MPI.COMM_WORLD)
    assert r.state.step == 4 and r.meta["reason"] == "failure" and r.state.all_finite()
    res = resume(shared_tmp / "fail", quiet=True)
    assert res.resumed_from.name == "checkpoint_00000004.h5"
    same_diagnostics(shared_tmp / "fail", ref.out, 1e-8 if MPI.COMM_WORLD.size > 1 else 1e-12, how)


@pytest.mark.parametrize("mode", [pytest.param("direct", marks=pytest.mark.mpi), "anderson"])
def test_signal_during_a_coupled_step_abandons_it(shared_tmp, monkeypatch, mode):
    """SIGUSR1 to rank 0 in the middle of a coupled step (its second nonlinear iteration): the
    ranks agree on it at the next iteration, the step is abandoned with the State untouched,
    the checkpoint holds the step before, no row of the abandoned step is written, and a
    resume from it ends as the unbroken run: to 1e-12 with Newton ("direct", a Jacobian at
    every iterate); the chord iteration keeps an LU from earlier steps, which a resume from
    an unscheduled checkpoint refactors, so there the two runs agree to the Newton
    tolerance only, and that comparison is left to the scheduled-checkpoint tests. Before,
    a signal waited for the step to end (3D steps of minutes: longer than a batch system's
    grace time)."""
    from femvesicle import coupled
    from femvesicle.run import Interrupted, resume, run

    cfg = config.load(overrides=CASES["implicit_auto"] + [f"solver.coupled='{mode}'"])
    ref = run(cfg, out=shared_tmp / "ref", quiet=True) if mode == "direct" else None
    real, seen = coupled.check_interrupt, {"second": 0, "step": None}

    def signalling(where):
        if where.endswith("iteration 2"):
            seen["second"] += 1
            if seen["second"] == 4 and MPI.COMM_WORLD.rank == 0:
                os.kill(os.getpid(), signal.SIGUSR1)
        real(where)

    monkeypatch.setattr(coupled, "check_interrupt", signalling)
    with pytest.raises(Interrupted) as info:
        run(cfg, out=shared_tmp / "stopped", quiet=True)
    monkeypatch.undo()
    i = info.value
    assert i.signal_name == "SIGUSR1" and seen["second"] == 4
    log = (shared_tmp / "stopped" / "run.log").read_text()
    assert re.search(rf"stop signal during coupled \w+ iteration 2: step {i.step + 1} .* abandoned", log), log
    r = ck.load_latest(shared_tmp / "stopped" / "checkpoints", MPI.COMM_WORLD)
    assert r.state.step == i.step and r.meta["reason"] == "SIGUSR1" and r.state.t == pytest.approx(i.t, abs=1e-15)
    assert read_csv(shared_tmp / "stopped" / "diagnostics.csv")["t"][-1] <= i.t + 1e-12
    if ref is not None:
        res = resume(shared_tmp / "stopped", quiet=True)
        assert res.resumed_from == i.checkpoint
        same_diagnostics(shared_tmp / "stopped", ref.out, 1e-8 if MPI.COMM_WORLD.size > 1 else 1e-12, "abandoned")


# ---------------------------------------------------------------- corrupt checkpoints, full disk
@pytest.mark.mpi
def test_truncated_newest_checkpoint_falls_back(shared_tmp):
    """The newest checkpoint truncated: the resume says so, puts it aside, continues from the
    previous one (its later rows dropped and recomputed) and ends as the unbroken run."""
    from femvesicle.run import resume, run

    comm = MPI.COMM_WORLD
    ref = run(config.load(overrides=SMALL + ["time.t_end=0.14"]), out=shared_tmp / "ref", quiet=True)
    out = shared_tmp / "run"
    res = run(config.load(overrides=SMALL + ["time.t_end=0.1"]), out=out, quiet=True)
    names = [p.name for p in ck.list_checkpoints(out / "checkpoints")]
    assert names == ["checkpoint_00000009.h5", "checkpoint_00000010.h5"] and res.checkpoint.name == names[-1]
    if comm.rank == 0:
        p = out / "checkpoints" / names[-1]
        with open(p, "r+b") as fh:
            fh.truncate(p.stat().st_size // 2)
    comm.barrier()
    res = resume(out, ["time.t_end=0.14"], quiet=True)
    assert res.resumed_from.name == "checkpoint_00000009.h5"
    assert (out / "checkpoints" / "checkpoint_00000010.h5.corrupt").is_file()
    log = (out / "run.log").read_text()
    assert "checkpoint_00000010.h5 skipped" in log and "from checkpoints/checkpoint_00000009.h5 (step 9" in log
    assert "diagnostics.csv continues after row 5 (1 later row(s) dropped)" in log
    assert "changed: time.t_end: 0.1 -> 0.14" in log
    same_diagnostics(out, ref.out, 1e-8 if comm.size > 1 else 1e-12, "after the fallback")
    if comm.rank == 0:
        check_series(out)


def _enospc(*args, **kwargs):
    raise OSError(28, "No space left on device")


@pytest.mark.mpi
def test_full_disk_reported_last_good_checkpoint_valid(shared_tmp, monkeypatch):
    """The disk fills after the first checkpoint (ENOSPC on one rank): every later checkpoint
    fails, is reported in the log, leaves no file behind and the run goes on; the first stays
    valid and a resume from it ends as the unbroken run."""
    from femvesicle.run import resume, run

    comm = MPI.COMM_WORLD
    cfg = config.load(overrides=SMALL + ["time.t_end=0.08"])
    ref = run(cfg, out=shared_tmp / "ref", quiet=True)
    real, state = ck.write_checkpoint, {"n": 0}

    def filling(*args, **kwargs):
        state["n"] += 1
        if state["n"] == 2 and comm.rank == comm.size - 1:
            monkeypatch.setattr(ck, "_write_slab", _enospc)
        return real(*args, **kwargs)

    monkeypatch.setattr(ck, "write_checkpoint", filling)
    out = shared_tmp / "run"
    run(cfg, out=out, quiet=True)
    monkeypatch.undo()
    assert [p.name for p in (out / "checkpoints").iterdir()] == ["checkpoint_00000003.h5"]  # no temporaries
    log = (out / "run.log").read_text() if comm.rank == 0 else ""
    if comm.rank == 0:
        assert re.search(r"checkpoint at step 6 failed: .*ENOSPC.*No space left on device; the last good "
                         r"checkpoint \(checkpoint_00000003\.h5\) stays valid; the run goes on", log), log
    assert ck.load_latest(out / "checkpoints", comm).state.step == 3
    resume(out, quiet=True)
    same_diagnostics(out, ref.out, 1e-8 if comm.size > 1 else 1e-12, "after a full disk")


@pytest.mark.mpi
def test_signal_on_a_full_disk_exits_5(shared_tmp, monkeypatch, capsys):
    """A signal arrives and the disk is full: the checkpoint fails, the CLI says so and exits 5;
    the earlier checkpoint is intact."""
    from femvesicle import stepper
    from femvesicle.cli import main

    comm = MPI.COMM_WORLD
    real, calls = stepper.NoFlow.advance, {"n": 0}

    def signalled(self, dt):
        calls["n"] += 1
        if calls["n"] == 5:
            monkeypatch.setattr(ck, "_write_slab", _enospc)
            if comm.rank == 0:
                os.kill(os.getpid(), signal.SIGTERM)
        return real(self, dt)

    monkeypatch.setattr(stepper.NoFlow, "advance", signalled)
    out = shared_tmp / "run"
    rc = main(["run", *sets(SMALL + ["time.t_end=0.2"]), "--out", str(out), "--quiet"])
    monkeypatch.undo()
    assert rc == 5
    if comm.rank == 0:
        err = capsys.readouterr().err
        assert "checkpoint error" in err and "ENOSPC" in err, err
    assert [p.name for p in ck.list_checkpoints(out / "checkpoints")] == ["checkpoint_00000003.h5"]
    assert ck.load_latest(out / "checkpoints", comm).state.step == 3


# ---------------------------------------------------------------- resume: what may change
@pytest.mark.mpi
def test_resume_extends_t_end_and_refuses_physics(shared_tmp, capsys):
    """A finished run (final checkpoint) continues to a later t_end as if run there at once; a
    --set of physics, mesh or time.dt is refused with a message, before anything is written."""
    from femvesicle.cli import main
    from femvesicle.run import resume, run

    comm = MPI.COMM_WORLD
    ref = run(config.load(overrides=SMALL + ["time.t_end=0.1"]), out=shared_tmp / "ref", quiet=True)
    out = shared_tmp / "run"
    res = run(config.load(overrides=SMALL + ["time.t_end=0.06"]), out=out, quiet=True)
    assert res.checkpoint.name == "checkpoint_00000006.h5"  # the end of the run
    before = {p.name: p.stat().st_mtime_ns for p in out.rglob("*")}
    for bad, words in ((["physics.Ca=1"], "physics.Ca: 36.0 -> 1.0"), (["time.dt=0.005"], "time.dt"),
                       (["mesh.h_bulk=0.3"], "mesh.h_bulk"), (["solver.coupling='implicit'"], "solver.coupling")):
        assert main(["run", "--resume", str(out), *sets(bad), "--quiet"]) == 2
        err = capsys.readouterr().err
        if comm.rank == 0:
            assert "refused to change" in err and words in err and "time.t_end" in err, err
    assert main(["run", "--resume", str(out), str(ROOT / "configs" / "shear_2d.toml")]) == 2
    assert main(["run", "--resume", str(shared_tmp / "nothing")]) == 2
    assert {p.name: p.stat().st_mtime_ns for p in out.rglob("*")} == before  # nothing written
    assert resume(out, quiet=True).rows == []  # already at t_end: nothing to do
    resume(out, ["time.t_end=0.1", "solver.membrane='iterative'"], quiet=True)
    same_diagnostics(out, ref.out, 1e-8, "extended")  # the iterative membrane solve: to its tolerance
    assert config.load(out / "config.toml").solver.membrane == "iterative"  # the folder's config follows


@pytest.mark.mpi
def test_no_checkpoint_no_resume_and_checkpoints_off_by_default(shared_tmp, capsys):
    from femvesicle.cli import main
    from femvesicle.run import run

    comm = MPI.COMM_WORLD
    out = shared_tmp / "run"
    run(config.load(overrides=COARSE + ["time.dt=0.01", "time.t_end=0.03", "output.every=1"]), out=out, quiet=True)
    assert not (out / "checkpoints").exists()
    assert sorted(p.name for p in out.glob("fields*")) == ["fields.h5", "fields.xdmf"]  # one file as before
    assert main(["run", "--resume", str(out), "--quiet"]) == 2
    if comm.rank == 0:
        assert "no checkpoint in" in capsys.readouterr().err


# ---------------------------------------------------------------- guards and defaults
ISSUE_3D = ["mesh.dim=3", "vesicle.shape='sphere'", "mesh.h_membrane=0.025"]


@needs_exe
def test_oversized_mesh_refused_quickly_writing_nothing(tmp_path):
    """The issue's case (the 2D h_membrane 0.025 on a 3D sphere: 5.9M cells, 582 s and 7 GB to
    build) is refused before the mesh is built, naming the keys and the estimate, and nothing
    is written. The whole CLI call takes 1–2 s (mostly imports; measured 1.4 s with two runs on
    the machine, printed below); the bound is far above that and far below the build, so a loaded
    machine does not fail it (test_size_guard_in_process_and_force shows gmsh is not run)."""
    out = tmp_path / "big"
    t0 = time.perf_counter()
    r = femvesicle(["run", *sets(ISSUE_3D), "--out", str(out)])
    elapsed = time.perf_counter() - t0
    assert r.returncode == 2, r.stderr
    assert elapsed < 60.0, elapsed
    for k in ("mesh.dim = 3", "mesh.h_membrane = 0.025", "mesh.h_bulk", "mesh.band_width", "mesh.refine",
              "cells", "GB", "--force"):
        assert k in r.stderr, r.stderr
    assert re.search(r"about 5\d{6} cells", r.stderr), r.stderr
    assert not out.exists() and list(tmp_path.iterdir()) == []
    print(f"refused in {elapsed:.2f} s: {r.stderr.strip()}")


def test_size_guard_in_process_and_force(tmp_path, monkeypatch):
    from femvesicle.meshes.box import MEMORY_ENV, MeshTooLarge
    from femvesicle.run import run

    import femvesicle.meshes.box as box

    def no_gmsh(*args, **kwargs):
        raise AssertionError("gmsh was run before the size guard")

    cfg = config.load(overrides=ISSUE_3D)
    with monkeypatch.context() as m:
        m.setattr(box, "_gmsh_model", no_gmsh)
        with pytest.raises(MeshTooLarge, match="mesh too large for this machine"):
            run(cfg, out=tmp_path / "big", quiet=True, comm=MPI.COMM_SELF)
    assert not (tmp_path / "big").exists()
    small = config.load(overrides=COARSE + ["time.t_end=0"])
    monkeypatch.setenv(MEMORY_ENV, "50M")  # a machine smaller than the run
    with pytest.raises(MeshTooLarge, match=r"more than the 0.0524 GB available \(\$FEMVESICLE_MEMORY_AVAILABLE\)"):
        run(small, out=tmp_path / "small", quiet=True, comm=MPI.COMM_SELF)
    assert not (tmp_path / "small").exists()
    run(small, out=tmp_path / "small", quiet=True, comm=MPI.COMM_SELF, force=True)
    assert "--force: building a mesh estimated above the available memory" in (tmp_path / "small" / "run.log").read_text()


@needs_exe
def test_sphere_without_axes_runs_with_3d_defaults(tmp_path):
    """`--set mesh.dim=3 --set vesicle.shape=sphere` on the built-in default (which gives no axes)
    runs, with the 3D cell sizes, and the log says which defaults were applied."""
    out = tmp_path / "sphere"
    r = femvesicle(["run", "--set", "mesh.dim=3", "--set", "vesicle.shape='sphere'", "--set",
                    "mesh.half_lengths=[1.4,1.4,1.4]", "--set", "time.t_end=0.01", "--out", str(out), "--quiet"])
    assert r.returncode == 0, r.stderr
    log = (out / "run.log").read_text()
    assert "default for mesh.dim = 3: mesh.h_membrane = 0.1 (3D default: 2 interface.eps_phi)" in log
    assert "default for mesh.dim = 3: mesh.h_bulk = 0.4 (3D default)" in log
    cfg = config.load(out / "config.toml")
    assert (cfg.mesh.h_membrane, cfg.mesh.h_bulk, cfg.vesicle.shape) == (0.1, 0.4, "sphere")
    assert config.applied_defaults(cfg) == ()  # the run folder's config gives every key
    d = read_csv(out / "diagnostics.csv")
    assert list(d["t"]) == pytest.approx([0.0, 0.01])


@needs_exe
@pytest.mark.slow
def test_default_sphere_3d_runs_in_minutes(tmp_path):
    """The 3D default sphere at the default box size (1.6e5 cells, 2.7e4 P1 dofs): the mesh in
    ~7 s, one no-flow step in ~30 s here (MUMPS on the 3-field membrane system)."""
    out = tmp_path / "sphere"
    t0 = time.perf_counter()
    r = femvesicle(["run", "--set", "mesh.dim=3", "--set", "vesicle.shape='sphere'", "--set", "time.t_end=0.01",
                    "--out", str(out), "--quiet"], timeout=1200)
    assert r.returncode == 0, r.stderr
    print(f"default 3D sphere, 1 step: {time.perf_counter() - t0:.0f} s")
    assert len(read_csv(out / "diagnostics.csv")["t"]) == 2
