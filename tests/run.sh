#!/usr/bin/env bash
# The whole test suite: unit tests, then every notebook at smoke size through nbmake.
# Exits non-zero on any failure, and when no test ran at all (pytest's exit 5).
set -euo pipefail
cd "$(dirname "$0")/.."
export DEEPRIG_SMOKE=1 MPLBACKEND=Agg
export DEEPRIG_FIG_DIR="${DEEPRIG_FIG_DIR:-$(mktemp -d)}"
# the .ipynb are generated from the committed py:percent notebooks
for nb in notebooks/[0-9]*.py; do
    jupytext --quiet --to ipynb "$nb"
done
python -m pytest -n 2 -q tests/ --nbmake notebooks/ "$@"
