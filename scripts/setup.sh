#!/usr/bin/env bash
# Set up a virtual environment with rndf and the extras asked for.
#
#   scripts/setup.sh            # extras: dev (everything: server, train, bench, tests)
#   EXTRAS=server scripts/setup.sh
#
# torch: an importable torch in the venv (a CUDA build, say) is kept. Otherwise the
# pinned release is installed first (torch==2.13.0, the CPU wheel on our machines),
# so that the range in pyproject.toml is satisfied and pip does not pull a CUDA build.
# Override with TORCH_SPEC, e.g. TORCH_SPEC="torch==2.13.0+cu128".
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3}
VENV=${RNDF_VENV:-.venv}
EXTRAS=${EXTRAS:-dev}
TORCH_SPEC=${TORCH_SPEC:-torch==2.13.0}

if [ ! -x "$VENV/bin/python" ]; then
  echo "setup: creating $VENV"
  "$PYTHON" -m venv "$VENV"
fi
PIP=("$VENV/bin/python" -m pip --disable-pip-version-check)

torch_version() { "$VENV/bin/python" -c "import torch; print('torch', torch.__version__)" 2>/dev/null || true; }
TORCH_VERSION=$(torch_version)
if [ -z "$TORCH_VERSION" ]; then
  echo "setup: installing $TORCH_SPEC"
  "${PIP[@]}" install -q "$TORCH_SPEC"
  TORCH_VERSION=$(torch_version)
fi
# The editable install is redone only when pyproject.toml (its dependencies, extras and
# console scripts) changed since the last one for these extras: the stamp records it.
STAMP="$VENV/.rndf-installed-$EXTRAS"
if [ -f "$STAMP" ] && [ "$STAMP" -nt pyproject.toml ] && "$VENV/bin/python" -c "import rndf" >/dev/null 2>&1; then
  echo "setup: rndf[$EXTRAS] is installed and current (pyproject.toml older than $STAMP)"
else
  echo "setup: installing rndf[$EXTRAS]"
  rm -f "$STAMP"
  "${PIP[@]}" install -q -e ".[$EXTRAS]"
  touch "$STAMP"
fi
echo "setup: done ($TORCH_VERSION)"
