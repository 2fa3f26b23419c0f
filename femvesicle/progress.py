"""Progress bar in simulated time (rank 0 only; silent with --quiet or off a terminal)."""
from __future__ import annotations

import sys


class Progress:
    def __init__(self, comm, t_end: float, quiet: bool = False):
        self._bar = None
        if comm.rank == 0 and not quiet:
            from tqdm import tqdm

            self._bar = tqdm(total=t_end, unit="t", file=sys.stderr, dynamic_ncols=True,
                             bar_format="{l_bar}{bar}| t={n:.4g}/{total:.4g} [{elapsed}<{remaining}{postfix}]")

    def update(self, t: float, dt: float, row: dict | None = None) -> None:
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
