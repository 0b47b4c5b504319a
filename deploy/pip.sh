#!/bin/sh
# pip inside the image build, honouring the Dockerfile's OFFLINE and CA_DIR arguments:
# OFFLINE=1 never contacts an index (everything comes from PIP_FIND_LINKS, the wheel folder),
# and certificates in /tmp/ca are trusted on top of pip's own bundle (TLS-intercepting proxies).
set -eu
python=/opt/fedvru/bin/python
extra=$(find /tmp/ca -maxdepth 1 -type f \( -name '*.pem' -o -name '*.crt' \) | sort)
if [ -n "$extra" ]; then
    # shellcheck disable=SC2086  # one path per word
    cat "$("$python" -c 'import pip._vendor.certifi as c; print(c.where())')" $extra > /tmp/ca-bundle.pem
    export PIP_CERT=/tmp/ca-bundle.pem
fi
if [ "${OFFLINE:-0}" = 1 ]; then
    export PIP_NO_INDEX=1
fi
exec "$python" -m pip "$@"
