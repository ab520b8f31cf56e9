#!/usr/bin/env bash
# PostgreSQL from Debian's packages, for the run catalogue's PostgreSQL test
# (tests/test_catalog.py): installs the server if initdb is not found; the test starts its
# own server in a temporary folder on 127.0.0.1 and stops it. Needs root (or sudo) and apt
# only when something is missing; idempotent, one line.
set -euo pipefail
SUDO=""
[ "$(id -u)" -eq 0 ] || SUDO="sudo -n"
if command -v initdb >/dev/null 2>&1 || ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1; then
    echo "pg-install: PostgreSQL server found ($(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | head -1))"
    exit 0
fi
printf 'pg-install: apt-get install postgresql ... '
$SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -q postgresql >/tmp/pg-install.log 2>&1 \
    || { $SUDO apt-get update -q >>/tmp/pg-install.log 2>&1 && \
         $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -q postgresql >>/tmp/pg-install.log 2>&1; } \
    || { echo "FAIL (see /tmp/pg-install.log)"; exit 1; }
echo "ok"
