import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from eval import loo


def _brute_force(cube, experiment):
    """Leave-one-out written out with explicit loops, as the paper's steps 1-5 read."""
    axis = loo.EXPERIMENTS[experiment]
    x = np.moveaxis(cube, axis, -1)
    a, b, k = x.shape
    correct = []
    for i in range(a):
        for j in range(b):
            rest = [x[i2, j2] for i2 in range(a) for j2 in range(b) if (i2, j2) != (i, j)]
            predicted = int(np.argmin(np.mean(rest, axis=0)))
            correct.append(predicted == int(np.argmin(x[i, j])))
    return np.mean(correct)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 100_000))
def test_vectorised_leave_one_out_equals_the_loop(seed):
    cube = np.random.default_rng(seed).random((3, 7, 7))
    for e in loo.EXPERIMENTS:
        assert loo.leave_one_out(cube, e).accuracy == pytest.approx(_brute_force(cube, e))
        assert loo.loo_accuracy(cube, e) == pytest.approx(_brute_force(cube, e))


def test_fold_counts_match_the_paper():
    cube = np.random.default_rng(0).random((3, 7, 7))
    assert len(loo.leave_one_out(cube, "path").truth) == 49
    assert len(loo.leave_one_out(cube, "day").truth) == 21
    assert len(loo.leave_one_out(cube, "time").truth) == 21


def test_planted_dominant_path_is_always_chosen():
    rng = np.random.default_rng(1)
    cube = 10.0 + rng.random((3, 7, 7))
    cube[1] -= 5.0  # path B is the least risky in every (day, time)
    folds = loo.leave_one_out(cube, "path")
    assert folds.accuracy == 1.0 and np.all(folds.predicted == 1)


def test_hand_made_table_with_known_answers():
    # Risk = path term + day term + time term: the least risky path, day and time are the same
    # everywhere, so every fold is right...
    path = np.array([3.0, 1.0, 2.0])
    day = np.array([5, 4, 4.5, 6, 7, 1, 2], float)
    time = np.array([2, 9, 5, 6, 4, 8, 3], float)
    cube = path[:, None, None] + day[None, :, None] + time[None, None, :]
    for e in loo.EXPERIMENTS:
        assert loo.leave_one_out(cube, e).accuracy == 1.0
    assert np.all(loo.leave_one_out(cube, "day").predicted == 5)  # Saturday
    assert np.all(loo.leave_one_out(cube, "time").predicted == 0)  # 07:00
    # ...except where one held-out cell breaks the pattern: on path A on Monday, 07:00 costs
    # 10 more, so 19:00 (3 < 2 + 10) is that fold's truth, while its prediction (from the other
    # 20 cells) stays 07:00. The other folds see 07:00's mean rise by 10 / 20 = 0.5, still the
    # least (2.5 < 3).
    broken = cube.copy()
    broken[0, 0, 0] += 10.0
    folds = loo.leave_one_out(broken, "time")
    wrong = [tuple(f) for f, ok in zip(folds.fixed, folds.correct) if not ok]
    assert wrong == [(0, 0)]
    assert folds.accuracy == pytest.approx(20 / 21)


def test_bootstrap_interval_brackets_a_clear_answer():
    rng = np.random.default_rng(2)
    runs = rng.normal(10.0, 1.0, size=(147, 50))
    runs.reshape(3, 7, 7, 50)[1] -= 5.0  # path B clearly safest
    boot = loo.bootstrap_accuracy(runs, (3, 7, 7), 100, seed=0)
    assert boot["path"].shape == (100,)
    lo, hi = loo.interval(boot["path"])
    assert lo == hi == 1.0
    lo, hi = loo.interval(boot["day"])  # no day effect: accuracy is chance-like and uncertain
    assert hi - lo > 0.05


def test_bad_inputs():
    with pytest.raises(ValueError, match="experiment"):
        loo.leave_one_out(np.zeros((3, 7, 7)), "weather")
    with pytest.raises(ValueError, match="cube"):
        loo.leave_one_out(np.zeros((3, 7)), "path")
