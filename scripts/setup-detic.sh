#!/usr/bin/env bash
# Install the `--detector detic` backend into .venv: detectron2 built against
# the venv's torch, Detic and CenterNet2 importable, and Detic's runtime needs.
#
#   make setup-detic                                   # from the upstream git repositories
#   REFLEXNAV_DETIC_SOURCES=../shared/vendor make setup-detic   # from a folder of archives
#
# Sources, at the commits pinned below (the three are Apache-2.0):
#   * REFLEXNAV_DETIC_SOURCES names a folder holding detectron2-<commit>.tar.gz,
#     Detic-<commit>.tar.gz and CenterNet2-<commit>.tar.gz (unmodified snapshots:
#     for machines that reach PyPI but not the repositories; CI uses
#     ../shared/vendor), or, when it is unset,
#   * `git clone` of the upstream repositories, checked out at those commits.
#
# What it does:
#   1. detectron2: `pip wheel --no-build-isolation --no-deps` against the venv's
#      torch (MAX_JOBS=2 by default), then that wheel installed with its runtime
#      dependencies from PyPI under constraints.txt (so torch stays as it is).
#      The C++ ops are CPU-only unless detectron2's own rule for CUDA kernels
#      holds: a CUDA torch that sees a GPU and a CUDA toolkit (CUDA_HOME/nvcc)
#      matching torch's CUDA version, or FORCE_CUDA=1 (then TORCH_CUDA_ARCH_LIST
#      says for which GPUs; a CUDA build takes several times longer). The wheel
#      is kept in $REFLEXNAV_CACHE_DIR (default ~/.cache/reflexnav/wheels), keyed
#      by detectron2's commit, torch's version, Python and cpu/cuda, so a fresh
#      venv (a fresh CI clone) does not compile it again.
#   2. Detic's runtime needs from PyPI, under constraints.txt: timm, openai's
#      `clip` module (PyPI clip-anytorch) and setuptools<81, whose
#      pkg_resources that module imports.
#   3. Detic unpacked to $VENV/src/Detic with CenterNet2 as its
#      third_party/CenterNet2 (as Detic's submodule pins it), and a .pth file
#      that puts exactly the `detic` and `centernet` packages on sys.path
#      (through $VENV/src/detic-path), so `import detic, centernet` works with
#      no --detic-root. `--detic-root $VENV/src/Detic` works too.
#
# Idempotent: a second run checks a stamp (the pins, this script, torch's
# version) and that the modules are there, and returns in a few seconds.
# Every failure ends with a message that says what to do.
set -euo pipefail
cd "$(dirname "$0")/.."
REPO=$(pwd)

VENV=${VENV:-.venv}
SOURCES=${REFLEXNAV_DETIC_SOURCES:-}
CACHE_DIR=${REFLEXNAV_CACHE_DIR:-${XDG_CACHE_HOME:-$HOME/.cache}/reflexnav}
export MAX_JOBS=${MAX_JOBS:-2}

# Pinned commits (shared/vendor/README.md): detectron2 and Detic at their newest,
# CenterNet2 at the commit Detic pins as its third_party/CenterNet2 submodule.
DETECTRON2_COMMIT=02b5c4e295e9
DETIC_COMMIT=436cda2a2347
CENTERNET2_COMMIT=8745e012e4db
DETECTRON2_GIT=https://github.com/facebookresearch/detectron2.git
DETIC_GIT=https://github.com/facebookresearch/Detic.git
CENTERNET2_GIT=https://github.com/xingyizhou/CenterNet2.git
# Detic's runtime needs beyond detectron2's (its demo's imports; its requirements.txt
# also lists training/evaluation tools that inference never imports).
DETIC_RUNTIME=("timm" "clip-anytorch" "setuptools<81")

fail() {
    echo "setup-detic: $*" >&2
    exit 1
}

PY="$VENV/bin/python"
[ -x "$PY" ] || fail "no virtual environment at $VENV: run 'make setup' (scripts/setup.sh) first"
PIP=("$PY" -m pip --disable-pip-version-check)
"$PY" -c "import torch" 2>/dev/null || fail "$VENV has no working torch: run 'make setup' first"

case "$VENV" in
    /*) SRC="$VENV/src" ;;
    *) SRC="$REPO/$VENV/src" ;;
esac
STAMP="$SRC/.detic-installed"
SITE=$("$PY" -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")
PTH="$SITE/reflexnav-detic.pth"

# The stamp: what was installed, for which torch, by which version of this script.
stamp_text() {
    local torch_version
    torch_version=$("$PY" -c "import importlib.metadata as m; print(m.version('torch'))")
    echo "detectron2=$DETECTRON2_COMMIT detic=$DETIC_COMMIT centernet2=$CENTERNET2_COMMIT torch=$torch_version"
    sha256sum "$REPO/scripts/setup-detic.sh" "$REPO/constraints.txt" | cut -d' ' -f1
}

# Cheap check (no torch import): every module findable and detectron2's ops built.
modules_present() {
    "$PY" - <<'EOF'
import importlib.util, sys
names = ("detectron2", "detectron2._C", "detic", "centernet", "clip", "timm", "pkg_resources")
missing = [n for n in names if importlib.util.find_spec(n) is None]
sys.exit(1 if missing else 0)
EOF
}

if [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$(stamp_text)" ] && modules_present; then
    echo "Detic backend already installed in $VENV (detectron2 $DETECTRON2_COMMIT, Detic $DETIC_COMMIT)"
    exit 0
fi

START=$(date +%s)
WORK=$(mktemp -d "${TMPDIR:-/tmp}/reflexnav-detic.XXXXXX")
trap 'rm -rf "$WORK"' EXIT

# fetch NAME COMMIT GIT_URL: the source tree of NAME at COMMIT, as $WORK/NAME (the archive, or git, checked below).
fetch() {
    local name=$1 commit=$2 url=$3
    if [ -n "$SOURCES" ]; then
        local archive="$SOURCES/$name-$commit.tar.gz"
        mkdir -p "$WORK/unpack-$name"
        tar -xzf "$archive" -C "$WORK/unpack-$name" || fail "cannot unpack $archive"
        [ -d "$WORK/unpack-$name/$name" ] || fail "$archive does not hold a top folder named $name/"
        mv "$WORK/unpack-$name/$name" "$WORK/$name"
    else
        echo "cloning $url at $commit"
        git clone --quiet --filter=blob:none "$url" "$WORK/$name" 2>&1 ||
            fail "cannot clone $url; without access to it, set REFLEXNAV_DETIC_SOURCES to a folder holding $name-$commit.tar.gz and the other two archives"
        git -C "$WORK/$name" -c advice.detachedHead=false checkout --quiet "$commit" ||
            fail "$url has no commit $commit"
    fi
}

# Check the sources before changing anything.
if [ -n "$SOURCES" ]; then
    [ -d "$SOURCES" ] || fail "REFLEXNAV_DETIC_SOURCES=$SOURCES is not a folder"
    SOURCES=$(cd "$SOURCES" && pwd)
    for archive in "detectron2-$DETECTRON2_COMMIT" "Detic-$DETIC_COMMIT" "CenterNet2-$CENTERNET2_COMMIT"; do
        [ -f "$SOURCES/$archive.tar.gz" ] ||
            fail "REFLEXNAV_DETIC_SOURCES=$SOURCES has no $archive.tar.gz (the pinned commit); put the three archives there, or unset it to clone the upstream repositories"
    done
else
    command -v git >/dev/null || fail "git is needed to fetch the sources (or set REFLEXNAV_DETIC_SOURCES to a folder with the archives)"
fi

# Detic and CenterNet2 first: a repository out of reach fails before anything is installed.
fetch Detic "$DETIC_COMMIT" "$DETIC_GIT"
fetch CenterNet2 "$CENTERNET2_COMMIT" "$CENTERNET2_GIT"
rm -rf "$WORK/Detic/third_party/CenterNet2"
mv "$WORK/CenterNet2" "$WORK/Detic/third_party/CenterNet2"

# Detic's runtime needs first: setuptools<81 is also what builds detectron2.
echo "installing Detic's runtime needs: ${DETIC_RUNTIME[*]}"
"${PIP[@]}" install -q -c constraints.txt "${DETIC_RUNTIME[@]}" || fail "pip could not install ${DETIC_RUNTIME[*]} from the package index"

# detectron2: a wheel built against this torch (cached), installed with its dependencies.
KEY=$("$PY" - <<'EOF'
import os, sys, importlib.metadata as m
import torch
from torch.utils.cpp_extension import CUDA_HOME
cuda = (torch.cuda.is_available() and CUDA_HOME is not None) or os.environ.get("FORCE_CUDA", "0") == "1"
print(f"torch{m.version('torch')}-py{sys.version_info[0]}{sys.version_info[1]}-{'cuda' if cuda else 'cpu'}")
EOF
)
WHEELS="$CACHE_DIR/wheels/detectron2-$DETECTRON2_COMMIT-$KEY"
if ! ls "$WHEELS"/detectron2-*.whl >/dev/null 2>&1; then
    fetch detectron2 "$DETECTRON2_COMMIT" "$DETECTRON2_GIT"
    echo "building detectron2 $DETECTRON2_COMMIT against $KEY (MAX_JOBS=$MAX_JOBS; a few minutes)"
    mkdir -p "$WORK/wheels"
    # torch's extension builder finds ninja on PATH (much faster than plain setuptools): the venv's first.
    PATH="$(cd "$VENV/bin" && pwd):$PATH" "${PIP[@]}" wheel -q --no-build-isolation --no-deps -w "$WORK/wheels" "$WORK/detectron2" ||
        fail "building detectron2 failed (see the compiler output above); it needs a C++ compiler (g++) and torch's headers, which the venv's torch ships"
    mkdir -p "$(dirname "$WHEELS")"
    rm -rf "$WHEELS.tmp.$$" && mkdir "$WHEELS.tmp.$$" && cp "$WORK"/wheels/detectron2-*.whl "$WHEELS.tmp.$$/"
    mv -T "$WHEELS.tmp.$$" "$WHEELS" 2>/dev/null || rm -rf "$WHEELS.tmp.$$"  # another run cached it first
fi
echo "installing detectron2 from $(basename "$WHEELS"/detectron2-*.whl)"
"${PIP[@]}" install -q -c constraints.txt --force-reinstall --no-deps "$WHEELS"/detectron2-*.whl ||
    fail "cannot install the cached detectron2 wheel; remove $WHEELS and run again to rebuild it"
"${PIP[@]}" install -q -c constraints.txt "$WHEELS"/detectron2-*.whl || fail "pip could not install detectron2's dependencies from the package index"

# Detic with CenterNet2 inside it (fetched above), and the .pth that makes both importable.
mkdir -p "$SRC"
rm -rf "$SRC/Detic" "$SRC/detic-path"
mv "$WORK/Detic" "$SRC/Detic"
mkdir -p "$SRC/detic-path"
ln -s ../Detic/detic "$SRC/detic-path/detic"
ln -s ../Detic/third_party/CenterNet2/centernet "$SRC/detic-path/centernet"
echo "$SRC/detic-path" >"$PTH"

"${PIP[@]}" check || fail "pip check found conflicts after installing the Detic backend (above)"
# The real check: everything imports, detectron2's ops load, Detic registers its models.
"$PY" -W ignore -c "import detectron2._C, centernet.config, detic.config, detic.modeling.utils, detic.modeling.text.text_encoder" ||
    fail "the Detic backend was installed but does not import (above)"
stamp_text >"$STAMP"
echo "Detic backend installed in $VENV in $(($(date +%s) - START)) s (Detic: $SRC/Detic)"
