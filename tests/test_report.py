"""``femvesicle report``: the self-contained HTML page of a run (femvesicle/report.py, docs/report.md).

A tiny 2D shear run (50 steps, checkpoints every 25 steps, so two field files and two
checkpoints) is made once per module; a 3D run folder is synthesised with h5py in the
dolfinx XDMF layout (fast), and a real 3D run is the slow test.
"""
from __future__ import annotations

import base64
import io
import math
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from femvesicle import config
from femvesicle.report import field_steps, membrane_segments_2d, report_command, write_report

ROOT = Path(__file__).parents[1]
MIN_STD = 8.0  # pixel standard deviation (0–255) above which a picture is not blank
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--disable-quic", "--no-first-run"]
# counts the images that decoded, once every image has loaded (window "load")
PROBE = ("<script>window.addEventListener('load',function(){var im=document.images,n=0;"
         "for(var i=0;i<im.length;i++){if(im[i].complete&&im[i].naturalWidth>0)n++;}"
         "document.body.setAttribute('data-images-loaded',n+'/'+im.length);});</script>")


# ---------------------------------------------------------------- helpers
def _pngs(page: str) -> list[np.ndarray]:
    from PIL import Image

    out = []
    for b64 in re.findall(r'src="data:image/png;base64,([^"]+)"', page):
        img = Image.open(io.BytesIO(base64.b64decode(b64, validate=True)))
        img.load()
        out.append(np.asarray(img.convert("RGB"), dtype=float))
    return out


def _assert_self_contained(page: str) -> None:
    srcs = re.findall(r"""\bsrc\s*=\s*["']?([^"'\s>]*)""", page, flags=re.I)
    assert srcs and all(s.startswith("data:") for s in srcs), [s[:40] for s in srcs if not s.startswith("data:")]
    hrefs = re.findall(r"""\bhref\s*=\s*["']?([^"'\s>]*)""", page, flags=re.I)
    assert all(h.startswith("#") for h in hrefs), hrefs
    assert not re.search(r"<link\b|@import|url\(|<script\b|<iframe\b|<object\b|<embed\b", page, flags=re.I)


def _colours(img: np.ndarray) -> tuple[int, int]:
    """Pixels that are clearly red (l_d end of the colour map) and clearly blue (l_o end)."""
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return int(np.sum((r > 150) & (b < 110) & (g < 120))), int(np.sum((b > 150) & (r < 110)))


def _section(page: str, name: str) -> str:
    m = re.search(rf'<section id="{name}">(.*?)</section>', page, flags=re.S)
    assert m, f"no section {name}"
    return m.group(1)


def _membrane_image(page: str) -> np.ndarray:
    imgs = _pngs(_section(page, "membrane"))
    assert len(imgs) == 1, "one membrane picture"
    return imgs[0]


# ---------------------------------------------------------------- runs
@pytest.fixture(scope="module")
def run2d(tmp_path_factory):
    from femvesicle.run import run

    cfg = config.load(ROOT / "configs" / "shear_2d.toml",
                      ["solver.coupling='split'", "time.dt=0.001", "time.t_end=0.05", "output.every=10",
                       "output.checkpoint_every=25"])
    out = tmp_path_factory.mktemp("report") / "shear"
    run(cfg, out=out, quiet=True)
    return out


def _tet_box(n: int, half: float):
    """A structured tetrahedral mesh of [−half, half]³ (6 tetrahedra per cube)."""
    g = np.linspace(-half, half, n + 1)
    X, Y, Z = np.meshgrid(g, g, g, indexing="ij")
    x = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)
    idx = np.arange((n + 1) ** 3).reshape(n + 1, n + 1, n + 1)
    cells = []
    for i in range(n):
        for j in range(n):
            for k in range(n):
                v = [idx[i + a, j + b, k + c] for a, b, c in
                     ((0, 0, 0), (1, 0, 0), (0, 1, 0), (1, 1, 0), (0, 0, 1), (1, 0, 1), (0, 1, 1), (1, 1, 1))]
                for t in ((0, 1, 3, 7), (0, 1, 5, 7), (0, 2, 3, 7), (0, 2, 6, 7), (0, 4, 5, 7), (0, 4, 6, 7)):
                    cells.append([v[q] for q in t])
    return x, np.array(cells, dtype=np.int64)


def _synthetic_run(folder: Path, flow: str = "none", energy_increase: bool = False) -> Path:
    """A 3D run folder as femvesicle writes it (config.toml, diagnostics.csv with every
    column, run.log, fields.h5 in dolfinx's layout): an ellipsoid φ = tanh(−d/√2ε) with
    c = tanh(3x) (l_d at x > 0), turning about y by 10° per output."""
    import h5py

    from femvesicle.diagnostics import COLUMNS

    folder.mkdir(parents=True)
    times = [0.0, 0.1, 0.2, 0.3]
    (folder / "config.toml").write_text(
        f'[mesh]\ndim = 3\nh_membrane = 0.1\n\n[physics]\nflow = "{flow}"\nboundary = "box_shear"\n\n'
        f'[time]\ndt = 0.01\nt_end = 0.3\n\n[output]\nevery = 10\n')
    rows = []
    for i, t in enumerate(times):
        r = {k: 0.0 for k in COLUMNS}
        r.update(t=t, volume=1.0 + 1e-6 * i, area=4.0 * (1 - 1e-4 * i), reduced_volume=0.9 + 0.001 * i,
                 theta_deg=10.0 * i, a_ld=0.5, E_bend=1.0 - 0.1 * i, E_surf=10.0, E_line=0.5, E_kin=0.0)
        r["E_total"] = r["E_bend"] + r["E_surf"] + r["E_line"] + (0.5 if energy_increase and i == 2 else 0.0)
        rows.append(r)
    (folder / "diagnostics.csv").write_text(
        ",".join(COLUMNS) + "\n" + "".join(",".join(repr(float(r[k])) for k in COLUMNS) + "\n" for r in rows))
    (folder / "run.log").write_text(
        "2026-01-01 10:00:00,000 INFO femvesicle run: mode no-flow, output x, 2 rank(s)\n"
        "2026-01-01 10:00:05,500 INFO t = 0: volume 1, area 4\n"
        "2026-01-01 10:01:05,500 INFO done: 4 output rows in x\n")
    x, cells = _tet_box(14, 1.3)
    with h5py.File(folder / "fields.h5", "w") as f:
        f["Mesh/mesh/geometry"] = x
        f["Mesh/mesh/topology"] = cells
        for i, t in enumerate(times):
            a = math.radians(10.0 * i)
            xr = x[:, 0] * math.cos(a) + x[:, -1] * math.sin(a)
            zr = -x[:, 0] * math.sin(a) + x[:, 2] * math.cos(a)
            d = np.sqrt((xr / 0.9) ** 2 + (x[:, 1] / 0.5) ** 2 + (zr / 0.5) ** 2) - 1.0
            key = repr(t).replace(".", "_") if t else "0"
            f[f"Function/phi/{key}"] = np.tanh(-d / (math.sqrt(2) * 0.1))[:, None]
            f[f"Function/c/{key}"] = np.tanh(3 * xr)[:, None]
            f[f"Function/u/{key}"] = np.zeros((len(x), 3))
    return folder


# ---------------------------------------------------------------- the page
def test_report_of_a_finished_2d_run(run2d):
    from femvesicle.io import read_csv

    path = write_report(run2d)
    assert path == run2d / "report.html" and path.is_file()
    page = path.read_text()
    _assert_self_contained(page)
    # the resolved config
    cfg = _section(page, "config")
    for s in ("[mesh]", "[physics]", "h_membrane", "eps_phi", "&quot;shear&quot;", "t_end", "checkpoint_every"):
        assert s in cfg, s
    # the regime with its evidence (the run is far too short to decide)
    reg = _section(page, "regime")
    assert "undecided" in reg and "evidence" in reg and "run too short" in reg and "confidence" in reg
    # the checks: drifts as computed from the table, the reduced volume range, rows
    d = read_csv(run2d / "diagnostics.csv")
    chk = _section(page, "checks")
    for name in ("volume", "area", "a_ld"):
        drift = np.max(np.abs(d[name][1:] / d[name][0] - 1))
        assert f"{drift:.3e}" in chk, name
    assert "reduced volume" in chk and f"{len(d['t'])} (t = 0" in chk
    assert "not checked: the shear flow" in chk
    assert "finished" in page and "done: 6 output rows" in page
    # timings
    tim = _section(page, "timings")
    assert "wall time" in tim and "MPI ranks" in tim and "output folder" in tim and "≈ 50 (fixed Δt" in tim
    # pictures: θ, energies, drifts, membrane; all decode and none is blank
    imgs = _pngs(page)
    assert len(imgs) == 4
    for img in imgs:
        assert img.shape[0] > 100 and img.shape[1] > 100 and img.std() > MIN_STD
    # the membrane panels: both phases drawn, from both field files and 4 times
    mem = _membrane_image(page)
    red, blue = _colours(mem)
    assert red > 200 and blue > 200, (red, blue)
    assert "4 of 6 stored steps: t = 0, " in page and "(from fields.h5, fields_001.h5)" in page


def test_membrane_curve_of_a_circle():
    """Marching triangles on φ = r − r₀ with c = x: the cut points lie on the circle to
    O(h²), the pieces close up, the length is 2πr₀ to 0.5 %, and c (linear) is exact. (r₀
    is off the grid's vertices: a vertex with φ = 0 exactly gives zero-length pieces.)"""
    r0 = 0.487
    n = 60
    g = np.linspace(-1, 1, n + 1)
    X, Y = np.meshgrid(g, g, indexing="ij")
    x = np.stack([X.ravel(), Y.ravel()], axis=1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel()
    cells = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    phi = np.hypot(x[:, 0], x[:, 1]) - r0
    seg, cv = membrane_segments_2d(x, cells, phi, x[:, 0].copy())
    h = 2 / n
    assert len(seg) > 50
    r = np.hypot(seg[..., 0], seg[..., 1])
    assert np.max(np.abs(r - r0)) < h**2
    np.testing.assert_allclose(cv, seg[..., 0], atol=1e-13)
    length = np.sum(np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1))
    assert abs(length / (2 * math.pi * r0) - 1) < 5e-3
    ends, counts = np.unique(np.round(seg.reshape(-1, 2), 10), axis=0, return_counts=True)
    assert np.all(counts == 2), "a closed curve: every end point is shared by two segments"
    # no curve where φ has one sign
    assert len(membrane_segments_2d(x, cells, phi + 5, x[:, 0])[0]) == 0


def test_report_of_a_running_run(run2d, tmp_path):
    """No 'done' line, the last CSV row gone and a partial line being written, the last field
    step incomplete (φ of its last time missing), the newest field file unreadable."""
    import h5py

    run = tmp_path / "running"
    shutil.copytree(run2d, run)
    (run / "report.html").unlink(missing_ok=True)
    log = (run / "run.log").read_text().splitlines(keepends=True)
    (run / "run.log").write_text("".join(l for l in log if " INFO done:" not in l))
    lines = (run / "diagnostics.csv").read_text().splitlines(keepends=True)
    t_last = float(lines[-2].split(",")[0])
    (run / "diagnostics.csv").write_text("".join(lines[:-1]) + lines[-1][:25])  # no newline: being written
    with h5py.File(run / "fields_001.h5", "a") as f:
        last = sorted(f["Function/phi"].keys(), key=lambda k: float(k.replace("_", ".")))[-1]
        del f[f"Function/phi/{last}"]
    shutil.rmtree(run / "checkpoints")
    steps, notes = field_steps(run)
    assert [s.source for s in steps] == ["fields.h5"] * 3 + ["fields_001.h5"] * 2 and not notes

    page = write_report(run).read_text()
    _assert_self_contained(page)
    assert f"running (last row t = {t_last:g}" in page
    assert "no &#x27;done&#x27; line" in page or "no 'done' line" in page
    assert "left out" in page  # the partial CSV line
    assert f"{len(lines) - 2} rows" in page
    mem = _membrane_image(page)
    assert mem.std() > MIN_STD
    assert "4 of 5 stored steps" in page

    # the newest field file held open by the solver: unreadable; the page says so and shows
    # the closed file's steps and the newest checkpoint
    shutil.copytree(run2d / "checkpoints", run / "checkpoints")
    data = (run / "fields_001.h5").read_bytes()
    (run / "fields_001.h5").write_bytes(data[: len(data) // 3])
    page = write_report(run).read_text()
    assert "fields_001.h5: not readable" in page
    assert "t = 0.05 (checkpoint) (from fields.h5, checkpoints/checkpoint_00000050.h5)" in page
    assert _membrane_image(page).std() > MIN_STD
    for img in _pngs(page):
        assert img.std() > MIN_STD


def test_report_survives_a_classifier_failure(run2d, tmp_path, monkeypatch):
    import femvesicle.regimes

    def boom(*a, **k):
        raise RuntimeError("synthetic classifier failure")

    monkeypatch.setattr(femvesicle.regimes, "classify", boom)
    page = write_report(run2d, out=tmp_path / "r.html").read_text()
    assert "classify failed: RuntimeError: synthetic classifier failure" in page
    assert "Conservation and energy checks" in page and len(_pngs(page)) == 4


def test_report_command(run2d, tmp_path, capsys):
    assert report_command(tmp_path / "nothing") == 2
    assert "not a run folder" in capsys.readouterr().err
    assert report_command(run2d) == 0
    assert capsys.readouterr().out.strip() == str(run2d / "report.html")


def test_report_of_a_synthetic_3d_run(tmp_path):
    """The φ = 0 surface (pyvista, off screen) is drawn and shows both phases; a run without
    shear gets the energy check."""
    run = _synthetic_run(tmp_path / "ves3d")
    page = write_report(run).read_text()
    _assert_self_contained(page)
    mem = _membrane_image(page)
    assert mem.std() > MIN_STD
    red, blue = _colours(mem)
    assert red > 500 and blue > 500, (red, blue)
    assert "4 of 4 stored steps" in page and "seen from −y" in page
    chk = _section(page, "checks")
    assert "E_total non-increasing" in chk and "<span class='ok'>yes</span>" in chk
    tim = _section(page, "timings")
    assert "1 min 05.5 s" in tim and "MPI ranks</td><td>2" in tim and "set-up / time stepping" in tim

    bad = _synthetic_run(tmp_path / "ves3d_up", energy_increase=True)
    chk = _section(write_report(bad).read_text(), "checks")
    assert "<span class='bad'>no</span>" in chk and "largest increase ΔE = 4.000e-01" in chk


def _chromium() -> str | None:
    for c in ("chromium", "chromium-browser", "google-chrome"):
        p = shutil.which(c)
        if p:
            return p
    return "/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None


def test_report_opens_in_chromium(run2d, tmp_path):
    """Headless Chromium renders the page (screenshot not blank) and every image loads; the
    probe itself reports a broken image."""
    exe = _chromium()
    if exe is None:
        pytest.skip("chromium is not installed (Debian: apt-get install -y --no-install-recommends chromium)")
    page = write_report(run2d, out=tmp_path / "report.html").read_text()
    n = len(_pngs(page))
    probe = tmp_path / "probe.html"
    probe.write_text(page.replace("</body>", PROBE + "</body>"))
    broken = tmp_path / "broken.html"
    broken.write_text(page.replace("</body>", '<img alt="x" src="data:image/png;base64,AAAA">' + PROBE + "</body>"))

    def chromium(*args, name):
        profile = tmp_path / f"profile-{name}"
        cmd = [exe, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *args]
        return subprocess.run(cmd, capture_output=True, text=True, timeout=120)

    r = chromium("--dump-dom", probe.as_uri(), name="dom")
    m = re.search(r'data-images-loaded="(\d+)/(\d+)"', r.stdout)
    assert m, f"no probe result in the DOM; stderr: {r.stderr[-2000:]}"
    assert (int(m.group(1)), int(m.group(2))) == (n, n)
    r = chromium("--dump-dom", broken.as_uri(), name="broken")
    m = re.search(r'data-images-loaded="(\d+)/(\d+)"', r.stdout)
    assert m and (int(m.group(1)), int(m.group(2))) == (n, n + 1)

    shot = tmp_path / "shot.png"
    r = chromium(f"--screenshot={shot}", "--window-size=1200,3000", probe.as_uri(), name="shot")
    assert shot.is_file(), r.stderr[-2000:]
    from PIL import Image

    img = np.asarray(Image.open(shot).convert("RGB"), dtype=float)
    assert img.shape[:2] == (3000, 1200)
    assert img.std() > MIN_STD
    red, blue = _colours(img)
    assert red > 100 and blue > 100, "the membrane picture is on the rendered page"


@pytest.mark.slow
def test_report_of_a_real_3d_run(tmp_path):
    """A small 3D run (about 70 s here): the membrane picture is the φ = 0 surface."""
    from femvesicle.run import run

    cfg = config.load(None, ["mesh.dim=3", "vesicle.axes=[0.8,0.55,0.55]", "mesh.half_lengths=[1.3,1.3,1.3]",
                             "mesh.h_membrane=0.1", "mesh.h_bulk=0.4", "interface.eps_phi=0.1",
                             "interface.eps_c=0.1", "mesh.band_width=0.3", "time.t_end=0.02", "time.dt=0.01",
                             "output.every=1"])
    out = tmp_path / "r3d"
    run(cfg, out=out, quiet=True)
    page = write_report(out).read_text()
    _assert_self_contained(page)
    mem = _membrane_image(page)
    assert mem.std() > MIN_STD
    red, blue = _colours(mem)
    assert red > 500 and blue > 500, (red, blue)
    assert "3 of 3 stored steps" in page and "finished" in page
    for img in _pngs(page):
        assert img.std() > MIN_STD


def test_status_from_run_log(tmp_path):
    """finished / stopped by a signal / failed / resumed and running, read from run.log."""
    from femvesicle.report import log_summary, read_config, read_table, run_status

    run = _synthetic_run(tmp_path / "log")
    head = ("2026-01-01 10:00:00,000 INFO femvesicle run: mode no-flow, output x, 1 rank(s)\n"
            "2026-01-01 10:00:02,000 INFO t = 0: volume 1, area 4\n")

    def status(text):
        (run / "run.log").write_text(text)
        log = log_summary(run)
        return run_status(run, read_table(run)[0], read_config(run)[0], log), log

    st, log = status(head + "2026-01-01 10:05:00,000 WARNING SIGTERM received: stopping after step 30 "
                            "(t = 0.3) with a checkpoint\n")
    assert st.state == "stopped" and "femvesicle run --resume" in st.text and len(log.problems) == 1
    st, _ = status(head + "2026-01-01 10:05:00,000 ERROR step 31 failed: diverged; writing a checkpoint\n")
    assert st.state == "failed" and "step 31 failed" in st.text
    st, log = status(head + "2026-01-01 10:05:00,000 WARNING SIGTERM received: stopping after step 30\n"
                     "2026-01-01 11:00:00,000 INFO femvesicle run --resume x: from checkpoints/c.h5 (step 30, "
                     "t = 0.3, reason signal, written on 1 rank(s)), continuing on 2 rank(s) to t_end = 0.3\n"
                     "2026-01-01 11:00:03,000 INFO resume: diagnostics.csv continues after row 4\n"
                     "2026-01-01 11:00:10,000 INFO adaptive dt: 40 steps accepted, 3 rejected\n")
    assert st.state == "running" and "running (last row t = 0.3 of t_end = 0.3" in st.text
    assert log.ranks == [1, 2] and len(log.sessions) == 2 and (log.accepted, log.rejected) == (40, 3)
    # set-up: 2 s + 3 s; stepping: 10:00:02 → 10:05:00 and 11:00:03 → the last write of the CSV
    assert log.stepping() > 298 + 7
    st, _ = status(head + "2026-01-01 10:05:00,000 INFO done: 4 output rows in x\n")
    assert st.state == "finished"
