#!/usr/bin/env bash
# Remove what scripts/install.sh installed (same DESTDIR, PREFIX, SYSCONFDIR).
#
#   sudo scripts/uninstall.sh            # stop and disable the service, remove
#                                        # binary, units, sysusers entry, docs
#   sudo scripts/uninstall.sh --purge    # also delete the config directory and
#                                        # every recorded session in /var/lib/scatterscan
#
# Without --purge the configuration and the sessions are kept. The
# scatterscan user and group are kept either way (sysusers.d(5): files it
# owned may remain; remove them with userdel if you are sure).
set -euo pipefail

purge=0
for arg in "$@"; do
  case "$arg" in
    --purge) purge=1 ;;
    --help|-h) awk 'NR>1 && /^#/ {sub(/^# ?/, ""); print; next} NR>1 {exit}' "$0"; exit 0 ;;
    *=*) export "${arg?}" ;;
    *) echo "uninstall.sh: unknown argument: $arg (try --help)" >&2; exit 2 ;;
  esac
done

DESTDIR="${DESTDIR:-}"
PREFIX="${PREFIX:-/usr/local}"
SYSCONFDIR="${SYSCONFDIR:-/etc}"
STATEDIR="${STATEDIR:-/var/lib/scatterscan}"

live=0
if [[ -z "$DESTDIR" && "$(id -u)" == 0 && -d /run/systemd/system ]]; then
  live=1
  systemctl disable --now scatterscan.service 2>/dev/null || true
fi

rm -f "$DESTDIR$PREFIX/bin/scatterscan" \
  "$DESTDIR$PREFIX/lib/systemd/system/scatterscan.service" \
  "$DESTDIR$PREFIX/lib/systemd/user/scatterscan.service" \
  "$DESTDIR$PREFIX/lib/sysusers.d/scatterscan.conf"
rm -rf "$DESTDIR$PREFIX/share/doc/scatterscan"

if [[ "$purge" == 1 ]]; then
  rm -rf "$DESTDIR$SYSCONFDIR/scatterscan" "$DESTDIR$STATEDIR"
  echo "removed the configuration and all sessions"
else
  echo "kept $DESTDIR$SYSCONFDIR/scatterscan and $DESTDIR$STATEDIR (use --purge to delete them)"
fi

if [[ "$live" == 1 ]]; then
  systemctl daemon-reload
fi
echo "uninstalled scatterscan (prefix $PREFIX${DESTDIR:+, staged under $DESTDIR})"
