#!/usr/bin/env bash
# Sets up .venv/ and runs the linter and the WHOLE test suite (engine, training and Blender tests), the tests
# marked slow included: this is what CI runs. For the quick loop while you work, skip the slow ones:
#   source scripts/env.sh && .venv/bin/python -m pytest -q            (pyproject's addopts: -m 'not slow')
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
source scripts/env.sh
.venv/bin/ruff check .
.venv/bin/python -m pytest -q -m "" "$@"  # -m "": no marker filter, slow tests run too
