#!/usr/bin/env bash
# The main job on a machine with no hardware: simulated SOUs → sou-bridge → a live view.
#
#   deploy/demo.sh [--seconds N] [--sous N] [--faults LIST] [--out DIR]
#
# Builds the workspace (debug), starts `sou-sim` (6 SOUs on pseudo-terminals), `sou-bridge` on them
# with a local safety log, and `sou-watch` (samples per SOU with rates) for N seconds; then stops
# everything and prints where each output went. Exits non-zero if any step failed; leaves no
# process behind.
set -euo pipefail
cd "$(dirname "$0")/.."

seconds=20
sous=6
faults=none
out=""
usage() { sed -n '2,9p' "$0" | sed 's/^# \{0,1\}//'; }
while [ $# -gt 0 ]; do
  case "$1" in
    --seconds) seconds="$2"; shift 2 ;;
    --sous) sous="$2"; shift 2 ;;
    --faults) faults="$2"; shift 2 ;;
    --out) out="$2"; shift 2 ;;
    -h|--help) usage; exit 0 ;;
    *) echo "demo.sh: unknown argument $1" >&2; usage >&2; exit 2 ;;
  esac
done

out="${out:-$(mktemp -d /tmp/mocap-demo.XXXXXX)}"
mkdir -p "$out"
target="${CARGO_TARGET_DIR:-target}"
bin="$target/debug"
rig="demo"
port=$(( 17000 + RANDOM % 2000 ))
endpoint="tcp/127.0.0.1:$port"

pids=()
cleanup() {
  for p in "${pids[@]:-}"; do
    [ -n "$p" ] && kill -INT "$p" 2>/dev/null || true
  done
  for p in "${pids[@]:-}"; do
    [ -n "$p" ] && { timeout 10 tail --pid="$p" -f /dev/null 2>/dev/null || kill -9 "$p" 2>/dev/null || true; }
  done
}
trap cleanup EXIT

echo "== build (cargo build --workspace --bins)"
cargo build --workspace --bins --quiet

echo "== sou-sim: $sous SOUs in $out/tty (faults: $faults)"
"$bin/sou-sim" --count "$sous" --dir "$out/tty" --faults "$faults" --duration $((seconds + 5)) \
  > "$out/sou-sim.json" 2> "$out/sou-sim.log" &
pids+=($!)

echo "== sou-bridge: rig $rig, listening on $endpoint, log $out/bridge.log"
"$bin/sou-bridge" --rig "$rig" --port "$out/tty/ttySOU*" --log "$out/bridge.log" \
  --listen "$endpoint" --no-multicast-scouting 2> "$out/sou-bridge.log" &
bridge=$!
pids+=($bridge)

# Wait until the bridge answers its status query.
for _ in $(seq 1 100); do
  if "$bin/sou-watch" --rig "$rig" --connect "$endpoint" --no-multicast-scouting --status > "$out/status-start.json" 2>/dev/null; then
    break
  fi
  sleep 0.2
done

echo "== sou-watch for $seconds s (samples per SOU, rates, gaps, age)"
"$bin/sou-watch" --rig "$rig" --connect "$endpoint" --no-multicast-scouting --duration "$seconds" \
  > "$out/watch.json"
"$bin/sou-watch" --rig "$rig" --connect "$endpoint" --no-multicast-scouting --status > "$out/status.json"

kill -INT "$bridge"
wait "$bridge"
bridge_rc=$?

echo
echo "== result"
python3 - "$out" <<'PY' || { echo "demo: could not summarise" >&2; exit 1; }
import json, sys, pathlib
out = pathlib.Path(sys.argv[1])
watch = json.loads((out / "watch.json").read_text().strip().splitlines()[-1])
status = json.loads((out / "status.json").read_text())
print(f"{'SOU':<5} {'received':>9} {'gaps':>5} {'bridge lines/s':>15} {'rejected':>9}")
ports = {p["sou"]: p for p in status["ports"] if p.get("sou")}
rates = {s["sou"]: s["lines_per_s"] for s in status["sous"]}
ok = True
for s in watch["sous"]:
    p = ports.get(s["sou"], {})
    print(f"{s['sou']:<5} {s['received']:>9} {s['gaps']:>5} {rates.get(s['sou'], 0):>15.1f} {p.get('rejected_total', 0):>9}")
    ok &= s["received"] > 0
if not watch["sous"]:
    print("no samples received")
    ok = False
sys.exit(0 if ok else 1)
PY
lines=$(wc -l < "$out/bridge.log")
echo
echo "outputs in $out:"
echo "  bridge.log      $lines lines, the thesis's Table 4 format (t_ms,SOU,yaw1,pitch1,roll1,yaw2,pitch2,roll2)"
echo "  status.json     the bridge's status report"
echo "  watch.json      what the live subscriber received per SOU"
echo "  *.log           each process's log"
[ "$bridge_rc" -eq 0 ] || { echo "demo: sou-bridge exited with $bridge_rc" >&2; exit 1; }
