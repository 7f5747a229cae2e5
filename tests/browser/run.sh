#!/usr/bin/env bash
# Browser tests of the operator page (issue 9): headless Chromium (Debian's
# /usr/bin/chromium) driven by playwright-core against a running simulated
# mission (sim + rt-control --operator + processing operator --commands),
# then the token check on a non-loopback bind. Needs the release binaries
# (cargo build --release --workspace --bins) and the test data (a CAD model
# for the finished inspection report). Artifacts (screenshot, logs):
# target/browser-artifacts/.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../.." && pwd)"
bin="${MOBISCAN_BIN:-$root/target/release}"
art="$root/target/browser-artifacts"
data="${MOBISCAN_DATA:-$root/../shared/data}"
part="$data/cad_models/trimesh_featuretype.stl"
chromium="${CHROMIUM:-/usr/bin/chromium}"

if [ ! -f "$part" ]; then
  if [ "${MOBISCAN_REQUIRE_DATA:-}" = 1 ]; then echo "browser tests: $part missing" >&2; exit 1; fi
  echo "SKIP browser tests: $part missing (set MOBISCAN_DATA)"; exit 0
fi
for b in sim rt-control processing make-scan; do
  [ -x "$bin/$b" ] || { echo "browser tests: $bin/$b missing: cargo build --release --workspace --bins" >&2; exit 1; }
done
[ -x "$chromium" ] || { echo "browser tests: $chromium missing (apt-get install chromium)" >&2; exit 1; }

cd "$here"
if [ ! -d node_modules/playwright-core ]; then
  npm install --no-audit --no-fund --loglevel=error
fi
mkdir -p "$art"
rm -f "$art"/*.png
work="$(mktemp -d)"
pids=()
cleanup() {
  for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done
  wait 2>/dev/null || true
  rm -rf "$work"
}
trap cleanup EXIT

free_port() { node -e 'const s=require("net").createServer().listen(0,"127.0.0.1",()=>{console.log(s.address().port);s.close()})'; }
wait_for() { # what seconds command...
  local what="$1" secs="$2"; shift 2
  for _ in $(seq 1 $((secs * 10))); do "$@" 2>/dev/null && return 0; sleep 0.1; done
  echo "browser tests: timed out waiting for $what" >&2; return 1
}
port_open() { (exec 3<>"/dev/tcp/127.0.0.1/$1") 2>/dev/null; }

echo "== a finished inspection report to show"
"$bin/make-scan" --part "$part" --points 150000 --isolated-rate 0 --dust-rate 0 --out "$work/scan.ply"
"$bin/processing" inspect "$work/scan.ply" "$part" --tolerance 12 --units m --report "$work/report" >/dev/null

echo "== simulated mission: sim, rt-control --operator, processing operator --commands"
export MOBISCAN_IPC_PREFIX="browser-$$"
lidar="$(free_port)"
http="$(free_port)"
mkdir -p "$work/sim"
"$bin/sim" run --config "$root/config/robot.yaml" --dir "$work/sim" --lidar-port "$lidar" >"$art/sim.json" 2>"$art/sim.log" &
pids+=($!)
wait_for "the simulator" 60 test -e "$work/sim/sim-ready"
"$bin/processing" operator --commands --report "$work/report" --part "$part" --cloud "$work/scan.ply" \
  --bind "127.0.0.1:$http" --mission "browser test" \
  --station "first goal:2" --station "second goal:2" --station "return:1" >"$art/operator.log" 2>&1 &
pids+=($!)
"$bin/rt-control" run --config "$root/config/robot.yaml" --sim-dir "$work/sim" --lidar-bind "127.0.0.1:$lidar" \
  --no-rt --operator --json --max-seconds 600 \
  --goal 1.0,0,0 --step wait:1 --goal 2.0,0.5,0.5 --step wait:1 --goal 0.5,0,0 \
  >"$art/rt-control.json" 2>"$art/rt-control.log" &
rt=$!
pids+=($rt)
wait_for "the operator page" 60 port_open "$http"

status=0
OPERATOR_URL="http://127.0.0.1:$http/" ARTIFACTS="$art" node operator.test.mjs || status=1
"$bin/rt-control" ctl "$work/sim/rt-ctl.sock" quit || true
wait "$rt" || status=1
"$bin/sim" ctl "$work/sim" quit || true

echo "== bound to 0.0.0.0 (reached over loopback): the token is required"
token="browser-$RANDOM$RANDOM-0123456789abcdef"
printf '%s\n' "$token" >"$work/token"
port="$(free_port)"
"$bin/processing" operator --report "$work/report" --bind "0.0.0.0:$port" --token-file "$work/token" \
  >"$art/operator-token.log" 2>&1 &
pids+=($!)
wait_for "the operator page (token)" 60 port_open "$port"
OPERATOR_URL="http://127.0.0.1:$port/" OPERATOR_TOKEN="$token" node token.test.mjs || status=1

[ -s "$art/operator.png" ] || { echo "browser tests: no screenshot" >&2; status=1; }
echo "screenshot: $art/operator.png"
exit "$status"
