# The distributed mpc-data-factory stack:
#
#   postgres        Prefect's database
#   prefect-server  Prefect API + UI (and its scheduler / late-run services), :4200
#   dask-scheduler  Dask scheduler :8786, its dashboard :8787
#   dask-worker     Dask workers (replicas; one process, one thread each: IPOPT/MUMPS
#                   is not thread-safe), write their chunks into the `stores` volume
#   runner          `mpc-factory serve`: serves every flow's deployment (and the nightly
#                   schedule); its flow runs submit their chunk tasks to dask-scheduler
#   dashboard       the Panel dashboard over the stores, :5006
#
#   cp .env.example .env                and set the credentials in it (.env is git-ignored)
#   docker compose up --build -d        then open http://localhost:4200 (user:password of
#                                       PREFECT_AUTH_STRING)
#   docker compose up -d --scale dask-worker=8
#
# Safe by default (docs/reliability.md): ports are published on 127.0.0.1 only; set
# MPC_FACTORY_PUBLISH_ADDRESS=0.0.0.0 in .env to open the Prefect UI/API, the Dask
# dashboard and the dashboard to the network deliberately (and MPC_FACTORY_DASHBOARD_ORIGIN
# to the host:port the browsers use). The Dask scheduler (8786) is never published:
# whoever reaches it runs code on the workers, which hold the stores read-write; only
# the services of this file reach it. The Prefect API asks for basic auth; credentials
# come from .env, and compose refuses to start without them or with the placeholders
# of .env.example (the credentials-check service).
#
# Names, paths and ports agree with flows/deploy_settings.py; tests/test_compose.py
# checks this file against the code without a Docker engine.

x-factory-image: &factory-image
  image: mpc-data-factory:0.1.0
  build:
    context: .
    dockerfile: Dockerfile

services:
  # Refuses the placeholder credentials of .env.example (a required variable refuses only
  # unset ones): the stack's roots below start only once this check has succeeded.
  credentials-check:
    <<: *factory-image
    command: python -m flows.credentials
    environment:
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env (copy .env.example)}
      PREFECT_AUTH_STRING: ${PREFECT_AUTH_STRING:?set PREFECT_AUTH_STRING in .env (copy .env.example)}
    restart: "no"

  postgres:
    image: postgres:16
    depends_on:
      credentials-check:
        condition: service_completed_successfully
    environment:
      POSTGRES_USER: ${POSTGRES_USER:?set POSTGRES_USER in .env (copy .env.example)}
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env (copy .env.example)}
      POSTGRES_DB: ${POSTGRES_DB:-prefect}
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U \"$$POSTGRES_USER\" -d \"$$POSTGRES_DB\""]
      interval: 5s
      timeout: 5s
      retries: 20
    restart: unless-stopped

  prefect-server:
    <<: *factory-image
    command: prefect server start --host 0.0.0.0 --port 4200
    environment:
      PREFECT_API_DATABASE_CONNECTION_URL: postgresql+asyncpg://${POSTGRES_USER}:${POSTGRES_PASSWORD}@postgres:5432/${POSTGRES_DB:-prefect}
      PREFECT_SERVER_ANALYTICS_ENABLED: "false"
      # Basic auth on the API and the UI ("user:password"); /api/health stays open for the
      # healthcheck below. Every client (runner, workers) sends the same string.
      PREFECT_SERVER_API_AUTH_STRING: ${PREFECT_AUTH_STRING:?set PREFECT_AUTH_STRING in .env (copy .env.example)}
      # The UI runs in the user's browser, which reaches the API through the published port.
      PREFECT_UI_API_URL: ${PREFECT_UI_API_URL:-http://localhost:4200/api}
    ports:
      - "${MPC_FACTORY_PUBLISH_ADDRESS:-127.0.0.1}:4200:4200"
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://localhost:4200/api/health', timeout=4)"]
      interval: 5s
      timeout: 5s
      retries: 30
      start_period: 20s
    restart: unless-stopped

  dask-scheduler:
    <<: *factory-image
    command: dask scheduler --host 0.0.0.0 --port 8786 --dashboard-address :8787
    depends_on:
      credentials-check:
        condition: service_completed_successfully
    # 8786 is not published: only the runner and the workers, on this file's network, reach it.
    ports:
      - "${MPC_FACTORY_PUBLISH_ADDRESS:-127.0.0.1}:8787:8787"
    restart: unless-stopped

  dask-worker:
    <<: *factory-image
    command: dask worker tcp://dask-scheduler:8786 --nworkers 1 --nthreads 1
    environment:
      MPC_FACTORY_STORE_ROOT: /data/stores
      PREFECT_SERVER_ANALYTICS_ENABLED: "false"
      # Tasks running in the workers report their states to the Prefect server.
      PREFECT_API_URL: http://prefect-server:4200/api
      PREFECT_API_AUTH_STRING: ${PREFECT_AUTH_STRING:?set PREFECT_AUTH_STRING in .env (copy .env.example)}
    volumes:
      - stores:/data/stores
    depends_on:
      - dask-scheduler
    deploy:
      replicas: 2
    restart: unless-stopped

  runner:
    <<: *factory-image
    command: mpc-factory serve
    environment:
      PREFECT_API_URL: http://prefect-server:4200/api
      PREFECT_API_AUTH_STRING: ${PREFECT_AUTH_STRING:?set PREFECT_AUTH_STRING in .env (copy .env.example)}
      PREFECT_SERVER_ANALYTICS_ENABLED: "false"
      MPC_FACTORY_DASK_ADDRESS: tcp://dask-scheduler:8786
      MPC_FACTORY_STORE_ROOT: /data/stores
    volumes:
      - stores:/data/stores
    depends_on:
      prefect-server:
        condition: service_healthy
      dask-scheduler:
        condition: service_started
    restart: unless-stopped

  dashboard:
    <<: *factory-image
    # Websocket connections only from the page as the browser addresses it (localhost:5006
    # through the loopback port); set MPC_FACTORY_DASHBOARD_ORIGIN=host:port when opening it.
    command: mpc-factory dashboard --port 5006 --address 0.0.0.0 --allow-websocket-origin ${MPC_FACTORY_DASHBOARD_ORIGIN:-localhost:5006} --allow-websocket-origin 127.0.0.1:5006
    depends_on:
      credentials-check:
        condition: service_completed_successfully
    environment:
      MPC_FACTORY_STORE_ROOT: /data/stores
    volumes:
      - stores:/data/stores:ro
    ports:
      - "${MPC_FACTORY_PUBLISH_ADDRESS:-127.0.0.1}:5006:5006"
    restart: unless-stopped

volumes:
  postgres-data:
  stores:
