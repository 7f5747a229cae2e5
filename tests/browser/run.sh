#!/usr/bin/env bash
# Browser tests of the operator page (issue 9): headless Chromium (Debian's
# /usr/bin/chromium) driven by playwright-core against a running simulated
# mission (sim + rt-control --operator + processing serve --operator, the
# page fed live by the pipeline),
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
  [ -f "$work/mission/sim.pid" ] && pids+=("$(cat "$work/mission/sim.pid")")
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

# The mission runs in simulated time (sim and rt-control in lockstep, paced
# to the wall clock so the page sees it live), on the robot's own
# configuration: Chromium's load beside it on 2 cores slows the simulated
# clock down instead of starving the 40 ms serial and 200 ms heartbeat
# watchdogs, which faulted free-running missions here.
robot="$root/config/robot.yaml"

# The design surface of the mission: a plate the scanner sweeps as the base
# drives (the simulator scans it; serve measures coverage on it), placed
# from the configuration's kinematics at the arm's start joints.
# The base starts off the origin and turned, so that a LiDAR scan drawn in
# the base frame instead of the world misses the walls the page checks.
arm_start="0,-0.3,0.5,0,0.6,0"
base_start="0.3,-0.2,0.35"
node "$here/plate.mjs" "$robot" "$work/plate.stl" "$arm_start" "$base_start"

echo "== a finished inspection report to show"
"$bin/make-scan" --part "$part" --points 150000 --isolated-rate 0 --dust-rate 0 --out "$work/scan.ply"
"$bin/processing" inspect "$work/scan.ply" "$part" --tolerance 12 --units m --report "$work/report" >/dev/null

echo "== simulated mission (lockstep): sim --sensors, rt-control --operator --sensors, processing serve --operator"
dir="$work/mission"
mkdir -p "$dir/sim"
export MOBISCAN_IPC_PREFIX="browser-$$"
lidar="$(free_port)"
tracker="$(free_port)"
scanner="$(free_port)"
http="$(free_port)"
status=0
# The page is served by the live pipeline (processing serve --operator):
# counters, cloud and pose come from the running mission. The scanner runs
# at a sixth of its rate (50 Hz x 1000 points): the page needs frames
# flowing, not the full stream.
"$bin/processing" serve --config "$robot" --out "$dir/out" --report "$work/report" \
  --operator "127.0.0.1:$http" --part "$work/plate.stl" --mission-name "browser test" \
  --station "first goal:2" --station "second goal:2" --station "return:1" --max-seconds 900 \
  >"$art/serve.json" 2>"$art/serve.log" &
op=$!
pids+=($op)
wait_for "the operator page" 60 port_open "$http"
# The mission starts once the browser has the page open, so that the page
# sees it from its first step.
(
  wait_for "the browser" 300 test -e "$dir/browser-ready"
  "$bin/sim" run --config "$robot" --dir "$dir/sim" --lidar-port "$lidar" --lockstep \
    --sensors --tracker-addr "127.0.0.1:$tracker" --scanner-addr "127.0.0.1:$scanner" \
    --scanner-hz 50 --points 1000 --start "$base_start" --arm-start "$arm_start" \
    --part "$work/plate.stl" --part-pose 0,0,0,0,0,0 \
    >"$art/sim.json" 2>"$art/sim.log" &
  echo $! >"$dir/sim.pid"
  wait_for "the simulator" 60 test -e "$dir/sim/sim-ready"
  exec "$bin/rt-control" run --config "$robot" --sim-dir "$dir/sim" --lidar-bind "127.0.0.1:$lidar" \
    --lockstep --lockstep-paced --operator --json --max-seconds 600 --initial-pose "$base_start" \
    --sensors --tracker-bind "127.0.0.1:$tracker" --scanner-bind "127.0.0.1:$scanner" \
    --goal 1.0,0,0 --step wait:1 --goal 2.0,0.5,0.5 --step wait:1 --goal 0.5,0,0 \
    >"$art/rt-control.json" 2>"$art/rt-control.log"
) &
rt=$!
pids+=($rt)
OPERATOR_URL="http://127.0.0.1:$http/" ARTIFACTS="$art" READY_FILE="$dir/browser-ready" node operator.test.mjs || status=1
"$bin/rt-control" ctl "$dir/sim/rt-ctl.sock" quit 2>/dev/null || true
wait "$rt" || true
"$bin/sim" ctl "$dir/sim" quit 2>/dev/null || true
[ -f "$dir/sim.pid" ] && pids+=("$(cat "$dir/sim.pid")")
kill "$op" 2>/dev/null || true
# What the mission itself did, whatever the page saw: a latched fault fails
# the run as surely as a failed page check.
faults="$(node -e 'const j=JSON.parse(require("fs").readFileSync(process.argv[1]));console.log(j.fault_history.map(f=>`${f.fault} (cycle ${f.cycle}, detail ${f.detail})`).join(", "))' "$art/rt-control.json" 2>/dev/null || echo "no rt-control summary (see $art/rt-control.log)")"
if [ -n "$faults" ]; then
  echo "browser tests: the simulated mission faulted: $faults" >&2
  tail -5 "$art/rt-control.log" >&2 || true
  status=1
fi
[ "$status" = 0 ] || echo "browser tests: FAILED (page checks above, artifacts in $art)" >&2

echo "== bound to 0.0.0.0 (reached over loopback): the token is required"
token="browser-$RANDOM$RANDOM-0123456789abcdef"
printf '%s\n' "$token" >"$work/token"
port="$(free_port)"
MOBISCAN_IPC_PREFIX="browser-$$-token" "$bin/processing" serve --config "$root/config/robot.yaml" --out "$work/out-token" \
  --report "$work/report" --operator "0.0.0.0:$port" --operator-token-file "$work/token" --max-seconds 600 \
  >"$art/operator-token.log" 2>&1 &
pids+=($!)
wait_for "the operator page (token)" 60 port_open "$port"
OPERATOR_URL="http://127.0.0.1:$port/" OPERATOR_TOKEN="$token" node token.test.mjs || status=1

[ -s "$art/operator.png" ] || { echo "browser tests: no screenshot" >&2; status=1; }
echo "screenshot: $art/operator.png"
exit "$status"
