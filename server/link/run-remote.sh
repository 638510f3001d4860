#!/usr/bin/env bash
# Seven cell agents and a server on this machine, over Zenoh on loopback (`make run-remote`).
# Each agent gets its own user and a random password (kept in data/remote/, 0600); the server
# checks them against its dictionary. Ctrl-C stops the server and every agent; each agent
# finishes its recording.
set -euo pipefail
BIN=${BIN:-target/release/scoopnet}
ADDR=${ADDR:-127.0.0.1:3000}
SITE=${SITE:-target/site}
LINK=${LINK:-tcp/127.0.0.1:7447}
DIR=data/remote
mkdir -p "$DIR"
chmod 700 "$DIR"
dictionary="$DIR/agents.txt"
: > "$dictionary"
chmod 600 "$dictionary"
for n in 1 2 3 4 5 6 7; do
    password_file="$DIR/cell$n.password"
    if [ ! -s "$password_file" ]; then
        (umask 077 && head -c 24 /dev/urandom | base64 | tr -d '/+=' > "$password_file")
    fi
    echo "cell$n:$(cat "$password_file")" >> "$dictionary"
done
pids=()
cleanup() {
    for pid in "${pids[@]}"; do kill -TERM "$pid" 2>/dev/null || true; done
    wait || true
}
trap cleanup EXIT INT TERM
"$BIN" serve --addr "$ADDR" --site-root "$SITE" --remote-cells 1,2,3,4,5,6,7 \
    --link-listen "$LINK" --link-dictionary "$dictionary" &
pids+=($!)
for n in 1 2 3 4 5 6 7; do
    "$BIN" cell --cell "$n" --seed "$n" --connect "$LINK" --password-file "$DIR/cell$n.password" \
        --recordings "$DIR/cell$n-recordings" 2> "$DIR/cell$n.log" &
    pids+=($!)
done
echo "seven agents started (logs in $DIR/cellN.log); serving http://$ADDR" >&2
wait "${pids[0]}"
