#!/usr/bin/env bash
# Builds the .deb (scripts/package-deb.sh) and checks it against independent truths:
# its file list (dpkg-deb -c) and control fields (dpkg-deb -I), the packaged binary runs
# and its app serves the built page,
# the desktop entry opens the app and handles telearm: links, and the udev rule names
# every board of agent/src/ports.rs (KNOWN_BOARDS) with TAG+="uaccess".
# Usage: bash scripts/test-package-deb.sh [options of package-deb.sh, e.g. --profile dev]
set -euo pipefail
cd "$(dirname "$0")/.."

fail() { echo "test-package-deb: FAIL: $*" >&2; exit 1; }

deb="$(bash scripts/package-deb.sh "$@" | tail -1)"
[ -f "$deb" ] || fail "no package at $deb"
version="$(sed -n '/^\[workspace.package\]/,/^\[/s/^version = "\(.*\)"/\1/p' Cargo.toml)"
arch="$(dpkg --print-architecture)"
[ "$(basename "$deb")" = "telearm-agent_${version}_${arch}.deb" ] || fail "named $(basename "$deb")"

list="$(dpkg-deb -c "$deb")"
for f in ./usr/bin/telearm-agent ./usr/share/applications/telearm.desktop \
         ./lib/udev/rules.d/60-telearm.rules ./usr/share/doc/telearm-agent/copyright; do
    echo "$list" | awk '{print $6}' | grep -qx "$f" || fail "$f not in the package:
$list"
done
echo "$list" | grep -q '^-rwxr-xr-x root/root .* ./usr/bin/telearm-agent$' \
    || fail "the binary is not root-owned and executable: $(echo "$list" | grep telearm-agent)"

info="$(dpkg-deb -I "$deb")"
for field in "Package: telearm-agent" "Version: $version" "Architecture: $arch" "Depends: libc6"; do
    echo "$info" | grep -q "^ $field\$" || fail "control has no \"$field\":
$info"
done
echo "$info" | grep -q ' postinst' || fail "no postinst"

tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
dpkg-deb -x "$deb" "$tmp"
"$tmp/usr/bin/telearm-agent" --version | grep -q "telearm-agent $version" || fail "the packaged binary does not run"
"$tmp/usr/bin/telearm-agent" app --help | grep -q -- '--no-browser' || fail "no app command"

# The packaged app serves the built page (web/dist embedded), not the "build it first" one.
"$tmp/usr/bin/telearm-agent" app --no-browser --config-dir "$tmp/config" >"$tmp/app.out" 2>"$tmp/app.err" &
app_pid=$!
url=
for _ in $(seq 1 100); do
    url="$(sed -n '1s/^telearm app: //p' "$tmp/app.out")"
    [ -n "$url" ] && break
    sleep 0.1
done
page="$( [ -n "$url" ] && curl -s --max-time 10 "$url" || true)"
kill "$app_pid" 2>/dev/null || true
wait "$app_pid" 2>/dev/null || true
[ -n "$url" ] || fail "the packaged app printed no address: $(cat "$tmp/app.err")"
echo "$page" | grep -q '<script type="module"' || fail "the packaged app does not serve the built page (web/dist was not embedded): $(echo "$page" | head -c 300)"

desktop="$tmp/usr/share/applications/telearm.desktop"
grep -qx 'Exec=telearm-agent app %u' "$desktop" || fail "desktop entry does not run the app"
grep -qx 'MimeType=x-scheme-handler/telearm;' "$desktop" || fail "desktop entry does not handle telearm: links"
grep -qx 'Type=Application' "$desktop" || fail "desktop entry type"
if command -v desktop-file-validate >/dev/null; then desktop-file-validate "$desktop" || fail "desktop-file-validate"; fi

rules="$tmp/lib/udev/rules.d/60-telearm.rules"
# Every board the agent detects (vid, pid as in ports.rs), and nothing else.
boards="$(grep -A2 'KnownBoard {' agent/src/ports.rs | grep -oE '(vid|pid): 0x[0-9A-Fa-f]{4}' \
    | sed 's/.*0x//' | tr 'A-F' 'a-f' | paste - - )"
[ -n "$boards" ] || fail "no KnownBoard found in agent/src/ports.rs"
n_boards=0
while read -r vid pid; do
    n_boards=$((n_boards + 1))
    grep -E "^SUBSYSTEM==\"tty\", ATTRS\{idVendor\}==\"$vid\", ATTRS\{idProduct\}==\"$pid\", TAG\+=\"uaccess\"" "$rules" >/dev/null \
        || fail "no uaccess rule for $vid:$pid"
done <<< "$boards"
[ "$(grep -c '^SUBSYSTEM' "$rules")" -eq "$n_boards" ] || fail "the rule file has other devices"
# udev's own parser, where it has one (systemd 253+: udevadm verify).
if udevadm verify --help >/dev/null 2>&1; then udevadm verify "$rules" || fail "udevadm verify"; fi

echo "test-package-deb: ok: $deb ($(du -h "$deb" | cut -f1), $n_boards boards in the udev rule)"
