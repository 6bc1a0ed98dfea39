# A whole run on one Docker host (or a swarm): router, learner, recorder and N actors, over TLS.
#
#   docker compose -f deploy/compose.yaml --profile setup run --rm certs   # once: deploy/certs/
#   docker compose -f deploy/compose.yaml up -d --scale actor=4
#   docker compose -f deploy/compose.yaml up -d --scale actor=8            # more actors, same run
#   docker compose -f deploy/compose.yaml down                             # the run folder stays
#
# ZFORCE_CONFIG picks the preset (default reacher-ppo), ZFORCE_IMAGE the image (zforce:cpu;
# build zforce:cuda with VARIANT=cuda). Every role but the router is a Zenoh client of the
# router: a Zenoh router does not relay between peers. A role that fails (the router not up
# yet, a crash) is restarted; the learner then resumes from the run folder (--resume-existing)
# and a restarted actor is a new incarnation (--new-incarnation), so no (actor, seq) repeats.
# The router's port is published for actors on other machines and for `zforce watch`.

x-role: &role
  image: ${ZFORCE_IMAGE:-zforce:cpu}
  build:
    context: ..
    dockerfile: deploy/docker/Dockerfile
    args:
      VARIANT: cpu
  restart: on-failure
  depends_on: [router]

services:
  router:
    <<: *role
    depends_on: []
    command: ["router", "--listen", "tls/0.0.0.0:7447", "--tls", "/certs"]
    ports: ["7447:7447"]
    volumes:
      - ./certs/ca.pem:/certs/ca.pem:ro
      - ./certs/router.pem:/certs/router.pem:ro
      - ./certs/router.key:/certs/router.key:ro

  learner:
    <<: *role
    command: ["learner", "${ZFORCE_CONFIG:-reacher-ppo}", "--run-dir", "/runs/${ZFORCE_CONFIG:-reacher-ppo}",
              "--mode", "client", "--connect", "tls/router:7447", "--tls", "/certs", "--resume-existing"]
    stop_grace_period: 2m   # drain, checkpoint, write the ledger
    volumes:
      - runs:/runs
      - ./certs/ca.pem:/certs/ca.pem:ro
      - ./certs/learner.pem:/certs/learner.pem:ro
      - ./certs/learner.key:/certs/learner.key:ro

  recorder:
    <<: *role
    command: ["record", "${ZFORCE_CONFIG:-reacher-ppo}", "--run-dir", "/runs/${ZFORCE_CONFIG:-reacher-ppo}",
              "--mode", "client", "--connect", "tls/router:7447", "--tls", "/certs"]
    stop_grace_period: 2m   # drain, close the MCAP file
    volumes:
      - runs:/runs
      - ./certs/ca.pem:/certs/ca.pem:ro
      - ./certs/recorder.pem:/certs/recorder.pem:ro
      - ./certs/recorder.key:/certs/recorder.key:ro

  actor:
    <<: *role
    command: ["actor", "${ZFORCE_CONFIG:-reacher-ppo}", "--mode", "client", "--connect", "tls/router:7447",
              "--tls", "/certs", "--name", "actor", "--new-incarnation"]
    stop_grace_period: 1m   # flush chunks, wait for the recorder (actor.flush_timeout_s)
    volumes:
      - ./certs/ca.pem:/certs/ca.pem:ro
      - ./certs/actor.pem:/certs/actor.pem:ro
      - ./certs/actor.key:/certs/actor.key:ro

  # One-off: the CA and a certificate per role into deploy/certs/ (the router's names the
  # hosts that reach it: the service name, and this host's for actors elsewhere).
  certs:
    <<: *role
    profiles: [setup]
    restart: "no"
    depends_on: []
    user: "0"   # to create the folder's files for the image's user, whoever owns deploy/certs
    command: ["certs", "--out", "/certs", "--hosts", "router,localhost,127.0.0.1", "--owner", "10001"]
    volumes:
      - ./certs:/certs

volumes:
  runs:   # the run folder: config, MCAP logs, checkpoints, ledger
