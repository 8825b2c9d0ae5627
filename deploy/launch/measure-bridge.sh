#!/usr/bin/env bash
# Measures sou-bridge's CPU and memory with simulated SOUs (a proxy for the Pi; see deploy/pi.md).
#
#   deploy/launch/measure-bridge.sh [--bin DIR] [--seconds 30] [--warm 5] [--rate 26] [--format v1|v2|v3] [--record]
#                                   [--pin-harness CPUS] [--pin-bridge CPUS] COUNT...
#
# For each COUNT: sou-sim --count COUNT --rate RATE --format FORMAT, sou-bridge on its ptys with a
# local log and one subscriber (sou-watch) on loopback; after WARM seconds (default 5), samples
# /proc/<bridge>/stat (utime+stime) and /proc/<bridge>/status (VmRSS, VmHWM) over SECONDS and prints
# one line per COUNT:
#   sous rate cpu_percent_of_one_core rss_kib_end rss_kib_peak lines_per_s
# --format v3: raw-mode units (two sensors each, fused by VQF on the bridge; the ports read at
# 500000 baud as real raw-mode units are); --rate then defaults to 200.
# --warm 330: measure once the history queryable is full (its default 300 s): the bridge's memory
# grows until then (RSS after 35 s is not the RSS of a bridge that runs all day).
# --record: a recorder (mocap-record run) records the rig as well, so every stream, raw frames
# included, goes over the network (the bridge's load while a session is recorded).
# --pin-harness CPUS: run the simulator, the subscriber and the recorder under `taskset -c CPUS`, so
# they stand in for hardware and a laptop without sharing the bridge's caches and run queue (on a
# Pi they do not run beside it); the bridge itself stays free to run anywhere.
# --pin-bridge CPUS: run the bridge under `taskset -c CPUS` (what systemd's CPUAffinity= does).
set -euo pipefail
repo="$(cd "$(dirname "$0")/../.." && pwd)"
bin="$repo/target/release"; seconds=30; warm=5; rate=; format=v1; record=; counts=()
harness=(); bridge=()
while [ $# -gt 0 ]; do
  case "$1" in
    --bin) bin="$2"; shift 2 ;;
    --seconds) seconds="$2"; shift 2 ;;
    --warm) warm="$2"; shift 2 ;;
    --rate) rate="$2"; shift 2 ;;
    --format) format="$2"; shift 2 ;;
    --record) record=1; shift ;;
    --pin-harness) harness=(taskset -c "$2"); shift 2 ;;
    --pin-bridge) bridge=(taskset -c "$2"); shift 2 ;;
    -h|--help) awk 'NR>1 && /^#/ { sub(/^# ?/, ""); print; next } NR>1 { exit }' "$0"; exit 0 ;;
    *) counts+=("$1"); shift ;;
  esac
done
[ ${#counts[@]} -gt 0 ] || counts=(6 12)
case "$format" in
  v1|v2) rate="${rate:-26}"; baud= ;;
  v3) rate="${rate:-200}"; baud=@500000 ;;
  *) echo "--format $format: expected v1, v2 or v3" >&2; exit 2 ;;
esac
tck=$(getconf CLK_TCK)
pids=()
cleanup() { for p in "${pids[@]:-}"; do [ -n "$p" ] && kill -INT "$p" 2>/dev/null || true; done; wait 2>/dev/null || true; }
trap cleanup EXIT
echo "sous rate_hz cpu_pct rss_kib rss_peak_kib lines_per_s"
for n in "${counts[@]}"; do
  d="$(mktemp -d /tmp/mocap-measure.XXXXXX)"
  port=$(( 20000 + RANDOM % 12000 ))
  "${harness[@]}" "$bin/sou-sim" --count "$n" --rate "$rate" --format "$format" --dir "$d" --boot 0.2 > /dev/null 2> "$d/sim.log" & sim=$!
  "${bridge[@]}" "$bin/sou-bridge" --rig measure --port "$d/ttySOU*$baud" --log "$d/table4.log" \
    --listen "tcp/127.0.0.1:$port" --no-multicast-scouting 2> "$d/bridge.log" & br=$!
  sleep 1
  "${harness[@]}" "$bin/sou-watch" --rig measure --connect "tcp/127.0.0.1:$port" --no-multicast-scouting \
    --mode client --duration $((warm + seconds + 5)) > "$d/watch.json" 2> "$d/watch.log" & w=$!
  pids=("$w" "$br" "$sim")
  if [ -n "$record" ]; then
    "${harness[@]}" "$bin/mocap-record" run --rig measure --name measure --out "$d/sessions" --connect "tcp/127.0.0.1:$port" \
      --no-multicast-scouting --mode client > "$d/rec.log" 2>&1 & rec=$!
    pids+=("$rec")
  fi
  sleep "$warm"
  t0=$(awk '{print $14+$15}' "/proc/$br/stat"); l0=$(wc -l < "$d/table4.log"); s0=$(date +%s.%N)
  sleep "$seconds"
  t1=$(awk '{print $14+$15}' "/proc/$br/stat"); l1=$(wc -l < "$d/table4.log"); s1=$(date +%s.%N)
  rss=$(awk '/VmRSS/ {print $2}' "/proc/$br/status"); hwm=$(awk '/VmHWM/ {print $2}' "/proc/$br/status")
  awk -v n="$n" -v r="$rate" -v t0="$t0" -v t1="$t1" -v s0="$s0" -v s1="$s1" -v tck="$tck" \
      -v rss="$rss" -v hwm="$hwm" -v l0="$l0" -v l1="$l1" \
      'BEGIN { dt = s1 - s0; printf "%d %g %.2f %d %d %.0f\n", n, r, 100 * (t1 - t0) / tck / dt, rss, hwm, (l1 - l0) / dt }'
  kill -INT "${pids[@]}" 2>/dev/null || true
  wait "${pids[@]}" 2>/dev/null || true
  pids=()
  rm -rf "$d"
done
