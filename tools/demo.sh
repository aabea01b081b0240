#!/usr/bin/env bash
# Set up (venv with the ROS 2 Jazzy wheels, or the sourced system ROS 2), build with colcon,
# run sim_ranges + estimator for a few seconds and print the error against ground truth
# beside the CRLB 1-sigma every second. Usage: tools/demo.sh [seconds] (default 10).
set -u
seconds="${1:-10}"
root="$(cd "$(dirname "$0")/.." && pwd)"
# shellcheck disable=SC1091
. "$root/tools/env.sh"
[ "$UWB_RELPOSE_ENV_OK" = 1 ] || exit 1
share="$root/install/uwb_relpose/share/uwb_relpose/config"
bin="$root/install/uwb_relpose/lib/uwb_relpose"
pids=()
cleanup() { for p in "${pids[@]}"; do kill -INT "$p" 2>/dev/null; done; wait 2>/dev/null; }
trap cleanup EXIT INT TERM
echo "ROS_DOMAIN_ID=$ROS_DOMAIN_ID ROS_AUTOMATIC_DISCOVERY_RANGE=$ROS_AUTOMATIC_DISCOVERY_RANGE"
"$bin/sim_ranges" --ros-args --params-file "$share/layout.yaml" \
  --params-file "$share/sim_ranges.yaml" --log-level warn & pids+=($!)
"$bin/estimator" --ros-args --params-file "$share/layout.yaml" \
  --params-file "$share/estimator.yaml" --log-level warn & pids+=($!)
"$bin/monitor" --ros-args -p duration:="$seconds.0"
status=$?
cleanup
trap - EXIT
exit $status
