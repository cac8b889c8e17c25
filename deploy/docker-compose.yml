# quaketag scale-out topology: zenoh router, PostgreSQL, the API (ingest + REST), two workers,
# and a phone-fleet replay (profile "demo"). See deploy/README.md.
#
#   QUAKETAG_ADMIN_KEY=change-me docker compose -f deploy/docker-compose.yml up -d --build
#   QUAKETAG_ADMIN_KEY=change-me docker compose -f deploy/docker-compose.yml --profile demo up replay
#
# The replay registers its phones just before it sends their recording, so they are on
# probation (pipeline/probation.py) and its building is tagged unknown; start the services
# with QUAKETAG_PROBATION_S=0 for a demo.
#
# tests/service/test_scale_out.py starts the same commands and environment as local processes.

name: quaketag

x-quaketag-env: &quaketag-env
  QUAKETAG_DATABASE_URL: postgresql+psycopg://quaketag:quaketag@postgres:5432/quaketag
  QUAKETAG_ADMIN_KEY: ${QUAKETAG_ADMIN_KEY:-quaketag-dev-admin-key}
  QUAKETAG_PROBATION_S: ${QUAKETAG_PROBATION_S:-86400}

x-quaketag-image: &quaketag-build
  context: ..
  dockerfile: deploy/Dockerfile
  target: service

services:
  zenoh:
    image: eclipse/zenoh:1.10.2  # the zenoh-python release the service is built with
    command: ["-c", "/etc/zenoh/zenoh-router.json5"]
    volumes:
      - ./zenoh-router.json5:/etc/zenoh/zenoh-router.json5:ro
    ports:
      - "7447:7447"
    restart: unless-stopped

  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: quaketag
      POSTGRES_PASSWORD: quaketag
      POSTGRES_DB: quaketag
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U quaketag -d quaketag"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  api:
    build: *quaketag-build
    image: quaketag:latest
    command: ["quaketag", "api", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      <<: *quaketag-env
      QUAKETAG_ZENOH_CONNECT: tcp/zenoh:7447
      # peers that reach the router learn this endpoint by gossip and connect to it directly
      # (a zenoh 1.x router does not forward between two peers); see deploy/README.md
      QUAKETAG_ZENOH_LISTEN: tcp/0.0.0.0:7447
    ports:
      - "8000:8000"
    depends_on:
      postgres:
        condition: service_healthy
      zenoh:
        condition: service_started
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2).status != 200)"
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 20s
    restart: unless-stopped

  worker:
    image: quaketag:latest
    command: ["quaketag", "worker"]
    environment:
      <<: *quaketag-env
      QUAKETAG_WORKER_LEASE_S: "15"
      QUAKETAG_WORKER_POLL_S: "0.5"
      QUAKETAG_WORKER_HEARTBEAT_FILE: /tmp/quaketag-worker.alive
    deploy:
      replicas: 2
    depends_on:
      api:
        condition: service_healthy
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import os, sys, time; sys.exit(time.time() - os.path.getmtime('/tmp/quaketag-worker.alive') > 30)"
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 30s
    restart: unless-stopped

  replay:
    profiles: ["demo"]
    build:
      context: ..
      dockerfile: deploy/Dockerfile
      target: sim
    image: quaketag-sim:latest
    command:
      - sh
      - -c
      - >-
        quaketag simulate --ground-motion stochastic:seed=7,pga_g=0.35,duration_s=25
        --building /src/clients/sim/buildings/demo-4story.json --phones-per-floor 2 --seed 7
        --out /tmp/demo-hall --quiet
        && quaketag replay /tmp/demo-hall --transport zenoh --api http://api:8000
        --zenoh-connect tcp/zenoh:7447 --speed 1
    environment:
      QUAKETAG_ADMIN_KEY: ${QUAKETAG_ADMIN_KEY:-quaketag-dev-admin-key}
    depends_on:
      api:
        condition: service_healthy
      zenoh:
        condition: service_started

volumes:
  pgdata:
