"""The paper's three leave-one-out decisions (Section V): which path, which day, which time.

The risk of all traversals is a cube f[P paths, 7 days, 7 times]. In the "path" experiment the
options are the paths and each fold holds out one (day, time): the held-out traversals (all
paths at that day and time) are the ground truth (their minimum-risk path is the right answer),
and the prediction is the path whose mean risk over the remaining (day, time) cells is smallest.
"day" folds over (path, time), "time" over (path, day). Accuracy = correct folds / folds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

EXPERIMENTS = {"path": 0, "day": 1, "time": 2}  # experiment -> axis of its options in the cube


@dataclass(frozen=True)
class Folds:
    """Every fold of one experiment, the fixed pair flattened in cube order."""

    experiment: str
    fixed: np.ndarray  # i64[F, 2]: indices of the two fixed axes (cube order)
    truth: np.ndarray  # i64[F]: the option with the least held-out risk
    predicted: np.ndarray  # i64[F]: the option with the least mean risk over the other folds
    held_out: np.ndarray  # f64[F, K]: risk of each option in the held-out cell
    predicted_risk: np.ndarray  # f64[F, K]: mean risk of each option over the other cells

    @property
    def correct(self) -> np.ndarray:
        return self.truth == self.predicted

    @property
    def accuracy(self) -> float:
        return float(np.mean(self.correct))


def _options_last(cube: np.ndarray, axis: int) -> np.ndarray:
    """[..., P, D, H] -> [..., A, B, K] with the option axis last (fixed axes in cube order)."""
    return np.moveaxis(cube, cube.ndim - 3 + axis, -1)


def loo_accuracy(cube: np.ndarray, experiment: str) -> np.ndarray:
    """Accuracy of one experiment for a batch of cubes f[..., P, D, H] -> f64[...]."""
    x = _options_last(np.asarray(cube, np.float64), EXPERIMENTS[experiment])
    n_cells = x.shape[-3] * x.shape[-2]
    total = x.sum(axis=(-3, -2), keepdims=True)
    others = (total - x) / (n_cells - 1)
    correct = np.argmin(others, axis=-1) == np.argmin(x, axis=-1)
    return correct.mean(axis=(-2, -1))


def leave_one_out(cube: np.ndarray, experiment: str) -> Folds:
    """All folds of one experiment on a single cube f[P, D, H]."""
    if experiment not in EXPERIMENTS:
        raise ValueError(f"experiment: unknown {experiment!r}; expected one of {list(EXPERIMENTS)}")
    cube = np.asarray(cube, np.float64)
    if cube.ndim != 3 or min(cube.shape) < 1:
        raise ValueError(f"cube: expected f[paths, days, times], got shape {cube.shape}")
    x = _options_last(cube, EXPERIMENTS[experiment])
    a, b, k = x.shape
    n_cells = a * b
    if n_cells < 2:
        raise ValueError(f"cube: a leave-one-out needs at least two folds (got {n_cells})")
    others = (x.sum(axis=(0, 1), keepdims=True) - x) / (n_cells - 1)
    fixed = np.array([(i, j) for i in range(a) for j in range(b)], np.int64)
    return Folds(
        experiment=experiment,
        fixed=fixed,
        truth=np.argmin(x, axis=-1).reshape(-1),
        predicted=np.argmin(others, axis=-1).reshape(-1),
        held_out=x.reshape(-1, k),
        predicted_risk=others.reshape(-1, k),
    )


def bootstrap_cubes(run_risk: np.ndarray, shape, n_resamples: int, seed: int, batch: int = 50):
    """Yield batches of risk cubes f64[b, *shape], each from runs resampled with replacement
    independently per traversal. run_risk: f[T, R] with T = prod(shape)."""
    r = np.asarray(run_risk, np.float64)
    t, n = r.shape
    rng = np.random.default_rng(seed)
    for lo in range(0, n_resamples, batch):
        b = min(batch, n_resamples - lo)
        idx = rng.integers(0, n, size=(b, t, n), dtype=np.int32)
        means = np.take_along_axis(r[None], idx, axis=2).mean(axis=2)
        yield means.reshape((b,) + tuple(shape))


def bootstrap_accuracy(run_risk, shape, n_resamples: int, seed: int, progress=None) -> dict:
    """Accuracy of each experiment on each bootstrap resample: {experiment: f64[n_resamples]}."""
    acc = {e: [] for e in EXPERIMENTS}
    done = 0
    for cubes in bootstrap_cubes(run_risk, shape, n_resamples, seed):
        for e in EXPERIMENTS:
            acc[e].append(loo_accuracy(cubes, e))
        done += len(cubes)
        if progress is not None:
            progress(done, n_resamples)
    return {e: np.concatenate(v) for e, v in acc.items()}


def interval(samples: np.ndarray, level: float = 0.95) -> tuple[float, float]:
    """Percentile interval of bootstrap samples."""
    lo, hi = np.quantile(samples, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)
