#!/usr/bin/env bash
# Make sure what the test suite needs is installed: PostgreSQL's server binaries (initdb,
# pg_ctl, postgres) for the throwaway server the tests start themselves (tests/pg.py), for the
# dashboard's browser test Debian's chromium, and for the tours' test curl and jq.
# Installs from Debian's packages what is missing (only as root) and changes nothing else on the
# machine: it never configures or starts the system's PostgreSQL cluster.
# Never fails the build by itself: the tests say what they miss (and fail under CI=true).
set -u
log() { printf 'ensure-services: %s\n' "$*" >&2; }
as_root() { [ "$(id -u)" = 0 ]; }
apt_updated=0
apt_install() {
  as_root || { log "not root: cannot install $*"; return 1; }
  if [ "$apt_updated" = 0 ]; then DEBIAN_FRONTEND=noninteractive apt-get update -qq >/dev/null 2>&1 || true; apt_updated=1; fi
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@" >/dev/null 2>&1
}

# PostgreSQL's server binaries where tests/pg.py looks for them: pg_config --bindir or the
# newest /usr/lib/postgresql/<ver>/bin. Installing the package is all; its cluster is left alone.
pg_server_binaries() {
  local dir
  for dir in "$(pg_config --bindir 2>/dev/null)" $(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V -r); do
    [ -n "$dir" ] && [ -x "$dir/initdb" ] && [ -x "$dir/pg_ctl" ] && [ -x "$dir/postgres" ] && [ -x "$dir/pg_isready" ] && return 0
  done
  return 1
}
if ! pg_server_binaries; then
  log "PostgreSQL server binaries missing: installing postgresql"
  apt_install postgresql || log "could not install postgresql"
fi

if [ ! -x /usr/bin/chromium ]; then
  log "chromium missing: installing chromium and chromium-driver"
  apt_install chromium chromium-driver || log "could not install chromium"
fi
for tool in curl jq; do
  command -v "$tool" >/dev/null 2>&1 || { log "$tool missing: installing it"; apt_install "$tool" || log "could not install $tool"; }
done
exit 0
