"""Network construction and validation: every bad definition gets one clear error."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import bn
from tests.bn.helpers import random_network


def sprinkler_parts():
    states = {"Rain": ("no", "yes"), "Sprinkler": ("off", "on"), "Grass": ("dry", "wet")}
    parents = {"Grass": ("Rain", "Sprinkler")}
    cpts = {
        "Rain": [0.8, 0.2],
        "Sprinkler": [0.6, 0.4],
        # Grass[rain, sprinkler, grass]
        "Grass": [[[1.0, 0.0], [0.1, 0.9]], [[0.2, 0.8], [0.01, 0.99]]],
    }
    return states, parents, cpts


def test_valid_network_structure():
    net = bn.Network(*sprinkler_parts(), name="sprinkler")
    assert net.variables == ("Rain", "Sprinkler", "Grass")
    assert net.parents["Grass"] == ("Rain", "Sprinkler")
    assert net.parents["Rain"] == ()
    assert net.cardinality("Grass") == 2
    assert net.state_index("Grass", "wet") == 1
    order = net.topological_order
    assert order.index("Grass") > order.index("Rain")
    assert order.index("Grass") > order.index("Sprinkler")
    assert net.ancestors(["Grass"]) == {"Grass", "Rain", "Sprinkler"}
    assert net.ancestors(["Rain"]) == {"Rain"}
    assert net.children("Rain") == ("Grass",)
    assert net.cpts["Grass"].dtype == np.float64
    with pytest.raises(ValueError):
        net.cpts["Grass"][0, 0, 0] = 0.5  # read-only


def test_children_declared_before_parents_and_equality():
    states, parents, cpts = sprinkler_parts()
    rev = dict(reversed(list(states.items())))
    a = bn.Network(states, parents, cpts)
    b = bn.Network(rev, parents, cpts)
    assert b.topological_order.index("Grass") == 2
    assert a.equals(b) and a != b  # same model, different declaration order
    assert a == bn.Network(states, parents, cpts)
    assert hash(a) == hash(bn.Network(states, parents, cpts))
    changed = a.replace_cpt("Rain", [0.7, 0.3])
    assert not a.equals(changed)
    assert changed.cpts["Rain"][1] == 0.3


def expect_error(match, states, parents, cpts, variable):
    with pytest.raises(bn.NetworkError, match=match) as info:
        bn.Network(states, parents, cpts)
    assert info.value.variable == variable
    return str(info.value)


def test_unknown_parent():
    states, parents, cpts = sprinkler_parts()
    parents["Grass"] = ("Rain", "Sun")
    expect_error(r"'Grass' has unknown parent 'Sun'", states, parents, cpts, "Grass")


def test_parents_for_unknown_variable():
    states, parents, cpts = sprinkler_parts()
    parents["Moon"] = ("Rain",)
    expect_error(r"unknown variable 'Moon'", states, parents, cpts, "Moon")


def test_cycle():
    states = {"A": ("0", "1"), "B": ("0", "1"), "C": ("0", "1")}
    parents = {"A": ("C",), "B": ("A",), "C": ("B",)}
    cpts = {v: [[0.5, 0.5], [0.5, 0.5]] for v in states}
    msg = expect_error(r"cycle", states, parents, cpts, "A")
    for v in "ABC":
        assert repr(v) in msg


def test_self_loop():
    states = {"A": ("0", "1")}
    expect_error(r"'A' is its own parent", states, {"A": ("A",)}, {"A": [[.5, .5], [.5, .5]]},
                 "A")


def test_wrong_shape_names_expected_shape():
    states, parents, cpts = sprinkler_parts()
    cpts["Grass"] = np.full((2, 2), 0.5)
    msg = expect_error(r"'Grass': CPT has shape \(2, 2\), expected \(2, 2, 2\)", states, parents,
                       cpts, "Grass")
    assert "Rain=2, Sprinkler=2, Grass=2" in msg


def test_negative_entry():
    states, parents, cpts = sprinkler_parts()
    cpts["Sprinkler"] = [1.2, -0.2]
    expect_error(r"'Sprinkler': CPT entry P\(Sprinkler=on\) \(index \(1,\)\) is negative "
                 r"\(-0\.2", states, parents, cpts, "Sprinkler")


def test_nan_entry():
    states, parents, cpts = sprinkler_parts()
    cpts["Rain"] = [np.nan, 1.0]
    expect_error(r"'Rain'.*is nan, not finite", states, parents, cpts, "Rain")


def test_column_not_summing_to_one_names_the_column():
    states, parents, cpts = sprinkler_parts()
    g = np.array(cpts["Grass"])
    g[1, 0] = [0.3, 0.6]
    cpts["Grass"] = g
    expect_error(r"column P\(Grass \| Rain=yes, Sprinkler=off\) \(index \(1, 0\)\) sums to "
                 r"0\.9", states, parents, cpts, "Grass")


def test_sum_tolerance_is_1e6():
    states, parents, cpts = sprinkler_parts()
    cpts["Rain"] = [0.8, 0.2 + 0.9e-6]
    bn.Network(states, parents, cpts)
    cpts["Rain"] = [0.8, 0.2 + 1.1e-6]
    expect_error(r"column P\(Rain\)", states, parents, cpts, "Rain")


def test_duplicate_state_names():
    states, parents, cpts = sprinkler_parts()
    states["Rain"] = ("no", "no")
    expect_error(r"'Rain' has duplicate state name 'no'", states, parents, cpts, "Rain")


def test_missing_and_unknown_cpt():
    states, parents, cpts = sprinkler_parts()
    del cpts["Rain"]
    expect_error(r"'Rain' has no CPT", states, parents, cpts, "Rain")
    states, parents, cpts = sprinkler_parts()
    cpts["Hail"] = [1.0]
    expect_error(r"CPT given for unknown variable 'Hail'", states, parents, cpts, "Hail")


def test_bad_names():
    states, parents, cpts = sprinkler_parts()
    states["Rain"] = ("no", "")
    with pytest.raises(bn.NetworkError, match=r"'Rain'.*state name"):
        bn.Network(states, parents, cpts)
    with pytest.raises(bn.NetworkError, match=r"states must be a sequence"):
        bn.Network({"A": "ab"}, {}, {"A": [0.5, 0.5]})
    with pytest.raises(bn.NetworkError, match=r"non-empty mapping"):
        bn.Network({}, {}, {})


def test_unknown_variable_lookup():
    net = bn.Network(*sprinkler_parts())
    with pytest.raises(bn.NetworkError, match=r"unknown variable 'Snow'"):
        net.cardinality("Snow")
    with pytest.raises(bn.NetworkError, match=r"'Grass' has no state 'muddy'"):
        net.state_index("Grass", "muddy")


CORRUPTIONS = ("negative", "scale_column", "shape", "nan", "drop_axis")


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 6), kind=st.sampled_from(CORRUPTIONS),
       pick=st.integers(0, 10_000))
def test_validator_rejects_every_corrupted_table(seed, n, kind, pick):
    net = random_network(seed, n)
    var = net.variables[pick % n]
    table = np.array(net.cpts[var])
    rng = np.random.default_rng(pick)
    col = tuple(int(rng.integers(0, s)) for s in table.shape[:-1])
    if kind == "negative":
        entry = col + (int(rng.integers(0, table.shape[-1])),)
        table[entry] = -1e-3 - table[entry]
    elif kind == "scale_column":
        table[col] = table[col] * (1.0 + rng.choice([-1, 1]) * rng.uniform(1e-5, 0.5))
    elif kind == "shape":
        table = np.concatenate([table, table[..., :1]], axis=-1)
    elif kind == "nan":
        table[col + (0,)] = np.nan
    elif kind == "drop_axis":  # a parent axis missing (or, for a root, one too many)
        table = table[0] if table.ndim > 1 else table[None]
    cpts = dict(net.cpts)
    cpts[var] = table
    with pytest.raises(bn.NetworkError) as info:
        bn.Network(dict(net.states), dict(net.parents), cpts)
    assert info.value.variable == var
    assert repr(var) in str(info.value)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 7))
def test_random_networks_are_valid_and_topologically_ordered(seed, n):
    net = random_network(seed, n, zero_fraction=0.3)
    order = net.topological_order
    assert sorted(order) == sorted(net.variables)
    for v in net.variables:
        for p in net.parents[v]:
            assert order.index(p) < order.index(v)
        np.testing.assert_allclose(net.cpts[v].sum(axis=-1), 1.0, atol=1e-12)


def test_pickle_round_trip_drops_compiled_cache():
    import pickle

    net = bn.Network(*sprinkler_parts(), name="sprinkler")
    before = np.asarray(bn.posterior(net, "Rain", {"Grass": 1}))
    assert net._cache  # holds a compiled plan now
    back = pickle.loads(pickle.dumps(net))
    assert back == net and back._cache == {}
    np.testing.assert_array_equal(bn.posterior(back, "Rain", {"Grass": 1}), before)
