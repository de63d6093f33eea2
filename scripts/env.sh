# Sourced by every ulel script: the venv and the ROS environment this project runs in.
# - creates .venv on first use and (re)installs the package when setup.py changed;
# - DDS discovery never leaves this machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST);
# - a ROS_DOMAIN_ID of this run's own unless the caller gave one.
ULEL_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
if [ -z "${ROS_DOMAIN_ID:-}" ]; then
  # 1..100 (0 is the default domain other tools use), one no other ulel run holds: the same
  # lock files as ulel_session.rosenv.reserve_domain_id, held by this shell (and inherited
  # by its children) until it exits
  _ulel_lockdir="${ULEL_DOMAIN_LOCK_DIR:-/tmp/ulel-ros-domains}"
  mkdir -p "$_ulel_lockdir"
  _start=$(( $$ % 100 ))
  for _i in $(seq 0 99); do
    _id=$(( (_start + _i) % 100 + 1 ))
    exec {ULEL_DOMAIN_FD}>"$_ulel_lockdir/$_id.lock"
    if flock -n "$ULEL_DOMAIN_FD"; then export ROS_DOMAIN_ID=$_id; break; fi
    exec {ULEL_DOMAIN_FD}>&-
  done
  if [ -z "${ROS_DOMAIN_ID:-}" ]; then
    echo "ulel: no free ROS_DOMAIN_ID in 1..100 (locks in $_ulel_lockdir)" >&2; exit 1
  fi
fi
export PYTHONUNBUFFERED=1

ulel_venv() {
  local py="${ULEL_PYTHON:-python3}"
  local venv="$ULEL_ROOT/.venv"
  local stamp="$venv/.ulel-installed"
  if [ ! -x "$venv/bin/python" ]; then
    echo "ulel: creating $venv" >&2
    "$py" -m venv "$venv" || { echo "ulel: could not create $venv with $py" >&2; return 1; }
  fi
  if [ ! -f "$stamp" ] || [ "$ULEL_ROOT/setup.py" -nt "$stamp" ] || [ "$ULEL_ROOT/package.xml" -nt "$stamp" ]; then
    echo "ulel: installing ulel and its pinned dependencies into $venv (first run takes a minute)" >&2
    "$venv/bin/python" -m pip install -q --upgrade pip >/dev/null 2>&1 || true
    "$venv/bin/python" -m pip install -q -e "$ULEL_ROOT[test]" || { echo "ulel: pip install failed" >&2; return 1; }
    touch "$stamp"
  fi
  export PATH="$venv/bin:$PATH"
  ULEL_PY="$venv/bin/python"
}

# gdb, for the transport fault tests (they kill a reader inside Fast DDS's message processing
# from a breakpoint): installed with apt-get where it is missing and we may (root, or sudo
# without a password); otherwise those tests are skipped, saying why
ulel_gdb() {
  command -v gdb >/dev/null 2>&1 && return 0
  local sudo=""
  if [ "$(id -u)" != 0 ]; then
    sudo -n true 2>/dev/null && sudo="sudo -n" || { echo "ulel: gdb missing and not root: the transport fault tests will be skipped" >&2; return 0; }
  fi
  if command -v apt-get >/dev/null 2>&1; then
    echo "ulel: installing gdb (apt-get) for the transport fault tests" >&2
    $sudo env DEBIAN_FRONTEND=noninteractive apt-get install -y -q gdb >/dev/null 2>&1 \
      || { $sudo apt-get update -q >/dev/null 2>&1 \
           && $sudo env DEBIAN_FRONTEND=noninteractive apt-get install -y -q gdb >/dev/null 2>&1; } \
      || echo "ulel: apt-get could not install gdb: the transport fault tests will be skipped" >&2
  else
    echo "ulel: gdb missing and no apt-get: the transport fault tests will be skipped" >&2
  fi
  return 0
}
