#!/usr/bin/env bash
# Create a venv and install reflexnav, ready to run and test.
#
#   bash scripts/setup.sh                                   # .venv, every extra (the default: make setup)
#   VENV=.venv-robot EXTRAS=ros,test bash scripts/setup.sh  # the robot side only: no torch (make setup-robot)
#
# With the models extra, torch and torchvision go in first, pinned together
# (constraints.txt), and the rest is installed under the same constraints so
# nothing replaces them. Idempotent: a second run only installs what changed.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3}
VENV=${VENV:-.venv}
EXTRAS=${EXTRAS:-all}

if [ ! -x "$VENV/bin/python" ]; then
    "$PYTHON" -m venv "$VENV"
fi
PIP=("$VENV/bin/python" -m pip --disable-pip-version-check)
"${PIP[@]}" install -q --upgrade pip
case ",$EXTRAS," in
    *,all,*|*,models,*) "${PIP[@]}" install -q -c constraints.txt torch torchvision ;;
esac
"${PIP[@]}" install -q -c constraints.txt -e ".[$EXTRAS]"
"${PIP[@]}" check
echo "reflexnav installed in $VENV (extras: $EXTRAS)"
