# An fdir deployment on one host: a Zenoh router, a fleet of satellites and its estimator,
# two diagnosis shards sharing one PostgreSQL store, and the API. Every process is a client
# of the router, logged in with its own user (docker/make-secrets.sh writes the secrets).
#   docker/make-secrets.sh && docker compose -f docker/compose.yaml up --build
# The README's "Deploying" says how to run the processes on several machines instead.
name: fdir

x-fdir: &fdir
  image: fdir:latest
  build: { context: .., dockerfile: docker/Dockerfile }
  restart: unless-stopped
  read_only: true
  tmpfs: [/tmp]
  depends_on: [zenoh-router]

x-store: &store
  environment:
    # libpq's own variable; --db names the server, the user and the database
    PGPASSWORD: ${POSTGRES_PASSWORD:?run docker/make-secrets.sh first}

services:
  zenoh-router:
    <<: *fdir
    depends_on: []
    command:
      - fdir
      - router
      - --config
      - /etc/fdir/zenoh-router.json5
      - --cfg
      - 'transport/auth/usrpwd/dictionary_file:"/run/secrets/zenoh-credentials"'
    configs:
      - { source: zenoh-router, target: /etc/fdir/zenoh-router.json5 }
    secrets: [zenoh-credentials]
    # published for processes on other machines (the README's "Deploying")
    ports: ["7447:7447"]

  # The fleet: one process flies every satellite at real speed, five of each scenario spread
  # along its orbit (`--fleet 5`: 20 satellites; a scenario's [fleet] table says more, see
  # docs/scenarios.md); the estimator is given the same scenarios and fleet.
  satellite:
    <<: *fdir
    command:
      - fdir
      - satellite
      - --scenario
      - /opt/fdir/scenarios/nominal.toml
      - --scenario
      - /opt/fdir/scenarios/sun_reflection.toml
      - --scenario
      - /opt/fdir/scenarios/panel_dipole.toml
      - --scenario
      - /opt/fdir/scenarios/bias.toml
      - --fleet
      - "5"
      - --speed
      - "1"
      - --mode
      - client
      - --zenoh-config
      - /run/secrets/zenoh-satellite.json5
      - --log-format
      - json
    # zenoh picks a config's format by its file name
    secrets: [{ source: zenoh-satellite, target: zenoh-satellite.json5 }]

  estimator:
    <<: *fdir
    command:
      - fdir
      - estimator
      - --scenario
      - /opt/fdir/scenarios/nominal.toml
      - --scenario
      - /opt/fdir/scenarios/sun_reflection.toml
      - --scenario
      - /opt/fdir/scenarios/panel_dipole.toml
      - --scenario
      - /opt/fdir/scenarios/bias.toml
      - --fleet
      - "5"
      - --recovery
      - reset
      - --mode
      - client
      - --zenoh-config
      - /run/secrets/zenoh-estimator.json5
      - --log-format
      - json
    # zenoh picks a config's format by its file name
    secrets: [{ source: zenoh-estimator, target: zenoh-estimator.json5 }]

  diagnose-1:
    <<: [*fdir, *store]
    depends_on: { zenoh-router: { condition: service_started }, postgres: { condition: service_healthy } }
    command:
      - fdir
      - diagnose
      - --db
      - postgresql://fdir@postgres:5432/fdir
      - --create-db
      - --shard
      - 1/2
      - --mode
      - client
      - --zenoh-config
      - /run/secrets/zenoh-diagnose.json5
      - --log-format
      - json
    # zenoh picks a config's format by its file name
    secrets: [{ source: zenoh-diagnose, target: zenoh-diagnose.json5 }]

  diagnose-2:
    <<: [*fdir, *store]
    depends_on: { zenoh-router: { condition: service_started }, postgres: { condition: service_healthy } }
    command:
      - fdir
      - diagnose
      - --db
      - postgresql://fdir@postgres:5432/fdir
      - --create-db
      - --shard
      - 2/2
      - --mode
      - client
      - --zenoh-config
      - /run/secrets/zenoh-diagnose.json5
      - --log-format
      - json
    # zenoh picks a config's format by its file name
    secrets: [{ source: zenoh-diagnose, target: zenoh-diagnose.json5 }]

  api:
    <<: [*fdir, *store]
    depends_on: { postgres: { condition: service_healthy } }
    command:
      - fdir
      - api
      - --db
      - postgresql://fdir@postgres:5432/fdir
      - --create-db
      - --host
      - 0.0.0.0
      - --port
      - "8000"
      - --token-file
      - /run/secrets/api-token
      - --log-format
      - json
    secrets: [api-token]
    ports: ["127.0.0.1:8000:8000"]

  postgres:
    image: postgres:16
    restart: unless-stopped
    environment:
      POSTGRES_USER: fdir
      POSTGRES_DB: fdir
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?run docker/make-secrets.sh first}
    volumes: [postgres-data:/var/lib/postgresql/data]
    healthcheck:
      test: [CMD, pg_isready, -U, fdir, -d, fdir]
      interval: 2s
      timeout: 2s
      retries: 30

configs:
  zenoh-router: { file: ./zenoh-router.json5 }

secrets:
  zenoh-credentials: { file: ./secrets/credentials.txt }
  zenoh-satellite: { file: ./secrets/zenoh-satellite.json5 }
  zenoh-estimator: { file: ./secrets/zenoh-estimator.json5 }
  zenoh-diagnose: { file: ./secrets/zenoh-diagnose.json5 }
  api-token: { file: ./secrets/api-token }

volumes:
  postgres-data:
