#!/usr/bin/env bash
# The dashboard in a real browser: Debian's Chromium (/usr/bin/chromium, from
# `apt-get install chromium`; never a browser download) driven by Playwright
# from PyPI, installed at the pinned version into .venv-browser/ (gitignored).
# `playwright install` is never run: the suite points Playwright at that
# Chromium (executable_path). Builds the server and runs
# tests/browser/test_dashboard.py, which starts it on a fresh database on a
# free port.
#
#   scripts/browser_test.sh                          # debug build
#   SCREENSHOTS="$PWD/docs/screenshots" scripts/browser_test.sh   # and the docs' screenshots
set -euo pipefail
cd "$(dirname "$0")/.."

version=1.66.0
venv=.venv-browser
chromium=${CHROMIUM:-/usr/bin/chromium}

if [ ! -x "$chromium" ]; then
    echo "browser suite: no Chromium at $chromium (apt-get install -y chromium)" >&2
    exit 1
fi
echo "== browser: build"
cargo build --locked --bin apprentice
if [ ! -x "$venv/bin/python" ] || ! "$venv/bin/python" -c "import playwright" 2>/dev/null ||
    [ "$("$venv/bin/pip" show playwright 2>/dev/null | sed -n 's/^Version: //p')" != "$version" ]; then
    echo "== browser: venv with playwright $version"
    python3 -m venv "$venv"
    "$venv/bin/pip" install -q "playwright==$version"
fi
echo "== browser: $("$chromium" --version 2>/dev/null)"
APPRENTICE_BIN="$PWD/target/debug/apprentice" CHROMIUM="$chromium" \
    "$venv/bin/python" tests/browser/test_dashboard.py
