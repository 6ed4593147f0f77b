#!/usr/bin/env bash
# PostgreSQL for the store's test suite: install it from Debian's packages (if missing), start a
# cluster listening on loopback only, create a role and a fresh, empty database, check that the
# URL connects, and print the SQLAlchemy URL as the LAST line of stdout (everything else goes
# to stderr). Idempotent: rerunning reuses the installation, the cluster and the role, and
# recreates the database empty. Any failure stops it with a message and a non-zero status.
#
#   export TEM_CONTINUAL_TEST_DB_URL=$(bash .ci/postgres.sh | tail -n 1)
#
# Settings (environment): TEM_PG_DB (tem_continual_test), TEM_PG_USER (tem), TEM_PG_PASSWORD
# (tem; a loopback-only test role), TEM_PG_PORT (the cluster's port, usually 5432).
set -euo pipefail

DB=${TEM_PG_DB:-tem_continual_test}
ROLE=${TEM_PG_USER:-tem}
PASSWORD=${TEM_PG_PASSWORD:-tem}

log() { echo "postgres.sh: $*" >&2; }
die() { log "FAILED: $*"; exit 1; }
trap 'die "command failed at line $LINENO: $BASH_COMMAND"' ERR

case "$DB$ROLE" in
    *[!A-Za-z0-9_]*) die "TEM_PG_DB and TEM_PG_USER must be letters, digits and underscores" ;;
esac
case "$PASSWORD" in
    *"'"*) die "TEM_PG_PASSWORD must not contain a single quote" ;;
esac

if [ "$(id -u)" -eq 0 ]; then
    SUDO=()
elif command -v sudo >/dev/null && sudo -n true 2>/dev/null; then
    SUDO=(sudo -n)
else
    die "needs root (or password-less sudo) to install and start PostgreSQL"
fi
as_postgres() { "${SUDO[@]}" runuser -u postgres -- "$@"; }

# 1. Install from Debian's packages.
if ! command -v pg_lsclusters >/dev/null || [ -z "$(ls /usr/lib/postgresql 2>/dev/null)" ]; then
    log "installing postgresql from Debian's packages"
    export DEBIAN_FRONTEND=noninteractive
    "${SUDO[@]}" apt-get update -qq >&2 || die "apt-get update failed"
    "${SUDO[@]}" apt-get install -y -qq postgresql >&2 || die "apt-get install postgresql failed"
fi
command -v pg_lsclusters >/dev/null || die "postgresql-common is not installed (no pg_lsclusters)"
VERSION=$(ls /usr/lib/postgresql | sort -V | tail -n 1)
[ -n "$VERSION" ] || die "no PostgreSQL server under /usr/lib/postgresql"

# 2. A cluster on loopback, started.
if ! pg_lsclusters -h | awk '{print $1, $2}' | grep -qx "$VERSION main"; then
    log "creating cluster $VERSION/main"
    "${SUDO[@]}" pg_createcluster "$VERSION" main >&2 || die "pg_createcluster $VERSION main failed"
fi
CONF=/etc/postgresql/$VERSION/main/postgresql.conf
if ! grep -Eq "^[[:space:]]*listen_addresses[[:space:]]*=[[:space:]]*'(localhost|127\.0\.0\.1)'" "$CONF"; then
    log "setting listen_addresses = 'localhost' in $CONF"
    echo "listen_addresses = 'localhost'" | "${SUDO[@]}" tee -a "$CONF" >/dev/null
    if pg_lsclusters -h | awk -v v="$VERSION" '$1 == v && $2 == "main" {print $4}' | grep -q online; then
        "${SUDO[@]}" pg_ctlcluster "$VERSION" main restart >&2 || die "restart failed"
    fi
fi
PORT=${TEM_PG_PORT:-$(pg_lsclusters -h | awk -v v="$VERSION" '$1 == v && $2 == "main" {print $3}')}
if ! pg_lsclusters -h | awk -v v="$VERSION" '$1 == v && $2 == "main" {print $4}' | grep -q online; then
    log "starting cluster $VERSION/main on port $PORT"
    "${SUDO[@]}" pg_ctlcluster "$VERSION" main start >&2 || die "pg_ctlcluster $VERSION main start failed"
fi
for _ in $(seq 1 60); do
    pg_isready -q -h 127.0.0.1 -p "$PORT" && break
    sleep 0.5
done
pg_isready -q -h 127.0.0.1 -p "$PORT" || die "PostgreSQL does not answer on 127.0.0.1:$PORT"

# 3. A role and a fresh database.
psql_admin() { as_postgres psql -p "$PORT" -v ON_ERROR_STOP=1 -qAt "$@"; }
if [ "$(psql_admin -c "SELECT 1 FROM pg_roles WHERE rolname = '$ROLE'")" != "1" ]; then
    log "creating role $ROLE"
    psql_admin -c "CREATE ROLE $ROLE LOGIN PASSWORD '$PASSWORD'" >&2
else
    psql_admin -c "ALTER ROLE $ROLE LOGIN PASSWORD '$PASSWORD'" >&2
fi
log "creating database $DB (dropping an old one)"
psql_admin -c "DROP DATABASE IF EXISTS $DB WITH (FORCE)" >&2
psql_admin -c "CREATE DATABASE $DB OWNER $ROLE" >&2

# 4. Check the URL works over TCP with the password, then print it.
PGPASSWORD=$PASSWORD psql -h 127.0.0.1 -p "$PORT" -U "$ROLE" -d "$DB" -v ON_ERROR_STOP=1 -qAt \
    -c "SELECT 1" >/dev/null || die "cannot connect as $ROLE to $DB on 127.0.0.1:$PORT"
log "PostgreSQL $VERSION ready on 127.0.0.1:$PORT, database $DB"
echo "postgresql+psycopg2://$ROLE:$PASSWORD@127.0.0.1:$PORT/$DB"
