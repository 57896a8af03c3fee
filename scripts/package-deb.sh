#!/usr/bin/env bash
# Builds the patient's package: target/debian/telearm-agent_VERSION_ARCH.deb (ARCH is
# dpkg's, amd64 on a PC), holding
#   /usr/bin/telearm-agent                        the agent, with the app embedded
#   /usr/share/applications/telearm.desktop       "telearm" in the menu: `telearm-agent app`,
#                                                 and the handler of telearm:// pairing links
#   /lib/udev/rules.d/60-telearm.rules            the board's serial port for the user at
#                                                 the computer (no dialout group)
#   /usr/share/doc/telearm-agent/copyright
# Installed with `sudo apt install ./telearm-agent_VERSION_amd64.deb`.
#
# Made with dpkg-deb directly rather than cargo-deb: cargo-deb is not on a fresh machine
# (it would be a `cargo install` with network access), dpkg-deb is on every Debian and
# Ubuntu, and the package is four files.
#
# Usage: bash scripts/package-deb.sh [--profile release|dev] [--binary PATH]
#   --profile  cargo profile to build (default release)
#   --binary   package this telearm-agent instead of building one
# The app's page is embedded at build time from web/dist: built here first (npm ci and
# vite build in web/, Node.js needed) when web/dist/app.html is missing.
set -euo pipefail
cd "$(dirname "$0")/.."

profile=release
binary=
while [ $# -gt 0 ]; do
    case "$1" in
        --profile) profile="$2"; shift 2 ;;
        --binary) binary="$2"; shift 2 ;;
        *) echo "package-deb.sh: unknown option $1 (--profile release|dev, --binary PATH)" >&2; exit 2 ;;
    esac
done

command -v dpkg-deb >/dev/null || { echo "package-deb.sh: dpkg-deb not found (Debian/Ubuntu: apt-get install dpkg)" >&2; exit 1; }
arch="$(dpkg --print-architecture)"
version="$(sed -n '/^\[workspace.package\]/,/^\[/s/^version = "\(.*\)"/\1/p' Cargo.toml)"
[ -n "$version" ] || { echo "package-deb.sh: no version in Cargo.toml [workspace.package]" >&2; exit 1; }
target="${CARGO_TARGET_DIR:-target}"

if [ -z "$binary" ]; then
    if [ ! -f web/dist/app.html ]; then
        # a package without the page would only tell the patient to build it
        command -v npm >/dev/null || { echo "package-deb.sh: web/dist/app.html is missing and npm is not installed: install Node.js 20.19+ (the patient's app page is built from web/)" >&2; exit 1; }
        echo "package-deb.sh: building the patient's app page (web/dist: npm ci, vite build)" >&2
        (cd web && npm ci --no-audit --no-fund --loglevel=error && npm run build --silent)
    fi
    cargo build --profile "$profile" -p telearm-agent --bin telearm-agent
    dir="$profile"; [ "$profile" = dev ] && dir=debug
    binary="$target/$dir/telearm-agent"
fi
[ -x "$binary" ] || { echo "package-deb.sh: $binary is not an executable" >&2; exit 1; }

out="$target/debian"
stage="$out/stage"
rm -rf "$stage"
install -D -m 0755 "$binary" "$stage/usr/bin/telearm-agent"
install -D -m 0644 packaging/telearm.desktop "$stage/usr/share/applications/telearm.desktop"
install -D -m 0644 packaging/60-telearm.rules "$stage/lib/udev/rules.d/60-telearm.rules"
install -d "$stage/usr/share/doc/telearm-agent" "$stage/DEBIAN"
cat > "$stage/usr/share/doc/telearm-agent/copyright" <<COPYRIGHT
Format: https://www.debian.org/doc/packaging-manuals/copyright-format/1.0/
Upstream-Name: telearm
License: MIT OR Apache-2.0
COPYRIGHT

installed_kb="$(du -sk "$stage" --exclude=DEBIAN | cut -f1)"
cat > "$stage/DEBIAN/control" <<CONTROL
Package: telearm-agent
Version: $version
Architecture: $arch
Maintainer: telearm maintainers <maintainers@example.invalid>
Installed-Size: $installed_kb
Depends: libc6
Recommends: xdg-utils
Section: science
Priority: optional
Homepage: https://example.invalid/telearm
Description: telearm home rehabilitation: the patient's app and sensor agent
 Guides a patient through the arm exercises their physician prescribed, with
 the telearm sensor board: pairing with the clinic, sensor calibration and each
 session in a local app opened in the web browser; the joint angles go to the
 clinic's telearm server. Menu entry "telearm"; the board's serial port is
 opened without extra permissions (udev rule).
CONTROL
# After install and removal: udev reads the new rule (a board plugged in already gets
# its permissions now) and the desktop learns the telearm: link handler. Neither is
# fatal: a container or chroot has no udev daemon.
cat > "$stage/DEBIAN/postinst" <<'POSTINST'
#!/bin/sh
set -e
if [ "$1" = configure ]; then
    if command -v udevadm >/dev/null 2>&1; then
        udevadm control --reload-rules 2>/dev/null || true
        udevadm trigger --subsystem-match=tty --action=change 2>/dev/null || true
    fi
    if command -v update-desktop-database >/dev/null 2>&1; then
        update-desktop-database -q /usr/share/applications 2>/dev/null || true
    fi
fi
exit 0
POSTINST
cp "$stage/DEBIAN/postinst" "$stage/DEBIAN/postrm"
sed -i 's/if \[ "\$1" = configure \]; then/if [ "$1" = remove ] || [ "$1" = purge ]; then/' "$stage/DEBIAN/postrm"
chmod 0755 "$stage/DEBIAN/postinst" "$stage/DEBIAN/postrm"

deb="$out/telearm-agent_${version}_${arch}.deb"
dpkg-deb --root-owner-group --build "$stage" "$deb" >/dev/null
echo "$deb"
