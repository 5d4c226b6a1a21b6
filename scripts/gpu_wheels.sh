#!/usr/bin/env bash
# Download the pure-Python packages that mira-marl needs beyond torch and numpy into .whl/,
# for a GPU machine that has PyTorch (and matplotlib, tensorboard) but no package index.
# Run it here, where pip reaches PyPI; benchmarks/gpu_check.sh installs .whl/ there.
#   bash scripts/gpu_wheels.sh [PYTHON_VERSION]   (default 3.12, the GPU image's)
set -euo pipefail
cd "$(dirname "$0")/.."
PYV=${1:-3.12}
PIP=${PIP:-.venv/bin/python -m pip}
mkdir -p .whl
grep -qx '/.whl/' .git/info/exclude 2>/dev/null || echo '/.whl/' >> .git/info/exclude
# The versions this checkout runs with, so that the GPU machine runs the same code paths.
pkgs=()
for name in tyro docstring-parser typeguard gymnasium farama-notifications pettingzoo; do
    version=$($PIP show "$name" 2>/dev/null | awk '/^Version:/ {print $2}')
    pkgs+=("$name${version:+==$version}")
done
$PIP download --quiet --no-deps --only-binary=:all: --python-version "$PYV" \
    --implementation cp --platform manylinux2014_x86_64 --platform any -d .whl "${pkgs[@]}"
ls .whl
