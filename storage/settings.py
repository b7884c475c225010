"""Names that the stores' readers (the dashboard) and the deployment files share.

Kept here, below ``flows/``, so the dashboard reads them without importing the
orchestration layer; ``flows/deploy_settings.py`` re-exports them for the compose
checks (``tests/test_compose.py``).
"""

from __future__ import annotations

#: Environment variable holding the directory (or fsspec URL) under which stores live.
STORE_ROOT_ENV = "MPC_FACTORY_STORE_ROOT"

#: Dashboard (Panel) port.
DASHBOARD_PORT = 5006
