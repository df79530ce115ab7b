#!/usr/bin/env bash
# The whole test suite, as on a fresh machine: install the project, then run
#   1. the host tier (unit tests + multi-process HIL over the loopback bridge, and the live
#      monitor's page in headless Chromium: installs chromium and chromium-driver with apt
#      where it runs as root; elsewhere that test says it was skipped and why);
#   2. the socketcan tier inside Debian's user-mode-linux kernel on a real vcan0
#      (installs user-mode-linux, kmod and can-utils with apt where it runs as root;
#      elsewhere that tier says it was skipped and why).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}

echo "== installing the project and its test dependencies"
"$PY" -m pip install --quiet --disable-pip-version-check -e '.[test]'

need=""
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
  for pkg in chromium chromium-driver user-mode-linux kmod can-utils; do
    dpkg -s "$pkg" >/dev/null 2>&1 || need="$need $pkg"
  done
  if [ -n "$need" ]; then
    echo "== installing Debian packages for the monitor page test and the socketcan tier:$need"
    { apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $need >/dev/null; } \
      || echo "== apt-get failed: the tests that need$need will say they were skipped and why"
  fi
fi

# Both tiers print each failure as it happens (--instafail: a tier cut off by its time
# limit still shows why it failed) and end a hung test after a bound far above any test's
# run time (--timeout: a hang guard, not a timing assertion; the tier goes on).
echo "== host tier (bridge bus)"
set +e
"$PY" -m pytest -q -m "not socketcan" --instafail --timeout=900 "$@"
host=$?
set -e
[ $host -eq 5 ] && host=0   # no tests collected is not a failure of this tier

uml=0
if command -v linux.uml >/dev/null 2>&1 && [ -x scripts/uml-vcan.sh ]; then
  echo "== socketcan tier (real vcan0 inside user-mode-linux)"
  set +e
  scripts/uml-vcan.sh "$PY" -m pytest -q -m socketcan -p no:cacheprovider --instafail --timeout=600 --durations=8
  uml=$?
  set -e
  [ $uml -eq 5 ] && { echo "socketcan tier: no tests collected"; uml=1; }
else
  echo "== socketcan tier skipped: user-mode-linux is not installed (needs root and apt-get) or scripts/uml-vcan.sh is missing"
fi
echo "== host tier exit $host, socketcan tier exit $uml"
[ $host -eq 0 ] && [ $uml -eq 0 ]
