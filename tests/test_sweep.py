"""The sweep tool (femvesicle.sweep, issue 16): the sweep file and its validation, the plan for
existing run folders (skip, resume, restart, refuse), the results (θ statistics, sweep.csv, the
phase diagram, the sweep page), and the whole thing in subprocesses: a 2×2 sweep of short 2D
shear runs killed with SIGKILL mid-run and rerun, and one point under mpirun.

The subprocess tests are serial (not marked ``mpi``): the sweep starts its own processes."""
import csv
import fcntl
import io
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mpi4py import MPI

from femvesicle import config
from femvesicle import sweep as sw

ROOT = Path(__file__).parents[1]
SHEAR = ROOT / "configs" / "shear_2d.toml"
serial = pytest.mark.skipif(MPI.COMM_WORLD.size > 1, reason="starts subprocesses: serial only")

#: the 2×2 sweep of the brief: 30 steps of the coarse 2D shear case per point
SWEEP_2X2 = f"""base = "{SHEAR}"
[set]
"solver.coupling" = "split"
"time.dt" = 0.001
"time.t_end" = 0.03
"output.every" = 5
[grid]
"physics.Ca" = [36, 10]
"composition.a_ld" = [0.6, 0.7]
"""
NAMES = ["Ca=36,a_ld=0.6", "Ca=36,a_ld=0.7", "Ca=10,a_ld=0.6", "Ca=10,a_ld=0.7"]


def env():
    return dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1", OMP_NUM_THREADS="1")


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def sweep_cmd(*args) -> list[str]:
    return [sys.executable, "-m", "femvesicle.sweep", *map(str, args)]


def read_rows(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def png_ok(path: Path) -> tuple[int, ...]:
    """The PNG decodes and is not blank: (height, width, distinct colours)."""
    import matplotlib.image as mpimg

    img = mpimg.imread(path)
    colours = np.unique((img[..., :3] * 255).astype(int).reshape(-1, 3), axis=0)
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100, img.shape
    assert np.ptp(img[..., :3]) > 0.5 and len(colours) > 8, f"{path} looks blank ({len(colours)} colours)"
    return img.shape[0], img.shape[1], len(colours)


# ---------------------------------------------------------------- the sweep file
def test_sweep_file_errors_are_reported_together(tmp_path):
    bad = write(tmp_path / "bad.toml", f"""base = "{SHEAR}"
flavour = "x"
[set]
Ca = 3
"physics.nope" = 1
"physics.Cn" = 0.1
[grid]
"physics.Cn" = [0.1, 0.2]
"physics.Ca" = 36
"physics.kappa_B" = []
""")
    with pytest.raises(sw.SweepError) as e:
        sw.load_sweep(bad)
    msg = str(e.value)
    for part in ("unknown top-level key(s) flavour", "'Ca' is not of the form section.key",
                 "physics.nope: unknown key in [physics]", "physics.Cn is both in [set] and in [grid]",
                 "physics.Ca = 36: must be a list", "physics.kappa_B = []: empty list", "nothing was run"):
        assert part in msg, msg
    for text, part in ((f'base = "{SHEAR}"\n[grid]\n', "[grid] is empty"),
                       (f'base = "{SHEAR}"\n[set]\n"time.t_end" = 1\n', "no points"),
                       ('base = "nowhere.toml"\n[grid]\n"physics.Ca" = [1]\n', "base = 'nowhere.toml': no such file"),
                       (f'base = "{SHEAR}"\n[grid]\n"physics.Ca" = [1]\n[[point]]\n"physics.Ca" = 2\n',
                        "either [grid] or [[point]]"),
                       (f'base = "{SHEAR}"\n[grid]\n"physics.Ca" = [1, 1.0]\n', "value(s) 1 given more than once"),
                       (f'base = "{SHEAR}"\n[grid]\nphysics.mu.x = [1]\n', "keys must be section.key")):
        with pytest.raises(sw.SweepError, match=re.escape(part)):
            sw.load_sweep(write(tmp_path / "s.toml", text))


def test_invalid_point_is_refused_before_anything_runs(tmp_path, capsys):
    s = write(tmp_path / "s.toml", SWEEP_2X2.replace("[36, 10]", "[36, -1]").replace("[0.6, 0.7]", "[0.6, 1.5]"))
    out = tmp_path / "out"
    assert sw.sweep_command([str(s), "--out", str(out)]) == sw.EXIT_REFUSED
    err = capsys.readouterr().err
    assert "3 error(s), nothing was run" in err, err
    for name, why in (("Ca=36,a_ld=1.5", "composition.a_ld = 1.5 must be in [0, 1]"),
                      ("Ca=-1,a_ld=0.6", "physics.Ca = -1.0 must be > 0"), ("Ca=-1,a_ld=1.5", "")):
        assert f"point {name}: config: {why}" in err, err
    assert "Ca=36,a_ld=0.6" not in err  # the valid point is not an error
    assert not out.exists()  # nothing written, nothing run


def test_points_names_and_overrides(tmp_path):
    s = write(tmp_path / "s.toml", f"""base = "{SHEAR}"
[set]
time.t_end = 0.2                    # unquoted dotted keys work too
time.dt = 0.001                     # fixed Δt: 200 steps (the base has "auto")
output.every = 50
[[point]]
"physics.Ca" = 0.03
"solver.coupling" = "implicit"
[[point]]
"physics.Ca" = 1e-5
"vesicle.axes" = [1.0, 0.565]
"physics.kappa_B" = 0.65
""")
    swp = sw.load_sweep(s)
    assert swp.keys == ("physics.Ca", "solver.coupling", "vesicle.axes", "physics.kappa_B")
    a, b = swp.points
    assert (a.name, b.name) == ("Ca=0.03,coupling=implicit", "Ca=1e-05,axes=1x0.565,kappa_B=0.65")
    assert a.cfg.time.t_end == 0.2 and a.cfg.solver.coupling == "implicit" and b.cfg.vesicle.axes == (1.0, 0.565)
    assert b.value("solver.coupling") == "implicit" and a.value("physics.kappa_B") == 1.0  # the base's values
    # output.checkpoint_every: ~20 checkpoints per run on output steps (200 steps, every 50: 50)
    assert a.cfg.output.checkpoint_every == 50 and "output.checkpoint_every=50" in a.overrides
    assert "set by the sweep" in swp.checkpoint_note
    own_text = SWEEP_2X2.replace('"output.every" = 5', '"output.every" = 5\n"output.checkpoint_every" = 7')
    own = sw.load_sweep(write(tmp_path / "t.toml", own_text))
    assert {p.cfg.output.checkpoint_every for p in own.points} == {7} and not own.checkpoint_note
    assert sw.point_name({"x.s": "a b/c", "y.s": 2}, {"x.s": "x.s", "y.s": "y.s"}) == "x.s=a_b_c,y.s=2"
    assert [p.name for p in sw._select(swp, ["1", "Ca=0.03,coupling=implicit", "1"])] == [b.name, a.name]
    with pytest.raises(sw.SweepError, match="--point 2, nope: no such point"):
        sw._select(swp, ["2", "nope"])
    long = sw.point_name({"a.b": "v" * 300}, {"a.b": "b"})
    assert len(long) == sw.NAME_MAX and long == sw.point_name({"a.b": "v" * 300}, {"a.b": "b"})


def test_plan_of_existing_run_folders(tmp_path, capsys):
    """skip (complete), resume (checkpoint), restart (no checkpoint), failed (kept), changed
    (refused by name): decided from the folders alone, without running anything."""
    swp = sw.load_sweep(write(tmp_path / "s.toml", SWEEP_2X2))
    out = tmp_path / "out"
    p0, p1, p2, p3 = swp.points
    for p in swp.points:
        assert sw.plan_point(out, p).action == "new"
    header = "t,theta_deg,E_total\n"
    stamp = "2026-01-01 00:00:0{},250 INFO "
    # p0: complete (rows up to t_end, run.log done)
    d0 = out / p0.name
    (d0 / "checkpoints").mkdir(parents=True)
    (d0 / "config.toml").write_text(p0.config_toml)
    (d0 / "diagnostics.csv").write_text(header + "".join(f"{t},1.0,2.0\n" for t in (0.0, 0.015, 0.03)))
    (d0 / "run.log").write_text(stamp.format(0) + "femvesicle run: mode coupled\n" + stamp.format(7) + "done: 3\n")
    # p1: interrupted after a checkpoint (a row cut short by the kill at the end)
    d1 = out / p1.name
    (d1 / "checkpoints").mkdir(parents=True)
    (d1 / "config.toml").write_text(p1.config_toml)
    (d1 / "diagnostics.csv").write_text(header + "0.0,1.0,2.0\n0.005,1.0,2.0\n0.01,1.")
    (d1 / "checkpoints" / "checkpoint_00000005.h5").write_bytes(b"")
    (d1 / "run.log").write_text(stamp.format(0) + "femvesicle run: mode coupled\n")
    # p2: interrupted before its first checkpoint
    d2 = out / p2.name
    d2.mkdir(parents=True)
    (d2 / "config.toml").write_text(p2.config_toml)
    (d2 / "run.log").write_text(stamp.format(0) + "femvesicle run: mode coupled\n")
    plans = [sw.plan_point(out, p) for p in swp.points]
    assert [pl.action for pl in plans] == ["skip", "resume", "restart", "new"]
    assert sw.log_wall_time(d0) == pytest.approx(7.0)
    assert sw.run_finished(d0, 0.03) and not sw.run_finished(d1, 0.03)
    assert len(sw.read_table(d1 / "diagnostics.csv")["t"]) == 2  # the cut row is left out
    resume = sw.point_command(swp, plans[1], out)
    assert resume[-4:] == ["run", "--resume", str(d1.resolve()), "--quiet"]
    restart = sw.point_command(swp, plans[2], out)
    assert "--overwrite" in restart and restart[restart.index("--out") + 1] == str(d2.resolve())
    assert "--overwrite" not in sw.point_command(swp, plans[3], out)
    if shutil.which("mpirun"):
        mpi = sw.point_command(swp, plans[3], out, mpi=3)
        assert mpi[1:4] == ["-n", "3", "--oversubscribe"] and "--bind-to" not in mpi
        assert sw.point_command(swp, plans[3], out, mpi=3, jobs=2)[4:6] == ["--bind-to", "none"]
        assert ("--allow-run-as-root" in mpi) == (os.geteuid() == 0)
    # a failed point is kept unless --retry-failed
    (out / "logs").mkdir()
    (out / "logs" / f"{p2.name}.json").write_text(json.dumps({"status": "failed", "error": "exit code 3: x"}))
    assert sw.plan_point(out, p2).action == "failed"
    assert sw.plan_point(out, p2, retry_failed=True).action == "restart"
    # a changed configuration is refused, naming the point and the key; nothing runs
    (d1 / "config.toml").write_text(p1.config_toml.replace("Cn = 0.2", "Cn = 0.3"))
    assert sw.plan_point(out, p1).action == "changed"
    logs_before = sorted(os.listdir(out / "logs"))
    assert sw.sweep_command([str(tmp_path / "s.toml"), "--out", str(out)]) == sw.EXIT_REFUSED
    err = capsys.readouterr().err
    assert f"point {p1.name}: physics.Cn: 0.3 (folder) -> 0.2 (sweep)" in err, err
    assert "1 point(s)" in err and sorted(os.listdir(out / "logs")) == logs_before


def test_two_point_runners_keep_sweep_csv_current(tmp_path):
    """Two ``--point`` runs share one sweep folder (a batch job each). A runner reads the
    points it does not run afresh at every write, so one that writes after the other's point
    has finished records it as done (it kept its first reading before); and the write waits
    for the lock the other holds, so two writers cannot interleave."""
    import threading

    swp = sw.load_sweep(write(tmp_path / "s.toml", SWEEP_2X2))
    out = tmp_path / "out"
    out.mkdir()
    p0, p1 = swp.points[:2]
    a = sw.SweepRunner(swp, out, [sw.plan_point(out, p0)], stream=io.StringIO())
    a.write_csv({p0.name})
    rows = {r["name"]: r for r in csv.DictReader(open(out / "sweep.csv"))}
    assert rows[p1.name]["status"] == "pending"
    # the other job finishes p1 (its folder complete)
    d1 = out / p1.name
    d1.mkdir()
    (d1 / "config.toml").write_text(p1.config_toml)
    (d1 / "diagnostics.csv").write_text("t,theta_deg,E_total\n" + "".join(f"{t},1.0,2.0\n" for t in (0.0, 0.03)))
    (d1 / "run.log").write_text("2026-01-01 00:00:00,250 INFO femvesicle run: mode coupled\n"
                                "2026-01-01 00:00:07,250 INFO done: 2\n")
    assert sw.run_finished(d1, p1.t_end)
    # ... while it holds the lock: a's write waits for it
    fh = open(out / sw.LOGS / sw.CSV_LOCK, "a")
    fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
    t = threading.Thread(target=a.write_csv, args=({p0.name},))
    t.start()
    t.join(0.5)
    assert t.is_alive(), "write_csv did not wait for the lock"
    fcntl.flock(fh.fileno(), fcntl.LOCK_UN)
    fh.close()
    t.join(10)
    assert not t.is_alive()
    rows = {r["name"]: r for r in csv.DictReader(open(out / "sweep.csv"))}
    assert rows[p1.name]["status"] == "done" and rows[p0.name]["status"] == "pending"


def test_example_sweep_files_load():
    """configs/sweeps/*.toml: every point of every example sweep is a valid configuration."""
    files = sorted((ROOT / "configs" / "sweeps").glob("*.toml"))
    assert {f.stem for f in files} >= {"v3_small", "v3_paper", "v4_small", "v4_paper", "v2_2d"}
    cwd = os.getcwd()
    try:
        os.chdir(ROOT)
        for f in files:
            swp = sw.load_sweep(f)
            assert swp.base.parent == ROOT / "configs", f
            assert all(p.cfg.output.checkpoint_every > 0 for p in swp.points), f
            if f.stem.startswith(("v3", "v4")) and "_2d" not in f.stem:  # the phase diagrams: 3D, >= 3 x 5 points
                assert len(swp.points) >= 15 and all(p.cfg.mesh.dim == 3 for p in swp.points), f
        # the 2D analogue of V3: 2D, the saturated laws, Ca >= 0.1 (below it c holds Δt at dt_min)
        v3 = sw.load_sweep(ROOT / "configs" / "sweeps" / "v3_2d.toml")
        assert all(p.cfg.mesh.dim == 2 and p.cfg.physics.c_saturation > 0 and p.cfg.physics.Ca >= 0.1
                   for p in v3.points)
        assert sorted({p.cfg.physics.kappa_B for p in v3.points}) == [0.25, 0.45, 0.65, 0.85]
        # ... and in the low-Ca belt with the log well: 2D, the paper's linear laws, the area by
        # the multiplier (the penalty lost 3-5 % there), Ca across the paper's transitions
        # 0.027 <~ Ca <~ 0.043 (kappa_B = 0.65)
        low = sw.load_sweep(ROOT / "configs" / "sweeps" / "v3_2d_log.toml")
        assert all(p.cfg.mesh.dim == 2 and p.cfg.physics.c_potential == "log" and p.cfg.physics.c_saturation == 0
                   and p.cfg.interface.c_well == "implicit" and p.cfg.solver.area == "multiplier" for p in low.points)
        cas = sorted({p.cfg.physics.Ca for p in low.points})
        assert cas[0] < 0.027 and cas[-1] > 0.043 and sum(0.027 <= ca <= 0.043 for ca in cas) >= 1
        assert len(low.points) >= 20
        # on the uniform mesh: the fixed band mesh held the shape near its first angle below
        # Ca ~ 0.2 (docs/implicit.md, "Grid pinning at low Ca"); the uniform h = ε one still
        # does below Ca = 0.035, and those points say so
        assert all(p.cfg.mesh.refine == "uniform" for p in low.points)
        assert all(bool(config.advisories(p.cfg)) == (p.cfg.physics.Ca < 0.035) for p in low.points)
        for name, eps in (("v2_2d", 0.1), ("v2_2d_eps005", 0.05)):
            v2 = sw.load_sweep(ROOT / "configs" / "sweeps" / f"{name}.toml")
            # section 3.2's three vesicles (MODEL.md V2): (d2, a_ld, Cn), at Ca = 36
            assert sorted((p.cfg.vesicle.axes[1], p.cfg.composition.a_ld, p.cfg.physics.Cn) for p in v2.points) == [
                (0.25, 0.5, 8.0), (0.35, 0.6, 2.0), (0.7, 0.7, 0.2)], name
            assert all(p.cfg.physics.Ca == 36 and p.cfg.mesh.dim == 2 for p in v2.points)
            # the eps = 0.05 at h = eps/2; eps = h = 0.1 for the coarse analogue
            assert all(p.cfg.interface.eps_phi == p.cfg.interface.eps_c == eps for p in v2.points), name
            assert all(p.cfg.mesh.h_membrane == (0.025 if eps == 0.05 else 0.1) for p in v2.points), name
            # the profile-tail reset only for the tank-treading d2 = 0.7 (docs/paper_cases.md)
            assert {p.cfg.vesicle.axes[1]: p.cfg.interface.reinit_every for p in v2.points} == {
                0.7: 0.05, 0.35: 0.0, 0.25: 0.0}, name
    finally:
        os.chdir(cwd)
    os.chdir("/")
    try:  # base = "configs/v3_small.toml" is found from the sweep file's folders as well
        v3 = sw.load_sweep(ROOT / "configs" / "sweeps" / "v3_small.toml")
    finally:
        os.chdir(cwd)
    assert v3.base == ROOT / "configs" / "v3_small.toml" and v3.keys == ("physics.kappa_B", "physics.Ca")
    assert len(v3.points) >= 20


def test_theta_statistics():
    t = np.linspace(0, 24, 481)
    th = 30 + 5 * np.sin(2 * np.pi * t / 4) + 0.1 * t
    st = sw.theta_stats(t, th)  # the second half: t in [12, 24], three periods
    assert st["theta_mean_deg"] == pytest.approx(31.8, abs=0.05)
    assert st["swing_amplitude_deg"] == pytest.approx(5, rel=0.03)
    assert st["swing_period"] == pytest.approx(4, rel=0.02)
    steady = sw.theta_stats(t, 25 + 0.01 * np.random.default_rng(0).standard_normal(t.size), t_from=15)
    assert steady["theta_mean_deg"] == pytest.approx(25, abs=0.01) and steady["swing_amplitude_deg"] < 0.05
    assert np.isnan(sw.theta_stats(t[:2], th[:2])["swing_period"])
    tumbling = sw.theta_stats(t, ((-30 * t + 90) % 180) - 90)  # θ wraps: the unwrapped trend is removed
    assert tumbling["swing_amplitude_deg"] < 1e-6


def test_phase_diagram_and_sweep_page_from_csv(tmp_path):
    """Drawn from sweep.csv alone: two axes (Ca on x, log), a strip for one key, one panel per
    value of a third key; the page inlines the diagram and a thumbnail per point."""
    rows, n = [], 0
    for kb in (0.25, 0.65):
        for ca in (0.01, 0.03, 1.0):
            for sigma in (0.5, 1.0):
                name = f"kappa_B={kb},Ca={ca},sigma_S={sigma}"
                (tmp_path / "three" / name).mkdir(parents=True)
                t = np.linspace(0, 4, 41)
                (tmp_path / "three" / name / "diagnostics.csv").write_text(
                    "t,theta_deg\n" + "".join(f"{a},{30 + 3 * np.sin(3 * a + n)}\n" for a in t))
                rows.append({"name": name, "physics.kappa_B": kb, "physics.Ca": ca, "physics.sigma_S": sigma,
                             "status": ["done", "done", "failed", "interrupted"][n % 4],
                             "regime": ["III", "VI", "", "", "Vb", "undecided"][n % 6]})
                n += 1
    keys = ["physics.kappa_B", "physics.Ca", "physics.sigma_S"]
    sw.write_csv(tmp_path / "three" / "sweep.csv", keys, rows)
    h, w, _ = png_ok(sw.plot_phase_diagram(tmp_path / "three"))
    assert w > 1.5 * h  # two panels side by side and the legend
    assert sw.is_sweep_dir(tmp_path / "three") and not sw.is_sweep_dir(tmp_path)
    page = sw.write_sweep_report(tmp_path / "three").read_text()
    assert page.count("data:image/png;base64,") == 1 + len(rows) and "kappa_B=0.65,Ca=1.0,sigma_S=1.0" in page
    strip = tmp_path / "one"
    strip.mkdir()
    sw.write_csv(strip / "sweep.csv", ["physics.sigma_S"], [
        {"name": f"sigma_S={s}", "physics.sigma_S": s, "status": "done", "regime": r}
        for s, r in ((0.2, "VIII"), (0.5, "II"), (0.85, "VII"))])
    h, w, _ = png_ok(sw.plot_phase_diagram(strip))
    assert w > 2.5 * h
    assert "no rows" in sw.write_sweep_report(strip).read_text()  # points without a folder


# ---------------------------------------------------------------- the sweep, killed and rerun
def _wait(cond, timeout, what):
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.05)
    return time.monotonic() - t0


@serial
def test_sweep_killed_and_rerun(tmp_path):
    """A 2×2 sweep is killed (SIGKILL to its process group) once the first point has finished
    and the second has written a checkpoint; the rerun skips the first (its files untouched),
    resumes the second from its checkpoint (femvesicle run --resume) and runs the other two;
    sweep.csv has the 4 rows with a regime, the PNG is drawn. Then a changed [set] is refused."""
    s = write(tmp_path / "s.toml", SWEEP_2X2)
    out = tmp_path / "out"
    d = [out / n for n in NAMES]
    with open(tmp_path / "first.log", "w") as log:
        proc = subprocess.Popen(sweep_cmd(s, "--out", out, "--jobs", 1), env=env(), stdout=log,
                                stderr=subprocess.STDOUT, start_new_session=True)
        try:
            waited = _wait(lambda: sw.run_finished(d[0], 0.03) and any((d[1] / "checkpoints").glob("*.h5")),
                           150, "point 0 done and point 1 checkpointed")
        finally:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    side = json.loads((out / "logs" / f"{NAMES[1]}.json").read_text())
    assert side["status"] == "running"  # the sweep died without recording an outcome
    _wait(lambda: not sw._group_alive(side["pgid"]), 10, "the killed sweep's point to die with it")
    assert not sw.run_finished(d[1], 0.03), "point 1 finished before the kill: nothing to resume"
    assert not d[2].exists() and not d[3].exists()
    cks = sorted(p.name for p in (d[1] / "checkpoints").glob("*.h5"))
    rows_before = len(sw.read_table(d[1] / "diagnostics.csv").get("t", []))
    done_files = {p.name: p.stat().st_mtime_ns for p in d[0].rglob("*") if p.is_file()}
    plans = [sw.plan_point(out, p).action for p in sw.load_sweep(s).points]
    assert plans == ["skip", "resume", "new", "new"]
    print(f"\nkilled after {waited:.1f} s: point 1 had {rows_before} rows and checkpoint(s) {cks}: it resumes")

    t0 = time.monotonic()
    second = subprocess.run(sweep_cmd(s, "--out", out, "--jobs", 2), env=env(), capture_output=True, text=True,
                            timeout=240)
    print(f"rerun in {time.monotonic() - t0:.1f} s; stderr tail:\n" + "\n".join(second.stderr.splitlines()[-6:]))
    assert second.returncode == 0, second.stderr
    # the finished point was not recomputed: its files untouched, its log has one attempt
    assert {p.name: p.stat().st_mtime_ns for p in d[0].rglob("*") if p.is_file()} == done_files
    assert (out / "logs" / f"{NAMES[0]}.log").read_text().count("=== ") == 1
    # the interrupted one resumed from its checkpoint and continued its rows without a gap
    log1 = (d[1] / "run.log").read_text()
    m = re.search(r"femvesicle run --resume .*: from checkpoints/(checkpoint_\d+\.h5) \(step (\d+)", log1)
    assert m and m.group(1) in cks, log1
    t1 = sw.read_table(d[1] / "diagnostics.csv")["t"]
    assert np.allclose(t1, np.arange(7) * 0.005), t1
    assert "resume: " in (out / "logs" / f"{NAMES[1]}.log").read_text()  # the sweep's header of the attempt
    rows = read_rows(out / "sweep.csv")
    assert [r["name"] for r in rows] == NAMES
    assert [r["action"] for r in rows] == ["skipped", "resumed", "new", "new"]
    for r in rows:
        assert r["status"] == "done" and r["regime"] and r["physics.Ca"] and r["composition.a_ld"], r
        assert float(r["t_last"]) == pytest.approx(0.03) and float(r["E_total"]) > 0 and float(r["wall_time_s"]) > 0
        assert np.isfinite(float(r["theta_mean_deg"]))
    assert {r["physics.Ca"] for r in rows} == {"36.0", "10.0"}
    png_ok(out / "phase_diagram.png")
    assert (out / "report.html").read_text().count("data:image/png;base64,") == 5
    print(f"resumed from {m.group(1)} (step {m.group(2)}); sweep.csv regimes: {[r['regime'] for r in rows]}")

    # an edited sweep file whose points now resolve differently: refused, naming every point
    edited = write(tmp_path / "s.toml",
                   SWEEP_2X2.replace('"output.every" = 5', '"output.every" = 5\n"physics.Cn" = 0.3'))
    third = subprocess.run(sweep_cmd(edited, "--out", out), env=env(), capture_output=True, text=True, timeout=60)
    assert third.returncode == sw.EXIT_REFUSED, third.stderr
    for n in NAMES:
        assert f"point {n}: physics.Cn: 0.2 (folder) -> 0.3 (sweep)" in third.stderr, third.stderr
    assert {p.name: p.stat().st_mtime_ns for p in d[0].rglob("*") if p.is_file()} == done_files

    # a longer t_end: refused as a change, continued from the end checkpoints with --extend
    longer = write(tmp_path / "s.toml", SWEEP_2X2.replace('"time.t_end" = 0.03', '"time.t_end" = 0.04'))
    fourth = subprocess.run(sweep_cmd(longer, "--out", out), env=env(), capture_output=True, text=True, timeout=60)
    assert fourth.returncode == sw.EXIT_REFUSED and "--extend continues it" in fourth.stderr, fourth.stderr
    fifth = subprocess.run(sweep_cmd(longer, "--out", out, "--jobs", 2, "--extend"), env=env(), capture_output=True,
                           text=True, timeout=240)
    assert fifth.returncode == 0, fifth.stderr
    rows = read_rows(out / "sweep.csv")
    assert [r["action"] for r in rows] == ["resumed"] * 4 and {r["t_last"] for r in rows} == {"0.04"}
    for x in d:
        assert np.allclose(sw.read_table(x / "diagnostics.csv")["t"], np.arange(9) * 0.005)
        assert "resume: diagnostics.csv continues after row 7" in (x / "run.log").read_text()
    assert [sw.plan_point(out, p).action for p in sw.load_sweep(longer).points] == ["skip"] * 4


@serial
@pytest.mark.skipif(shutil.which("mpirun") is None, reason="needs mpirun")
def test_point_under_mpirun(tmp_path):
    """--mpi 2: the point runs under mpirun -n 2 --oversubscribe (and --allow-run-as-root as root)."""
    s = write(tmp_path / "s.toml", f"""base = "{SHEAR}"
[set]
"solver.coupling" = "split"
"time.dt" = 0.001
"time.t_end" = 0.005
"output.every" = 5
"output.xdmf" = false
[[point]]
"physics.Ca" = 36
""")
    out = tmp_path / "out"
    r = subprocess.run(sweep_cmd(s, "--out", out, "--mpi", 2), env=env(), capture_output=True, text=True,
                       timeout=180)
    assert r.returncode == 0, r.stderr
    assert "on 2 ranks" in r.stderr or "2 rank(s)" in (out / "Ca=36" / "run.log").read_text()
    assert "mpirun -n 2 --oversubscribe" in (out / "logs" / "Ca=36.log").read_text()
    (row,) = read_rows(out / "sweep.csv")
    assert row["status"] == "done" and row["regime"] == "undecided" and row["exit_code"] == "0"
