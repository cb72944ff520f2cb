#!/usr/bin/env bash
# One-command set-up and run: installs what is missing, then runs the demo or the tests.
#   bash run.sh demo [pgat-slam demo options]   simulate the default world and run it end to end
#   bash run.sh test [pytest options]           the test suite
#   bash run.sh bench [benchmark options]       the benchmarks (slow)
set -euo pipefail
cd "$(dirname "$0")"
PY=${PYTHON:-python3}

install() {
  # open3d needs libusb-1.0 (and OpenMP) from the system on a bare Debian.
  if ! dpkg -s libusb-1.0-0 >/dev/null 2>&1 || ! dpkg -s libgomp1 >/dev/null 2>&1; then
    if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi
    $SUDO apt-get update -qq && $SUDO apt-get install -y -qq libusb-1.0-0 libgomp1 >/dev/null
  fi
  # CI and this machine pin the CPU build of torch (constraints-ci.txt); the package itself asks for a range.
  "$PY" -m pip install -q --disable-pip-version-check -c constraints-ci.txt -e ".[test]"
  # The rerun CLI asks about analytics once and can hang on a fresh machine.
  timeout 60 "$PY" -m rerun analytics disable >/dev/null 2>&1 || true
}

cmd=${1:-demo}; shift || true
case "$cmd" in
  demo)  install; exec "$PY" -m pipelines.cli demo "$@" ;;
  test)  install; exec "$PY" -m pytest -q "$@" ;;
  bench) install; exec "$PY" -m benchmarks.run "$@" ;;
  *) echo "usage: bash run.sh demo|test|bench [options]" >&2; exit 2 ;;
esac
