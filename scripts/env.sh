# Sourced by every ulel script: the venv and the ROS environment this project runs in.
# - creates .venv on first use and (re)installs the package when setup.py changed;
# - DDS discovery never leaves this machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST);
# - a ROS_DOMAIN_ID of this run's own unless the caller gave one.
ULEL_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
if [ -z "${ROS_DOMAIN_ID:-}" ]; then
  # 1..101 (0 is the default domain other tools use); spread by PID so parallel runs differ
  export ROS_DOMAIN_ID=$(( ($$ % 101) + 1 ))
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
