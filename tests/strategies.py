"""The hypothesis strategies of the property tests, in one place (as ``xarray.testing.strategies``):
what a campaign's draws, a store's chunkings and a sweep's costs may be."""

import numpy as np
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

#: A campaign seed and a scenario id: the sampler's stream is SeedSequence([seed, id]).
seeds = st.integers(min_value=0, max_value=2**32 - 1)
scenario_ids = st.integers(min_value=0, max_value=10**6)


@st.composite
def cost_sets(draw, max_scenarios: int = 30):
    """(J*, J_base, J) for n scenarios: negative costs like the reactor's, the baseline and
    the controller no better than J* by more than a few per cent."""
    n = draw(st.integers(min_value=2, max_value=max_scenarios))
    unit = st.floats(min_value=0.0, max_value=0.3, allow_nan=False)
    j_star = draw(arrays(np.float64, n, elements=st.floats(min_value=-50.0, max_value=-1.0)))
    base_gap = draw(arrays(np.float64, n, elements=unit))
    gap = draw(arrays(np.float64, n, elements=unit))
    return j_star, j_star * (1 - base_gap), j_star * (1 - gap)


@st.composite
def chunkings_and_orders(draw, n_scenarios: int):
    """A chunk size (beyond n: one chunk of every scenario) and an order of its chunks."""
    chunk_size = draw(st.integers(1, n_scenarios + 2))
    n_chunks = -(-n_scenarios // chunk_size)
    return chunk_size, draw(st.permutations(range(n_chunks)))


@st.composite
def chunkings_orders_and_writers(draw, n_scenarios: int, max_writers: int = 4):
    """:func:`chunkings_and_orders` and a number of concurrent writers."""
    chunk_size, order = draw(chunkings_and_orders(n_scenarios))
    return chunk_size, order, draw(st.integers(1, max_writers))


@st.composite
def windows_and_chunks(draw, horizon: int):
    """A training window (M, m) in range for ``horizon`` and a (scenario, time) chunking."""
    M = draw(st.integers(min_value=0, max_value=horizon - 1))
    m = draw(st.integers(min_value=1, max_value=horizon - M))
    return M, m, draw(st.integers(1, 10)), draw(st.integers(1, horizon + 1))
