#!/usr/bin/env bash
# Installs what the tests, the firmware builds and the demo need, once. Idempotent: quiet
# when everything is there. Debian packages need root (CI runs as root).
set -euo pipefail
cd "$(dirname "$0")/.."

need_apt=()
command -v avr-gcc >/dev/null 2>&1 || need_apt+=(gcc-avr avr-libc)
command -v avr-objcopy >/dev/null 2>&1 || need_apt+=(binutils-avr)
command -v simavr >/dev/null 2>&1 || need_apt+=(simavr)
[ -f /usr/include/simavr/sim_avr.h ] || need_apt+=(libsimavr-dev)
command -v chromium >/dev/null 2>&1 || need_apt+=(chromium)
command -v firefox-esr >/dev/null 2>&1 || need_apt+=(firefox-esr xvfb) # web e2e in Firefox (needs a display for WebGL)
command -v pdftotext >/dev/null 2>&1 || need_apt+=(poppler-utils)
command -v curl >/dev/null 2>&1 || need_apt+=(curl)
[ -f /usr/lib/x86_64-linux-gnu/faketime/libfaketime.so.1 ] || need_apt+=(faketime) # agent clock-jump fault test
ls /usr/lib/postgresql/*/bin/pg_ctl >/dev/null 2>&1 || need_apt+=(postgresql) # the server suites on PostgreSQL (scripts/pg-cluster.sh)
command -v haproxy >/dev/null 2>&1 || need_apt+=(haproxy) # failover through a real balancer (server/tests/failover.rs)
command -v nats-server >/dev/null 2>&1 || [ -x /usr/sbin/nats-server ] || need_apt+=(nats-server) # the live relay between instances (server/tests/live_fanout.rs)
if [ ${#need_apt[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then
    echo "== apt-get install ${need_apt[*]}"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need_apt[@]}" >/dev/null
  else
    echo "missing Debian packages: ${need_apt[*]} (run as root, or install them with apt-get)" >&2
    exit 1
  fi
fi

rustup target list --installed | grep -q thumbv6m-none-eabi || rustup target add thumbv6m-none-eabi
if ! rustup component list --toolchain nightly --installed 2>/dev/null | grep -q rust-src; then
  rustup toolchain install nightly --profile minimal --component rust-src
fi
command -v node >/dev/null 2>&1 || { echo "Node.js (20.19 or newer) is needed for the web app" >&2; exit 1; }
# The FHIR export is validated with fhir.resources (server/tests/flow.rs).
if ! python3 -c "import fhir.resources" >/dev/null 2>&1; then
  echo "== pip install fhir.resources"
  command -v pip3 >/dev/null 2>&1 || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq python3-pip >/dev/null; }
  pip3 install -q fhir.resources 2>/dev/null || pip3 install -q --break-system-packages fhir.resources
fi
