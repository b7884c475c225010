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


def test_cstr_is_do_mpcs_klatt_engell_reactor(cstr):
    """The constants, bounds and uncertainty of do-mpc's examples/CSTR (Q in MJ/h)."""
    from plants.models import cstr as module

    assert (module.K0_AB, module.K0_BC, module.K0_AD) == (1.287e12, 1.287e12, 9.043e9)
    assert (module.E_AB, module.E_AD, module.H_AD, module.C_A0) == (9758.3, 8560.0, -41.85, 5.1)
    assert cstr.input_lower == (5.0, -8.5) and cstr.input_upper == (100.0, 0.0)
    assert cstr.dt == 0.005 and cstr.n_u == 2 and cstr.output_names == ("T_R", "T_K")
    # do-mpc's robust scenarios alpha in {0.95, 1.05}, beta in {0.9, 1.1} are +-1 sigma.
    assert cstr.w_nominal == (1.0, 1.0) and cstr.w_sigma == (0.05, 0.1)
    assert cstr.input_bins is None and cstr.learner == "rf_regressor"
    sizes = cstr.study_sizes
    assert sizes.M + max(sizes.m_values) <= cstr.horizon


def test_the_reactors_study_sizes_are_the_papers(reactor):
    sizes = reactor.study_sizes
    assert (sizes.scenarios("quick"), sizes.scenarios("paper")) == ((200, 60), (500, 100))
    assert sizes.M == 10 and sizes.m_values == (10, 50, 100, 150, 200)
    assert reactor.learner == "rf_classifier"


def test_per_input_classes_label_each_combination_and_decode_it():
    from plants.labels import InputBins, PerInputBins, bins_from_dict

    bins = PerInputBins((InputBins((0.5,), (0.0, 1.0)), InputBins((-1.0, 1.0), (-2.0, 0.0, 2.0))))
    u = np.array([[0.1, -3.0], [0.9, 0.2], [0.2, 5.0], [1.0, -1.0]])
    labels = bins.label(u)
    np.testing.assert_array_equal(labels, [1, 5, 3, 4])
    np.testing.assert_array_equal(bins.classes, np.arange(1, 7))
    np.testing.assert_array_equal(bins.inputs(labels), [[0.0, -2.0], [1.0, 0.0], [0.0, 2.0], [1.0, -2.0]])
    assert bins_from_dict(bins.to_dict()) == bins


def test_a_plant_with_study_sizes_beyond_its_horizon_is_refused():
    from plants.model import PlantSizes

    fields = {f: getattr(get_model("van_der_pol"), f) for f in get_model("van_der_pol").__dataclass_fields__}
    with pytest.raises(ValueError, match=r"sizes.M \+ max\(sizes.m_values\) must be <= horizon = 40, got 10 \+ 200"):
        PlantModel(**{**fields, "name": "too_long", "sizes": PlantSizes()})
