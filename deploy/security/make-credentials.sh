#!/bin/sh
# Make fresh random passwords for the roles of a secured tubempc deployment.
#
#   deploy/security/make-credentials.sh OUT_DIR
#
# Writes (mode 600, directory 700):
#   OUT_DIR/credentials.txt          the router's user/password dictionary ("user:password")
#   OUT_DIR/clients/<role>.json5     copies of deploy/security/clients/<role>.json5 and
#   OUT_DIR/clients/<role>-tls.json5 <role>-tls.json5 with the placeholder password replaced
#   OUT_DIR/clients/<role>-mtls.json5 (copied: mTLS uses certificates, not passwords)
# Environment: ROLES (default "plant controller designer recorder launcher observer
# foxglove ros2").
#
# OUT_DIR is a secret: keep it out of the repository and out of images; mount it read-only
# where the router (credentials.txt) and each service (its own clients/<role>*.json5 only)
# need it. Rotation: run again into a new directory, restart the router with the new
# dictionary, then the services with their new files (docs/security.md).
set -eu

if [ "$#" -ne 1 ]; then
    echo "usage: $0 OUT_DIR" >&2
    exit 2
fi
out=$1
here=$(cd "$(dirname "$0")" && pwd)
roles=${ROLES:-plant controller designer recorder launcher observer foxglove ros2}

umask 077
mkdir -p "$out/clients"
chmod 700 "$out" "$out/clients"

# 24 random bytes as hex: no ':' (the dictionary's separator), nothing to escape in JSON5.
password() { od -An -tx1 -N24 /dev/urandom | tr -d ' \n'; }

: > "$out/credentials.txt.tmp"
for role in $roles; do
    pw=$(password)
    printf '%s:%s\n' "$role" "$pw" >> "$out/credentials.txt.tmp"
    for variant in "" "-tls"; do
        src="$here/clients/$role$variant.json5"
        [ -f "$src" ] || continue
        sed "s/CHANGE-ME-$role/$pw/" "$src" > "$out/clients/$role$variant.json5"
    done
    if [ -f "$here/clients/$role-mtls.json5" ]; then
        cp "$here/clients/$role-mtls.json5" "$out/clients/"
    fi
done
mv "$out/credentials.txt.tmp" "$out/credentials.txt"
echo "credentials for: $roles in $out (credentials.txt, clients/)"
