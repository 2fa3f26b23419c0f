"""Run folder, CLI and ParaView: what a user gets from `femvesicle run`."""
import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from mpi4py import MPI

from femvesicle import config
from femvesicle.cli import main
from femvesicle.diagnostics import COLUMNS
from femvesicle.io import OutputError, RunWriter, read_csv
from femvesicle.run import run
from helpers import assert_same_columns, run_on_all_ranks_and_one, setup

FAST = ["mesh.h_membrane=0.05", "mesh.h_bulk=0.25"]


@pytest.mark.mpi
def test_default_setup_run_writes_run_folder(shared_tmp):
    out = shared_tmp / "default"
    cfg = config.load(overrides=FAST + ["time.t_end=0"])  # the set-up-only mode
    res = run(cfg, out=out, quiet=True)
    assert (out / "config.toml").is_file() and (out / "fields.xdmf").is_file() and (out / "run.log").is_file()
    assert config.load(out / "config.toml") == cfg  # the resolved config is in the folder
    d = read_csv(out / "diagnostics.csv")
    assert tuple(d) == COLUMNS and len(d["t"]) == 1
    assert d["a_ld"][0] == pytest.approx(0.5, rel=1e-2)  # default: one l_d cap, a_ld 0.5
    assert d["n_ld_domains"][0] == 1 and d["theta_deg"][0] == pytest.approx(0.0, abs=0.5)
    assert res.rows[0]["volume"] == pytest.approx(d["volume"][0])


def test_cli_default_and_config_command(tmp_path, capsys):
    assert main(["run", "--quiet", "--out", str(tmp_path / "r"), "--set", "mesh.h_membrane=0.05"]) == 0
    assert (tmp_path / "r" / "diagnostics.csv").is_file()
    # the same folder again is refused: an earlier run is never overwritten silently
    assert main(["run", "--quiet", "--out", str(tmp_path / "r")]) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert main(["config", "--set", "mesh.dim=3"]) == 0
    assert 'shape = "ellipsoid"' in capsys.readouterr().out


@pytest.mark.parametrize("overrides, words", [
    (["physics.Caa=1"], "physics.Caa"),
    (["composition.a_ld=2"], "composition.a_ld"),
    (["time.dt=-1"], "time.dt"),
    (["vesicle.axes=[1.95,0.5]"], "does not fit"),
])
def test_bad_config_writes_nothing(tmp_path, capsys, overrides, words):
    out = tmp_path / "bad"
    args = ["run", "--quiet", "--out", str(out)]
    for o in overrides:
        args += ["--set", o]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert words in err and err.count("error") == 1
    assert not out.exists()


def test_bad_config_file_writes_nothing(tmp_path, capsys):
    f = tmp_path / "c.toml"
    f.write_text("[interface]\neps_phi = 0\n")
    assert main(["run", str(f), "--out", str(tmp_path / "o")]) == 2
    assert "interface.eps_phi" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.skipif(os.geteuid() == 0 and not os.environ.get("FEMVESICLE_TEST_CHMOD"),
                    reason="root ignores permission bits; the unwritable case is tested with a file path")
def test_unwritable_output_chmod(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    with pytest.raises(OutputError, match="not writable"):
        run(config.load(overrides=FAST), out=ro / "x", quiet=True)


def test_unwritable_output_folder(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(["run", "--quiet", "--out", str(blocker / "sub")]) == 2
    assert "not writable" in capsys.readouterr().err
    assert main(["run", "--quiet", "--out", str(blocker)]) == 2
    assert "not a folder" in capsys.readouterr().err


@pytest.mark.mpi
def test_coupled_quiescent_energy_decreases(shared_tmp):
    """Steps 1–4 with walls at rest: F + Re∫½|u|² is non-increasing, ∫φ conserved."""
    cfg = config.load(overrides=FAST + ["physics.flow='quiescent'", "time.t_end=0.006", "time.dt=0.0005",
                                        "output.every=2"])
    run(cfg, out=shared_tmp / "quiescent", quiet=True)
    d = read_csv(shared_tmp / "quiescent" / "diagnostics.csv")
    assert len(d["t"]) == 7
    assert np.all(np.diff(d["E_total"]) < 0), d["E_total"]
    assert np.abs(d["volume"] / d["volume"][0] - 1).max() < 1e-10
    assert d["E_kin"][0] == 0 and d["E_kin"][-1] < d["E_kin"][1]  # the flow the membrane drives decays


def test_coupled_shear_tilts_vesicle(tmp_path):
    """In shear u = (γy, 0) an ellipse aligned with x tilts toward positive θ (the extension axis)."""
    cfg = config.load(overrides=FAST + ["physics.flow='shear'", "time.t_end=0.01", "time.dt=0.0005",
                                        "output.every=10"])
    run(cfg, out=tmp_path / "shear", quiet=True)
    d = read_csv(tmp_path / "shear" / "diagnostics.csv")
    assert abs(d["theta_deg"][0]) < 0.1 and d["theta_deg"][-1] > d["theta_deg"][1] > 0.05


def test_writer_refuses_nan_fields(tmp_path):
    cfg, st, _ = setup(FAST, comm=MPI.COMM_SELF)
    with RunWriter(MPI.COMM_SELF, tmp_path, cfg, st.mesh) as w:
        w.write_fields(st)
        st.phi.x.array[0] = np.nan
        with pytest.raises(FloatingPointError):
            w.write_fields(st)


def _pvbatch(xdmf: Path) -> dict:
    exe = shutil.which("pvbatch")
    assert exe, "pvbatch missing: dev.sh installs paraview (Debian)"
    cmd = ["xvfb-run", "-a", exe, str(Path(__file__).with_name("paraview_inspect.py")), str(xdmf)]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    line = [l for l in p.stdout.splitlines() if l.startswith("PVJSON")]
    assert p.returncode == 0 and line, p.stdout + p.stderr
    return json.loads(line[-1][len("PVJSON"):])


def test_paraview_opens_time_series(tmp_path):
    """ParaView's own XDMF reader sees every field, every time step, with the written values."""
    cfg, st, _ = setup(FAST, comm=MPI.COMM_SELF)
    times = [0.0, 0.5, 1.25]
    with RunWriter(MPI.COMM_SELF, tmp_path, cfg, st.mesh) as w:
        for k, t in enumerate(times):
            st.t = t
            st.lam.x.array[:] = k  # a marker per time step
            w.write_fields(st)
    seen = _pvbatch(tmp_path / "fields.xdmf")
    assert seen["times"] == pytest.approx(times)
    assert set(seen["arrays"]) >= {"phi", "omega", "g", "c", "omega_c", "p", "lam", "u"}
    assert seen["points"] == st.mesh.geometry.x.shape[0]
    assert [a["range"] for a in seen["arrays"]["lam"]] == [[0, 0], [1, 1], [2, 2]]
    assert seen["arrays"]["u"][0]["components"] == 3  # ParaView pads 2D vectors to 3
    lo, hi = seen["arrays"]["phi"][0]["range"]
    assert -1 <= lo < -0.99 and 0.99 < hi <= 1


@pytest.mark.mpi
def test_no_flow_run_end_to_end(shared_tmp):
    """`femvesicle run` in no-flow mode: energy decreases, ∫φ (volume) and a_ld conserved, rows kept."""
    cfg = config.load(overrides=FAST + ["time.t_end=0.06", "time.dt=0.01", "output.every=2",
                                        "physics.kappa_B=0.5"])
    res = run(cfg, out=shared_tmp / "noflow", quiet=True)
    d = read_csv(shared_tmp / "noflow" / "diagnostics.csv")
    assert list(d["t"]) == pytest.approx([0.0, 0.02, 0.04, 0.06])
    assert np.all(np.diff(d["E_total"]) < 0)
    assert np.abs(d["volume"] / d["volume"][0] - 1).max() < 1e-10
    assert np.abs(d["a_ld"] / d["a_ld"][0] - 1).max() < 1e-9
    assert res.state.t == pytest.approx(0.06)


def test_fixed_membrane_run_coarsens(tmp_path):
    cfg = config.load(overrides=FAST + ["vesicle.shape='circle'", "physics.fix_membrane=true",
                                        "composition.init='random'", "composition.a_ld=0.3",
                                        "physics.Pe_Gamma=1", "physics.Cn=0.12",
                                        "time.t_end=0.004", "time.dt=0.001", "output.every=2"])
    run(cfg, out=tmp_path / "fixed", quiet=True)
    d = read_csv(tmp_path / "fixed" / "diagnostics.csv")
    assert np.all(np.diff(d["E_line"]) < 0) and d["n_ld_domains"][-1] < d["n_ld_domains"][0]
    assert np.all(d["volume"] == d["volume"][0])  # φ is held
    assert np.abs(d["a_ld"] / d["a_ld"][0] - 1).max() < 1e-9


@pytest.mark.mpi
def test_adaptive_run_conserves_across_remesh(shared_tmp):
    """mesh.adapt with a schedule: the run re-meshes, writes fields_001.xdmf, and ∫φ
    (the volume column) and ∫ζ_φ c are carried across to 1e-10 relative."""
    out = shared_tmp / "adapt"
    # a_ld = 0.7: ∫ζ_φ c is far from 0, so its relative change means something
    cfg = config.load(overrides=FAST + ["mesh.adapt=true", "mesh.remesh_every=2", "time.t_end=0.04",
                                        "time.dt=0.01", "output.every=1", "composition.a_ld=0.7"])
    res = run(cfg, out=out, quiet=True)
    d = read_csv(out / "diagnostics.csv")
    assert (out / "fields_001.xdmf").is_file() and (out / "run.log").is_file()
    assert np.abs(d["volume"] / d["volume"][0] - 1).max() < 1e-10
    rep = res.state.extras["remesh"]
    assert rep["rel_change_after"]["int_zeta_c"] < 1e-10 and rep["rel_change_after"]["int_phi"] < 1e-10


@pytest.mark.mpi
def test_diagnostics_independent_of_rank_count(shared_tmp):
    """The same fixed-mesh no-flow run on all ranks and on one rank alone gives the same
    diagnostics CSV to 1e-8 relative (only solver round-off differs)."""
    over = FAST + ["time.t_end=0.04", "time.dt=0.01", "output.every=2", "composition.a_ld=0.6",
                   "physics.kappa_B=0.5", "vesicle.angle_deg=20"]
    cfg = config.load(overrides=over)
    a, b = run_on_all_ranks_and_one(cfg, shared_tmp)
    assert_same_columns(a, b, 1e-8, COLUMNS)


@pytest.mark.skipif(MPI.COMM_WORLD.rank != 0, reason="file-level check on one rank")
def test_resume_keeps_the_rows_of_an_older_csv_layout(tmp_path):
    """A run written before a column was added (n_membranes, 2026-12-22) resumes: its rows
    are kept, the new column is NaN in them; a column that no longer exists is refused."""
    from femvesicle.io import _truncate_csv

    old = [k for k in COLUMNS if k != "n_membranes"]
    p = tmp_path / "diagnostics.csv"
    rows = [[str(i + 0.5 * j) for j in range(len(old))] for i in range(4)]
    p.write_text("\n".join([",".join(old)] + [",".join(r) for r in rows]) + "\n")
    assert _truncate_csv(p, 3) == 1
    d = read_csv(p)
    assert list(d) == list(COLUMNS) and d["t"].size == 3
    assert np.isnan(d["n_membranes"]).all()
    for j, k in enumerate(old):
        assert np.array_equal(d[k], [i + 0.5 * j for i in range(3)]), k
    p.write_text(",".join(old + ["gone"]) + "\n" + ",".join("1" * (len(old) + 1)) + "\n")
    with pytest.raises(OutputError, match="gone"):
        _truncate_csv(p, 1)
