import textwrap

import numpy as np
import pytest

from optimal_control.campaign import CampaignSpec
from plants.model import PlantModel, available_models, get_model
from storage.store import TrajectoryStore
from tasks.solving import solve_chunk


def test_registry_lists_the_builtin_models():
    assert {"parallel_reactor", "van_der_pol"} <= set(available_models())


def test_reactor_is_the_papers(reactor):
    assert reactor.input_lower == (0.049,) and reactor.input_upper == (0.449,)
    assert reactor.dt == 0.02 and reactor.horizon == 250
    assert reactor.x0_lower == (1e-4, 1e-4, 1e-4) and reactor.x0_upper == (0.5, 0.2, 0.25)
    assert reactor.w_nominal == (1e4, 400.0, 0.55) and reactor.w_sigma == (0.33, 0.33, 0.33)
    assert reactor.output_names == ("x2",)


def test_unknown_model_names_the_known_ones():
    with pytest.raises(ValueError, match=r"model: unknown model 'nope'; registered models are \["):
        get_model("nope")


def test_inconsistent_model_is_rejected():
    reactor = get_model("parallel_reactor")
    fields = {f: getattr(reactor, f) for f in reactor.__dataclass_fields__}
    with pytest.raises(ValueError, match="w_nominal has 2 entries, expected 3"):
        PlantModel(**{**fields, "name": "broken", "w_nominal": (1.0, 2.0)})


USER_PLANT = """
import casadi as ca
from plants.model import PlantModel

TANK = PlantModel(
    name="user_tank",
    description="a leaking tank with an uncertain outflow coefficient",
    state_names=("level",), input_names=("inflow",), output_names=("level",),
    param_names=("k",),
    dynamics=lambda x, u, w: u[0] - w[0] * ca.sqrt(x[0] + 1e-6),
    output=lambda x, u, w: x[0],
    stage_cost=lambda x, u, w: 0.1 * ((x[0] - 1.0) ** 2 + 0.01 * u[0] ** 2),
    input_lower=(0.0,), input_upper=(2.0,),
    x0_lower=(0.2,), x0_upper=(1.5,),
    w_nominal=(0.5,), w_sigma=(0.2,),
    dt=0.1, horizon=15, state_lower=(0.0,), state_upper=(10.0,),
)
"""


def test_a_user_adds_a_plant_by_writing_one_file(tmp_path, monkeypatch):
    (tmp_path / "my_plant.py").write_text(textwrap.dedent(USER_PLANT))
    monkeypatch.syspath_prepend(str(tmp_path))
    spec = CampaignSpec(model="my_plant:TANK", n_scenarios=3, seed=1)
    store = TrajectoryStore.create(str(tmp_path / "tank.zarr"), spec, chunk_size=3)
    summary = solve_chunk(store.url, 0)
    assert summary["solved"] == 3
    ds = store.dataset()
    assert list(ds["state"].values) == ["level"] and ds.sizes["time"] == 16
    # The optimum drives the level towards 1 from wherever it starts.
    assert np.all(np.abs(ds["x"].values[:, -1, 0] - 1.0) < np.abs(ds["x0"].values[:, 0] - 1.0) + 1e-9)
