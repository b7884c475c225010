# One image for every mpc-data-factory service of docker-compose.yml: the Prefect
# server, the Dask scheduler and workers, the deployment runner and the dashboard.
FROM python:3.11-slim

# gcc is needed at run time, not only to build wheels: the OCP solver compiles its
# CasADi functions with gcc inside the Dask workers.
RUN apt-get update \
    && apt-get install -y --no-install-recommends build-essential \
    && rm -rf /var/lib/apt/lists/*

ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PREFECT_SERVER_ANALYTICS_ENABLED=false \
    MPC_FACTORY_STORE_ROOT=/data/stores

WORKDIR /opt/mpc-data-factory

# The project with its dependencies pinned to the tested lock (constraints.txt), so
# the containers run the versions the test suite ran. .dockerignore keeps .venv,
# .git and local stores out of the context.
COPY . .
RUN pip install -c constraints.txt .

# An unprivileged user that owns the store root: a named volume mounted there
# starts with this ownership. Generated CasADi code goes to the user's home.
RUN useradd --create-home --uid 1000 factory \
    && mkdir -p /data/stores \
    && chown factory:factory /data/stores
USER factory
WORKDIR /home/factory

# No ENTRYPOINT: each compose service gives its whole command (mpc-factory, dask,
# prefect). Alone, the image serves the deployments.
CMD ["mpc-factory", "serve"]
