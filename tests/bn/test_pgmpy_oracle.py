"""pgmpy 1.1.2 as the oracle: every shipped bnlearn network with <= 40 variables.

pgmpy's own BIF reader parses each file independently of ours; its VariableElimination answers
the same hard and soft (virtual) evidence queries one row at a time. Agreement within 1e-9 in
float64.
"""

import functools
import warnings

import numpy as np
import pytest

import bn
from bn import forward_sample
from tests.bn.helpers import example_models_dir, pgmpy_model, small_example_networks

pytest.importorskip("pgmpy")
pytestmark = pytest.mark.filterwarnings("ignore::FutureWarning")  # pgmpy deprecation notes

NETWORKS = small_example_networks(40)
TOL = 1e-9


def test_the_small_networks_ship_with_pgmpy():
    # pgmpy 1.1.2 ships these offline under pgmpy/utils/example_models
    assert {"asia", "cancer", "earthquake", "sachs", "survey", "alarm", "child", "insurance",
            "water", "mildew"} <= set(NETWORKS)


@functools.cache
def _models(name):
    ours = bn.read_bif(example_models_dir() / f"{name}.bif.gz")
    return ours, pgmpy_model(name)


def _pgmpy_posterior(model, query, hard, soft):
    from pgmpy.factors.discrete import TabularCPD
    from pgmpy.inference import VariableElimination

    virtual = [TabularCPD(v, len(lik), np.asarray(lik, dtype=float).reshape(-1, 1),
                          state_names={v: model.get_cpds(v).state_names[v]})
               for v, lik in soft.items()]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ve = VariableElimination(model)  # fresh: virtual evidence modifies the model it holds
        res = ve.query([query], evidence=hard, virtual_evidence=virtual or None,
                       show_progress=False)
    names = res.state_names[query]
    return res, names


@pytest.mark.parametrize("name", NETWORKS)
def test_reader_agrees_with_pgmpy_reader(name):
    ours, theirs = _models(name)
    converted = bn.from_pgmpy(theirs)
    assert converted.equals(ours, atol=0.0)  # same states, parents and identical CPT numbers


@pytest.mark.parametrize("name", NETWORKS)
def test_posteriors_match_pgmpy(name, x64):
    net, model = _models(name)
    rng = np.random.default_rng(sum(map(ord, name)))
    names = list(net.variables)
    for trial, (n_hard, n_soft, rows) in enumerate([(3, 0, 3), (8, 2, 2)]):
        n_hard = min(n_hard, len(names) - 1)
        chosen = [str(v) for v in rng.permutation(names)]
        query, hard_vars = chosen[0], chosen[1 : 1 + n_hard]
        soft_vars = [str(v) for v in rng.choice(names, size=n_soft, replace=False)]
        sample = forward_sample(net, rows, rng)  # evidence with P > 0
        hard = {v: sample[v] for v in hard_vars}
        soft = {v: rng.uniform(0.05, 1.0, size=(rows, net.cardinality(v))) for v in soft_vars}
        post = np.asarray(bn.posterior(net, query, hard, soft))
        assert post.dtype == np.float64
        for b in range(rows):
            ev = {v: net.states[v][int(a[b])] for v, a in hard.items()}
            res, state_names = _pgmpy_posterior(model, query, ev,
                                                {v: a[b] for v, a in soft.items()})
            ref = np.array([res.values[state_names.index(s)] for s in net.states[query]])
            np.testing.assert_allclose(post[b], ref, rtol=0, atol=TOL,
                                       err_msg=f"{name} trial {trial} row {b}: P({query} | {ev})")


def test_to_and_from_pgmpy_round_trip():
    net = bn.accident.load_accident_network()
    model = bn.to_pgmpy(net)
    assert model.check_model()
    assert sorted(model.nodes()) == sorted(net.variables)
    back = bn.from_pgmpy(model)
    assert back.equals(net, atol=0.0)
    assert back.name == net.name


def test_accident_table_matches_pgmpy(x64):
    from pgmpy.inference import VariableElimination
    from pgmpy.readwrite import BIFReader

    model = BIFReader(path=str(bn.accident.ACCIDENT_BIF)).get_model()
    ve = VariableElimination(model)
    table = bn.accident.accident_table(dtype=np.float64)
    inputs = bn.accident.INPUTS
    net = bn.accident.load_accident_network()
    for idx in np.ndindex(table.shape):
        ev = {v: net.states[v][i] for v, i in zip(inputs, idx, strict=True)}
        res = ve.query(["Accident"], evidence=ev, show_progress=False)
        assert abs(res.get_value(Accident="yes") - table[idx]) < TOL


def test_from_pgmpy_rejects_inconsistent_parent_states():
    model = bn.to_pgmpy(bn.accident.load_accident_network())
    cpd = model.get_cpds("RoadSurface")
    cpd.state_names["Weather"] = ["fog", "rain", "cloudy", "clear"]  # reversed in one CPD only
    with pytest.raises(bn.NetworkError, match=r"'RoadSurface' lists the states of parent "
                                              r"'Weather'"):
        bn.from_pgmpy(model)
