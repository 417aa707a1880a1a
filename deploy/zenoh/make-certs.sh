#!/bin/sh
# Make a CA and the certificates of deploy/zenoh/*.json5 with the openssl CLI.
#   deploy/zenoh/make-certs.sh DIR EDGE_HOST [GROUNDSTATION_CN]
# DIR gets ca.crt/ca.key, edge.crt/edge.key (subjectAltName EDGE_HOST) and
# groundstation.crt/groundstation.key (common name GROUNDSTATION_CN, default
# arborseg-groundstation, which is the subject tls-edge-acl.json5 allows).
# A CA already in DIR (ca.crt + ca.key) is kept, so more certificates can be signed by it.
set -eu
dir=$1; host=$2; gs_cn=${3:-arborseg-groundstation}
mkdir -p "$dir"; cd "$dir"
case "$host" in *[!0-9.]*) san="DNS:$host" ;; *) san="IP:$host" ;; esac
[ -f ca.key ] && [ -f ca.crt ] || openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days 3650 \
  -subj "/CN=arborseg-ca" -keyout ca.key -out ca.crt \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
leaf() {  # name cn san
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -subj "/CN=$2" \
    -keyout "$1.key" -out "$1.csr" 2>/dev/null
  printf 'basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=serverAuth,clientAuth\nsubjectAltName=%s\n' "$3" > "$1.ext"
  openssl x509 -req -in "$1.csr" -CA ca.crt -CAkey ca.key -CAcreateserial -days 825 -extfile "$1.ext" \
    -out "$1.crt" 2>/dev/null
  rm -f "$1.csr" "$1.ext"
}
leaf edge edge "$san"
leaf groundstation "$gs_cn" "DNS:$gs_cn"
chmod 600 ./*.key
echo "certificates in $dir"
