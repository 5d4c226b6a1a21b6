#!/usr/bin/env bash
# Create .venv in the repository root and install mira-marl with its test extras, at the
# versions in constraints.txt (the set CI tests).
# torch==2.13.0 goes in first: it is the CPU wheel, and the package's own torch range
# admits it, so nothing pulls a multi-GB CUDA build afterwards. Everything else comes from
# PyPI alone.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    "$PYTHON" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet -c constraints.txt "torch==2.13.0"
.venv/bin/python -m pip install --quiet -c constraints.txt -e ".[test]"
echo "mira-marl installed in .venv ($(.venv/bin/python -c 'import torch; print("torch", torch.__version__)'))"
