# Source this file (bash) to use the project: `source env.sh`.
# Activates the virtual environment with the ROS 2 Jazzy wheels, sources the colcon workspace
# puts sls-uq on PATH and, when no real ros2 command is on PATH, adds the small ros2 front end in tools/bin.
_sls_root="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
# shellcheck disable=SC1091
source "$_sls_root/.venv/bin/activate"
# colcon's setup scripts read unset variables; relax nounset while sourcing them.
_sls_nounset=$([[ $- == *u* ]] && echo 1 || true); set +u
# shellcheck disable=SC1091
source "$_sls_root/ros2_ws/install/setup.bash"
[ -n "$_sls_nounset" ] && set -u
# The wheels' rclpy is found through the venv prefix; ament_index needs it on AMENT_PREFIX_PATH.
case ":${AMENT_PREFIX_PATH:-}:" in *":$VIRTUAL_ENV:"*) ;; *) export AMENT_PREFIX_PATH="${AMENT_PREFIX_PATH:+$AMENT_PREFIX_PATH:}$VIRTUAL_ENV" ;; esac
case ":$PATH:" in *":$_sls_root/tools/bin:"*) ;; *) export PATH="$_sls_root/tools/bin:$PATH" ;; esac
if ! command -v ros2 >/dev/null 2>&1; then
  export PATH="$PATH:$_sls_root/tools/ros2cli"
fi
export SLS_UQ_ROOT="$_sls_root"
unset _sls_root _sls_nounset
