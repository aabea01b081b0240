#!/usr/bin/env bash
# Set up and build as tools/demo.sh does, then run the whole test suite (pytest).
# Extra arguments go to pytest, e.g. tools/test.sh -k solver -x
set -u
root="$(cd "$(dirname "$0")/.." && pwd)"
# shellcheck disable=SC1091
. "$root/tools/env.sh"
[ "$UWB_RELPOSE_ENV_OK" = 1 ] || exit 1
if [ $# -eq 0 ]; then set -- test; fi
cd "$root" && python -m pytest -q -p no:cacheprovider "$@"
