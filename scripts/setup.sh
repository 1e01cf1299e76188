#!/usr/bin/env bash
# Create .venv and install reflexnav with every extra, ready to run and test.
#
# torch and torchvision go in first, pinned together (constraints.txt), and the
# rest is installed under the same constraints so nothing replaces them.
# Idempotent: a second run only installs what changed.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3}
VENV=${VENV:-.venv}

if [ ! -x "$VENV/bin/python" ]; then
    "$PYTHON" -m venv "$VENV"
fi
PIP=("$VENV/bin/python" -m pip --disable-pip-version-check)
"${PIP[@]}" install -q --upgrade pip
"${PIP[@]}" install -q -c constraints.txt torch torchvision
"${PIP[@]}" install -q -c constraints.txt -e '.[all]'
"${PIP[@]}" check
echo "reflexnav installed in $VENV"
