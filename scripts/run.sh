#!/usr/bin/env bash
# Set everything up, then run stalkbot's main job on embedded defaults: the operator console
# (stalkbot serve: SQLite in the user's data folder, the simulated robot, a small twin field
# made on the first start). Ctrl-C stops it. Extra arguments go to stalkbot serve.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
exec .venv/bin/stalkbot serve "$@"
