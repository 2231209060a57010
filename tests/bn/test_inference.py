"""Exact inference: hand-computed posteriors, brute-force enumeration, evidence handling."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import bn
from tests.bn.helpers import brute_force_joint, brute_force_posterior, random_network
from tests.bn.test_network import sprinkler_parts


@pytest.fixture
def sprinkler():
    return bn.Network(*sprinkler_parts(), name="sprinkler")


# By hand, with P(R=yes)=0.2, P(S=on)=0.4 and P(G=wet | R, S) = 0, .9, .8, .99 for
# (no,off), (no,on), (yes,off), (yes,on):
#   P(R=yes, G=wet) = .2*.6*.8 + .2*.4*.99 = .096 + .0792 = .1752
#   P(G=wet)        = .8*.4*.9 + .1752     = .288 + .1752 = .4632
P_RAIN_WET = 0.1752
P_WET = 0.4632


def test_hand_computed_posteriors(sprinkler, x64):
    wet = {"Grass": np.array([1])}
    post = np.asarray(bn.posterior(sprinkler, "Rain", wet))
    assert post.shape == (1, 2) and post.dtype == np.float64
    np.testing.assert_allclose(post[0], [1 - P_RAIN_WET / P_WET, P_RAIN_WET / P_WET], atol=1e-15)
    # explaining away: the sprinkler was on -> rain less likely: .0792 / (.0792 + .288)
    post = bn.posterior(sprinkler, "Rain", {"Grass": 1, "Sprinkler": 1})
    np.testing.assert_allclose(post[0, 1], 0.0792 / (0.0792 + 0.288), atol=1e-15)
    # no evidence: the prior, and the marginal of a child
    np.testing.assert_allclose(bn.posterior(sprinkler, "Rain")[0], [0.8, 0.2], atol=1e-15)
    np.testing.assert_allclose(bn.posterior(sprinkler, "Grass")[0], [1 - P_WET, P_WET],
                               atol=1e-15)
    np.testing.assert_allclose(bn.evidence_probability(sprinkler, wet), [P_WET], atol=1e-15)
    np.testing.assert_allclose(bn.evidence_probability(sprinkler, {}), [1.0])


def test_hand_computed_soft_evidence(sprinkler, x64):
    # likelihood (dry .3, wet .9): P(R=yes) ∝ .0248*.3 + .1752*.9 = .16512,
    # normaliser .5368*.3 + .4632*.9 = .57792 -> 2/7
    lik = {"Grass": np.array([0.3, 0.9])}
    post = bn.posterior(sprinkler, "Rain", soft_evidence=lik)
    np.testing.assert_allclose(post[0], [5 / 7, 2 / 7], atol=1e-14)
    np.testing.assert_allclose(bn.evidence_probability(sprinkler, soft_evidence=lik), [0.57792],
                               atol=1e-15)
    # scaling the likelihood does not change the posterior
    post2 = bn.posterior(sprinkler, "Rain", soft_evidence={"Grass": [3.0, 9.0]})
    np.testing.assert_allclose(post2, post, atol=1e-14)
    # soft evidence on the query itself multiplies its prior: .2*.5 / (.8*1 + .2*.5)
    post3 = bn.posterior(sprinkler, "Rain", soft_evidence={"Rain": [1.0, 0.5]})
    np.testing.assert_allclose(post3[0, 1], 0.1 / 0.9, atol=1e-15)


def test_batched_rows_broadcast_and_state_names(sprinkler, x64):
    ev = {"Grass": np.array([0, 1, 1, 0]), "Sprinkler": 1}
    post = np.asarray(bn.posterior(sprinkler, "Rain", ev))
    assert post.shape == (4, 2)
    for b in range(4):
        ref, _ = brute_force_posterior(sprinkler, "Rain", {"Grass": ev["Grass"][b], "Sprinkler": 1})
        np.testing.assert_allclose(post[b], ref, atol=1e-14)
    by_name = bn.posterior(sprinkler, "Rain", {"Grass": np.array(["dry", "wet", "wet", "dry"]),
                                               "Sprinkler": "on"})
    np.testing.assert_allclose(by_name, post, atol=0)
    # soft evidence per row together with hard evidence on another variable
    lik = np.array([[1.0, 0.0], [0.5, 0.5], [0.1, 0.9], [0.7, 0.3]])
    post = np.asarray(bn.posterior(sprinkler, "Rain", {"Sprinkler": 0}, {"Grass": lik}))
    for b in range(4):
        ref, _ = brute_force_posterior(sprinkler, "Rain", {"Sprinkler": 0}, {"Grass": lik[b]})
        np.testing.assert_allclose(post[b], ref, atol=1e-14)
    # hard and soft evidence on the same variable: the likelihood only scales P(evidence)
    pe = bn.evidence_probability(sprinkler, {"Grass": np.array([0, 1])},
                                 {"Grass": np.array([[0.5, 1.0], [0.5, 0.25]])})
    np.testing.assert_allclose(pe, [(1 - P_WET) * 0.5, P_WET * 0.25], atol=1e-15)


def or_gate():
    # C = A or B, deterministic
    states = {"A": ("0", "1"), "B": ("0", "1"), "C": ("0", "1")}
    cpts = {"A": [0.7, 0.3], "B": [0.6, 0.4],
            "C": [[[1.0, 0.0], [0.0, 1.0]], [[0.0, 1.0], [0.0, 1.0]]]}
    return bn.Network(states, {"C": ("A", "B")}, cpts)


def test_deterministic_zeros_and_impossible_evidence(x64):
    net = or_gate()
    # C = 0 forces A = B = 0 exactly
    np.testing.assert_array_equal(bn.posterior(net, "A", {"C": 0})[0], [1.0, 0.0])
    # C = 1: P(A=1 | C=1) = .3 / (1 - .7*.6)
    np.testing.assert_allclose(bn.posterior(net, "A", {"C": 1})[0, 1], 0.3 / 0.58, atol=1e-15)
    # impossible rows (A=1, C=0) give P(evidence) = 0 and a NaN posterior; other rows are fine
    ev = {"A": np.array([1, 0]), "C": np.array([0, 0])}
    pe = np.asarray(bn.evidence_probability(net, ev))
    np.testing.assert_allclose(pe, [0.0, 0.7 * 0.6], atol=1e-15)
    post = np.asarray(bn.posterior(net, "B", ev))
    assert np.isnan(post[0]).all()
    np.testing.assert_array_equal(post[1], [1.0, 0.0])
    # soft evidence that rules everything out is impossible too
    assert np.isnan(np.asarray(bn.posterior(net, "A", soft_evidence={"C": [0.0, 0.0]}))).all()


def test_float32_by_default(sprinkler, no_x64):
    post = bn.posterior(sprinkler, "Rain", {"Grass": 1})
    assert post.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(post)[0, 1], P_RAIN_WET / P_WET, rtol=1e-6)


def test_works_under_jit_with_traced_evidence(sprinkler, x64):
    @jax.jit
    def f(grass, lik):
        return bn.posterior(sprinkler, "Rain", {"Grass": grass}, {"Sprinkler": lik})

    grass = jnp.array([0, 1, 1])
    lik = jnp.array([[1.0, 0.0], [0.0, 1.0], [0.5, 0.5]])
    np.testing.assert_allclose(f(grass, lik), bn.posterior(sprinkler, "Rain", {"Grass": grass},
                                                           {"Sprinkler": lik}), atol=1e-15)


def test_plan_is_computed_once_per_signature(sprinkler):
    bn.posterior(sprinkler, "Rain", {"Grass": np.array([0, 1])})
    plans = {k: v for k, v in sprinkler._cache.items() if k[0] == "plan"}
    bn.posterior(sprinkler, "Rain", {"Grass": np.array([1, 1, 0])})  # other batch size
    bn.posterior(sprinkler, "Rain", {"Grass": 1})
    after = {k: v for k, v in sprinkler._cache.items() if k[0] == "plan"}
    assert after.keys() == plans.keys()
    assert all(after[k] is plans[k] for k in plans)


def test_barren_nodes_are_pruned(sprinkler):
    from bn.inference import _plan

    plan = _plan(sprinkler, ("Rain",), (), ())
    assert plan.variables == ("Rain",)  # Grass is barren, Sprinkler unrelated
    plan = _plan(sprinkler, ("Rain",), ("Grass",), ())
    assert set(plan.variables) == {"Rain", "Sprinkler", "Grass"}


@pytest.mark.parametrize("call, match", [
    (lambda n: bn.posterior(n, "Snow", {}), r"unknown query variable 'Snow'"),
    (lambda n: bn.posterior(n, ["Rain"], {}), r"query must be one variable name"),
    (lambda n: bn.posterior(n, "Rain", {"Hail": 0}), r"unknown evidence variable 'Hail'"),
    (lambda n: bn.posterior(n, "Rain", {"Rain": 0}), r"'Rain' is both queried and given"),
    (lambda n: bn.posterior(n, "Rain", {"Grass": 2}), r"'Grass': state index 2 out of range"),
    (lambda n: bn.posterior(n, "Rain", {"Grass": np.array([0, -1])}),
     r"'Grass': state index -1 out of range"),
    (lambda n: bn.posterior(n, "Rain", {"Grass": jnp.array([0, 5])}),
     r"'Grass': state index 5 out of range"),
    (lambda n: bn.posterior(n, "Rain", {"Grass": np.array([0.0, 1.0])}),
     r"'Grass' must be integer state indices, got dtype float64"),
    (lambda n: bn.posterior(n, "Rain", {"Grass": np.zeros((2, 2), int)}),
     r"'Grass' must be a scalar or a 1-d array"),
    (lambda n: bn.posterior(n, "Rain", {"Grass": "muddy"}), r"'Grass' has no state 'muddy'"),
    (lambda n: bn.posterior(n, "Rain", {"Grass": ["dry", "mud"]}), r"unknown state 'mud'"),
    (lambda n: bn.posterior(n, "Rain", {"Grass": [0, 1], "Sprinkler": [0, 1, 1]}),
     r"batch size: evidence 'Grass' has 2, evidence 'Sprinkler' has 3"),
    (lambda n: bn.posterior(n, "Rain", soft_evidence={"Grass": [1.0, 1.0, 1.0]}),
     r"soft evidence for 'Grass' must have shape \(2,\) or \(B, 2\)"),
    (lambda n: bn.posterior(n, "Rain", soft_evidence={"Grass": [1.0, -1.0]}),
     r"'Grass' must be finite and >= 0"),
    (lambda n: bn.posterior(n, "Rain", [("Grass", 1)]), r"evidence must be a mapping"),
    (lambda n: bn.conditional_table(n, "Rain", ["Rain"]), r"'Rain' is also in given"),
    (lambda n: bn.joint_table(n, ["Rain", "Rain"]), r"listed twice"),
])
def test_bad_queries_raise_one_clear_error(sprinkler, call, match):
    with pytest.raises(bn.EvidenceError, match=match):
        call(sprinkler)


def test_conditional_and_joint_tables(sprinkler):
    table = bn.conditional_table(sprinkler, "Grass", ["Rain", "Sprinkler"])
    np.testing.assert_allclose(table, sprinkler.cpts["Grass"], atol=1e-15)  # parents: the CPT
    table = bn.conditional_table(sprinkler, "Rain", "Grass")
    assert table.shape == (2, 2) and table.dtype == np.float64
    np.testing.assert_allclose(table[1], [1 - P_RAIN_WET / P_WET, P_RAIN_WET / P_WET],
                               atol=1e-15)
    names, joint = brute_force_joint(sprinkler)
    np.testing.assert_allclose(bn.joint_table(sprinkler, ["Grass", "Rain"]),
                               joint.sum(axis=1).T, atol=1e-15)
    # zero-probability conditioning rows are NaN
    t = bn.conditional_table(or_gate(), "B", ["A", "C"])
    assert np.isnan(t[1, 0]).all() and not np.isnan(t[0, 0]).any()


def _random_rows(net, rng, n_rows, hard_vars, soft_vars):
    hard = {v: rng.integers(0, net.cardinality(v), size=n_rows) for v in hard_vars}
    soft = {}
    for v in soft_vars:
        lik = rng.random((n_rows, net.cardinality(v)))
        lik[rng.random(lik.shape) < 0.2] = 0.0  # some exact zeros
        soft[v] = lik
    return hard, soft


@settings(max_examples=25, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 100_000), n=st.integers(1, 6), zeros=st.sampled_from([0.0, 0.3]),
       data=st.data())
def test_random_networks_match_brute_force(x64, seed, n, zeros, data):
    net = random_network(seed, n, zero_fraction=zeros)
    rng = np.random.default_rng(seed)
    names = net.variables
    query = data.draw(st.sampled_from(names), label="query")
    others = [v for v in names if v != query]
    hard_vars = data.draw(st.lists(st.sampled_from(others), unique=True, max_size=len(others))
                          if others else st.just([]), label="hard")
    soft_vars = data.draw(st.lists(st.sampled_from(names), unique=True, max_size=2),
                          label="soft")
    hard, soft = _random_rows(net, rng, 3, hard_vars, soft_vars)
    post = np.asarray(bn.posterior(net, query, hard, soft))
    pe = np.asarray(bn.evidence_probability(net, hard, soft))
    rows = 3 if hard or soft else 1  # nothing batched: one row
    assert post.shape == (rows, net.cardinality(query)) and pe.shape == (rows,)
    for b in range(rows):
        ref, ref_pe = brute_force_posterior(net, query, {v: a[b] for v, a in hard.items()},
                                            {v: a[b] for v, a in soft.items()})
        np.testing.assert_allclose(pe[b], ref_pe, rtol=1e-12, atol=1e-300)
        if ref_pe > 0:
            np.testing.assert_allclose(post[b], ref, atol=1e-12)
            np.testing.assert_allclose(post[b].sum(), 1.0, atol=1e-12)
        else:
            assert np.isnan(post[b]).all()


def test_long_chain_many_labels_matches_matrix_power(x64):
    # 80 variables: more than the 52 einsum letters, so labels are renamed per step
    n = 80
    t = np.array([[0.9, 0.1], [0.3, 0.7]])
    names = [f"X{i}" for i in range(n)]
    net = bn.Network({v: ("a", "b") for v in names},
                     {names[i]: (names[i - 1],) for i in range(1, n)},
                     {names[0]: [0.5, 0.5], **{v: t for v in names[1:]}})
    post = bn.posterior(net, names[-1], {names[0]: np.array([0, 1])})
    np.testing.assert_allclose(post, np.linalg.matrix_power(t, n - 1), atol=1e-12)
    # evidence at both ends: P(X40 | X0 = a, X79 = b) ∝ T^40[a, :] * T^39[:, b]
    post = np.asarray(bn.posterior(net, names[40], {names[0]: 0, names[-1]: 1}))[0]
    ref = np.linalg.matrix_power(t, 40)[0] * np.linalg.matrix_power(t, 39)[:, 1]
    np.testing.assert_allclose(post, ref / ref.sum(), atol=1e-12)


def test_forward_sample_frequencies_match_the_joint():
    """Ancestral samples of a 2-node network follow P(A) P(B | A) (chi-square, fixed seed)."""
    import numpy as np

    import bn

    net = bn.Network(
        states={"A": ["a0", "a1"], "B": ["b0", "b1", "b2"]},
        parents={"B": ["A"]},
        cpts={"A": [0.3, 0.7], "B": [[0.2, 0.5, 0.3], [0.6, 0.1, 0.3]]},
    )
    n = 20000
    s = bn.forward_sample(net, n, np.random.default_rng(0))
    counts = np.zeros((2, 3))
    np.add.at(counts, (s["A"], s["B"]), 1)
    expected = n * np.array([0.3, 0.7])[:, None] * np.array([[0.2, 0.5, 0.3], [0.6, 0.1, 0.3]])
    chi2 = ((counts - expected) ** 2 / expected).sum()
    assert chi2 < 20.5  # 5 degrees of freedom, p = 0.001
