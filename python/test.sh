#!/usr/bin/env bash
# Builds the Python module with maturin, installs the wheel, and runs its pytest suite.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m pip install -q -r python/requirements-test.txt
rm -rf target/wheels
maturin build --quiet -m python/Cargo.toml -o target/wheels
python3 -m pip install -q --force-reinstall --no-deps target/wheels/imitdiff-*.whl
python3 -m pytest -q python/tests
