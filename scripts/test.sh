#!/usr/bin/env bash
# Installs everything the test suite needs on a fresh Debian machine, then runs it.
# Usage: bash scripts/test.sh [extra pytest args]   (CI=true: any skip fails the run; .ci/run sets it;
#        EVLA_TEST_SKIP_INSTALL=1: skip the apt / pip steps on a machine set up already)
set -euo pipefail
cd "$(dirname "$0")/.."

if [ "${EVLA_TEST_SKIP_INSTALL:-0}" != 1 ]; then  # =1: the packages below are installed already
  # AVR toolchain + simavr for the firmware tests (Debian packages; no arduino-cli needed).
  APT_PKGS="gcc-avr avr-libc binutils-avr simavr libsimavr-dev libsimavrparts1 arduino-core-avr arduino-builder libosmesa6"
  missing=""
  for p in $APT_PKGS; do dpkg -s "$p" >/dev/null 2>&1 || missing="$missing $p"; done
  if [ -n "$missing" ]; then
    if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq $missing >/dev/null
  fi

  # Python packages (the libero extra lets CI run one LIBERO task through our runner). torch 2.14.1 + torchvision 0.29.1 are the pair whose torchvision imports
  # (timm needs torchvision for the parity tests); PyPI's torchvision fails beside a CPU torch.
  python -m pip install -q -e '.[test,libero]'
fi

export TF_CPP_MIN_LOG_LEVEL=2
export EVLA_REQUIRE_FIRMWARE_TOOLS=1  # a missing AVR toolchain fails the firmware tests instead of skipping
# Under CI=true (.ci/run sets it) tests/conftest.py turns every skip into a failure (tests/require.py);
# the junit report lets this script check that once more, independently of those hooks.
report_dir="$(mktemp -d)"
trap 'rm -rf "$report_dir"' EXIT
set +e
# --continue-on-collection-errors: a module that fails to import (or skips at import under CI) fails
# the run without hiding every other module's results
python -m pytest -m "not slow and not gpu" -q -rs -p no:cacheprovider --durations=30 \
  --continue-on-collection-errors --junitxml="$report_dir/junit.xml" "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then  # pytest's "no tests collected": a selection that runs nothing is an error here
  echo "scripts/test.sh: pytest collected no tests (exit 5) for: ${*:-the whole suite}" >&2
  exit 1
fi
[ "$rc" -eq 0 ] || exit "$rc"
case "${CI:-}" in
  1|true|TRUE|True|yes) python -m tests.require "$report_dir/junit.xml" ;;
esac
