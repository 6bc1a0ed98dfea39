#!/usr/bin/env bash
# Build the image and run zforce in it, the two ways the deployment files promise, on one Docker
# host: `zforce launch debug` in one container, then deploy/compose.yaml over TLS with the ACL
# (certs one-off, `up --scale actor=2`, a third actor added mid-run, the recorder and the
# learner paused 15 s each, the learner and an actor crashed with kill -9 and restarted by
# compose, the roles stopped actors first), and check the run's MCAP log: every chunk each
# actor says it sent, no seq missing in any incarnation.
#
#   bash deploy/docker/smoke.sh                        # python:3.11-slim, torch from the CPU index
#   BUILD_ARGS="--build-arg BASE=my-python:3.11 --build-arg VARIANT=wheels" bash deploy/docker/smoke.sh
#
# Needs a Docker daemon, compose (`docker compose` or `docker-compose`) and root on the Docker
# host (the crash is a kill -9 of the container's process: `docker kill` would not be restarted). Run from anywhere;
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
wait_line() {  # up to 30 tries for a progress line with $1 and without $2; prints it; false if none
    for _ in $(seq 30); do
        line=$(watch || true)
        [[ $line == *"$1"* && ( -z ${2:-} || $line != *"$2"* ) ]] && { echo "  $line"; return 0; }
        sleep 2
    done
    echo "  $line"; return 1
}
wait_line "actors 2" "env steps 0 " || fail "two actors did not appear on the bus"
"${COMPOSE[@]}" up -d --scale actor=3 2> /dev/null
wait_line "actors 3" || fail "the third actor did not join"

echo "smoke: pause the recorder, then the learner, 15 s each (docker pause: the cgroup freezer, a SIGSTOP)"
for role in recorder learner; do
    id=$("${COMPOSE[@]}" ps -q "$role"); docker pause "$id" > /dev/null; sleep 15; docker unpause "$id" > /dev/null
done
wait_line "actors 3" || fail "an actor was gone after the pauses"

echo "smoke: kill -9 the learner and an actor (a crash, not docker kill: compose restarts them)"
crash() { kill -9 "$(docker inspect -f '{{.State.Pid}}' "$1")"; }
learner=$("${COMPOSE[@]}" ps -q learner); actor=$("${COMPOSE[@]}" ps -q actor | sed -n 1p)  # sed reads it all: no SIGPIPE under pipefail
crash "$learner"; sleep 2; crash "$actor"
for _ in $(seq 45); do
    [ "$(docker inspect -f '{{.RestartCount}}' "$learner")" -ge 1 ] && [ "$(docker inspect -f '{{.RestartCount}}' "$actor")" -ge 1 ] && break
    sleep 2
done
wait_line "actors 3" "updates 0 " || true  # the restart checks below say what failed
[ "$(docker inspect -f '{{.RestartCount}}' "$learner")" -ge 1 ] || fail "the learner was not restarted"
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
# 3 actors' final counts (the crashed actor's restart among them) and, in the log, one more
# incarnation: the crashed one, which never sent final stats.
assert len(sent) == 3 and len(log) == 4 and set(sent) < set(log), (sent, sorted(log))
for name, got in sorted(log.items()):
    assert got["first_seq"] == 0 and not got["missing_seq"] and not got["duplicate_seq"], (name, got)
    if name in sent:
        assert got["chunks"] == int(sent[name]), (name, sent[name], got)
    print(f"  logged: {name} {got['chunks']} chunks, seq 0-{got['last_seq']}, none missing"
          + (f" (sent {sent[name]})" if name in sent else " (crashed: no final count)"))
EOF
echo "smoke: passed"
