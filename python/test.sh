#!/usr/bin/env bash
# Builds the Python module (a debug build, which compiles fastest) with maturin and runs its pytest suite. Both run
# in a virtual environment under target/ that sees the system's packages (PyTorch for the references), so the debug
# wheel never replaces an imitdiff installed in the user's own Python, such as a release build for evaluations.
set -euo pipefail
cd "$(dirname "$0")/.."
venv=target/python-test-venv
python3 -m venv --system-site-packages "$venv"
export PATH="$PWD/$venv/bin:$PATH"
python -m pip install -q -r python/requirements-test.txt
rm -rf target/wheels
maturin build --quiet -m python/Cargo.toml -o target/wheels
python -m pip install -q --force-reinstall --no-deps target/wheels/imitdiff-*.whl
python -m pytest -q python/tests
