#!/usr/bin/env bash
# Set everything up, then run stalkbot's main job on embedded defaults (the demo).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
exec .venv/bin/stalkbot demo "$@"
