#!/bin/sh
# Make what a secure qbfd deployment needs, into one directory:
#   ca.pem, ca.key          a certificate authority of its own (ten years)
#   router.pem, router.key  the router's certificate, for every name given with -n
#   CLIENT.pem, CLIENT.key  one client certificate per client, common name CLIENT
#   passwords.txt           the router's user:password dictionary, a random password per client
#   router.json5            the router configuration (router.json5 here, its paths set to DIR)
#   CLIENT.json5            each client's configuration (client.json5 here: user, password, certificate)
#
# usage: make-certs.sh [-n ROUTER_NAME]... DIR [CLIENT...]
#   ROUTER_NAME  a host name or address clients connect to (default: localhost and 127.0.0.1)
#   CLIENT       default: diagnoser agent-r1 agent-r2 viewer operator (an agent's name is agent-ROBOT)
#
# Private keys, passwords.txt and client configurations (they hold the password)
# are made readable by their owner only: qbfd refuses to start with secrets
# that its group or others can read. What exists in DIR is kept (the CA, the
# router's files, a client's files), so running it again adds clients.
set -eu

here=$(cd "$(dirname "$0")" && pwd)
names=""
while getopts n: opt; do
    case $opt in
        n) names="$names $OPTARG" ;;
        *) echo "usage: $0 [-n ROUTER_NAME]... DIR [CLIENT...]" >&2; exit 2 ;;
    esac
done
shift $((OPTIND - 1))
[ $# -ge 1 ] || { echo "usage: $0 [-n ROUTER_NAME]... DIR [CLIENT...]" >&2; exit 2; }
dir=$1
shift
[ $# -ge 1 ] || set -- diagnoser agent-r1 agent-r2 viewer operator
names=${names# }
[ -n "$names" ] || names="localhost 127.0.0.1"
command -v openssl >/dev/null || { echo "$0: openssl is needed (apt-get install openssl)" >&2; exit 1; }

umask 077
mkdir -p "$dir"
dir=$(cd "$dir" && pwd)
days=3650
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

# P-256 keys in PKCS#8: what rustls (zenoh's TLS) reads
new_key() {
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1"
}

# sign NAME KEY EXTENSIONS: a certificate for common name NAME signed by the CA
sign() {
    openssl req -new -key "$2" -subj "/CN=$1" -out "$work/$1.csr"
    printf '%s\n' "$3" > "$work/$1.ext"
    # quiet when it works ("Certificate request self-signature ok"), all of it when not
    if ! openssl x509 -req -in "$work/$1.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca.key" -CAcreateserial \
        -CAserial "$work/ca.srl" -days $days -sha256 -extfile "$work/$1.ext" -out "$dir/$1.pem" 2>"$work/err"; then
        cat "$work/err" >&2
        exit 1
    fi
    chmod 644 "$dir/$1.pem"
}

if [ ! -f "$dir/ca.pem" ]; then
    new_key "$dir/ca.key"
    openssl req -x509 -new -key "$dir/ca.key" -subj "/CN=qbfd CA" -days $days -sha256 \
        -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
        -out "$dir/ca.pem"
    chmod 644 "$dir/ca.pem"
fi

if [ ! -f "$dir/router.pem" ]; then
    san=""
    for n in $names; do
        case $n in
            *[!0-9.]*) case $n in *:*) entry="IP:$n" ;; *) entry="DNS:$n" ;; esac ;;
            *) entry="IP:$n" ;;
        esac
        san="${san:+$san,}$entry"
    done
    new_key "$dir/router.key"
    sign router "$dir/router.key" "basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$san"
fi

first_name=${names%% *}
case $first_name in *:*) first_name="[$first_name]" ;; esac

touch "$dir/passwords.txt"
for client in "$@"; do
    case $client in
        router|ca|passwords) echo "$0: '$client' is not a client name" >&2; exit 2 ;;
        *[!A-Za-z0-9_.-]*|"") echo "$0: client name '$client' must match [A-Za-z0-9_.-]+" >&2; exit 2 ;;
    esac
    [ -f "$dir/$client.pem" ] && continue
    new_key "$dir/$client.key"
    sign "$client" "$dir/$client.key" "basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth"
    password=$(openssl rand -hex 24)
    grep -v "^$client:" "$dir/passwords.txt" > "$work/passwords.txt" || true
    echo "$client:$password" >> "$work/passwords.txt"
    cat "$work/passwords.txt" > "$dir/passwords.txt"
    sed -e "s|/etc/qbfd/secure|$dir|g" -e "s|@CLIENT@|$client|g" -e "s|@PASSWORD@|$password|g" \
        -e "s|@ROUTER@|$first_name|g" "$here/client.json5" > "$dir/$client.json5"
done

# an edited router.json5 (robots added to its access control list) is kept
if [ ! -f "$dir/router.json5" ]; then
    sed -e "s|/etc/qbfd/secure|$dir|g" "$here/router.json5" > "$dir/router.json5"
    chmod 644 "$dir/router.json5"
fi
echo "$dir: ca.pem, router.pem (for $names), passwords.txt, router.json5 and for $*: .pem, .key, .json5"
