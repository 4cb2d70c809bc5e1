#!/usr/bin/env bash
# Set everything up, then run the whole test suite (lint included). Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
.venv/bin/ruff check .
.venv/bin/ruff format --check .
# pytest exits 5 when it collects no tests; that is a failure here like any other non-zero exit.
.venv/bin/python -m pytest "$@"
