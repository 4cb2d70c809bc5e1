#!/usr/bin/env bash
# Set stalkbot up on a Debian machine: the system libraries Open3D needs, a virtual environment
# in .venv at the repository root, and the package with its test extras (editable).
# Safe to run again: it only installs what is missing or changed.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3}
if ! "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
    echo "setup: stalkbot needs Python >= 3.11 as '$PYTHON' (set PYTHON=/path/to/python3.11)" >&2
    exit 1
fi

# Open3D's wheel links against these; on a fresh Debian machine 'import open3d' fails without
# libusb-1.0-0 ("libusb-1.0.so.0: cannot open shared object file"). chromium: the console's
# browser tests drive Debian's (Playwright cannot download its own here).
debian_packages=(libusb-1.0-0 libgl1 libegl1 libgomp1 chromium)
missing=()
if command -v dpkg-query >/dev/null; then
    for pkg in "${debian_packages[@]}"; do
        dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" \
            || missing+=("$pkg")
    done
fi
if [ ${#missing[@]} -gt 0 ]; then
    if [ "$(id -u)" -eq 0 ]; then
        echo "setup: installing Debian packages: ${missing[*]}"
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
    else
        echo "setup: missing Debian packages; run this, then run setup again:" >&2
        echo "    sudo apt-get install -y ${missing[*]}" >&2
        exit 1
    fi
fi

if [ ! -x .venv/bin/python ]; then
    echo "setup: creating .venv"
    "$PYTHON" -m venv .venv
fi

# Reinstall only when the declared dependencies change.
stamp=.venv/.stalkbot-installed
want=$(sha256sum pyproject.toml | cut -c1-16)
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
    echo "setup: installing stalkbot and its test extras into .venv (a few minutes the first time)"
    log=$(mktemp)
    if ! { .venv/bin/python -m pip install -q --upgrade pip \
           && .venv/bin/python -m pip install -q -e ".[test]"; } >"$log" 2>&1; then
        grep -v "^WARNING: Location" "$log" >&2 || true
        echo "setup: pip install failed (full log: $log)" >&2
        exit 1
    fi
    rm -f "$log"
    echo "$want" >"$stamp"
fi

.venv/bin/python -c "import open3d, cv2, pipeline" \
    || { echo "setup: the installed environment does not import; see the error above" >&2; exit 1; }
