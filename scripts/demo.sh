#!/usr/bin/env bash
# The main job: scarabd runs the emulated SCARAB in real time and scarabctl drives it, exactly as
# on the robot (stand, walk forward, turn, stop, sit), then the daemon shuts down.
set -euo pipefail
BIN="$(cd "$(dirname "$0")/.." && pwd)/.venv/bin"
RUN="$(mktemp -d)"
CMD="ipc://$RUN/command.ipc"
TEL="ipc://$RUN/telemetry.ipc"
CTL=("$BIN/scarabctl" -c "$CMD" -t "$TEL" --timeout 1.0)

"$BIN/scarabd" --hal emulator --terrain "${TERRAIN:-rough}" \
    --command-endpoint "$CMD" --telemetry-endpoint "$TEL" --log-format console &
DAEMON=$!
trap 'kill "$DAEMON" 2>/dev/null || true; rm -rf "$RUN"' EXIT

for _ in $(seq 50); do "${CTL[@]}" status >/dev/null 2>&1 && break; sleep 0.2; done
pose() { "${CTL[@]}" telemetry --topic state --count 1 --json | "$BIN/python" -c '
import json, sys
p = json.loads(sys.stdin.readline())["pose"]
print("  trunk at x=%+.3f m y=%+.3f m, yaw %+.3f rad (%s)" % (p["position"][0], p["position"][1], p["yaw"], p["source"]))'; }

echo "== stand up";            "${CTL[@]}" stand;  sleep 3; pose
echo "== walk forward 10 s";   "${CTL[@]}" walk --vx 0.025 --duration 10; pose
echo "== turn left 8 s";       "${CTL[@]}" walk --yaw 0.09 --duration 8; pose
echo "== status";              "${CTL[@]}" status
echo "== sit down";            "${CTL[@]}" sit; sleep 3
echo "== shut down";           "${CTL[@]}" shutdown
wait "$DAEMON"
