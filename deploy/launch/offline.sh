#!/usr/bin/env bash
# Offline: a recorded session → mocap-record verify → mocap-process run → mocap-export bvh + blender.
#
#   deploy/launch/offline.sh SESSION [--out DIR] [--tpose START:END] [--smooth SPEC] [--rate HZ]
#                            [--fps F] [--mapping FILE] [--render OUT.png|OUT.mp4] [--logs DIR]
#
#   SESSION        a recorder session directory (holds raw.csv, session.json) or a thesis-format raw log
#   --out DIR      outputs (default: SESSION/export, or ./export for a log file)
#   --tpose A:B    T-pose interval in seconds of the session (default 0.5:2.5; `none` to skip)
#   --smooth SPEC  mocap-process run --smooth (default: its own, quat-gaussian:sigma=1)
#   --rate HZ      resample to HZ (default 60)
#   --fps F        frame rate of the BVH and of the Blender keys (default 60)
#   --mapping FILE Blender mapping (default: exporter/demo/demo_mapping.json, the demo rig's)
#   --render OUT   make the Blender script also render a still or an animation
#   --logs DIR     each step's stdout/stderr (default: OUT/logs)
#
# Binaries: ${MOCAP_BIN:-<repo>/target/debug}. Each step must succeed and leave its output, else the
# script stops with exit 1. Ctrl-C stops the running step (exit 130). Nothing runs in the background
# afterwards. Blender itself is not started: run `blender -b RIG.blend --python OUT/anim.py`.
set -euo pipefail
source "$(dirname "$0")/lib.sh"

session=""; out=""; tpose="0.5:2.5"; smooth=""; rate=60; fps=60
mapping="$repo/exporter/demo/demo_mapping.json"; render=""; logdir=""
while [ $# -gt 0 ]; do
  case "$1" in
    --out) out="$2"; shift 2 ;;
    --tpose) tpose="$2"; shift 2 ;;
    --smooth) smooth="$2"; shift 2 ;;
    --rate) rate="$2"; shift 2 ;;
    --fps) fps="$2"; shift 2 ;;
    --mapping) mapping="$2"; shift 2 ;;
    --render) render="$2"; shift 2 ;;
    --logs) logdir="$2"; shift 2 ;;
    -h|--help) usage; exit 0 ;;
    -*) echo "offline.sh: unknown argument $1" >&2; usage >&2; exit 2 ;;
    *) [ -z "$session" ] || { echo "offline.sh: one SESSION only" >&2; exit 2; }; session="$1"; shift ;;
  esac
done
[ -n "$session" ] || { usage >&2; exit 2; }
[ -e "$session" ] || { echo "offline.sh: $session does not exist" >&2; exit 2; }
need_bin mocap-process mocap-export
if [ -d "$session" ]; then out="${out:-$session/export}"; else out="${out:-export}"; fi
mkdir -p "$out"; out="$(cd "$out" && pwd)"
logdir="${logdir:-$out/logs}"; mkdir -p "$logdir"

# step NAME OUTPUT COMMAND... : runs COMMAND (as a supervised node), then checks OUTPUT is non-empty.
step() {
  local name="$1" output="$2" pid rc=0; shift 2
  start "$name" "$@"
  pid="$(pid_of "$name")"
  while kill -0 "$pid" 2>/dev/null; do sleep 0.1; done
  wait "$pid" || rc=$?
  if [ "$rc" != 0 ]; then
    echo "offline: $name failed (exit $rc); its log ($logdir/$name.log):" >&2
    tail -n 20 "$logdir/$name.log" >&2
    exit 1
  fi
  if [ -n "$output" ] && [ ! -s "$output" ]; then
    echo "offline: $name wrote no $output" >&2
    exit 1
  fi
  echo "launch: done $name"
}

if [ -d "$session" ] && [ -f "$session/session.json" ]; then
  need_bin mocap-record
  step verify "" "$MOCAP_BIN/mocap-record" verify "$session"
fi
args=(run "$session" -o "$out/processed.csv" --rate "$rate")
[ "$tpose" = none ] || args+=(--tpose "$tpose")
[ -z "$smooth" ] || args+=(--smooth "$smooth")
step process "$out/processed.csv" "$MOCAP_BIN/mocap-process" "${args[@]}"
step summary "$logdir/summary.out" "$MOCAP_BIN/mocap-process" summary "$session"
step bvh "$out/session.bvh" "$MOCAP_BIN/mocap-export" bvh "$out/processed.csv" -o "$out/session.bvh" --fps "$fps"
bargs=(blender "$out/processed.csv" --mapping "$mapping" -o "$out/anim.py" --fps "$fps")
[ -z "$render" ] || bargs+=(--render "$render")
step blender "$out/anim.py" "$MOCAP_BIN/mocap-export" "${bargs[@]}"

echo
cat "$logdir/summary.out"
cat <<MSG

offline: outputs in $out
  processed.csv  relative rotations per node ($rate Hz, T-pose ${tpose})
  session.bvh    BVH ($fps fps) — import in Blender, MotionBuilder, …
  anim.py        Blender script: blender -b RIG.blend --python $out/anim.py  (rig: mocap-export demo-rig -o DIR)
  logs/          each step's output
MSG
