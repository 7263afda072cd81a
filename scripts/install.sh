#!/usr/bin/env bash
# Install scatterscan as a system service (see docs/lab-setup.md).
#
#   sudo scripts/install.sh                  # build (--release --features aravis,v4l) and install
#   scripts/install.sh --binary PATH         # install an already built binary
#   DESTDIR=/tmp/stage scripts/install.sh    # stage into a directory (packaging, tests)
#
# Variables (environment or VAR=value arguments):
#   DESTDIR      staging root, prepended to every path below (default: empty)
#   PREFIX       /usr/local; binary in $PREFIX/bin, units in $PREFIX/lib/systemd,
#                sysusers in $PREFIX/lib/sysusers.d, docs in $PREFIX/share/doc
#   SYSCONFDIR   /etc; the config goes to $SYSCONFDIR/scatterscan/scatterscan.toml
#   FEATURES     cargo features for the build (default: aravis,v4l)
#   BINARY       prebuilt binary to install instead of building (same as --binary)
#
# An existing config is never overwritten: the new example is written next to
# it as scatterscan.toml.new. On a live system (no DESTDIR, run as root, systemd
# running) the service user is created with systemd-sysusers and systemd is
# reloaded; the service is not started: that is `systemctl enable --now
# scatterscan`, after the config is edited.
set -euo pipefail

here="$(cd "$(dirname "$0")/.." && pwd)"

for arg in "$@"; do
  case "$arg" in
    --binary=*) BINARY="${arg#--binary=}" ;;
    --binary) want_binary=1 ;;
    --help|-h) awk 'NR>1 && /^#/ {sub(/^# ?/, ""); print; next} NR>1 {exit}' "$0"; exit 0 ;;
    *=*) export "${arg?}" ;;
    *)
      if [[ "${want_binary:-}" == 1 ]]; then BINARY="$arg"; want_binary=
      else echo "install.sh: unknown argument: $arg (try --help)" >&2; exit 2
      fi ;;
  esac
done
if [[ "${want_binary:-}" == 1 ]]; then
  echo "install.sh: --binary needs a path" >&2; exit 2
fi

DESTDIR="${DESTDIR:-}"
PREFIX="${PREFIX:-/usr/local}"
SYSCONFDIR="${SYSCONFDIR:-/etc}"
FEATURES="${FEATURES:-aravis,v4l}"
BINARY="${BINARY:-}"

bindir="$PREFIX/bin"
unitdir="$PREFIX/lib/systemd/system"
userunitdir="$PREFIX/lib/systemd/user"
sysusersdir="$PREFIX/lib/sysusers.d"
docdir="$PREFIX/share/doc/scatterscan"
confdir="$SYSCONFDIR/scatterscan"

if [[ -z "$BINARY" ]]; then
  echo "building: cargo build --release --features $FEATURES"
  (cd "$here" && cargo build --release --features "$FEATURES")
  BINARY="$here/target/release/scatterscan"
fi
if [[ ! -x "$BINARY" ]]; then
  echo "install.sh: $BINARY is not an executable file" >&2
  exit 1
fi

# The units name the default prefix and config directory; point them at
# where this install really puts things.
rewrite() {
  sed -e "s#/usr/local/bin/scatterscan#$bindir/scatterscan#g" \
      -e "s#/usr/local/share/doc/scatterscan#$docdir#g" \
      -e "s#/etc/scatterscan/#$confdir/#g" "$1"
}

install -d "$DESTDIR$bindir" "$DESTDIR$unitdir" "$DESTDIR$userunitdir" \
  "$DESTDIR$sysusersdir" "$DESTDIR$docdir" "$DESTDIR$confdir"
install -m 0755 "$BINARY" "$DESTDIR$bindir/scatterscan"
rewrite "$here/systemd/scatterscan.service" > "$DESTDIR$unitdir/scatterscan.service"
rewrite "$here/systemd/scatterscan-user.service" > "$DESTDIR$userunitdir/scatterscan.service"
chmod 0644 "$DESTDIR$unitdir/scatterscan.service" "$DESTDIR$userunitdir/scatterscan.service"
install -m 0644 "$here/systemd/scatterscan.sysusers" "$DESTDIR$sysusersdir/scatterscan.conf"
for doc in lab-setup.md observability.md http-api.md configuration.md; do
  if [[ -f "$here/docs/$doc" ]]; then
    install -m 0644 "$here/docs/$doc" "$DESTDIR$docdir/$doc"
  fi
done
install -m 0644 "$here/systemd/scatterscan.toml" "$DESTDIR$docdir/scatterscan.toml.example"
# The console walkthrough's pictures, which lab-setup.md shows.
if [[ -d "$here/docs/img/console" ]]; then
  install -d "$DESTDIR$docdir/img/console"
  install -m 0644 "$here"/docs/img/console/*.png "$DESTDIR$docdir/img/console/"
fi

live=0
if [[ -z "$DESTDIR" && "$(id -u)" == 0 && -d /run/systemd/system ]]; then
  live=1
  systemd-sysusers "$sysusersdir/scatterscan.conf"
fi

# The config may hold the bearer token: readable by root and the service
# group only (the group exists once sysusers ran; staged installs skip it).
config="$DESTDIR$confdir/scatterscan.toml"
if [[ -e "$config" ]]; then
  install -m 0640 "$here/systemd/scatterscan.toml" "$config.new"
  target="$config.new"
  echo "kept the existing $config; the new example is $config.new"
else
  install -m 0640 "$here/systemd/scatterscan.toml" "$config"
  target="$config"
  echo "installed the example config as $config"
fi
if [[ -z "$DESTDIR" ]] && getent group scatterscan >/dev/null; then
  chgrp scatterscan "$target"
fi

if [[ "$live" == 1 ]]; then
  systemctl daemon-reload
  echo "next: edit $confdir/scatterscan.toml, then: systemctl enable --now scatterscan"
fi
echo "installed scatterscan: prefix $PREFIX, config $confdir${DESTDIR:+, staged under $DESTDIR}"
