#!/usr/bin/env bash
# Start Azurite, Microsoft's Azure Blob Storage emulator (npm package `azurite`), on 127.0.0.1
# for the az:// object-store test, and create the test container. Idempotent: an emulator
# already answering on the port is reused. Prints the environment affmap needs:
#   eval "$(bash scripts/azurite-up.sh)"
set -euo pipefail
PORT=${AFFMAP_AZ_PORT:-10000}
DIR=${AFFMAP_AZ_DIR:-/tmp/affmap-azurite}
CONTAINER=${AFFMAP_AZ_CONTAINER:-affmap-test}
# The emulator's well-known development account (public, documented by Microsoft).
ACCOUNT=devstoreaccount1
KEY='Eby8vdM02xNOcqFlqUwJPLlmEtlCDXJ1OUzFT50uSRZ6IFsuFq2UVErCz4I6tq/K1SZFPTOtr/KBHBeksoGMGw=='
up() { curl -s -o /dev/null --max-time 2 "http://127.0.0.1:$PORT/" 2>/dev/null; }
if ! up; then
    mkdir -p "$DIR/data"
    if [ ! -x "$DIR/npm/node_modules/.bin/azurite-blob" ]; then
        npm install --silent --no-audit --no-fund --prefix "$DIR/npm" 'azurite@3' >&2
    fi
    nohup "$DIR/npm/node_modules/.bin/azurite-blob" --blobHost 127.0.0.1 --blobPort "$PORT" \
        --location "$DIR/data" --skipApiVersionCheck --loose --disableTelemetry \
        >"$DIR/azurite.log" 2>&1 </dev/null &
    for _ in $(seq 1 60); do
        up && break
        sleep 1
    done
    if ! up; then
        echo "azurite-up: Azurite did not answer on 127.0.0.1:$PORT; its log:" >&2
        tail -n 30 "$DIR/azurite.log" >&2
        exit 1
    fi
fi
python3 -c 'import azure.storage.blob' 2>/dev/null \
    || python3 -m pip install --quiet --disable-pip-version-check 'azure-storage-blob>=12' >&2
python3 - "$PORT" "$ACCOUNT" "$KEY" "$CONTAINER" <<'PY' >&2
import sys
from azure.core.exceptions import ResourceExistsError
from azure.storage.blob import BlobServiceClient
port, account, key, container = sys.argv[1:]
cs = (f"DefaultEndpointsProtocol=http;AccountName={account};AccountKey={key};"
      f"BlobEndpoint=http://127.0.0.1:{port}/{account};")
try:
    BlobServiceClient.from_connection_string(cs).create_container(container)
except ResourceExistsError:
    pass
PY
echo "export AZURE_STORAGE_USE_EMULATOR=true"
echo "export AZURITE_BLOB_STORAGE_URL=http://127.0.0.1:$PORT"
echo "export AFFMAP_TEST_AZ_CONTAINER=$CONTAINER"
