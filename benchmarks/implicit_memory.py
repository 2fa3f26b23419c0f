"""Peak memory of the implicit coupled step against the size guard's estimate.

    python benchmarks/implicit_memory.py                    # the 2D and 3D cases of docs/implicit.md
    python benchmarks/implicit_memory.py --only 2d          # shear_2d only (about 2 min)
    python benchmarks/implicit_memory.py --case configs/sec32_d025_tiny.toml

Each case is a ``femvesicle run`` to t = 3·10⁻⁵ (Δt = auto from 10⁻⁵: three steps, the first
factorization and its refactorizations) in its own process, so that its peak resident size
(``ru_maxrss``) is its own. Prints, per case: cells, the coupled system's dofs N (from the run's
log), the peak, and ``meshes.box.estimate_size``'s estimate (``IMPLICIT_MEMORY_FIT``) with its
relative error. One process, MUMPS. Other processes on the machine do not change the peak, only
the wall time.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHORT = ["solver.coupling='implicit'", "time.dt='auto'", "time.t_end=3e-5", "output.xdmf=false"]
EPS = {0.05: ["interface.eps_phi=0.05", "interface.eps_c=0.05"],
       0.125: ["interface.eps_phi=0.125", "interface.eps_c=0.125"],
       0.15: ["interface.eps_phi=0.15", "interface.eps_c=0.15"]}
CASES = {
    "2d": [("configs/shear_2d.toml", [f"mesh.velocity_degree={v}", f"mesh.h_membrane={h}", *EPS[0.05]])
           for v in (1, 2) for h in (0.05, 0.025, 0.0125)],
    "3d": [("configs/sec32_d070_tiny.toml", [f"mesh.velocity_degree={v}", f"mesh.h_membrane={h}", *EPS[e]])
           for v in (1, 2) for h, e in ((0.3, 0.15), (0.25, 0.125))]
          + [("configs/sec32_d070_tiny.toml", []), ("configs/sec32_d025_tiny.toml", [])],
}

CHILD = r"""
import json, re, resource, sys
from femvesicle import cli, config
from femvesicle.meshes.box import estimate_size
cfg_path, out, over = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
est = estimate_size(config.load(cfg_path, overrides=over))
argv = ["run", cfg_path, "--out", out, "--quiet", "--overwrite", "--force"]
for o in over:
    argv += ["--set", o]
rc = cli.main(argv)
log = open(out + "/run.log").read()
n = re.search(r"one system of (\d+) dofs", log)
c = re.search(r"mesh: .*?(\d+) cells, (\d+) vertices", log)
print(json.dumps({"rc": rc, "peak": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
                  "N": int(n.group(1)), "cells": int(c.group(1)), "estimate": est["memory_bytes"],
                  "N_estimate": est["dofs_coupled"]}))
"""


def run_case(cfg: str, over: list[str], workdir: str) -> dict:
    over = [*SHORT, *over]
    p = subprocess.run([sys.executable, "-c", CHILD, str(ROOT / cfg), workdir, json.dumps(over)],
                       capture_output=True, text=True)
    if p.returncode != 0 or not p.stdout.strip():
        raise RuntimeError(f"{cfg} {over}: the run failed:\n{p.stderr[-2000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=sorted(CASES), default=None, help="one group of cases")
    ap.add_argument("--case", action="append", default=[], help="a config of your own (repeatable)")
    args = ap.parse_args()
    cases = [(c, []) for c in args.case] or [c for k in (args.only,) if k for c in CASES[k]] or \
        [c for k in sorted(CASES) for c in CASES[k]]
    print(f"{'config':28s} {'overrides':44s} {'cells':>7s} {'N':>8s} {'peak GB':>8s} {'est GB':>7s} {'error':>6s}")
    with tempfile.TemporaryDirectory() as tmp:
        for cfg, over in cases:
            r = run_case(cfg, over, str(Path(tmp) / "run"))
            err = r["estimate"] / r["peak"] - 1
            shown = " ".join(o.split("=")[0].split(".")[-1] + "=" + o.split("=", 1)[1]
                             for o in over if "eps_c" not in o)
            print(f"{Path(cfg).name:28s} {shown:44s} {r['cells']:7d} {r['N']:8d} {r['peak'] / 1e9:8.2f} "
                  f"{r['estimate'] / 1e9:7.2f} {err:+6.0%}", flush=True)


if __name__ == "__main__":
    main()
