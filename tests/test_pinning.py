"""Grid pinning (femvesicle/pinning.py, docs/implicit.md "Grid pinning at low Ca"): the discrete
bending energy of a rotated membrane on a fixed mesh, and the start-of-run warning's thresholds
that rest on it."""
from pathlib import Path

import numpy as np
import pytest

from femvesicle import config, pinning
from femvesicle import sweep as sw

ROOT = Path(__file__).resolve().parents[1]
ANGLES = np.arange(0.0, 31.0, 3.0)


@pytest.fixture(scope="module")
def v3_2d():
    """The low-Ca 2D sweep's set-up (ellipse (1, 0.565), ε = h = 0.1, walls at ±2)."""
    s = sw.load_sweep(ROOT / "configs" / "sweeps" / "v3_2d_log.toml")
    return config.load(s.base, [f"{k}={sw.toml_value(v)}" for k, v in s.fixed.items()])


@pytest.fixture(scope="module")
def landscapes(v3_2d):
    return {kind: pinning.bending_landscape(v3_2d.replace(mesh={"refine": kind}), ANGLES)
            for kind in ("band", "uniform")}


@pytest.mark.mpi
def test_rotation_costs_energy_on_the_band_mesh_not_on_the_lattice(landscapes):
    """The continuous E_b does not depend on the angle; on gmsh's uniform periodic mesh (a
    lattice) the discrete one varies by 0.2 %, on the unstructured band mesh by 5.6 %."""
    spread = {k: np.ptp(v["E"]) / v["E"].mean() for k, v in landscapes.items()}
    assert spread["uniform"] < 0.005, spread
    assert spread["band"] > 0.03, spread
    assert landscapes["band"]["slope"] > 3 * landscapes["uniform"]["slope"]
    # the same vesicle on both meshes: the enclosed area agrees (π·1·0.565 = 1.775)
    a = [v["area"] for v in landscapes.values()]
    assert a[0] == pytest.approx(np.pi * 0.565, rel=0.03) and a[1] == pytest.approx(a[0], rel=0.02)


@pytest.mark.mpi
def test_the_warning_thresholds_are_where_P_is_2(v3_2d, landscapes):
    """config.PINNING_CA is the Ca at which the pinning number P reaches P_FREE = 2 on each
    mesh (within 15 %): the runs were free below P = 1.97 and held above 6.9."""
    for kind, land in landscapes.items():
        Ca_free = land["slope"] / (pinning.P_FREE * pinning.torque_scale(v3_2d, land["area"]))
        assert Ca_free == pytest.approx(config.PINNING_CA[kind], rel=0.15), (kind, Ca_free)
    # the calibration runs' verdicts (docs/implicit.md): band free at Ca = 0.3, held at 0.035;
    # uniform free at 0.035, held at 0.01
    P = lambda kind, Ca: pinning.pinning_number(landscapes[kind], v3_2d, Ca)  # noqa: E731
    assert pinning.verdict(P("band", 0.3)) == "free" and pinning.verdict(P("band", 0.035)) == "pinned"
    assert pinning.verdict(P("uniform", 0.035)) == "free" and pinning.verdict(P("uniform", 0.01)) == "pinned"


def test_landscape_rejects_bad_angles(v3_2d):
    with pytest.raises(ValueError, match="angles"):
        pinning.bending_landscape(v3_2d, [0.0, 10.0])
    with pytest.raises(ValueError, match="angles"):
        pinning.bending_landscape(v3_2d, [0.0, 10.0, 5.0])
