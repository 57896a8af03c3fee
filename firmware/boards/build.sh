#!/usr/bin/env bash
# Builds both board firmwares, prints their sizes, and boots the Nano one in simavr to check
# that it sends decodable frames. Installs what it needs when missing (as root: Debian
# packages; always: rustup target/component, elf2uf2-rs).
#
#   bash firmware/boards/build.sh
#
# Outputs (under ${CARGO_TARGET_DIR:-target}/boards/):
#   pico/thumbv6m-none-eabi/release/telearm-pico(.uf2)   Raspberry Pi Pico
#   nano/avr-none/release/telearm-nano.elf(.hex)          Arduino Nano
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/../.." && pwd)"
cd "$ROOT"
OUT="${CARGO_TARGET_DIR:-$ROOT/target}/boards"
mkdir -p "$OUT"

# ---------------------------------------------------------------- tools
need_apt=()
command -v avr-gcc >/dev/null 2>&1 || need_apt+=(gcc-avr avr-libc)
command -v avr-objcopy >/dev/null 2>&1 || need_apt+=(binutils-avr)
command -v simavr >/dev/null 2>&1 || need_apt+=(simavr)
[ -f /usr/include/simavr/sim_avr.h ] || need_apt+=(libsimavr-dev)
command -v gcc >/dev/null 2>&1 || need_apt+=(gcc)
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
if ! command -v elf2uf2-rs >/dev/null 2>&1; then
  echo "== cargo install elf2uf2-rs (once)"
  # Without the serial-terminal feature: it needs libudev, and we only convert files.
  cargo install elf2uf2-rs --locked --no-default-features --quiet
fi

size_of() { # ELF -> "flash_bytes ram_bytes" from the section table (text+data, data+bss)
  size -A "$1" | awk '
    $1 ~ /^\.(vector_table|boot2|text|rodata)$/ { flash += $2 }
    $1 == ".data" { flash += $2; ram += $2 }
    $1 ~ /^\.(bss|uninit|noinit)$/ { ram += $2 }
    END { print flash, ram }'
}

# ---------------------------------------------------------------- Pico
echo "== Raspberry Pi Pico (thumbv6m-none-eabi, stable)"
(cd firmware/boards/pico && cargo build --release --quiet --target-dir "$OUT/pico")
PICO_ELF="$OUT/pico/thumbv6m-none-eabi/release/telearm-pico"
elf2uf2-rs "$PICO_ELF" "$PICO_ELF.uf2" >/dev/null
read -r pico_flash pico_ram < <(size_of "$PICO_ELF")
echo "pico: flash $pico_flash B of 2 MB, static RAM $pico_ram B of 264 KB (stack not included)"
echo "pico: $PICO_ELF.uf2 ($(stat -c %s "$PICO_ELF.uf2") B)"

# ---------------------------------------------------------------- Nano
echo "== Arduino Nano (avr-none, nightly, build-std=core)"
(cd firmware/boards/nano && cargo +nightly build --release --quiet --target-dir "$OUT/nano")
NANO_ELF="$OUT/nano/avr-none/release/telearm-nano.elf"
avr-objcopy -O ihex -R .eeprom "$NANO_ELF" "${NANO_ELF%.elf}.hex"
avr-size -C --mcu=atmega328p "$NANO_ELF" | grep -E "Program|Data"
echo "nano: ${NANO_ELF%.elf}.hex"

# ---------------------------------------------------------------- Nano boot smoke test
# simavr runs the ELF for 2.5 simulated seconds with nothing on the I2C bus; the USART
# bytes must decode to hello frames of a Nano with 0 sensors and status frames, no errors.
echo "== Nano in simavr: UART output must decode"
gcc -O2 -Wall -I/usr/include/simavr -o "$OUT/uart_capture" firmware/boards/nano/sim/uart_capture.c -lsimavr
"$OUT/uart_capture" "$NANO_ELF" 2.5 "$OUT/nano-uart.bin" >/dev/null
cargo run --quiet -p telearm-protocol --example decode_stream -- "$OUT/nano-uart.bin" --expect-board nano
echo "boards: 1 passed, 0 failed"
