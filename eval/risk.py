"""Risk of traversals (paper Eqs. 1-4): R(x) = sum_i L_i * P(Accident | I_i), per Monte Carlo run.

I_i = (pedestrian bin at second i, Night, Weekday, Weather of the traversal). One jitted
computation covers all traversals x runs x seconds.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from bn.accident import night_state, pedestrian_bin, weather_state, weekday_state
from crowdsim.demand import DAYS, TIMES
from crowdsim.rollout import TraversalGrid


@functools.partial(jax.jit, static_argnames="loss")
def per_run_risk(near_counts, valid, night, weekday, weather, table, loss):
    """Risk of every run, dollars.

    near_counts: i32[T, R, S] pedestrians within 20 m per second; valid: bool[T, R, S];
    night, weekday: i32[T] BN states; weather: i32[T, R] BN state per run;
    table: f32[4, 2, 4, 4] P(Accident=yes | Pedestrians, Night, Weekday, Weather);
    loss: q -> dollars. Returns f32[T, R].
    """
    q = jnp.asarray(near_counts)
    p = table[
        pedestrian_bin(q),
        jnp.asarray(night)[:, None, None],
        jnp.asarray(weekday)[:, None, None],
        jnp.asarray(weather)[:, :, None],
    ]
    step_risk = jnp.where(valid, loss(q) * p, 0.0)
    return jnp.sum(step_risk, axis=-1)


def traversal_states(grid: TraversalGrid) -> tuple[np.ndarray, np.ndarray]:
    """BN Night and Weekday states i32[T] of each traversal (from its day and time)."""
    night = np.array([night_state(TIMES[t]) for t in grid.time_idx], np.int32)
    weekday = np.array([weekday_state(DAYS[d]) for d in grid.day_idx], np.int32)
    return night, weekday


def draw_weather(key, n_traversals: int, n_runs: int, weather: str, climate) -> np.ndarray:
    """Weather state i32[T, R]: fixed, or drawn once per run from `climate` ((name, p), ...)."""
    if weather != "climate":
        return np.full((n_traversals, n_runs), weather_state(weather), np.int32)
    states = np.array([weather_state(w) for w, _ in climate], np.int32)
    probs = np.array([p for _, p in climate], np.float32)
    t, r = np.indices((n_traversals, n_runs), dtype=np.int32)
    return np.asarray(_draw_climate(key, states, probs, t, r), np.int32)


@jax.jit
def _draw_climate(key, states, probs, t, r):
    """i32[T, R] states drawn with `probs`; keys per (traversal, run) so that fewer runs are a
    prefix of more runs."""

    def one(t, r):
        k = jax.random.fold_in(jax.random.fold_in(key, t), r)
        return states[jax.random.choice(k, probs.shape[0], p=probs)]

    return jax.vmap(jax.vmap(one))(t, r)


def summarise(run_risk: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean risk f64[T] over runs and its standard error f64[T] (0 with a single run)."""
    r = np.asarray(run_risk, np.float64)
    mean = r.mean(axis=1)
    se = r.std(axis=1, ddof=1) / np.sqrt(r.shape[1]) if r.shape[1] > 1 else np.zeros(len(r))
    return mean, se


def normalise_by_path(risk_mean: np.ndarray, grid: TraversalGrid) -> np.ndarray:
    """Risk of each traversal divided by the sum over its path's traversals (paper Fig. 3)."""
    out = np.zeros_like(risk_mean, dtype=np.float64)
    for p in np.unique(grid.path_idx):
        m = grid.path_idx == p
        out[m] = risk_mean[m] / risk_mean[m].sum()
    return out
