#!/usr/bin/env bash
# A development CA and one certificate per identity of the secured reflexnav link (docs/deploy.md).
#
#   scripts/gen-certs.sh [--out DIR] [--identity CN]... [NAME|IP]...
#
# --out DIR       where to write (default: deploy/certs/ under the repository, git-ignored)
# --identity CN   make only this identity (repeatable); default: all of
#                 router camera fusion base clip detic operator ros-bridge
# NAME|IP         the robot's host names and addresses, which the clients dial: the router's
#                 subjectAltNames (DNS:localhost and IP:127.0.0.1 are always in)
#
# Every certificate is EC P-256, signed by DIR/ca.pem, with CN = the identity:
# the robot router's access-control list (deploy/zenoh/robot-router.json5)
# tells the clients apart by that CN. Only the router's certificate is a
# server certificate (extendedKeyUsage serverAuth, the robot's names as
# subjectAltNames); every other identity's is client-only (clientAuth, no
# names), so no client's key can pose as the router, even to a client that
# dials a redirected name. An existing DIR/ca.pem + ca.key is reused, so
# identities can be added (or re-issued with more names) later without
# re-issuing the others; delete the folder to start over. Writes DIR/ca.pem,
# DIR/ca.key, DIR/<cn>.pem, DIR/<cn>.key. The folder is mode 700 and keys 600,
# re-issued ones included. Copy to each host only what it needs
# (docs/deploy.md); ca.key stays where it was made.
set -euo pipefail

ALL_IDENTITIES=(router camera fusion base clip detic operator ros-bridge)
REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
OUT="$REPO/deploy/certs"
DAYS_CA=3650
DAYS_LEAF=825
identities=()
extra=()

usage() { sed -n '2,24p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'; }

while [ $# -gt 0 ]; do
  case "$1" in
    -o|--out) [ $# -ge 2 ] || { echo "gen-certs.sh: $1 needs a folder" >&2; exit 2; }; OUT="$2"; shift 2 ;;
    --out=*) OUT="${1#--out=}"; shift ;;
    -i|--identity) [ $# -ge 2 ] || { echo "gen-certs.sh: $1 needs a name" >&2; exit 2; }; identities+=("$2"); shift 2 ;;
    --identity=*) identities+=("${1#--identity=}"); shift ;;
    -h|--help) usage; exit 0 ;;
    -*) echo "gen-certs.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
    *) extra+=("$1"); shift ;;
  esac
done
[ ${#identities[@]} -gt 0 ] || identities=("${ALL_IDENTITIES[@]}")

command -v openssl >/dev/null || { echo "gen-certs.sh: openssl is not installed" >&2; exit 1; }

for cn in "${identities[@]}"; do
  [[ "$cn" =~ ^[A-Za-z0-9][A-Za-z0-9._-]*$ ]] || { echo "gen-certs.sh: identity '$cn': letters, digits, '._-' only" >&2; exit 2; }
done

san="DNS:localhost,IP:127.0.0.1"
ip_re='^[0-9]+(\.[0-9]+){3}$|:'
for name in "${extra[@]}"; do
  if [[ "$name" =~ $ip_re ]]; then
    san="$san,IP:$name"
  elif [[ "$name" =~ ^[A-Za-z0-9*]([A-Za-z0-9.-]*[A-Za-z0-9])?$ ]]; then
    san="$san,DNS:$name"
  else
    echo "gen-certs.sh: '$name' is neither a host name nor an IP address" >&2; exit 2
  fi
done

umask 077
mkdir -p "$OUT"
chmod 700 "$OUT"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

if [ -s "$OUT/ca.pem" ] && [ -s "$OUT/ca.key" ]; then
  chmod 600 "$OUT/ca.key"
  echo "reusing the CA in $OUT/ca.pem"
else
  rm -f "$OUT/ca.key"  # a fresh file under umask 077, whatever mode an old one had
  openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$OUT/ca.key" 2>/dev/null
  chmod 600 "$OUT/ca.key"
  openssl req -x509 -new -key "$OUT/ca.key" -sha256 -days "$DAYS_CA" \
    -subj "/O=reflexnav development/CN=reflexnav development CA" \
    -addext "basicConstraints=critical,CA:TRUE,pathlen:0" \
    -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -addext "subjectKeyIdentifier=hash" \
    -out "$OUT/ca.pem"
  chmod 644 "$OUT/ca.pem"
  echo "made a CA: $OUT/ca.pem"
fi

# The router: the one server certificate, with the robot's names. Everyone else: client-only, no names.
cat >"$tmp/server.ext" <<EOF
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth
subjectAltName=$san
subjectKeyIdentifier=hash
authorityKeyIdentifier=keyid
EOF
cat >"$tmp/client.ext" <<EOF
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth
subjectKeyIdentifier=hash
authorityKeyIdentifier=keyid
EOF

for cn in "${identities[@]}"; do
  if [ "$cn" = router ]; then ext=server what="server, $san"; else ext=client what="client only"; fi
  rm -f "$OUT/$cn.key"  # a fresh file under umask 077: a re-issued key never keeps an old file's mode
  openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$OUT/$cn.key" 2>/dev/null
  chmod 600 "$OUT/$cn.key"
  openssl req -new -key "$OUT/$cn.key" -subj "/O=reflexnav/CN=$cn" -out "$tmp/$cn.csr"
  openssl x509 -req -in "$tmp/$cn.csr" -CA "$OUT/ca.pem" -CAkey "$OUT/ca.key" -CAcreateserial \
    -CAserial "$tmp/ca.srl" -sha256 -days "$DAYS_LEAF" -extfile "$tmp/$ext.ext" -out "$OUT/$cn.pem" 2>/dev/null
  chmod 644 "$OUT/$cn.pem"
  echo "made $OUT/$cn.pem (CN=$cn, $what)"
done
