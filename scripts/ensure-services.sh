#!/usr/bin/env bash
# Make sure the services the test suite talks to are there: PostgreSQL on 127.0.0.1:5432
# (trust auth, database `test`), for the dashboard's browser test Debian's chromium, and for
# the README tour's test curl and jq.
# Starts what is installed but stopped; installs from Debian's packages what is missing
# (only as root). Never fails the build by itself: the tests say what they miss
# (and fail under CI=true).
set -u
log() { printf 'ensure-services: %s\n' "$*" >&2; }
as_root() { [ "$(id -u)" = 0 ]; }
apt_updated=0
apt_install() {
  as_root || { log "not root: cannot install $*"; return 1; }
  if [ "$apt_updated" = 0 ]; then DEBIAN_FRONTEND=noninteractive apt-get update -qq >/dev/null 2>&1 || true; apt_updated=1; fi
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@" >/dev/null 2>&1
}

pg_ready() { pg_isready -q -h 127.0.0.1 -p 5432 2>/dev/null; }
if ! pg_ready; then
  if ! command -v pg_ctlcluster >/dev/null 2>&1 && ! ls /etc/postgresql/*/main >/dev/null 2>&1; then
    log "PostgreSQL missing: installing it"
    apt_install postgresql || log "could not install postgresql"
  fi
  if ls /etc/postgresql/*/main >/dev/null 2>&1; then
    ver=$(ls /etc/postgresql | sort -V | tail -n 1)
    conf=/etc/postgresql/$ver/main
    # trust auth on loopback, as the test suite expects
    if as_root && [ -f "$conf/pg_hba.conf" ] && ! grep -q '^host all all 127.0.0.1/32 trust' "$conf/pg_hba.conf"; then
      sed -i '1i host all all 127.0.0.1/32 trust\nhost all all ::1/128 trust\nlocal all all trust' "$conf/pg_hba.conf"
    fi
    log "starting PostgreSQL $ver"
    pg_ctlcluster --skip-systemctl-redirect "$ver" main start >/dev/null 2>&1 || true
    for _ in $(seq 1 30); do pg_ready && break; sleep 1; done
  fi
fi
if pg_ready; then
  if ! psql -h 127.0.0.1 -U postgres -lqt 2>/dev/null | cut -d'|' -f1 | grep -qw test; then
    psql -h 127.0.0.1 -U postgres -c 'CREATE DATABASE test' >/dev/null 2>&1 || log "could not create database test"
  fi
else
  log "PostgreSQL is not reachable on 127.0.0.1:5432"
fi

if [ ! -x /usr/bin/chromium ]; then
  log "chromium missing: installing chromium and chromium-driver"
  apt_install chromium chromium-driver || log "could not install chromium"
fi
for tool in curl jq; do
  command -v "$tool" >/dev/null 2>&1 || { log "$tool missing: installing it"; apt_install "$tool" || log "could not install $tool"; }
done
exit 0
