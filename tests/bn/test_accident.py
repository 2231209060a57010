"""The accident network: documented monotonicity, the documented formula, discretisers."""

import itertools
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import bn
from bn import accident as acc
from tests.bn.helpers import brute_force_joint


@pytest.fixture(scope="module")
def net():
    return acc.load_accident_network()


@pytest.fixture(scope="module")
def table():
    return acc.accident_table(dtype=np.float64)


def test_shipped_network_shape(net, table):
    assert acc.ACCIDENT_BIF.is_file()
    assert [net.cardinality(v) for v in acc.INPUTS] == [4, 2, 4, 4]
    assert net.states["Weather"] == acc.WEATHERS
    assert net.states["Night"] == ("false", "true")
    hidden = set(net.variables) - set(acc.INPUTS) - {"Accident"}
    assert hidden == {"Visibility", "RoadSurface", "Traffic"}
    assert net.parents["Accident"] == ("Pedestrians", "Visibility", "RoadSurface", "Traffic")
    assert table.shape == (4, 2, 4, 4)
    t32 = acc.accident_table()
    assert t32.dtype == np.float32 and t32.shape == (4, 2, 4, 4)
    np.testing.assert_allclose(t32, table, rtol=1e-6)
    assert np.all((table > 0) & (table < 1))


def test_table_matches_brute_force_enumeration(net, table):
    names, joint = brute_force_joint(net)
    keep = [names.index(v) for v in (*acc.INPUTS, "Accident")]
    marg = joint.sum(axis=tuple(i for i in range(len(names)) if i not in keep))
    marg = np.moveaxis(marg, np.argsort(np.argsort(keep)), range(len(keep)))
    ref = marg[..., 1] / marg.sum(axis=-1)
    np.testing.assert_allclose(table, ref, rtol=1e-12)


def test_table_matches_batched_posterior(net, table, x64):
    idx = np.array(list(np.ndindex(table.shape)))
    ev = {v: idx[:, i] for i, v in enumerate(acc.INPUTS)}
    post = np.asarray(bn.posterior(net, "Accident", ev))[:, net.state_index("Accident", "yes")]
    np.testing.assert_allclose(post, table[tuple(idx.T)], atol=1e-14)


def test_table_follows_the_formula_documented_in_the_bif_file(net, table):
    # constants copied from the header of bn/data/accident.bif
    base, a_ped = 0.005, np.array([1.0, 2.5, 5.0, 9.0])
    a_vis, a_road, a_traffic = np.array([1.0, 1.8, 3.2]), np.array([1.0, 1.6]), np.array(
        [1.0, 1.2, 1.45])
    vis, road, traffic = net.cpts["Visibility"], net.cpts["RoadSurface"], net.cpts["Traffic"]
    for p, n, d, w in itertools.product(range(4), range(2), range(4), range(4)):
        expected = (base * a_ped[p] * (vis[n, w] @ a_vis) * (road[w] @ a_road)
                    * (traffic[d, n] @ a_traffic))
        assert abs(table[p, n, d, w] - expected) < 2e-6  # CPT rounded to 6 decimals
    assert "P(yes | p, v, r, t) = 0.005 * a_ped[p]" in acc.ACCIDENT_BIF.read_text()


def test_table_is_monotone_as_documented(table):
    # Pedestrians strictly increasing
    assert np.all(np.diff(table, axis=0) > 0)
    # Night: true > false
    assert np.all(table[:, 1] > table[:, 0])
    # Weather: clear < cloudy < rain < fog
    assert np.all(np.diff(table, axis=3) > 0)
    # Weekday: Fri > Mon-Thu > Sat > Sun
    fri, monthu, sat, sun = (table[:, :, i] for i in (1, 0, 2, 3))
    assert np.all(fri > monthu) and np.all(monthu > sat) and np.all(sat > sun)


def test_hidden_cpts_are_ordered_by_stochastic_dominance(net):
    def dominates(worse, better):  # first-order: CDF of the worse one is never above
        return np.all(np.cumsum(worse)[:-1] <= np.cumsum(better)[:-1] + 1e-12)

    vis = net.cpts["Visibility"]  # [night, weather, visibility]
    for n in range(2):
        for w in range(3):
            assert dominates(vis[n, w + 1], vis[n, w])
    for w in range(4):
        assert dominates(vis[1, w], vis[0, w])
    traffic = net.cpts["Traffic"]  # [weekday, night, traffic]
    for n in range(2):
        for worse, better in ((1, 0), (0, 2), (2, 3)):
            assert dominates(traffic[worse, n], traffic[better, n])


def test_missing_inputs_are_reported(tmp_path, net):
    cut = bn.Network({v: net.states[v] for v in net.variables if v != "Weather"}
                     | {"Weather2": ("a", "b")},
                     {v: tuple(p if p != "Weather" else "Weather2" for p in net.parents[v])
                      for v in net.variables if v != "Weather"},
                     {**{v: net.cpts[v] for v in net.variables if v not in ("Weather",
                                                                            "Visibility",
                                                                            "RoadSurface")},
                      "Weather2": [0.5, 0.5], "Visibility": net.cpts["Visibility"][:, :2],
                      "RoadSurface": net.cpts["RoadSurface"][:2]})
    path = tmp_path / "cut.bif"
    bn.write_bif(cut, path)
    with pytest.raises(acc.AccidentNetworkError, match=r"input variable 'Weather' \(4 states\) "
                                                       r"is missing"):
        acc.load_accident_network(path)
    night3 = bn.Network({"Pedestrians": ("a",) * 1, "Night": ("x", "y", "z"), "Accident": ("no",)},
                        {}, {"Pedestrians": [1.0], "Night": [0.2, 0.3, 0.5], "Accident": [1.0]})
    with pytest.raises(acc.AccidentNetworkError) as info:
        acc.accident_table(night3)
    msg = str(info.value)
    assert "'Pedestrians' has 1 states, expected 4" in msg
    assert "'Night' has 3 states, expected 2" in msg
    assert "'Weekday' (4 states) is missing" in msg
    assert "'Accident' has no state 'yes'" in msg


def test_a_user_network_can_be_swapped_in(tmp_path, net, table):
    # a user's network: same inputs and output, a different Accident CPT (twice as risky)
    cpt = np.array(net.cpts["Accident"])
    cpt[..., 1] *= 2
    cpt[..., 0] = 1 - cpt[..., 1]
    mine = net.replace_cpt("Accident", cpt)
    path = tmp_path / "mine.bif"
    bn.write_bif(mine, path)
    loaded = acc.load_accident_network(path)
    np.testing.assert_allclose(acc.accident_table(loaded, np.float64), 2 * table, rtol=1e-12)


def test_zero_prior_input_is_reported(net):
    bad = net.replace_cpt("Weather", [0.5, 0.5, 0.0, 0.0])
    with pytest.raises(acc.AccidentNetworkError, match=r"'Weather': 2\} has probability 0"):
        acc.accident_table(bad)


# ---------------------------------------------------------------------------- discretisers
@pytest.mark.parametrize("count, state", [(0, 0), (1, 0), (2, 0), (3, 1), (7, 1), (8, 2),
                                          (15, 2), (16, 3), (17, 3), (10**6, 3)])
def test_pedestrian_bin_edges(count, state):
    assert acc.PEDESTRIAN_BIN_EDGES == (0, 3, 8, 16)
    assert acc.pedestrian_bin(count) == state
    assert isinstance(acc.pedestrian_bin(count), int)
    assert int(acc.pedestrian_bin(jnp.int32(count))) == state


def test_pedestrian_bin_arrays_numpy_and_jax():
    counts = np.array([[0, 2, 3], [7, 8, 16]])
    expected = np.array([[0, 0, 1], [1, 2, 3]])
    out = acc.pedestrian_bin(counts)
    assert isinstance(out, np.ndarray) and out.shape == (2, 3)
    np.testing.assert_array_equal(out, expected)
    jitted = jax.jit(acc.pedestrian_bin)(jnp.asarray(counts))
    assert isinstance(jitted, jax.Array) and jitted.dtype == jnp.int32
    np.testing.assert_array_equal(jitted, expected)
    np.testing.assert_array_equal(jax.vmap(acc.pedestrian_bin)(jnp.asarray(counts)), expected)


# The JAX path as one compiled program per shape (eager, each of its ops compiles on its own).
_pedestrian_bin_jit = jax.jit(acc.pedestrian_bin)


@given(st.lists(st.integers(0, 10_000), min_size=1, max_size=50))
def test_pedestrian_bin_property(counts):
    counts = np.array(counts)
    ref = np.array([max(i for i, e in enumerate(acc.PEDESTRIAN_BIN_EDGES) if c >= e)
                    for c in counts])
    np.testing.assert_array_equal(acc.pedestrian_bin(counts), ref)
    np.testing.assert_array_equal(_pedestrian_bin_jit(jax.device_put(counts)), ref)


@pytest.mark.parametrize("bad", [-1, np.array([3, -2]), float("nan"), "five", [1, None]])
def test_pedestrian_bin_rejects_bad_counts(bad):
    with pytest.raises(acc.DiscretiserError, match="pedestrian count"):
        acc.pedestrian_bin(bad)


def test_weekday_state():
    assert acc.DAYS == ("Mon", "Tue", "Wed", "Thu", "Fri", "Sat", "Sun")
    states = [acc.weekday_state(d) for d in acc.DAYS]
    assert states == [0, 0, 0, 0, 1, 2, 3]
    assert [acc.weekday_state(i) for i in range(7)] == states
    assert acc.weekday_state("friday") == 1 and acc.weekday_state(" SUN ") == 3
    assert acc.weekday_state(np.int64(5)) == 2


@pytest.mark.parametrize("bad", ["Funday", "", "Mo", 7, -1, 2.0, True, None])
def test_weekday_state_rejects(bad):
    with pytest.raises(acc.DiscretiserError, match="day"):
        acc.weekday_state(bad)


@pytest.mark.parametrize("hour, state", [(0, 1), (6, 1), (7, 0), (12, 0), (18, 0), (19, 1),
                                         (23, 1), ("06:59", 1), ("07:00", 0), ("18:59", 0),
                                         ("19:00", 1), ("00:00", 1), ("7:30", 0),
                                         ("23:59:59", 1), (np.int32(20), 1)])
def test_night_state_edges(hour, state):
    assert acc.night_state(hour) == state


@pytest.mark.parametrize("bad", [24, -1, "24:00", "12:60", "7", "noon", "07:00 pm", 7.5, True,
                                 None])
def test_night_state_rejects(bad):
    with pytest.raises(acc.DiscretiserError, match="hour|time"):
        acc.night_state(bad)


def test_weather_state():
    assert [acc.weather_state(w) for w in acc.WEATHERS] == [0, 1, 2, 3]
    assert acc.weather_state("Rain") == 2
    for bad in ("snow", "", None, 2):
        with pytest.raises(acc.DiscretiserError, match="unknown weather"):
            acc.weather_state(bad)


def test_discretised_inputs_index_the_table(table):
    # 14 pedestrians on a Friday at 21:30 in the rain
    p = table[acc.pedestrian_bin(14), acc.night_state("21:30"), acc.weekday_state("Fri"),
              acc.weather_state("rain")]
    assert p == table[2, 1, 1, 2]


def test_import_needs_neither_pgmpy_nor_other_packages():
    code = ("import sys, bn; bn.accident.accident_table(); "
            "bad = [m for m in ('pgmpy', 'crowdsim', 'train', 'eval') if m in sys.modules]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120,
                   cwd=str(acc.ACCIDENT_BIF.parents[2]))
