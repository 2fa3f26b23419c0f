"""Post-processing of a run's diagnostics (``diagnostics.csv``, femvesicle.io.read_csv).

Steady inclination and tank treading (MODEL.md, sharp-interface references): a
vesicle tank-treads when its inclination θ(t) settles while its membrane material
keeps rotating. A passive l_d patch (κ_B = σ_S = 1, a small line tension Cn) marks
the material; its angle about the vesicle centroid (``ld_angle_deg``) then turns
steadily, clockwise in the shear u = (γy, 0) (negative rate).
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# Ring axis in the body frame -> name (femvesicle.surface, femvesicle.regimes).
RING_ORIENTATION = {"vorticity": "vertical", "normal": "lateral", "long": "waist"}


def read_csv(path: str | Path) -> dict[str, np.ndarray]:
    """diagnostics.csv as columns of floats (no dolfinx: report and classify read it)."""
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        rows = list(reader)
        names = reader.fieldnames or []
    return {k: np.array([float(r[k]) for r in rows]) for k in names}


def _window(t: np.ndarray, t_from: float) -> np.ndarray:
    w = np.asarray(t) >= t_from
    if w.sum() < 3:
        raise ValueError(f"fewer than 3 diagnostics rows at t >= {t_from} (t_end = {t[-1]:g})")
    return w


def unwrap_deg(angle_deg: np.ndarray, period: float = 360.0) -> np.ndarray:
    """Continuous angle (degrees) from values given modulo ``period`` (360: a direction in
    (−180, 180]; 180: an axis such as theta_deg in (−90, 90]); NaNs are kept. Steps
    between rows must stay below period / 2."""
    a = np.asarray(angle_deg, dtype=float)
    out = np.full_like(a, np.nan)
    ok = np.isfinite(a)
    k = 360.0 / period
    out[ok] = np.degrees(np.unwrap(np.radians(k * a[ok]))) / k
    return out


def unwrap_axis_deg(theta_deg: np.ndarray) -> np.ndarray:
    """The inclination θ of an axis (defined modulo 180°) made continuous: a tumbling
    vesicle's θ keeps decreasing through −90° instead of jumping to +90°."""
    return unwrap_deg(theta_deg, period=180.0)


@dataclass(frozen=True)
class SteadyAngle:
    """θ over the window [t_from, t_end]: mean, least-squares drift (deg per unit time)
    and the spread max − min."""
    mean: float
    drift: float
    spread: float
    t_from: float

    def converged(self, drift_tol: float, spread_tol: float) -> bool:
        return abs(self.drift) <= drift_tol and self.spread <= spread_tol


def steady_angle(t, theta_deg, t_from: float) -> SteadyAngle:
    """Steady inclination over t ≥ t_from (θ in degrees)."""
    t, th = np.asarray(t, dtype=float), np.asarray(theta_deg, dtype=float)
    w = _window(t, t_from)
    if not np.all(np.isfinite(th[w])):
        raise ValueError("theta_deg is NaN in the window: the shape is isotropic in the shear plane")
    drift = float(np.polyfit(t[w], th[w], 1)[0])
    return SteadyAngle(float(th[w].mean()), drift, float(th[w].max() - th[w].min()), t_from)


def rotation_rate(t, angle_deg, t_from: float) -> float:
    """Least-squares rate (rad per unit time) of an angle column (e.g. ``ld_angle_deg``)
    over t ≥ t_from, after unwrapping."""
    t = np.asarray(t, dtype=float)
    a = unwrap_deg(angle_deg)
    w = _window(t, t_from) & np.isfinite(a)
    if w.sum() < 3:
        raise ValueError("the angle is NaN in the window (no l_d patch, or a centred one)")
    return float(np.polyfit(t[w], np.radians(a[w]), 1)[0])


def material_rate(t, theta_deg, ld_angle_deg, t_from: float) -> float:
    """Rate (rad per unit time) of the membrane marker relative to the long axis:
    d(ld_angle − θ)/dt over t ≥ t_from. Non-zero at a steady θ: tank treading."""
    rel = unwrap_deg(np.asarray(ld_angle_deg, dtype=float) - np.asarray(theta_deg, dtype=float))
    return rotation_rate(t, rel, t_from)


def tank_treading(d: dict, t_from: float) -> dict:
    """Summary of a shear run's diagnostics ``d`` (columns as in diagnostics.COLUMNS)."""
    th = steady_angle(d["t"], d["theta_deg"], t_from)
    rate = material_rate(d["t"], d["theta_deg"], d["ld_angle_deg"], t_from)
    S = np.asarray(d["area"])
    return {"theta_mean": th.mean, "theta_drift": th.drift, "theta_spread": th.spread,
            "t_from": t_from, "material_rate": rate,
            "period": (2 * math.pi / abs(rate)) if rate != 0 else math.inf,
            "area_change_max": float(np.max(np.abs(S / S[0] - 1))),
            "reduced_volume_end": float(d["reduced_volume"][-1])}


__all__ = ["SteadyAngle", "steady_angle", "rotation_rate", "material_rate", "tank_treading",
           "unwrap_deg"]


def hysteresis_flips(t, s, h):
    """Times where s crosses +h upward after having been below −h, or −h downward after
    +h (hysteresis h): a noisy signal does not count as an oscillation."""
    state, out = 0, []
    for ti, si in zip(t, s):
        if si > h and state <= 0:
            if state < 0:
                out.append(ti)
            state = 1
        elif si < -h and state >= 0:
            if state > 0:
                out.append(ti)
            state = -1
    return np.array(out)
