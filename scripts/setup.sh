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

if ! "$VENV/bin/python" -c "import torch" >/dev/null 2>&1; then
  echo "setup: installing $TORCH_SPEC"
  "${PIP[@]}" install -q "$TORCH_SPEC"
fi
echo "setup: installing rndf[$EXTRAS]"
"${PIP[@]}" install -q -e ".[$EXTRAS]"
echo "setup: done ($("$VENV/bin/python" -c 'import torch; print("torch", torch.__version__)'))"
