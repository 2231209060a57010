import copy
import json

import jax
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import crowdsim
from crowdsim import rollout
from crowdsim.demand import (
    DAYS,
    DEFAULT_DEMAND,
    TIMES,
    DemandError,
    count_pmf,
    day_index,
    parse_demand,
    time_index,
)

MON, FRI, SAT, SUN = 0, 4, 5, 6
T07, T09, T11, T13, T15, T17, T19 = range(7)


@pytest.fixture(scope="module")
def profiles():
    return crowdsim.load_demand().profiles


def test_profiles_encode_the_papers_assumptions(profiles):
    for kind in ("commercial", "parking"):
        p = profiles[kind]
        for d in range(5):  # weekdays surge at 9:00 and 17:00
            assert min(p[d, T09], p[d, T17]) > max(p[d, T07], p[d, T11], p[d, T13], p[d, T15])
        assert p[:5].mean() > 1.5 * p[5:].mean()
    mall = profiles["mall"]
    assert np.all(mall[:, T19] > mall[:, T07])  # busier towards the evening
    assert mall[SAT, T19] == mall.max()  # the Saturday night surge
    bazaar = profiles["bazaar"]
    assert bazaar[5:].mean() > 1.5 * bazaar[:5].mean()


def test_count_pmf_is_a_distribution_with_the_profile_mean():
    for n, p in [(0, 0.3), (8, 0.0), (30, 0.85), (80, 0.95), (50, 1.0)]:
        pmf = count_pmf(n, p)
        assert pmf.shape == (n + 1,)
        assert abs(pmf.sum() - 1.0) < 1e-12
        assert abs((np.arange(n + 1) * pmf).sum() - n * p) < 1e-9


@given(st.integers(0, 6), st.sampled_from(TIMES))
def test_day_and_time_parsing(d, t):
    assert day_index(DAYS[d]) == d
    assert day_index(DAYS[d].upper()) == d
    assert TIMES[time_index(t)] == t
    assert time_index(t.lstrip("0")) == time_index(t)


@pytest.mark.parametrize("bad", ["Funday", 7, -1, True, None, "Mo"])
def test_bad_day(bad):
    with pytest.raises(DemandError, match="day"):
        day_index(bad)


@pytest.mark.parametrize("bad", ["08:00", "25:00", "7:30", 8, "noon", None])
def test_bad_time(bad):
    with pytest.raises(DemandError, match="time"):
        time_index(bad)


def test_demand_validation():
    doc = json.loads(DEFAULT_DEMAND.read_text())
    bad = copy.deepcopy(doc)
    bad["profiles"]["mall"][5][6] = 1.5
    with pytest.raises(DemandError, match=r"profiles.mall\[Sat\]\[19:00\].*1.5"):
        parse_demand(bad)
    bad = copy.deepcopy(doc)
    del bad["profiles"]["bazaar"]
    with pytest.raises(DemandError, match="profiles.bazaar"):
        parse_demand(bad)
    bad = copy.deepcopy(doc)
    bad["profiles"]["residential"] = [[0.1] * 7] * 6
    with pytest.raises(DemandError, match="shape"):
        parse_demand(bad)


def test_spawn_counts_follow_the_profile():
    """Mean drawn count per landmark matches max * profile within 4 standard errors."""
    town = crowdsim.load_town()
    demand = crowdsim.load_demand()
    world = rollout.build_world(town, demand, rollout.SimConfig())
    n = 4000
    path, day, time = 0, MON, T17
    keys = jax.random.split(jax.random.key(7), n)
    init = jax.jit(jax.vmap(lambda k: rollout.init_run(k, path, day, time, world)[1]))
    peds = init(keys)
    group = np.asarray(peds.group)
    active = np.asarray(peds.active)
    slots = np.asarray(world.slot_group[path])
    presence = demand.presence_probability(town)[:, day, time]
    for lm in np.unique(slots[slots >= 0]):
        counts = np.sum(active & (group == lm) & (slots >= 0), axis=1)
        m = town.landmarks[lm].max_pedestrians
        p = presence[lm]
        se = np.sqrt(m * p * (1 - p) / n) + 1e-9
        assert abs(counts.mean() - m * p) < 4 * se, (lm, counts.mean(), m * p)
        assert counts.max() <= m
