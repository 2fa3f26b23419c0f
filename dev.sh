#!/usr/bin/env bash
# femvesicle set-up and entry point.
#   bash dev.sh run  [--set k=v ...] [--out DIR]  install what is missing, then run the main
#                    job: demos/shear_2d.py (2D two-component vesicle in shear, PNG of theta(t))
#   bash dev.sh test                            install what is missing, then run the tests
# Idempotent: when everything is installed it only checks and goes on.
set -euo pipefail
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
cd "$here"
VENV=${FEMVESICLE_VENV:-$here/.venv}
PY=/usr/bin/python3

need_apt=()
for pkg in python3-dolfinx-real python3-dolfinx-mpc python3-gmsh python3-venv \
           python3-h5py-mpi python3-scipy libopenblas0-serial paraview python3-paraview xvfb xauth chromium; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || need_apt+=("$pkg")
done
if [ ${#need_apt[@]} -gt 0 ]; then
  echo "[dev.sh] installing Debian packages: ${need_apt[*]}" >&2
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO=sudo
  $SUDO apt-get update -q
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q --no-install-recommends "${need_apt[@]}"
fi

ver=$($PY -c "import dolfinx; print(dolfinx.__version__)")
case "$ver" in
  0.5.*) ;;
  *) echo "[dev.sh] femvesicle is written for dolfinx 0.5.x (Debian 12); found $ver. Stop." >&2; exit 1;;
esac

stamp="$VENV/.femvesicle-installed"
if [ ! -x "$VENV/bin/python" ]; then
  echo "[dev.sh] creating venv $VENV" >&2
  $PY -m venv --system-site-packages "$VENV"
fi
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ] || [ constraints.txt -nt "$stamp" ]; then
  echo "[dev.sh] installing femvesicle (editable) into $VENV" >&2
  "$VENV/bin/python" -m pip install -q -c constraints.txt -e ".[test]"
  touch "$stamp"
fi

export OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
export PATH="$VENV/bin:$PATH"

cmd=${1:-run}; shift || true
case "$cmd" in
  run)  exec "$VENV/bin/python" demos/shear_2d.py "$@" ;;
  test) exec bash tests/run_all.sh "$@" ;;
  shell) exec "$@" ;;
  *) echo "usage: bash dev.sh {run|test|shell CMD...}" >&2; exit 2 ;;
esac
