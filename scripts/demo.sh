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
  echo "== 1/2 building the web app (npm ci, vite build; under a minute)"
  (cd web && npm ci --no-audit --no-fund --loglevel=error && npm run build --silent)
  # Not -q: cargo's own progress bar ("Building [====>   ] 210/380: crate") shows that the
  # build moves; the first build takes about 8-10 minutes on two cores, later ones seconds.
  echo "== 2/2 building the release binaries (the first time about 8-10 minutes on two cores)"
  cargo build --release -p telearm-server -p telearm-agent
  SERVER="$TARGET/release/telearm-server"
  AGENT="$TARGET/release/telearm-agent"
fi

rm -rf "$DIR"
mkdir -p "$DIR"
DB="$DIR/telearm.db"
echo "$DEMO_PASSWORD" | "$SERVER" --log warn create-user --database "$DB" --username "$DEMO_USER" \
  --display-name "Dr. Demo" >/dev/null

# In its own session (setsid): Ctrl-C in the terminal reaches the agent, which ends its
# session and uploads what is left, while the server keeps running until the agent is done
# (cleanup stops it after); otherwise both stop at once and the session's end stays queued.
setsid "$SERVER" --database "$DB" --listen "127.0.0.1:$PORT" --web-dir web/dist --log warn &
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
post "/api/v1/patients/$PATIENT_ID/clinical" '{"diagnosis":"Ischaemic stroke (6 weeks ago), weakness of the right arm","icd10":"I63.9","affected_side":"right","dominant_side":"right","language":"en"}' >/dev/null
post "/api/v1/patients/$PATIENT_ID/notes" '{"body":"Start with shoulder and elbow flexion, two sets of five, three times a week. Review in six weeks."}' >/dev/null
# The plan: shoulder flexion (goal 80 deg) and elbow flexion (goal 120 deg), 2 sets of 5 each,
# 10 s rest, 3 sessions a week.
START=$(date -u -d '43 days ago' +%F)
post "/api/v1/patients/$PATIENT_ID/prescriptions" '{"sessions_per_week":3,"start_date":"'"$START"'","items":[{"exercise":"shoulder_flexion","side":"right","sets":2,"repetitions":5,"goal_deg":80,"tolerance_deg":5,"rest_s":10},{"exercise":"elbow_flexion","side":"right","sets":2,"repetitions":5,"goal_deg":120,"tolerance_deg":5,"rest_s":10}]}' >/dev/null
code=$(post "/api/v1/patients/$PATIENT_ID/pairing-codes" '{}')
CODE=$(echo "$code" | sed -n 's/.*"code":"\([^"]*\)".*/\1/p')

# The patient's side: pair, calibrate the (simulated) sensors, then exercise.
AGENT_DIR="$DIR/agent"
"$AGENT" pair --server "$URL" --code "$CODE" --config-dir "$AGENT_DIR" --device-name "demo laptop"
echo "== calibrating the simulated sensors (about 20 s)"
# The agent's output is for a real patient ("Strap the sensors on again ..."): the demo
# keeps it in a log and says what the simulated patient did.
"$AGENT" calibrate --simulate --speed 10 --config-dir "$AGENT_DIR" >"$DIR/calibrate.log" 2>&1 \
  || { echo "the simulated calibration failed: see $DIR/calibrate.log" >&2; exit 1; }
echo "   the simulated patient laid each sensor on its six sides, then turned it; calibration stored (log: $DIR/calibrate.log)"
# Six weeks of earlier sessions, three a week, through the real pipeline (simulated board ->
# agent -> server), backdated, by a patient whose range of motion grows from 55 % to 95 %
# of the full exercise amplitudes: the progress charts show a recovery.
echo "== six weeks of earlier sessions following the plan (simulated as fast as the agent reads, about 1-2 min)"
HISTORY_START=$(date +%s)
n=0
for days in 42 40 37 35 33 30 28 26 23 21 19 16 14 12 9 7 5 2; do
  scale=$(awk -v d="$days" 'BEGIN { printf "%.3f", 0.95 - 0.40 * (d - 2) / 40 }')
  # Pain eases over the weeks: 6 before / 4 after at the start, 2 / 1 at the end.
  before=$(awk -v d="$days" 'BEGIN { printf "%d", 2 + 4 * (d - 2) / 40 + 0.5 }')
  after=$(awk -v d="$days" 'BEGIN { printf "%d", 1 + 3 * (d - 2) / 40 + 0.5 }')
  # 9 days ago she exercised at a steel table: the field at the forearm and hand turned
  # for a minute (that session's Magnetic field section shows it).
  table=()
  where=""
  if [ "$days" = 9 ]; then table=(--simulate-steel-table 30-90); where=", at a steel table from 30 to 90 s"; fi
  "$AGENT" run --simulate plan --speed 0 --pain-before "$before" --pain-after "$after" \
    --backdate-days "$days" --simulate-rom-scale "$scale" "${table[@]}" --config-dir "$AGENT_DIR" 2>&1 \
    | grep -E "Session ended|still queued" | sed "s/^/  $days days ago, range $scale$where: /" || true
  n=$((n + 1))
done
echo "   $n sessions in $(( $(date +%s) - HISTORY_START )) s"
progress=$(curl -fsS -b "$JAR" "$URL/api/v1/patients/$PATIENT_ID/progress")
echo "$progress" | node -e '
  let s = ""; process.stdin.on("data", d => s += d).on("end", () => {
    const p = JSON.parse(s);
    const f = v => v == null ? "-" : v.toFixed(1);
    for (const e of p.exercises) {
      const t = e.trend;
      console.log(`   ${e.exercise}: peak ${f(t.first_deg)} -> ${f(t.latest_deg)} deg (goal ${f(e.goal_deg)}), ${f(t.trend_deg_per_week)} deg/week over ${t.sessions} sessions, ${e.sets_reaching_goal} of ${e.sets_completed} sets reached the goal`);
    }
  });'

[ "${TELEARM_DEMO_HISTORY_ONLY:-0}" = 1 ] && exit 0

# The patient's app (what a patient uses instead of a terminal), on a second computer of
# the same patient: its own pairing code and folder, the sensor calibration copied (the
# same simulated board), a simulated patient who does the plan's sets when the session is
# started from the app.
APP_DIR="$DIR/app"
mkdir -p "$APP_DIR"
cp -r "$AGENT_DIR/calibration" "$APP_DIR/"
code=$(post "/api/v1/patients/$PATIENT_ID/pairing-codes" '{}')
APP_CODE=$(echo "$code" | sed -n 's/.*"code":"\([^"]*\)".*/\1/p')
"$AGENT" pair --server "$URL" --code "$APP_CODE" --config-dir "$APP_DIR" --device-name "demo tablet" >/dev/null
"$AGENT" app --simulate --no-browser --config-dir "$APP_DIR" >"$DIR/app.out" 2>"$DIR/app.log" &
APP_PID=$!
cleanup() {
  kill "$APP_PID" 2>/dev/null || true
  kill "$SERVER_PID" 2>/dev/null || true
  wait "$APP_PID" "$SERVER_PID" 2>/dev/null || true
}
trap cleanup EXIT
APP_URL=""
for _ in $(seq 1 50); do
  APP_URL=$(sed -n 's/^telearm app: //p' "$DIR/app.out" | head -1)
  [ -n "$APP_URL" ] && break
  sleep 0.2
done
[ -n "$APP_URL" ] || { echo "the patient's app did not start: see $DIR/app.log" >&2; exit 1; }
command -v xdg-open >/dev/null 2>&1 && [ -n "${DISPLAY:-}${WAYLAND_DISPLAY:-}" ] && xdg-open "$APP_URL" >/dev/null 2>&1 || true

cat <<MSG

telearm demo is running.
  Physician: open $URL in a browser and log in as "$DEMO_USER" with password
    "$DEMO_PASSWORD". The patient "Ana Demo" is exercising now: open her page and
    choose Live.
  Patient's app: $APP_URL
    (press "Start today's session": the simulated patient does the plan's sets, in
    English or Spanish)
Press Ctrl-C to stop.

MSG
# Live: the simulated patient does today's plan, session after session, until Ctrl-C.
trap 'cleanup; exit 130' INT TERM
while true; do
  # Ctrl-C reaches the agent (in the foreground): it ends the set and the session and
  # uploads the rest within --drain-timeout; then the trap stops the server.
  # Its words are for the (simulated) patient: marked as such. sed ignores Ctrl-C, so the
  # agent can still write its last lines after the interrupt.
  "$AGENT" run --simulate plan --pain-before 2 --pain-after 1 --drain-timeout 10 --config-dir "$AGENT_DIR" 2>&1 \
    | (trap '' INT; sed -u 's/^/  [told to the simulated patient] /')
done
