#!/usr/bin/env bash
# Checks the unit files with `systemd-analyze verify`, pointing ExecStart at
# the release binaries of this checkout (the installed paths do not exist on
# a build machine). Usage: config/systemd/verify.sh [TARGET_DIR]
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
bin="$(cd "${1:-$here/../../target/release}" && pwd)"
if ! command -v systemd-analyze >/dev/null; then
  # Under CI (MOBISCAN_REQUIRE_DATA=1) nothing may skip.
  if [ "${MOBISCAN_REQUIRE_DATA:-}" = 1 ]; then
    echo "systemd-analyze not installed (apt-get install systemd) and MOBISCAN_REQUIRE_DATA=1 demands it" >&2
    exit 1
  fi
  echo "SKIP: systemd-analyze not installed (apt-get install systemd)"; exit 0
fi
for b in rt-control processing; do
  test -x "$bin/$b" || { echo "$bin/$b missing: build with cargo build --release --workspace --bins"; exit 1; }
done
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
for unit in "$here"/*.service; do
  sed "s|/opt/mobiscan/bin/|$bin/|g" "$unit" > "$work/$(basename "$unit")"
done
systemd-analyze verify "$work"/*.service
echo "systemd units: verified ($(ls "$here"/*.service | wc -l) units)"
