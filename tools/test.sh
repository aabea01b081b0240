#!/usr/bin/env bash
# Set up and build as tools/demo.sh does, then run the whole test suite (pytest).
# Extra arguments go to pytest, e.g. tools/test.sh -k solver -x
set -u
root="$(cd "$(dirname "$0")/.." && pwd)"
# shellcheck disable=SC1091
. "$root/tools/env.sh"
[ "$UWB_RELPOSE_ENV_OK" = 1 ] || exit 1
if [ $# -eq 0 ]; then set -- test; fi
# The suite tests the install just built (as `colcon test` would), not the source folder:
# PYTHONSAFEPATH keeps the current directory off the import path of pytest and of every
# program a test starts, so `import uwb_relpose` finds the install, whose kernels env.sh has
# compiled (the source folder's would compile again, test by test, on a fresh clone).
export PYTHONSAFEPATH=1
cd "$root" && python -m pytest -q -p no:cacheprovider "$@"
