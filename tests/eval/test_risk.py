import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bn import accident as acc
from eval.loss import LifeAndPropertyLoss, LifeLoss
from eval.risk import draw_weather, normalise_by_path, per_run_risk, summarise

TABLE = acc.accident_table()


def _case(seed, T=5, R=4, S=30):
    rng = np.random.default_rng(seed)
    near = rng.integers(0, 40, size=(T, R, S)).astype(np.int32)
    length = rng.integers(1, S + 1, size=(T, R))
    valid = np.arange(S)[None, None] < length[..., None]
    near = np.where(valid, near, 0)
    night = rng.integers(0, 2, T).astype(np.int32)
    weekday = rng.integers(0, 4, T).astype(np.int32)
    weather = rng.integers(0, 4, (T, R)).astype(np.int32)
    return near, valid, night, weekday, weather


def _numpy_risk(near, valid, night, weekday, weather, w1, extra=0.0):
    T, R, S = near.shape
    out = np.zeros((T, R))
    edges = np.array(acc.PEDESTRIAN_BIN_EDGES)
    for t in range(T):
        for r in range(R):
            for s in range(S):
                if not valid[t, r, s]:
                    continue
                q = near[t, r, s]
                b = np.searchsorted(edges, q, side="right") - 1
                p = TABLE[b, night[t], weekday[t], weather[t, r]]
                out[t, r] += (q * w1 + extra) * p
    return out


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 10_000))
def test_risk_matches_a_numpy_recomputation(seed):
    case = _case(seed)
    got = np.asarray(per_run_risk(*case, TABLE, LifeLoss(10_000_000.0)))
    np.testing.assert_allclose(got, _numpy_risk(*case, 10_000_000.0), rtol=2e-5)


def test_risk_is_linear_in_w1_and_takes_other_losses():
    case = _case(1)
    r1 = np.asarray(per_run_risk(*case, TABLE, LifeLoss(1.0)), np.float64)
    r7 = np.asarray(per_run_risk(*case, TABLE, LifeLoss(7.0)), np.float64)
    np.testing.assert_allclose(r7, 7.0 * r1, rtol=1e-5)
    prop = np.asarray(per_run_risk(*case, TABLE, LifeAndPropertyLoss(1.0, 1000.0)))
    np.testing.assert_allclose(prop, _numpy_risk(*case, 1.0, extra=1000.0), rtol=2e-5)


def test_invalid_seconds_and_empty_roads_carry_no_risk():
    near, valid, night, weekday, weather = _case(2)
    r = per_run_risk(np.zeros_like(near), valid, night, weekday, weather, TABLE, LifeLoss())
    assert np.all(np.asarray(r) == 0.0)
    r = per_run_risk(near, np.zeros_like(valid), night, weekday, weather, TABLE, LifeLoss())
    assert np.all(np.asarray(r) == 0.0)


def test_summary_and_normalisation():
    runs = np.array([[1.0, 3.0], [2.0, 2.0], [4.0, 8.0]])
    mean, se = summarise(runs)
    np.testing.assert_allclose(mean, [2.0, 2.0, 6.0])
    np.testing.assert_allclose(se, [np.sqrt(2) / np.sqrt(2), 0.0, np.sqrt(8) / np.sqrt(2)])

    class G:
        path_idx = np.array([0, 0, 1])

    np.testing.assert_allclose(normalise_by_path(mean, G), [0.5, 0.5, 1.0])


def test_weather_fixed_or_drawn_from_the_climate():
    fixed = draw_weather(jax.random.key(0), 3, 5, "rain", ())
    assert np.all(fixed == acc.weather_state("rain"))
    climate = (("clear", 0.7), ("fog", 0.3))
    w = draw_weather(jax.random.key(0), 40, 100, "climate", climate)
    share_fog = np.mean(w == acc.weather_state("fog"))
    assert abs(share_fog - 0.3) < 4 * np.sqrt(0.3 * 0.7 / w.size)
    assert set(np.unique(w)) <= {acc.weather_state("clear"), acc.weather_state("fog")}
    fewer = draw_weather(jax.random.key(0), 40, 30, "climate", climate)
    assert np.array_equal(fewer, w[:, :30])  # fewer runs are a prefix of more runs


@pytest.mark.parametrize("w1", [1.0, 1e7])
def test_loss_values(w1):
    np.testing.assert_allclose(LifeLoss(w1)(np.array([0, 3])), [0.0, 3 * w1])
