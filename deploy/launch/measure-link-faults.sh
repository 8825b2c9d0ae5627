#!/usr/bin/env bash
# Records simulated raw-mode units over a faulty link and reports what the link did and what the
# session holds: a bridge in one network namespace, a recorder in another, a veth between them.
# Needs root, iproute2 and nftables (the tests' Wi-Fi fault setup; this VM has no netem).
#
#   deploy/launch/measure-link-faults.sh [--bin DIR] [--count 6] [--rate 200] [--loss 100]
#       [--fault-ms 3000] [--times 8] [--gap 6] [--stalled-link-ms MS]
#
# sou-sim --format v3 (COUNT units at RATE frames/s, ports at 500000 baud) → sou-bridge → over the
# veth → mocap-record run. After 8 s, TIMES faults of FAULT_MS each, GAP s apart: each side drops
# LOSS % of the packets it sends (100: everything, a blackout). 10 s after the last, the session is
# stopped by remote control and verified. One line is printed:
#   loss fault_ms times stalled_link_ms recorder_connections received recovered lost verify
# recorder_connections counts the recorder's TCP connections to the bridge seen until the stop
# (`ss`, every 0.2 s): 1 means the link was never closed and reopened. --stalled-link-ms is passed to the bridge (its default 500 when not given).
set -euo pipefail
repo="$(cd "$(dirname "$0")/../.." && pwd)"
bin="$repo/target/release"; count=6; rate=200; loss=100; fault_ms=3000; times=8; gap=6; stall=()
while [ $# -gt 0 ]; do
  case "$1" in
    --bin) bin="$2"; shift 2 ;;
    --count) count="$2"; shift 2 ;;
    --rate) rate="$2"; shift 2 ;;
    --loss) loss="$2"; shift 2 ;;
    --fault-ms) fault_ms="$2"; shift 2 ;;
    --times) times="$2"; shift 2 ;;
    --gap) gap="$2"; shift 2 ;;
    --stalled-link-ms) stall=(--stalled-link-ms "$2"); shift 2 ;;
    -h|--help) awk 'NR>1 && /^#/ { sub(/^# ?/, ""); print; next } NR>1 { exit }' "$0"; exit 0 ;;
    *) echo "measure-link-faults: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
for t in ip nft ss; do
  command -v "$t" >/dev/null || { echo "measure-link-faults: $t not found (apt-get install iproute2 nftables)" >&2; exit 2; }
done
[ "$(id -u)" = 0 ] || { echo "measure-link-faults: needs root (network namespaces)" >&2; exit 2; }
for b in sou-sim sou-bridge mocap-record; do
  [ -x "$bin/$b" ] || { echo "measure-link-faults: $bin/$b not found (cargo build --release --workspace --bins, or --bin DIR)" >&2; exit 2; }
done

n=$(( $$ % 200 + 20 )); a="mlf-a-$n"; b="mlf-b-$n"; ip_a="10.78.$n.1"; ip_b="10.78.$n.2"
dir=$(mktemp -d); pids=(); sampler=
cleanup() {
  [ -n "$sampler" ] && kill "$sampler" 2>/dev/null || true
  for p in "${pids[@]:-}"; do [ -n "$p" ] && kill -INT "$p" 2>/dev/null || true; done
  wait 2>/dev/null || true
  ip netns del "$a" 2>/dev/null || true; ip netns del "$b" 2>/dev/null || true
  rm -rf "$dir"
}
trap cleanup EXIT
ip netns add "$a"; ip netns add "$b"
ip link add "mva$n" netns "$a" type veth peer name "mvb$n" netns "$b"
ip -n "$a" addr add "$ip_a/24" dev "mva$n"; ip -n "$b" addr add "$ip_b/24" dev "mvb$n"
for ns in "$a" "$b"; do ip -n "$ns" link set lo up; done
ip -n "$a" link set "mva$n" up; ip -n "$b" link set "mvb$n" up

fault() {  # fault on|off
  local ns
  for ns in "$a" "$b"; do
    if [ "$1" = off ]; then ip netns exec "$ns" nft delete table inet mlf; continue; fi
    ip netns exec "$ns" nft add table inet mlf
    ip netns exec "$ns" nft add chain inet mlf out '{ type filter hook output priority 0 ; }'
    if [ "$loss" -ge 100 ]; then
      ip netns exec "$ns" nft add rule inet mlf out oifname != lo drop
    else
      ip netns exec "$ns" nft add rule inet mlf out oifname != lo numgen random mod 100 '<' "$loss" drop
    fi
  done
}

duration=$(( 8 + times * (fault_ms / 1000 + gap + 1) + 30 ))
ip netns exec "$a" "$bin/sou-sim" --dir "$dir" --count "$count" --rate "$rate" --format v3 --duration "$duration" --boot 0.2 \
  >"$dir/sim.out" 2>"$dir/sim.err" & pids+=($!)
ip netns exec "$a" "$bin/sou-bridge" --rig mlf --port "$dir/ttySOU*@500000" --listen "tcp/$ip_a:7447" --no-multicast-scouting \
  --rescan 0.2 "${stall[@]}" 2>"$dir/bridge.err" & pids+=($!)
sleep 2
ip netns exec "$b" "$bin/mocap-record" run --out "$dir/sessions" --rig mlf --recorder laptop --name s --connect "tcp/$ip_a:7447" \
  --listen "tcp/$ip_b:7448" --no-multicast-scouting --stop-timeout 120 >"$dir/rec.out" 2>"$dir/rec.err" & pids+=($!)
( while :; do ip netns exec "$a" ss -tnH state established '( sport = :7447 )' | awk '{print $4}'; sleep 0.2; done ) \
  >"$dir/conns" 2>/dev/null & sampler=$!
sleep 8
secs=$(awk -v m="$fault_ms" 'BEGIN { printf "%.3f", m / 1000 }')
for _ in $(seq "$times"); do fault on; sleep "$secs"; fault off; sleep "$gap"; done
sleep 10
kill "$sampler" 2>/dev/null || true; sampler=
ip netns exec "$b" "$bin/mocap-record" ctl --rig mlf --recorder laptop stop --connect "tcp/$ip_b:7448" --no-multicast-scouting \
  >"$dir/stop.out" 2>&1 || { echo "measure-link-faults: ctl stop failed: $(cat "$dir/stop.out")" >&2; exit 1; }
conns=$(sort -u "$dir/conns" | wc -l)
totals=$(python3 - "$dir/sessions/s/session.json" <<'EOF'
import json, sys
st = json.load(open(sys.argv[1]))["streams"]
print(sum(x["received"] for x in st), sum(x["recovered"] for x in st), sum(x["lost"] for x in st))
EOF
)
if "$bin/mocap-record" verify "$dir/sessions/s" >"$dir/verify.out" 2>&1; then v=OK; else v=FAILED; fi
echo "$loss $fault_ms $times ${stall[1]:-500} $conns $totals $v"
