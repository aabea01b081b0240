#!/usr/bin/env bash
# Set up (venv with the ROS 2 Jazzy wheels, or the sourced system ROS 2), build with colcon,
# run sim_ranges + estimator for a few seconds and print the error against ground truth
# beside the CRLB 1-sigma every second.
# Usage: tools/demo.sh [--robots N] [--consistency] [--odometry] [seconds] (default 10 s;
# N = 1, or 3 for the three-robot layout of config/multi_robot.yaml: one estimator node, one
# error line per robot). --consistency adds config/sim_ranges_consistency.yaml (burst ranging
# at 6 m, where the CRLB is the estimator's covariance, so the mean NEES can be checked
# against its band). --odometry adds config/sim_ranges_odometry.yaml: both robots' odometry,
# the host driving a circle, so the estimator runs its default window over time.
set -u
robots=1
sim_extra=()
while [ $# -gt 0 ]; do
  case "$1" in
    --robots) robots="${2:-}"; shift 2 ;;
    --consistency) sim_extra+=(--params-file "@sim_ranges_consistency.yaml"); shift ;;
    --odometry) sim_extra+=(--params-file "@sim_ranges_odometry.yaml"); shift ;;
    *) break ;;
  esac
done
seconds="${1:-10}"
case "$robots" in
  1) layout=layout.yaml ;;
  3) layout=multi_robot.yaml ;;
  *) echo "error: --robots must be 1 or 3 (the layouts in config/), got '$robots'" >&2
     exit 2 ;;
esac
root="$(cd "$(dirname "$0")/.." && pwd)"
# shellcheck disable=SC1091
. "$root/tools/env.sh"
[ "$UWB_RELPOSE_ENV_OK" = 1 ] || exit 1
share="$root/install/uwb_relpose/share/uwb_relpose/config"
bin="$root/install/uwb_relpose/lib/uwb_relpose"
for i in "${!sim_extra[@]}"; do sim_extra[$i]="${sim_extra[$i]/#@/$share/}"; done
pids=()
cleanup() { for p in "${pids[@]}"; do kill -INT "$p" 2>/dev/null; done; wait 2>/dev/null; }
trap cleanup EXIT INT TERM
echo "ROS_DOMAIN_ID=$ROS_DOMAIN_ID ROS_AUTOMATIC_DISCOVERY_RANGE=$ROS_AUTOMATIC_DISCOVERY_RANGE"
"$bin/sim_ranges" --ros-args --params-file "$share/$layout" \
  --params-file "$share/sim_ranges.yaml" "${sim_extra[@]}" --log-level warn & pids+=($!)
"$bin/estimator" --ros-args --params-file "$share/$layout" \
  --params-file "$share/estimator.yaml" --params-file "$share/sim_estimator.yaml" \
  --log-level warn & pids+=($!)
"$bin/monitor" --ros-args --params-file "$share/$layout" -p duration:="$seconds.0"
status=$?
cleanup
trap - EXIT
exit $status
