"""Names shared by the deployment files and the code.

``docker-compose.yml`` (and ``Dockerfile``) and the Python code agree through these
constants: the environment variable names the code reads, the store root inside the
containers, and the service ports. ``tests/test_compose.py`` checks the compose file
against them; change a value here and in the compose file together.
"""

from __future__ import annotations

#: Environment variable holding the Dask scheduler address (``tcp://host:port``) that
#: flows submit their chunk tasks to; unset means a temporary LocalCluster.
DASK_ADDRESS_ENV = "MPC_FACTORY_DASK_ADDRESS"

#: Environment variable holding the directory (or fsspec URL) under which stores live.
STORE_ROOT_ENV = "MPC_FACTORY_STORE_ROOT"

#: Where the shared ``stores`` volume is mounted in the containers.
DEFAULT_CONTAINER_STORE_ROOT = "/data/stores"

#: Prefect server API / UI port.
PREFECT_PORT = 4200

#: Dask scheduler port.
DASK_SCHEDULER_PORT = 8786

#: Dashboard (Panel) port.
DASHBOARD_PORT = 5006
