#!/bin/sh
# Make a private CA, a router (server) certificate and one client certificate per role, for
# the TLS / mTLS router configurations of this directory.
#
#   deploy/security/make-certs.sh OUT_DIR [SERVER_NAME ...]
#
# SERVER_NAME: the DNS names or IP addresses clients use in their `tls/<name>:7447` endpoint;
# rustls checks the endpoint's host against the certificate's subjectAltName (the CN is not
# used). Default: router localhost 127.0.0.1.
#
# Environment: ROUTERS (default "router"): the router certificates to make (several hosts'
# routers, e.g. "robot-router edge-router": CN=<name>). CLIENTS (default "plant controller designer recorder launcher observer foxglove ros2"): the client
# certificates to make; each gets CN=<name>, which an mTLS router can match in ACL subjects
# (`cert_common_names`). DAYS (default 365): validity.
#
# Output (PEM; private keys PKCS#8, mode 600): ca.pem ca.key router.pem router.key
# <client>.pem <client>.key. Keep ca.key offline: whoever holds it can mint any identity.
# Nothing here is committed: generate per deployment (the tests generate their own).
set -eu

if [ "$#" -lt 1 ]; then
    echo "usage: $0 OUT_DIR [SERVER_NAME ...]" >&2
    exit 2
fi
out=$1
shift
[ "$#" -gt 0 ] || set -- router localhost 127.0.0.1
clients=${CLIENTS:-plant controller designer recorder launcher observer foxglove ros2}
days=${DAYS:-365}

command -v openssl >/dev/null 2>&1 || { echo "$0: openssl not found" >&2; exit 1; }
mkdir -p "$out"
umask 077

# subjectAltName list: IPv4 literals as IP:, the rest as DNS:
san=""
for name in "$@"; do
    case $name in
        *[!0-9.]*) entry="DNS:$name" ;;
        *) entry="IP:$name" ;;
    esac
    san="${san:+$san,}$entry"
done

key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

# The certificate authority.
key "$out/ca.key"
openssl req -x509 -new -key "$out/ca.key" -sha256 -days "$days" -subj "/CN=tubempc-ca" \
    -addext "basicConstraints=critical,CA:TRUE" \
    -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -out "$out/ca.pem"

# sign NAME SUBJECT EXTENSIONS: a leaf certificate signed by the CA.
sign() {
    key "$out/$1.key"
    openssl req -new -key "$out/$1.key" -subj "$2" -out "$out/$1.csr"
    printf '%s\n' "basicConstraints=critical,CA:FALSE" \
        "keyUsage=critical,digitalSignature,keyEncipherment" "$3" > "$out/$1.ext"
    openssl x509 -req -in "$out/$1.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" \
        -CAcreateserial -sha256 -days "$days" -extfile "$out/$1.ext" -out "$out/$1.pem" 2>/dev/null
    rm -f "$out/$1.csr" "$out/$1.ext"
}

# The router(s): a server for clients, and a client when it connects to another router.
# ROUTERS (default "router"): one certificate each; "router" has CN=tubempc-router, any
# other name CN=<name> (the routers of several hosts tell each other apart by it).
for r in ${ROUTERS:-router}; do
    cn=$r
    [ "$r" = router ] && cn=tubempc-router
    sign "$r" "/CN=$cn" "extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$san"
done
for c in $clients; do
    sign "$c" "/CN=$c" "extendedKeyUsage=clientAuth"
done
rm -f "$out/ca.srl"
chmod 644 "$out"/*.pem
echo "certificates in $out: ca.pem $(printf '%s.pem ' ${ROUTERS:-router} $clients)(keys: *.key)"
