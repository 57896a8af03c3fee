#!/usr/bin/env bash
# The web app's tests: npm ci, production build, unit tests (node --test) and the
# end-to-end tests in headless Chromium (playwright-core) and in Firefox ESR
# (puppeteer-core over WebDriver BiDi, under Xvfb for Mesa's software WebGL) against the
# real telearm-server binary, and the patient's app journey (e2e/app.mjs) against the real
# server and the real telearm-agent (`app --simulate`) in Chromium, then the same journey in
# Firefox ESR (`e2e/app.mjs --browser firefox`, under Xvfb).
# Prints one closing line "web: N passed, M failed" (every part's counts added up). Called
# from scripts/test.sh.
# Env: TELEARM_SERVER_BIN, TELEARM_AGENT_BIN (skip the cargo builds), CARGO_TARGET_DIR,
# CHROMIUM, FIREFOX, E2E_FIREFOX=0 (skip both Firefox runs).
set -uo pipefail
cd "$(dirname "$0")"

# Debian packages the e2e tests drive: chromium and firefox-esr (the browsers, never
# downloaded builds), xvfb (a display for Firefox: headless Firefox finds no GL driver
# without one, with it Mesa's llvmpipe gives WebGL 2) and poppler-utils (pdftotext reads
# the printed report back).
need=()
command -v "${CHROMIUM:-/usr/bin/chromium}" >/dev/null 2>&1 || need+=(chromium)
if [ "${E2E_FIREFOX:-1}" != 0 ]; then
  command -v "${FIREFOX:-/usr/bin/firefox-esr}" >/dev/null 2>&1 || need+=(firefox-esr)
  command -v xvfb-run >/dev/null 2>&1 || need+=(xvfb)
fi
command -v pdftotext >/dev/null 2>&1 || need+=(poppler-utils)
if [ ${#need[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then
    echo "== apt-get install ${need[*]}"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
  else
    echo "missing Debian packages: ${need[*]} (run as root or install them)" >&2
    exit 1
  fi
fi

echo "== npm ci"
npm ci --no-audit --no-fund --loglevel=error || { echo "web: 0 passed, 1 failed"; exit 1; }
echo "== npm run build"
npm run build --silent || { echo "web: 0 passed, 1 failed"; exit 1; }

echo "== unit tests (node --test)"
unit_out=$(node --test test/ 2>&1)
unit_rc=$?
echo "$unit_out" | grep -E '^(not ok|# (pass|fail))' || true
[ $unit_rc -ne 0 ] && echo "$unit_out" | grep -A20 '^not ok' | head -60
unit_pass=$(echo "$unit_out" | sed -n 's/^# pass \([0-9]*\)/\1/p' | tail -1)
unit_fail=$(echo "$unit_out" | sed -n 's/^# fail \([0-9]*\)/\1/p' | tail -1)
unit_pass=${unit_pass:-0}
unit_fail=${unit_fail:-1}

echo "== server binary"
if [ -z "${TELEARM_SERVER_BIN:-}" ]; then
  (cd .. && cargo build -q -p telearm-server) || { echo "web: $unit_pass passed, $((unit_fail + 1)) failed"; exit 1; }
  export TELEARM_SERVER_BIN="${CARGO_TARGET_DIR:-$(cd .. && pwd)/target}/debug/telearm-server"
  # Built after `npm run build`: the binary carries web/dist; test that copy.
  export E2E_EMBEDDED=1
fi

echo "== end-to-end tests (headless Chromium, real server)"
e2e_out=$(node e2e/run.mjs 2>&1)
echo "$e2e_out"
e2e_pass=$(echo "$e2e_out" | sed -n 's/^e2e: \([0-9]*\) passed, \([0-9]*\) failed$/\1/p' | tail -1)
e2e_fail=$(echo "$e2e_out" | sed -n 's/^e2e: \([0-9]*\) passed, \([0-9]*\) failed$/\2/p' | tail -1)
e2e_pass=${e2e_pass:-0}
e2e_fail=${e2e_fail:-1}

echo "== agent binary"
agent_build_fail=0
if [ -z "${TELEARM_AGENT_BIN:-}" ]; then
  # built after `npm run build` too: the agent embeds web/dist (app.html) and serves it
  if (cd .. && cargo build -q -p telearm-agent); then
    export TELEARM_AGENT_BIN="${CARGO_TARGET_DIR:-$(cd .. && pwd)/target}/debug/telearm-agent"
  else
    agent_build_fail=1
  fi
fi

app_pass=0
app_fail=1
if [ "$agent_build_fail" = 0 ]; then
  echo "== end-to-end test of the patient's app (headless Chromium, real server and agent)"
  app_out=$(node e2e/app.mjs 2>&1)
  echo "$app_out"
  app_pass=$(echo "$app_out" | sed -n 's/^e2e-app: \([0-9]*\) passed, \([0-9]*\) failed$/\1/p' | tail -1)
  app_fail=$(echo "$app_out" | sed -n 's/^e2e-app: \([0-9]*\) passed, \([0-9]*\) failed$/\2/p' | tail -1)
  app_pass=${app_pass:-0}
  app_fail=${app_fail:-1}
fi

appff_pass=0
appff_fail=0
if [ "${E2E_FIREFOX:-1}" != 0 ]; then
  appff_fail=1
  if [ "$agent_build_fail" = 0 ]; then
    echo "== end-to-end test of the patient's app (Firefox ESR over WebDriver BiDi, real server and agent)"
    appff_out=$(xvfb-run -a -s "-screen 0 1280x1024x24" node e2e/app.mjs --browser firefox 2>&1)
    echo "$appff_out"
    appff_pass=$(echo "$appff_out" | sed -n 's/^e2e-app-firefox: \([0-9]*\) passed, \([0-9]*\) failed$/\1/p' | tail -1)
    appff_fail=$(echo "$appff_out" | sed -n 's/^e2e-app-firefox: \([0-9]*\) passed, \([0-9]*\) failed$/\2/p' | tail -1)
    appff_pass=${appff_pass:-0}
    appff_fail=${appff_fail:-1}
  fi
fi

ff_pass=0
ff_fail=0
if [ "${E2E_FIREFOX:-1}" != 0 ]; then
  echo "== end-to-end tests (Firefox ESR over WebDriver BiDi, real server)"
  ff_out=$(xvfb-run -a -s "-screen 0 1280x1024x24" node e2e/firefox.mjs 2>&1)
  echo "$ff_out"
  ff_pass=$(echo "$ff_out" | sed -n 's/^e2e-firefox: \([0-9]*\) passed, \([0-9]*\) failed$/\1/p' | tail -1)
  ff_fail=$(echo "$ff_out" | sed -n 's/^e2e-firefox: \([0-9]*\) passed, \([0-9]*\) failed$/\2/p' | tail -1)
  ff_pass=${ff_pass:-0}
  ff_fail=${ff_fail:-1}
fi

passed=$((unit_pass + e2e_pass + app_pass + appff_pass + ff_pass))
failed=$((unit_fail + e2e_fail + app_fail + appff_fail + ff_fail))
echo "screenshots, report.pdf, metrics.json, app-metrics.json, app-firefox-metrics.json and firefox-metrics.json: web/test-artifacts/"
echo "web: $passed passed, $failed failed"
[ "$failed" -eq 0 ]
