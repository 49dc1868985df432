#!/usr/bin/env bash
# Makes a site CA, a server certificate and client certificates for odufinder-server's TLS and
# mTLS (docs/SECURITY.md), with openssl.
#
#   scripts/make-certs.sh DIR [--server-name NAME]... [--client NAME[:ROLE]]... [--days N]
#                             [--expired-client NAME]
#
# DIR/ca.pem, ca.key          the site CA (keep ca.key offline; robots get ca.pem)
# DIR/server.pem, server.key  for --tls-cert/--tls-key; names: localhost, 127.0.0.1, ::1 and
#                             every --server-name (a DNS name or an IP address)
# DIR/client-NAME.pem, .key   for the client's --tls-cert/--tls-key; subject CN=NAME, which the
#                             server's tokens file maps to a role with a line NAME TAB ROLE TAB x509
# --expired-client NAME       a client certificate that expired in 2020 (for tests)
# An existing ca.pem/ca.key in DIR is reused, so more clients can be added later. Keys are
# ECDSA P-256, mode 0600.
set -euo pipefail
[ $# -ge 1 ] || { sed -n 2,16p "$0"; exit 2; }
dir=$1; shift
names=(); clients=(); expired=(); days=825
while [ $# -gt 0 ]; do
  case "$1" in
    --server-name) names+=("$2"); shift 2 ;;
    --client) clients+=("${2%%:*}"); shift 2 ;;
    --expired-client) expired+=("$2"); shift 2 ;;
    --days) days=$2; shift 2 ;;
    *) echo "make-certs.sh: unknown argument $1" >&2; exit 2 ;;
  esac
done
command -v openssl >/dev/null || { echo "make-certs.sh: openssl is not installed" >&2; exit 1; }
mkdir -p "$dir"
umask 077
cd "$dir"
key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }
check_name() {
  [[ "$1" =~ ^[A-Za-z0-9._@-]{1,64}$ ]] || { echo "make-certs.sh: bad name '$1'" >&2; exit 2; }
}

if [ ! -s ca.pem ] || [ ! -s ca.key ]; then
  key ca.key
  openssl req -x509 -new -key ca.key -sha256 -days "$((days * 2))" -subj "/CN=odufinder site CA" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -out ca.pem
fi

san="DNS:localhost,IP:127.0.0.1,IP:::1"
for n in "${names[@]}"; do
  if [[ "$n" =~ ^[0-9.]+$ || "$n" == *:* ]]; then san+=",IP:$n"; else san+=",DNS:$n"; fi
done
sign() {  # sign NAME CN EXT [extra openssl x509 args...]
  local name=$1 cn=$2 ext=$3; shift 3
  key "$name.key"
  openssl req -new -key "$name.key" -subj "/CN=$cn" -out "$name.csr"
  printf '%s\n' "$ext" > "$name.ext"
  openssl x509 -req -in "$name.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -sha256 \
    -extfile "$name.ext" -out "$name.pem" "$@" 2>/dev/null
  rm -f "$name.csr" "$name.ext"
}
sign server "${names[0]:-localhost}" \
  "basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth
subjectAltName=$san" -days "$days"
for c in "${clients[@]}"; do
  check_name "$c"
  sign "client-$c" "$c" "basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth" -days "$days"
done
for c in "${expired[@]}"; do
  check_name "$c"
  # openssl x509 cannot back-date; `openssl ca` can, with a throw-away database.
  key "client-$c.key"
  openssl req -new -key "client-$c.key" -subj "/CN=$c" -out "client-$c.csr"
  mkdir -p ca-db && : > ca-db/index.txt && echo 01 > ca-db/serial
  cat > ca-db/ca.cnf <<CNF
[ca]
default_ca = site
[site]
database = ca-db/index.txt
serial = ca-db/serial
new_certs_dir = ca-db
certificate = ca.pem
private_key = ca.key
default_md = sha256
policy = any
unique_subject = no
x509_extensions = client
[any]
commonName = supplied
[client]
basicConstraints = CA:FALSE
keyUsage = critical,digitalSignature
extendedKeyUsage = clientAuth
CNF
  openssl ca -batch -config ca-db/ca.cnf -in "client-$c.csr" -out "client-$c.pem" -notext \
    -startdate 20200101000000Z -enddate 20200201000000Z 2>/dev/null
  rm -rf ca-db "client-$c.csr"
done
rm -f ca.srl
chmod 600 ./*.key; chmod 644 ./*.pem
echo "certificates in $(pwd): ca.pem server.pem${clients[*]:+ $(printf 'client-%s.pem ' "${clients[@]}")}"
