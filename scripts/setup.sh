#!/usr/bin/env bash
# Installs what the tests and the firmware builds need. Idempotent; quiet when all is there.
set -euo pipefail
cd "$(dirname "$0")/.."

need_apt=()
command -v avr-gcc >/dev/null 2>&1 || need_apt+=(gcc-avr avr-libc)
command -v simavr >/dev/null 2>&1 || need_apt+=(simavr)
if [ ${#need_apt[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then
    echo "== apt-get install ${need_apt[*]}"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need_apt[@]}" >/dev/null
  else
    echo "missing Debian packages: ${need_apt[*]} (run as root or install them)" >&2
    exit 1
  fi
fi

rustup target list --installed | grep -q thumbv6m-none-eabi || rustup target add thumbv6m-none-eabi
if ! rustup component list --toolchain nightly --installed 2>/dev/null | grep -q rust-src; then
  rustup toolchain install nightly --profile minimal --component rust-src
fi
