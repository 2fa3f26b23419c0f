"""Progress bar in simulated time (rank 0 only; silent with --quiet or off a terminal)."""
from __future__ import annotations

import sys


class Progress:
    """tqdm bar on a terminal; off a terminal, one log line per output row instead."""

    def __init__(self, comm, t_end: float, quiet: bool = False):
        self._bar = None
        self._log = comm.rank == 0 and not quiet and not sys.stderr.isatty()
        if comm.rank == 0 and not quiet and sys.stderr.isatty():
            from tqdm import tqdm

            self._bar = tqdm(total=t_end, unit="t", file=sys.stderr, dynamic_ncols=True,
                             bar_format="{l_bar}{bar}| t={n:.4g}/{total:.4g} [{elapsed}<{remaining}{postfix}]")

    def update(self, t: float, dt: float, row: dict | None = None) -> None:
        if self._log and row is not None:
            from femvesicle.io import logger

            logger.info("t = %.6g (dt %.3g): E_total %.6g, theta %.2f deg, area %.6g",
                        t, dt, row["E_total"], row["theta_deg"], row["area"])
        if self._bar is None:
            return
        self._bar.n = min(t, self._bar.total)
        post = {"dt": f"{dt:.2e}"}
        if row is not None:
            post["E_total"] = f"{row['E_total']:.5g}"
            post["theta"] = f"{row['theta_deg']:.1f}"
        self._bar.set_postfix(post, refresh=False)
        self._bar.refresh()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self._bar is not None:
            self._bar.close()
        return False
