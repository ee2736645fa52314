# navtest field deployment: a Zenoh router and every navtest service, simulated by default.
#
#   navtest certs init deploy/certs              # private CA + router + one cert per principal
#   sudo chown -R 10001:10001 deploy/certs/clients   # the image's unprivileged user reads its key
#   docker compose up --build                    # a whole simulated trial; viewer on 127.0.0.1:8080
#   docker compose -f compose.yaml -f compose.devices.yaml up   # real receivers (see that file)
#
# Every link is TLS with mutual authentication (client certificate CN = the service's id) and
# the router enforces the access control generated from the trial (deploy/router.json5, made by
# `navtest acl navtest/data/demo.toml --deploy deploy`; regenerate it for another trial).
# Validated without a Docker engine by tests/test_compose.py and tests/test_compose_run.py
# (see docs/deploy.md for what was and was not validated).
name: navtest

x-healthcheck: &healthcheck
  interval: 30s
  timeout: 20s
  retries: 3
  start_period: 30s

x-navtest: &navtest
  image: navtest:0.1.0
  build:
    context: .
    dockerfile: Dockerfile
  restart: unless-stopped
  init: true
  # SIGINT lets every process finish its files (recording chunk, journal, reports)
  stop_signal: SIGINT
  stop_grace_period: 20s
  read_only: true
  tmpfs: [/tmp]
  cap_drop: [ALL]
  security_opt: ["no-new-privileges:true"]
  networks: [trial]
  depends_on:
    router:
      # navtest clients retry until the router listens; no dependency on its REST healthcheck
      condition: service_started

services:
  router:
    # the official zenohd image, pinned to the Python package's version (eclipse-zenoh==1.10.2)
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    init: true
    command: [-c, /deploy/router.json5, --rest-http-port, "127.0.0.1:8000"]
    environment:
      # warnings, refused handshakes, and every access-control decision (denials included)
      RUST_LOG: "warn,zenoh_transport::unicast::establishment::accept=debug,zenoh::net::routing::interceptor::access_control=trace"
    ports:
      # rovers on Wi-Fi/LTE reach the router here: TLS + client certificates + ACL only.
      # The REST API (8000) stays on the container's loopback and is never published.
      - "7447:7447/tcp"
    volumes:
      - ./deploy/router.json5:/deploy/router.json5:ro
      - ./deploy/certs/ca.pem:/certs/ca.pem:ro
      - ./deploy/certs/router.pem:/certs/router.pem:ro
      - ./deploy/certs/router-key.pem:/certs/router-key.pem:ro
    networks: [trial]
    healthcheck:
      # busybox wget of the alpine-based image, on the REST API bound to loopback
      test: [CMD-SHELL, "wget -q -O /dev/null 'http://127.0.0.1:8000/@/*/router' || exit 1"]
      <<: *healthcheck

  base:
    <<: *navtest
    command: [base, --trial, /etc/navtest/trial.toml, --id, base1, --sim,
      --mode, client, --connect, "tls/router:7447", --no-default-endpoint,
      --zenoh-config, /deploy/clients/base1.json5]
    volumes:
      - ${NAVTEST_TRIAL_FILE:-./navtest/data/demo.toml}:/etc/navtest/trial.toml:ro
      - ./deploy/clients/base1.json5:/deploy/clients/base1.json5:ro
      - ./deploy/certs/ca.pem:/certs/ca.pem:ro
      - ./deploy/certs/clients/base1.pem:/certs/clients/base1.pem:ro
      - ./deploy/certs/clients/base1-key.pem:/certs/clients/base1-key.pem:ro
    healthcheck:
      test: [CMD, navtest, -q, health, --mode, client, --connect, "tls/router:7447",
             --no-default-endpoint, --zenoh-config, /deploy/clients/base1.json5, --key, navtest/demo/base/base1/status]
      <<: *healthcheck

  rover-1:
    <<: *navtest
    command: [rover, --trial, /etc/navtest/trial.toml, --id, r1, --sim,
      --journal, /data/journals/r1,
      --mode, client, --connect, "tls/router:7447", --no-default-endpoint,
      --zenoh-config, /deploy/clients/r1.json5]
    volumes:
      - ${NAVTEST_TRIAL_FILE:-./navtest/data/demo.toml}:/etc/navtest/trial.toml:ro
      - journals:/data/journals
      - ./deploy/clients/r1.json5:/deploy/clients/r1.json5:ro
      - ./deploy/certs/ca.pem:/certs/ca.pem:ro
      - ./deploy/certs/clients/r1.pem:/certs/clients/r1.pem:ro
      - ./deploy/certs/clients/r1-key.pem:/certs/clients/r1-key.pem:ro
    healthcheck:
      test: [CMD, navtest, -q, health, --mode, client, --connect, "tls/router:7447",
             --no-default-endpoint, --zenoh-config, /deploy/clients/r1.json5, --key, navtest/demo/rover/r1/status]
      <<: *healthcheck

  rover-2:
    <<: *navtest
    command: [rover, --trial, /etc/navtest/trial.toml, --id, r2, --sim,
      --journal, /data/journals/r2,
      --mode, client, --connect, "tls/router:7447", --no-default-endpoint,
      --zenoh-config, /deploy/clients/r2.json5]
    volumes:
      - ${NAVTEST_TRIAL_FILE:-./navtest/data/demo.toml}:/etc/navtest/trial.toml:ro
      - journals:/data/journals
      - ./deploy/clients/r2.json5:/deploy/clients/r2.json5:ro
      - ./deploy/certs/ca.pem:/certs/ca.pem:ro
      - ./deploy/certs/clients/r2.pem:/certs/clients/r2.pem:ro
      - ./deploy/certs/clients/r2-key.pem:/certs/clients/r2-key.pem:ro
    healthcheck:
      test: [CMD, navtest, -q, health, --mode, client, --connect, "tls/router:7447",
             --no-default-endpoint, --zenoh-config, /deploy/clients/r2.json5, --key, navtest/demo/rover/r2/status]
      <<: *healthcheck

  rover-3:
    <<: *navtest
    command: [rover, --trial, /etc/navtest/trial.toml, --id, r3, --sim,
      --journal, /data/journals/r3,
      --mode, client, --connect, "tls/router:7447", --no-default-endpoint,
      --zenoh-config, /deploy/clients/r3.json5]
    volumes:
      - ${NAVTEST_TRIAL_FILE:-./navtest/data/demo.toml}:/etc/navtest/trial.toml:ro
      - journals:/data/journals
      - ./deploy/clients/r3.json5:/deploy/clients/r3.json5:ro
      - ./deploy/certs/ca.pem:/certs/ca.pem:ro
      - ./deploy/certs/clients/r3.pem:/certs/clients/r3.pem:ro
      - ./deploy/certs/clients/r3-key.pem:/certs/clients/r3-key.pem:ro
    healthcheck:
      test: [CMD, navtest, -q, health, --mode, client, --connect, "tls/router:7447",
             --no-default-endpoint, --zenoh-config, /deploy/clients/r3.json5, --key, navtest/demo/rover/r3/status]
      <<: *healthcheck

  rover-4:
    <<: *navtest
    command: [rover, --trial, /etc/navtest/trial.toml, --id, r4, --sim,
      --journal, /data/journals/r4,
      --mode, client, --connect, "tls/router:7447", --no-default-endpoint,
      --zenoh-config, /deploy/clients/r4.json5]
    volumes:
      - ${NAVTEST_TRIAL_FILE:-./navtest/data/demo.toml}:/etc/navtest/trial.toml:ro
      - journals:/data/journals
      - ./deploy/clients/r4.json5:/deploy/clients/r4.json5:ro
      - ./deploy/certs/ca.pem:/certs/ca.pem:ro
      - ./deploy/certs/clients/r4.pem:/certs/clients/r4.pem:ro
      - ./deploy/certs/clients/r4-key.pem:/certs/clients/r4-key.pem:ro
    healthcheck:
      test: [CMD, navtest, -q, health, --mode, client, --connect, "tls/router:7447",
             --no-default-endpoint, --zenoh-config, /deploy/clients/r4.json5, --key, navtest/demo/rover/r4/status]
      <<: *healthcheck

  rover-5:
    <<: *navtest
    command: [rover, --trial, /etc/navtest/trial.toml, --id, r5, --sim,
      --journal, /data/journals/r5,
      --mode, client, --connect, "tls/router:7447", --no-default-endpoint,
      --zenoh-config, /deploy/clients/r5.json5]
    volumes:
      - ${NAVTEST_TRIAL_FILE:-./navtest/data/demo.toml}:/etc/navtest/trial.toml:ro
      - journals:/data/journals
      - ./deploy/clients/r5.json5:/deploy/clients/r5.json5:ro
      - ./deploy/certs/ca.pem:/certs/ca.pem:ro
      - ./deploy/certs/clients/r5.pem:/certs/clients/r5.pem:ro
      - ./deploy/certs/clients/r5-key.pem:/certs/clients/r5-key.pem:ro
    healthcheck:
      test: [CMD, navtest, -q, health, --mode, client, --connect, "tls/router:7447",
             --no-default-endpoint, --zenoh-config, /deploy/clients/r5.json5, --key, navtest/demo/rover/r5/status]
      <<: *healthcheck

  evaluator:
    <<: *navtest
    command: [evaluator, --trial, /etc/navtest/trial.toml, --id, evaluator, --out, /data/reports,
      --mode, client, --connect, "tls/router:7447", --no-default-endpoint,
      --zenoh-config, /deploy/clients/evaluator.json5]
    volumes:
      - ${NAVTEST_TRIAL_FILE:-./navtest/data/demo.toml}:/etc/navtest/trial.toml:ro
      - reports:/data/reports
      - ./deploy/clients/evaluator.json5:/deploy/clients/evaluator.json5:ro
      - ./deploy/certs/ca.pem:/certs/ca.pem:ro
      - ./deploy/certs/clients/evaluator.pem:/certs/clients/evaluator.pem:ro
      - ./deploy/certs/clients/evaluator-key.pem:/certs/clients/evaluator-key.pem:ro
    healthcheck:
      test: [CMD, navtest, -q, health, --mode, client, --connect, "tls/router:7447",
             --no-default-endpoint, --zenoh-config, /deploy/clients/evaluator.json5, --key, navtest/demo/evaluator/evaluator/status]
      <<: *healthcheck

  recorder:
    <<: *navtest
    command: [record, --trial, /etc/navtest/trial.toml, -o, /data/recordings/trial.mcap,
      --rotate-min, "60",
      --mode, client, --connect, "tls/router:7447", --no-default-endpoint,
      --zenoh-config, /deploy/clients/recorder.json5]
    volumes:
      - ${NAVTEST_TRIAL_FILE:-./navtest/data/demo.toml}:/etc/navtest/trial.toml:ro
      - recordings:/data/recordings
      - ./deploy/clients/recorder.json5:/deploy/clients/recorder.json5:ro
      - ./deploy/certs/ca.pem:/certs/ca.pem:ro
      - ./deploy/certs/clients/recorder.pem:/certs/clients/recorder.pem:ro
      - ./deploy/certs/clients/recorder-key.pem:/certs/clients/recorder-key.pem:ro
    healthcheck:
      # healthy while the recording keeps growing (chunks are flushed every few seconds)
      test: [CMD, navtest, -q, health, --fresh, /data/recordings, --max-age, "60"]
      <<: *healthcheck

  viewer:
    <<: *navtest
    # inside its container the viewer must listen on all of the container's interfaces for the
    # port mapping to reach it; the host publishes it on 127.0.0.1 only (viser has no login):
    # reach it remotely through an SSH tunnel or an authenticating proxy (docs/viewer.md)
    command: [viewer, --trial, /etc/navtest/trial.toml, --host, 0.0.0.0, --port, "8080",
      --mode, client, --connect, "tls/router:7447", --no-default-endpoint,
      --zenoh-config, /deploy/clients/viewer.json5]
    ports:
      - "127.0.0.1:8080:8080/tcp"
    volumes:
      - ${NAVTEST_TRIAL_FILE:-./navtest/data/demo.toml}:/etc/navtest/trial.toml:ro
      - ./deploy/clients/viewer.json5:/deploy/clients/viewer.json5:ro
      - ./deploy/certs/ca.pem:/certs/ca.pem:ro
      - ./deploy/certs/clients/viewer.pem:/certs/clients/viewer.pem:ro
      - ./deploy/certs/clients/viewer-key.pem:/certs/clients/viewer-key.pem:ro
    healthcheck:
      test: [CMD, navtest, -q, health, --url, "http://127.0.0.1:8080/"]
      <<: *healthcheck

networks:
  trial: {}

volumes:
  recordings: {}
  reports: {}
  journals: {}
