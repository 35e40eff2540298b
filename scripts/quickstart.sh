#!/usr/bin/env bash
# Quick start 1: install, start desectd on the bundled simulator, show it working.
# The daemon keeps running until Ctrl-C; talk to it from another shell with
#   .venv/bin/desectctl --socket /tmp/desectd-quickstart/desectd.sock status
source "$(dirname "$0")/env.sh"
run=/tmp/desectd-quickstart
mkdir -p "$run"
sock="$run/desectd.sock"
desectd --sim --api-socket "$sock" >"$run/desectd.log" 2>&1 &
pid=$!
trap 'kill -TERM $pid 2>/dev/null; wait $pid 2>/dev/null; echo "desectd stopped"' EXIT
for _ in $(seq 1 60); do
  desectctl --socket "$sock" status >/dev/null 2>&1 && break
  kill -0 $pid 2>/dev/null || { echo "desectd exited:"; tail -n 20 "$run/desectd.log"; exit 1; }
  sleep 0.5
done
show() { echo "\$ desectctl $*"; desectctl --socket "$sock" "$@"; }
summary() {
  desectctl --socket "$sock" status | python -c '
import json, sys
s = json.load(sys.stdin)
loop = s["loop"]
print("state %s, %.0f Hz, %d cycles, period p99 %.0f us"
      % (s["state"], loop["rate_hz"], loop["cycles"], loop["period_p99_us"]))
for a in s["axes"]:
    print("  %-12s node %d  %-18s %8d counts"
          % (a["name"], a["node_id"], a["cia402_state"], a["position_counts"]))
t = s["telemetry"]
print("every cycle recorded to %s; live view (Foxglove): %s" % (t["recording"], t["live_url"]))'
}
echo "desectd --sim is up (pid $pid, log $run/desectd.log). It boots latched in ESTOP:"
summary
echo "\$ tools/estop --key config/estop-sim.key arm      # the pendant releases the latch"
tools/estop --key config/estop-sim.key arm
show reset
show enable
show jog '{"axis": "prox_0", "counts": 22528, "wait": true}'
show move_to '{"pose": {"position": [3, 10, 2], "quaternion": [1, 0, 0, 0]}, "duration_s": 4}'
summary
echo
echo "desectd keeps running; try: desectctl --socket $sock status   (Ctrl-C here stops it)"
wait $pid
