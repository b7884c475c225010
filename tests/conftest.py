import os

import pytest

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")


@pytest.fixture(scope="session")
def reactor():
    from control.model import get_model

    return get_model("parallel_reactor")


@pytest.fixture(scope="session")
def van_der_pol():
    from control.model import get_model

    return get_model("van_der_pol")
