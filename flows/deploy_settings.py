"""Names shared by the deployment files and the code.

``docker-compose.yml`` (and ``Dockerfile``) and the Python code agree through these
constants: the environment variable names the code reads, the store root inside the
containers, and the service ports. ``tests/test_compose.py`` checks the compose file
against them; change a value here and in the compose file together.
"""

from __future__ import annotations

# The dashboard reads these two without importing flows/: they live in storage/.
from storage.settings import DASHBOARD_PORT, STORE_ROOT_ENV  # noqa: F401 - re-exported

#: Environment variable holding the Dask scheduler address (``tcp://host:port``) that
#: flows submit their chunk tasks to; unset means a temporary LocalCluster.
DASK_ADDRESS_ENV = "MPC_FACTORY_DASK_ADDRESS"

#: Where the shared ``stores`` volume is mounted in the containers.
DEFAULT_CONTAINER_STORE_ROOT = "/data/stores"

#: Prefect server API / UI port.
PREFECT_PORT = 4200

#: Dask scheduler port.
DASK_SCHEDULER_PORT = 8786

#: Cron schedule of the ``generate-nightly`` deployment (02:00 in its timezone).
DEFAULT_NIGHTLY_CRON = "0 2 * * *"

#: Root of the deployments' default stores when neither ``--store-root`` nor the environment sets one.
DEFAULT_STORE_ROOT = "runs"
