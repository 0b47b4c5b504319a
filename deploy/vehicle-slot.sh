#!/bin/bash
# Entry point of the scalable vehicle service (`docker compose up --scale vehicle=N`): take the
# lowest free vehicle slot of a folder all replicas share, then run `fedvru client` as that
# vehicle - its shard, its state folder and (with a PKI) its token.
#
# Compose gives replicas no ordinal to pick a shard from, and hashing the hostname collides. A
# slot is instead held by an flock on FLEET_DIR/slot-<i>.lock for exactly as long as the client
# process lives (the descriptor survives the exec), so a crashed or removed replica frees its
# slot by itself, and whoever takes a slot next acts as that slot's vehicle, never as another's.
#
# Environment:
#   FEDVRU_NUM_SHARDS        slots are FEDVRU_SLOT_FIRST .. FEDVRU_NUM_SHARDS-1 (required)
#   FEDVRU_SLOT_FIRST        first slot this service may take (default 0), so that fixed
#                            vehicles can keep the slots below it
#   FEDVRU_FLEET_DIR         the shared folder (default /var/lib/fedvru/fleet)
#   FEDVRU_VEHICLE_PKI_DIR   if set, the token is $FEDVRU_VEHICLE_PKI_DIR/vehicle-<i>/token
#                            (the layout of python -m fedvru.server.devcerts)
# Arguments are passed on to `fedvru client`.
set -euo pipefail

num_shards="${FEDVRU_NUM_SHARDS:?set FEDVRU_NUM_SHARDS: the slots are 0..FEDVRU_NUM_SHARDS-1}"
first="${FEDVRU_SLOT_FIRST:-0}"
fleet_dir="${FEDVRU_FLEET_DIR:-/var/lib/fedvru/fleet}"
mkdir -p "$fleet_dir"

for ((slot = first; slot < num_shards; slot++)); do
    exec 9>"$fleet_dir/slot-$slot.lock"
    if flock --nonblock 9; then
        export FEDVRU_SHARD_INDEX="$slot" FEDVRU_STATE_DIR="$fleet_dir/vehicle-$slot"
        if [[ -n "${FEDVRU_VEHICLE_PKI_DIR:-}" ]]; then
            export FEDVRU_TOKEN_FILE="$FEDVRU_VEHICLE_PKI_DIR/vehicle-$slot/token"
        fi
        echo "vehicle slot $slot of $first..$((num_shards - 1)) taken by ${HOSTNAME:-this container}" >&2
        exec fedvru client "$@"
    fi
    exec 9>&-
done
echo "all vehicle slots $first..$((num_shards - 1)) are taken: raise FEDVRU_NUM_SHARDS (FEDVRU_FLEET_SIZE in compose)" >&2
exit 1
