#!/usr/bin/env bash
# One entry point for a fresh machine: creates or reuses .venv, installs what is
# needed (ROS 2 Jazzy rclpy + Fast DDS from the package index, CPU torch, ...),
# then runs the main job or the test suite.
#
#   bash run.sh demo [ARGS]   # corr-transfer demo: the main job
#   bash run.sh test [ARGS]   # lint + the whole pytest suite (what CI runs)
#   bash run.sh shell         # a shell inside the set-up environment
set -euo pipefail
cd "$(dirname "$0")"
ROOT=$PWD
VENV=$ROOT/.venv

setup() {
    if [ ! -x "$VENV/bin/python" ]; then
        echo "[run.sh] creating $VENV" >&2
        python3 -m venv "$VENV"
    fi
    # Reinstall only when what we install from changed.
    local stamp
    stamp="$VENV/.installed-$(cat requirements.txt setup.py setup.cfg package.xml | sha256sum | cut -c1-16)"
    if [ ! -f "$stamp" ]; then
        echo "[run.sh] installing dependencies into $VENV (first run: a few minutes)" >&2
        "$VENV/bin/python" -m pip install --quiet --upgrade pip 2>&1 | grep -v "is ignored" >&2 || true
        "$VENV/bin/python" -m pip install --quiet -r requirements.txt 2>&1 | grep -v "is ignored" >&2 || true
        "$VENV/bin/python" -m pip install --quiet --no-deps --no-build-isolation -e . 2>&1 | grep -v "is ignored" >&2 || true
        "$VENV/bin/python" -c "import rclpy, torch, pybullet, rosbags, corr_transfer" \
            || { echo "[run.sh] installation failed" >&2; exit 1; }
        rm -f "$VENV"/.installed-*
        touch "$stamp"
    fi
    export PATH="$VENV/bin:$PATH"
    export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}"
    export MPLBACKEND=Agg
}

cmd=${1:-}
shift || true
case "$cmd" in
    demo)
        setup
        exec corr-transfer demo "$@"
        ;;
    test)
        setup
        ruff check corr_transfer test benchmarks
        exec python -m pytest "$@"
        ;;
    shell)
        setup
        exec "${SHELL:-bash}"
        ;;
    *)
        echo "usage: bash run.sh demo|test|shell [ARGS]" >&2
        exit 2
        ;;
esac
