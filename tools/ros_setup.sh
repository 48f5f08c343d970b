#!/usr/bin/env bash
# ros_setup.sh VENV_DIR
#
# Installs ROS 2 Kilted from the PyPI wheels (ros-kilted-*) into an existing
# Python virtual environment, builds the interface package
# knee_contact_interfaces/ with CMake using that venv as prefix, installs it
# there, builds the messages of tf2_msgs (tools/tf2_msgs: no wheel has them) the same
# way, and checks that rclpy and the service type work.
#
# Idempotent: the pip step is skipped when its stamp matches the package list,
# the CMake build when the stamp matches the hash of the interface sources.
# The wheels exist for CPython 3.10-3.13 on x86_64 Linux only; elsewhere use a
# ROS 2 install (colcon build --paths . knee_contact_interfaces).
#
# Environment knobs:
#   ROS_SETUP_VERIFY=0   skip the rclpy round-trip checks (import check stays)
#   ROS_SETUP_FORCE=1    redo the pip and build steps even if stamps match
#
# After this, "$VENV/bin/python" imports rclpy and knee_contact_interfaces with
# no environment set up: ros-wheels-bootstrapper (a .pth hook) re-executes the
# interpreter once with LD_LIBRARY_PATH=$VENV/lib:... and
# _ROS_WHEELS_BOOTSTRAP_COMPLETE=1; child processes inherit both.
set -euo pipefail

log() { printf '[ros_setup] %s\n' "$*" >&2; }
die() { printf '[ros_setup] ERROR: %s\n' "$*" >&2; exit 1; }

[ $# -eq 1 ] || die "usage: $0 VENV_DIR"
[ -x "$1/bin/python" ] || die "$1 is not a virtual environment (no bin/python); create it first with: python3 -m venv $1"

VENV="$(cd "$1" && pwd)"
PY="$VENV/bin/python"
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
SRC="$ROOT/knee_contact_interfaces"
FIX="$ROOT/tools/cmake/drop_missing_includes.cmake"
STATE="$VENV/.ros_setup"
T0=$(date +%s%N)

# A sourced ROS 2 install or another bootstrapped venv must not leak in.
unset AMENT_PREFIX_PATH CMAKE_PREFIX_PATH COLCON_PREFIX_PATH PYTHONPATH \
      LD_LIBRARY_PATH _ROS_WHEELS_BOOTSTRAP_COMPLETE PYTHONHOME || true

# ---------------------------------------------------------------- platform
PYVER="$("$PY" -c 'import sys; print("%d.%d" % sys.version_info[:2])')"
ARCH="$(uname -m)"
if [ "$(uname -s)" != Linux ] || [ "$ARCH" != x86_64 ]; then
  die "ros-kilted wheels exist for x86_64 Linux only (this is $(uname -s)/$ARCH); use a ROS 2 Kilted install instead"
fi
case "$PYVER" in
  3.10|3.11|3.12|3.13) ;;
  *) die "ros-kilted wheels exist for CPython 3.10-3.13, the venv has $PYVER" ;;
esac
mkdir -p "$STATE"

# ---------------------------------------------------------------- pip step
# Top-level pins; the ros-kilted-* wheels pin their ros-* dependencies.
# Runtime:
PKGS_RUNTIME=(
  ros-kilted-rclpy==9.1.2
  ros-kilted-rmw-fastrtps-cpp==9.3.3
  ros-kilted-std-msgs==5.5.1
  ros-kilted-sensor-msgs==5.5.1
  ros-kilted-geometry-msgs==5.5.1
  ros-kilted-rosgraph-msgs==2.3.0
  ros-kilted-visualization-msgs==5.5.1
  ros-wheels-bootstrapper==0.1.2
)
# Build time of knee_contact_interfaces (the wheels' metadata is incomplete,
# hence the explicit extras); empy, lark-parser and numpy come as dependencies.
PKGS_BUILD=(
  ros-kilted-ament-cmake==2.7.3
  ros-kilted-ament-cmake-include-directories==2.7.3
  ros-kilted-ament-cmake-ros-core==0.14.5
  ros-kilted-ament-package==0.17.2
  ros-kilted-rosidl-default-generators==1.7.1
  ros-kilted-rosidl-core-generators==0.3.1
  catkin_pkg
)
PIP_STAMP="$STATE/pip.stamp"
PIP_WANT="$(printf '%s\n' "python=$PYVER" "${PKGS_RUNTIME[@]}" "${PKGS_BUILD[@]}")"

if [ "${ROS_SETUP_FORCE:-0}" != 1 ] && [ -f "$PIP_STAMP" ] \
   && [ "$(cat "$PIP_STAMP")" = "$PIP_WANT" ] \
   && [ -d "$VENV/lib/python$PYVER/site-packages/rclpy" ]; then
  log "pip: up to date (stamp $PIP_STAMP)"
else
  log "pip: installing ROS 2 Kilted wheels into $VENV"
  rm -f "$PIP_STAMP"
  # (the filter drops this machine's noise about absent file:// indexes)
  "$PY" -m pip install --quiet --disable-pip-version-check \
    "${PKGS_RUNTIME[@]}" "${PKGS_BUILD[@]}" 2>&1 \
    | { grep -v -e "is ignored: it is neither a file nor a directory" || true; } >&2
  printf '%s\n' "$PIP_WANT" > "$PIP_STAMP"
fi

# ---------------------------------------------------------------- build tools
# gcc, g++, make, cmake >= 3.21 and Python.h; apt-get installs what is missing
# (only when root on Debian/Ubuntu). Only checked when a build is needed.
ensure_build_tools() {
  need_apt=()
  for tool in cmake make gcc g++; do
    command -v "$tool" >/dev/null 2>&1 || need_apt+=("$tool")
  done
  py_headers_ok() {
    "$PY" -c 'import os, sys, sysconfig; sys.exit(not os.path.isfile(os.path.join(sysconfig.get_paths()["include"], "Python.h")))'
  }
  py_headers_ok || need_apt+=("python$PYVER-dev")
  if [ ${#need_apt[@]} -gt 0 ]; then
    debs=("${need_apt[@]}")   # the tool names are also the Debian package names
    [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1 \
      || die "missing: ${need_apt[*]}; install them (Debian: apt-get install ${debs[*]})"
    log "apt-get: installing ${debs[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq --no-install-recommends "${debs[@]}" >/dev/null
    py_headers_ok || die "Python.h for $PY still not found (a non-Debian Python needs its own headers)"
  fi
  CMAKE_VER="$(cmake --version | awk 'NR==1{print $3}')"
  printf '3.21\n%s\n' "$CMAKE_VER" | sort -V -C \
    || die "CMake >= 3.21 is needed, found $CMAKE_VER"
}

# ---------------------------------------------------------------- build step
# build_interfaces NAME SRC: the ament_cmake interface package in SRC into the venv, skipped
# when its stamp (sources, the CMake fix, the pip step, the prefix) is unchanged.
build_interfaces() {
  local name="$1" src="$2"
  local build="$STATE/build/$name" stamp="$STATE/$name.stamp" want
  want="$({ (cd "$src" && find . -type f ! -name '*~' -print0 | LC_ALL=C sort -z | xargs -0 sha256sum)
            sha256sum "$FIX" | awk '{print $1}'
            cat "$PIP_STAMP"
            echo "prefix=$VENV"
          } | sha256sum | awk '{print $1}')"
  if [ "${ROS_SETUP_FORCE:-0}" != 1 ] && [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] \
     && [ -d "$VENV/lib/python$PYVER/site-packages/$name" ]; then
    log "build: $name up to date (stamp $stamp)"
    return
  fi
  log "build: $name -> $VENV"
  ensure_build_tools
  rm -f "$stamp"
  rm -rf "$build"
  mkdir -p "$build"
  if ! {
    cmake -S "$src" -B "$build" \
      -DCMAKE_BUILD_TYPE=Release \
      -DCMAKE_PREFIX_PATH="$VENV" \
      -DCMAKE_INSTALL_PREFIX="$VENV" \
      -DPython3_EXECUTABLE="$PY" \
      -DBUILD_TESTING=OFF \
      -DCMAKE_PROJECT_INCLUDE="$FIX" \
    && cmake --build "$build" -j "$(nproc)" \
    && cmake --install "$build"
  } > "$build/ros_setup.log" 2>&1; then
    tail -n 40 "$build/ros_setup.log" >&2
    die "building $name failed; full log: $build/ros_setup.log"
  fi
  echo "$want" > "$stamp"
}

build_interfaces knee_contact_interfaces "$SRC"
# No PyPI wheel has tf2_msgs; replay publishes a bag's /tf with the messages of upstream
# tf2_msgs built from tools/tf2_msgs (the same definitions, so the same type hashes).
build_interfaces tf2_msgs "$ROOT/tools/tf2_msgs"

# ---------------------------------------------------------------- verify
LOGDIR="$(mktemp -d "${TMPDIR:-/tmp}/ros_setup_log.XXXXXX")"
trap 'rm -rf "$LOGDIR"' EXIT
export ROS_LOG_DIR="$LOGDIR"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_DOMAIN_ID="${ROS_SETUP_DOMAIN_ID:-$(( 10 + $$ % 90 ))}"
export ROS_SETUP_VERIFY="${ROS_SETUP_VERIFY:-1}"

"$PY" - <<'PYEOF'
import os, subprocess, sys, time

import rclpy
from rclpy.node import Node
from knee_contact_interfaces.srv import ComputeLoads
from sensor_msgs.msg import JointState          # noqa: F401  (runtime deps)
from geometry_msgs.msg import WrenchStamped     # noqa: F401
from rosgraph_msgs.msg import Clock             # noqa: F401
from tf2_msgs.msg import TFMessage              # noqa: F401  (replay of /tf, /knee/markers)
from visualization_msgs.msg import MarkerArray  # noqa: F401

print("[ros_setup] import: rclpy, knee_contact_interfaces.srv.ComputeLoads OK",
      file=sys.stderr)

# ament_index (used by ros2cli and get_package_share_directory) needs
# AMENT_PREFIX_PATH to contain the venv; rclpy itself does not.
os.environ["AMENT_PREFIX_PATH"] = sys.prefix
from ament_index_python.packages import get_package_share_directory
share = get_package_share_directory("knee_contact_interfaces")
assert os.path.isfile(os.path.join(share, "srv", "ComputeLoads.srv")), share
del os.environ["AMENT_PREFIX_PATH"]
if os.environ["ROS_SETUP_VERIFY"] == "0":
    sys.exit(0)

SERVICE = "/ros_setup_check_%d" % os.getpid()

SERVER = r'''
import os, sys, rclpy
from rclpy.node import Node
from knee_contact_interfaces.srv import ComputeLoads

def handle(req, resp):
    n = len(req.x_t)
    resp.success = True
    resp.fx = [2.0 * x for x in req.x_t]
    resp.fy = [2.0 * y for y in req.y_t]
    resp.mz = [2.0 * z for z in req.z_r]
    resp.dfx_dx = resp.dfy_dy = [2.0] * n
    resp.dfx_dy = resp.dfy_dx = [0.0] * n
    resp.in_domain = [True] * n
    resp.message = "pid %d" % os.getpid()
    return resp

def make_server(name, service):
    node = Node(name)
    node.create_service(ComputeLoads, service, handle)
    return node

if __name__ == "__main__":
    rclpy.init()
    node = make_server("ros_setup_server", sys.argv[1])
    print("ready", flush=True)
    try:
        rclpy.spin(node)
    except Exception:
        pass
'''
ns = {"__name__": "ros_setup_server"}
exec(compile(SERVER, "<server>", "exec"), ns)


def call(client_node, executor, service, n=3, repeat=10, timeout=10.0):
    """Discover `service`, call it 1 + `repeat` times, check the answers.

    Returns (discovery s, first call s, median of the repeats s, message).
    The first call can take ~0.15 s across processes: wait_for_service()
    returns once the request path is matched, the reply path may lag.
    """
    cli = client_node.create_client(ComputeLoads, service)
    t = time.monotonic()
    if not cli.wait_for_service(timeout_sec=timeout):
        raise SystemExit("[ros_setup] FAIL: service %s not discovered in %.0f s"
                         % (service, timeout))
    t_disc = time.monotonic() - t
    req = ComputeLoads.Request(x_t=[0.001 * i for i in range(n)],
                               y_t=[0.002 * i for i in range(n)],
                               z_r=[0.01 * i for i in range(n)])
    times = []
    for _ in range(1 + repeat):
        t = time.monotonic()
        fut = cli.call_async(req)
        executor.spin_until_future_complete(fut, timeout_sec=timeout)
        times.append(time.monotonic() - t)
        resp = fut.result()
        if resp is None:
            raise SystemExit("[ros_setup] FAIL: no response from %s in %.0f s"
                             % (service, timeout))
        assert resp.success and len(resp.fx) == n, resp
        assert list(resp.in_domain) == [True] * n, resp
        assert abs(resp.fx[-1] - 2 * req.x_t[-1]) < 1e-12, resp
    client_node.destroy_client(cli)
    rest = sorted(times[1:])
    return t_disc, times[0], rest[len(rest) // 2], resp.message


rclpy.init()
from rclpy.executors import SingleThreadedExecutor

# 1) server and client in one process
ex = SingleThreadedExecutor()
server = ns["make_server"]("ros_setup_server", SERVICE)
client = Node("ros_setup_client")
ex.add_node(server)
ex.add_node(client)
d, c0, c, _ = call(client, ex, SERVICE)
print("[ros_setup] round trip, one process: OK (discovery %.2f s, first call"
      " %.1f ms, median %.2f ms)" % (d, 1e3 * c0, 1e3 * c), file=sys.stderr)
ex.remove_node(server)
server.destroy_node()

# 2) server in a child process started by this interpreter
proc = subprocess.Popen([sys.executable, "-c", SERVER, SERVICE + "_child"],
                        stdout=subprocess.PIPE, text=True)
try:
    line = proc.stdout.readline().strip()
    if line != "ready":
        raise SystemExit("[ros_setup] FAIL: server process did not start (%r)" % line)
    d, c0, c, msg = call(client, ex, SERVICE + "_child", timeout=15.0)
    assert msg == "pid %d" % proc.pid, msg
    print("[ros_setup] round trip, two processes: OK (discovery %.2f s, first"
          " call %.1f ms, median %.2f ms)" % (d, 1e3 * c0, 1e3 * c),
          file=sys.stderr)
finally:
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
client.destroy_node()
rclpy.try_shutdown()
PYEOF

log "done in $(( ($(date +%s%N) - T0) / 1000000 )) ms; run $PY directly, no sourcing needed"
