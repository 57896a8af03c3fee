#!/usr/bin/env bash
# The telearm demo: the server on an embedded SQLite file with a demo physician and a demo
# patient, a simulated patient (the real firmware core on a simulated board behind a
# pseudo-terminal) calibrated, paired and streaming a live session. Runs until Ctrl-C.
# Usage: bash scripts/demo.sh        (env: TELEARM_DEMO_PORT, default 8080)
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
PORT=${TELEARM_DEMO_PORT:-8080}
URL="http://127.0.0.1:$PORT"
DEMO_USER=demo
DEMO_PASSWORD=demo-physician-2026
DIR="$ROOT/target/demo"
TARGET="${CARGO_TARGET_DIR:-$ROOT/target}"

command -v node >/dev/null 2>&1 || { echo "Node.js is needed to build the web app" >&2; exit 1; }
command -v curl >/dev/null 2>&1 || { echo "curl is needed (apt-get install curl)" >&2; exit 1; }

# TELEARM_DEMO_BIN_DIR=DIR: use the binaries already built in DIR (and the built web app)
# instead of building; TELEARM_DEMO_HISTORY_ONLY=1: stop after the history and its trend.
if [ -n "${TELEARM_DEMO_BIN_DIR:-}" ]; then
  SERVER="$TELEARM_DEMO_BIN_DIR/telearm-server"
  AGENT="$TELEARM_DEMO_BIN_DIR/telearm-agent"
else
  echo "== building the web app and the release binaries (the first time takes a few minutes)"
  (cd web && npm ci --no-audit --no-fund --loglevel=error && npm run build --silent)
  cargo build --release -q -p telearm-server -p telearm-agent
  SERVER="$TARGET/release/telearm-server"
  AGENT="$TARGET/release/telearm-agent"
fi

rm -rf "$DIR"
mkdir -p "$DIR"
DB="$DIR/telearm.db"
echo "$DEMO_PASSWORD" | "$SERVER" --log warn create-user --database "$DB" --username "$DEMO_USER" \
  --display-name "Dr. Demo" >/dev/null

"$SERVER" --database "$DB" --listen "127.0.0.1:$PORT" --web-dir web/dist --log warn &
SERVER_PID=$!
cleanup() { kill "$SERVER_PID" 2>/dev/null || true; wait "$SERVER_PID" 2>/dev/null || true; }
trap cleanup EXIT INT TERM
for _ in $(seq 1 50); do
  curl -fsS "$URL/healthz" >/dev/null 2>&1 && break
  sleep 0.2
done
curl -fsS "$URL/healthz" >/dev/null || { echo "the server did not start on $URL" >&2; exit 1; }

# The physician creates the patient, a prescription and a pairing code, as in the web app.
JAR="$DIR/cookies"
login=$(curl -fsS -c "$JAR" -H 'Content-Type: application/json' \
  -d "{\"username\":\"$DEMO_USER\",\"password\":\"$DEMO_PASSWORD\"}" "$URL/api/v1/auth/login")
CSRF=$(echo "$login" | sed -n 's/.*"csrf_token":"\([^"]*\)".*/\1/p')
post() { curl -fsS -b "$JAR" -H 'Content-Type: application/json' -H "X-CSRF-Token: $CSRF" -d "$2" "$URL$1"; }
patient=$(post /api/v1/patients '{"display_name":"Ana Demo"}')
PATIENT_ID=$(echo "$patient" | sed -n 's/.*"id":"\([^"]*\)".*/\1/p')
post "/api/v1/patients/$PATIENT_ID/prescriptions" '{"exercises":["shoulder_flexion","elbow_flexion"],"target_repetitions":10,"sessions_per_week":3,"targets":[{"joint":"shoulder_flexion","min_deg":0,"max_deg":90},{"joint":"elbow_flexion","min_deg":0,"max_deg":130}]}' >/dev/null
code=$(post "/api/v1/patients/$PATIENT_ID/pairing-codes" '{}')
CODE=$(echo "$code" | sed -n 's/.*"code":"\([^"]*\)".*/\1/p')

# The patient's side: pair, calibrate the (simulated) sensors, then exercise.
AGENT_DIR="$DIR/agent"
"$AGENT" pair --server "$URL" --code "$CODE" --config-dir "$AGENT_DIR" --device-name "demo laptop"
echo "== calibrating the simulated sensors (about 20 s)"
"$AGENT" calibrate --simulate --speed 10 --config-dir "$AGENT_DIR" 2>&1 | tail -2
# Six weeks of earlier sessions, three a week, through the real pipeline (simulated board ->
# agent -> server), backdated, by a patient whose range of motion grows from 55 % to 95 %
# of the full exercise amplitudes: the progress charts show a recovery.
echo "== six weeks of earlier sessions (simulated at 20x real time, about 1 min)"
HISTORY_START=$(date +%s)
n=0
for days in 42 40 37 35 33 30 28 26 23 21 19 16 14 12 9 7 5 2; do
  scale=$(awk -v d="$days" 'BEGIN { printf "%.3f", 0.95 - 0.40 * (d - 2) / 40 }')
  "$AGENT" run --simulate shoulder_flexion,elbow_flexion --speed 20 --duration 50 \
    --backdate-days "$days" --simulate-rom-scale "$scale" --config-dir "$AGENT_DIR" 2>&1 \
    | grep -E "Session ended|still queued" | sed "s/^/  $days days ago, range $scale: /" || true
  n=$((n + 1))
done
echo "   $n sessions in $(( $(date +%s) - HISTORY_START )) s"
progress=$(curl -fsS -b "$JAR" "$URL/api/v1/patients/$PATIENT_ID/progress")
echo "$progress" | node -e '
  let s = ""; process.stdin.on("data", d => s += d).on("end", () => {
    const p = JSON.parse(s);
    for (const j of p.joints.filter(j => ["shoulder_flexion", "elbow_flexion"].includes(j.joint))) {
      const f = v => v == null ? "-" : v.toFixed(1);
      console.log(`   ${j.joint}: range ${f(j.first_range_deg)} -> ${f(j.latest_range_deg)} deg, ${f(j.slope_deg_per_week)} deg/week over ${j.points.length} sessions`);
    }
  });'

[ "${TELEARM_DEMO_HISTORY_ONLY:-0}" = 1 ] && exit 0

cat <<MSG

telearm demo is running.
  Open $URL in a browser and log in as "$DEMO_USER" with password "$DEMO_PASSWORD".
  The patient "Ana Demo" is exercising now: open her page and choose Live.
Press Ctrl-C to stop.

MSG
"$AGENT" run --simulate shoulder_flexion,elbow_flexion,shoulder_abduction,reach,drink --config-dir "$AGENT_DIR"
