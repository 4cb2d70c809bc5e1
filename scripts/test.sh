#!/usr/bin/env bash
# Set everything up, then run the whole test suite (lint included). Extra arguments go to pytest.
# The store's PostgreSQL tests run against a cluster of the tests' own (scripts/test-postgres.sh
# installs Debian's postgresql when missing and starts it); a cluster this script started is
# stopped when it ends.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
.venv/bin/ruff check .
.venv/bin/ruff format --check .
if ! scripts/test-postgres.sh status; then
    trap 'scripts/test-postgres.sh stop || true' EXIT
fi
STALKBOT_TEST_POSTGRES_URL=$(scripts/test-postgres.sh start)
export STALKBOT_TEST_POSTGRES_URL
# pytest exits 5 when it collects no tests; that is a failure here like any other non-zero exit.
.venv/bin/python -m pytest "$@"
