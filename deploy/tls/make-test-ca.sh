#!/usr/bin/env bash
# Makes a throw-away certificate authority and the certificates of a test deployment.
#
#   deploy/tls/make-test-ca.sh [OUT_DIR]          (default OUT_DIR: ./tls)
#
# OUT_DIR/ca.pem                  the deployment's CA (root_ca_certificate of every node)
# OUT_DIR/<name>.pem, <name>.key  leaf certificate and its P-256 key, for
#   robot, gpu, console, router   the legitimate nodes; the CN is the name, which the access
#                                 control rules in deploy/zenoh/ match on (robot: the peer
#                                 variant's robots, which may share a CN, see deploy/README.md)
#   robot-<id>                    one per robot id in $ROBOTS (default "aloha_sim aloha_2"), CN
#                                 "robot-<id>": the router variant's robots, each its own identity
#   rogue                         signed by the right CA but with CN "rogue", which no rule allows
#   intruder                      CN "console", but signed by another CA (OUT_DIR/other-ca.pem),
#                                 so no node accepts it
#
# Every leaf carries serverAuth and clientAuth (a Zenoh peer both listens and connects) and the
# subject alternative names DNS:<name>, DNS:<name>.rdt.local, DNS:localhost, IP:127.0.0.1.
# Add addresses per node with SAN_<name>, e.g.  SAN_gpu="DNS:gpu0.lab,IP:10.0.0.12" ('-' in the
# name becomes '_': SAN_robot_aloha_sim); nodes that connect with verify_name_on_connect check
# the name or address they dialled against these.
#
# These are test certificates: the keys are written unencrypted and the CA key sits next to
# them. For a real deployment use your own PKI and keep the CA key offline.
set -euo pipefail

out="${1:-tls}"
days="${DAYS:-30}"
read -r -a robots <<<"${ROBOTS:-aloha_sim aloha_2}"
mkdir -p "$out"
cd "$out"
umask 077

make_ca() { # file-stem, subject
    openssl req -x509 -new -nodes -days "$days" -subj "$2" \
        -newkey ec -pkeyopt ec_paramgen_curve:P-256 \
        -keyout "$1.key" -out "$1.pem" \
        -addext "basicConstraints=critical,CA:TRUE" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
}

make_leaf() { # name, CN, CA file-stem
    local name="$1" cn="$2" ca="$3"
    local extra_var="SAN_${name//-/_}"
    local san="DNS:${name},DNS:${name}.rdt.local,DNS:localhost,IP:127.0.0.1"
    if [ -n "${!extra_var:-}" ]; then
        san="${san},${!extra_var}"
    fi
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$name.key" 2>/dev/null
    openssl req -new -key "$name.key" -subj "/O=rdt test deployment/CN=${cn}" -out "$name.csr"
    cat >"$name.ext" <<EOF
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=${san}
EOF
    openssl x509 -req -in "$name.csr" -CA "$ca.pem" -CAkey "$ca.key" -CAcreateserial \
        -days "$days" -sha256 -extfile "$name.ext" -out "$name.pem" 2>/dev/null
    rm -f "$name.csr" "$name.ext"
}

make_ca ca "/O=rdt test deployment/CN=rdt test CA"
make_ca other-ca "/O=somebody else/CN=another CA"

for name in robot gpu console router "${robots[@]/#/robot-}"; do
    make_leaf "$name" "$name" ca
done
make_leaf rogue rogue ca
make_leaf intruder console other-ca

rm -f ./*.srl
# The keys stay private to the owner; certificates may be read by anyone.
chmod 600 ./*.key
chmod 644 ./*.pem
for name in robot gpu console router "${robots[@]/#/robot-}" rogue intruder; do
    openssl verify -CAfile ca.pem "$name.pem" >/dev/null 2>&1 && ok=accepted || ok=refused
    echo "$out/$name.pem: $(openssl x509 -in "$name.pem" -noout -subject | sed 's/^subject=//'), by ca.pem: $ok"
done
