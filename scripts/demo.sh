#!/usr/bin/env bash
# The main job: the paper's scenario as recorded multi-process lockstep sessions of the node
# graph (classic; adaptive from the good and the bad start; Shtessel), then the report.
#   scripts/demo.sh [OUT_DIR] [--duration S] [--seed N]
# (a thin wrapper: creates/reuses .venv, then ulel_session/demo.py runs the four sessions
# through the one launcher, ulel_session/launch.py)
set -uo pipefail
case " $* " in *" -h "*|*" --help "*) sed -n '2,4p' "$0"; exit 0;; esac
source "$(dirname "$0")/env.sh"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
ulel_venv || exit 1
cd "$ULEL_ROOT"
exec "$ULEL_PY" -m ulel_session.demo "$@"
