#!/usr/bin/env bash
# Render a run's report.html in headless Chromium to a PNG (what a person sees first).
#   scripts/screenshot_report.sh RUN_DIR [OUT.png] [WIDTHxHEIGHT]
# Needs Debian's chromium (apt-get install chromium); not used by CI.
set -euo pipefail
run=${1:?usage: scripts/screenshot_report.sh RUN_DIR [OUT.png] [WIDTHxHEIGHT]}
out=${2:-$run/report.png}
size=${3:-1280x4000}
html="$run/report.html"
[ -f "$html" ] || { echo "screenshot_report: $html not found (run sbds-bench run first)" >&2; exit 2; }
browser=$(command -v chromium || command -v chromium-browser || true)
[ -n "$browser" ] || { echo "screenshot_report: chromium not installed (apt-get install chromium)" >&2; exit 2; }
profile=$(mktemp -d)
trap 'rm -rf "$profile"' EXIT
# The flags keep Chromium off the network (this machine has none) and out of the user's profile.
"$browser" --headless --no-sandbox --disable-gpu --disable-quic --no-first-run \
  --disable-background-networking --disable-component-update --disable-sync \
  --user-data-dir="$profile" --hide-scrollbars --window-size="${size/x/,}" \
  --screenshot="$(realpath -m "$out")" "file://$(realpath "$html")" >/dev/null 2>&1
[ -s "$out" ] || { echo "screenshot_report: chromium wrote no screenshot" >&2; exit 1; }
echo "screenshot: $out"
