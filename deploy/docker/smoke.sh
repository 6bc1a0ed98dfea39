#!/usr/bin/env bash
# Build the image and run zforce in it, the two ways the deployment files promise, on one Docker
# host: `zforce launch debug` in one container, then deploy/compose.yaml over TLS with the ACL
# (certs one-off, `up --scale actor=2`, a third actor added mid-run, the roles stopped actors
# first), and check the run's MCAP log: every chunk each actor says it sent, no seq missing.
#
#   bash deploy/docker/smoke.sh                        # python:3.11-slim, torch from the CPU index
#   BUILD_ARGS="--build-arg BASE=my-python:3.11 --build-arg VARIANT=wheels" bash deploy/docker/smoke.sh
#
# Needs a Docker daemon and compose (`docker compose` or `docker-compose`). Run from anywhere;
# it leaves nothing behind (project zforce-smoke, its volume and deploy/certs are removed).
set -euo pipefail
cd "$(dirname "$0")/../.."
IMAGE=${ZFORCE_IMAGE:-zforce:smoke}
PROJECT=zforce-smoke
if docker compose version > /dev/null 2>&1; then COMPOSE=(docker compose); else COMPOSE=(docker-compose); fi
COMPOSE+=(-p "$PROJECT" -f deploy/compose.yaml)
export ZFORCE_IMAGE=$IMAGE ZFORCE_CONFIG=debug
[ -e deploy/certs ] && { echo "smoke: deploy/certs exists; move it away first" >&2; exit 2; }
runs=$(mktemp -d)
cleanup() {
    "${COMPOSE[@]}" down -v --remove-orphans > /dev/null 2>&1 || true
    rm -rf deploy/certs "$runs"
}
trap cleanup EXIT
fail() { echo "smoke: FAILED: $*" >&2; exit 1; }

echo "smoke: building $IMAGE"
# shellcheck disable=SC2086
docker build -q -f deploy/docker/Dockerfile ${BUILD_ARGS:-} -t "$IMAGE" . > /dev/null

echo "smoke: zforce launch debug in one container"
chmod 777 "$runs"
timeout 300 docker run --rm -v "$runs:/runs" "$IMAGE" launch debug --run-dir /runs/debug | tail -2 \
    || fail "launch debug in the container"

echo "smoke: compose over TLS: certs, 2 actors, then 3"
"${COMPOSE[@]}" --profile setup run --rm certs | tail -1
"${COMPOSE[@]}" up -d --scale actor=2 2> /dev/null
watch() {  # one progress line, read on the compose network with the recorder's certificate
    timeout 60 docker run --rm --network "${PROJECT}_default" -v "$PWD/deploy/certs:/certs:ro" "$IMAGE" \
        watch --connect tls/router:7447 --tls /certs --once | tail -1
}
for _ in $(seq 30); do line=$(watch || true); [[ $line == *"actors 2"* && $line != *"env steps 0 "* ]] && break; sleep 2; done
echo "  $line"
[[ $line == *"actors 2"* ]] || fail "two actors did not appear on the bus"
"${COMPOSE[@]}" up -d --scale actor=3 2> /dev/null
for _ in $(seq 30); do line=$(watch || true); [[ $line == *"actors 3"* ]] && break; sleep 2; done
echo "  $line"
[[ $line == *"actors 3"* ]] || fail "the third actor did not join"
sleep 10
"${COMPOSE[@]}" stop actor 2> /dev/null
"${COMPOSE[@]}" stop learner 2> /dev/null
"${COMPOSE[@]}" stop recorder 2> /dev/null

sent=$("${COMPOSE[@]}" logs actor 2> /dev/null | sed -n 's/.*actor \(actor\.[0-9a-f]*\) stopped: [0-9]* env steps, \([0-9]*\) chunks.*/\1 \2/p')
echo "$sent" | sed 's/^/  sent: /'
"${COMPOSE[@]}" logs recorder 2> /dev/null | grep "recorder stopped" | sed 's/.*\(recorder stopped.*\)/  \1/'
docker run --rm -v "${PROJECT}_runs:/runs" "$IMAGE" inspect --json /runs/debug > "$runs/inspect.json"
SENT="$sent" python3 - "$runs/inspect.json" <<'EOF' || fail "the log does not hold what the actors sent"
import json, os, sys
log = json.load(open(sys.argv[1]))["actors"]
sent = dict(line.split() for line in os.environ["SENT"].splitlines() if line.strip())
assert len(sent) == 3, f"expected 3 actors' final counts, got {sent}"
for name, chunks in sent.items():
    got = log.get(name, {})
    assert got.get("chunks") == int(chunks) and not got["missing_seq"] and not got["duplicate_seq"], (name, chunks, got)
    print(f"  logged: {name} {got['chunks']} chunks, seq {got['first_seq']}-{got['last_seq']}, none missing")
EOF
echo "smoke: passed"
