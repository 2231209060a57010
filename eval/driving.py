"""Driving the decisions: the chosen traversals, driven by each driver on the same runs.

After the leave-one-out decisions, every traversal that one of them chose (the predicted path of
a "which path?" fold, the predicted day of a "which day?" fold, the predicted time of a "which
time?" fold) is driven for its Monte Carlo runs by the learned controller and by the rule-based
driver. The runs are seeded by their traversal's index in the full grid
(``simulate_traversals(..., traversal_ids=...)``), so each driver meets the very same crowds as
in the risk table, and the driver that drove the risk table is not simulated twice.

Per driver: collisions with pedestrians, near misses (closest approach of a pedestrian to the car
body under ``near_miss_m`` = 1 m, no contact), speed-limit violations (top speed above the 10 m/s
limit), time-outs (the end not reached within the engine's horizon), mean travel time and mean
risk of those runs (the accident network on their per-second pedestrian counts).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crowdsim.rollout import TraversalGrid, TraversalResult
from eval import loo

NEAR_MISS_M = 1.0


def chosen_traversals(folds: dict, shape: tuple[int, int, int]) -> np.ndarray:
    """i64[C]: sorted distinct grid indices of the traversals any leave-one-out fold chose.

    `folds`: experiment -> :class:`loo.Folds` of a cube of `shape` (paths, days, times); the
    grid is path-major then day then time (``traversal_grid`` order)."""
    picks = []
    for experiment, f in folds.items():
        axis = loo.EXPERIMENTS[experiment]
        cells = np.insert(f.fixed, axis, f.predicted, axis=1)  # [F, 3] (path, day, time)
        picks.append(np.ravel_multi_index(cells.T, shape))
    return np.unique(np.concatenate(picks))


def subgrid(grid: TraversalGrid, idx: np.ndarray) -> TraversalGrid:
    """The traversals `idx` of `grid`, in that order."""
    return TraversalGrid(grid.path_idx[idx], grid.day_idx[idx], grid.time_idx[idx],
                         grid.path_names)


def take_runs(sim: TraversalResult, idx: np.ndarray, n_runs: int,
              grid: TraversalGrid) -> TraversalResult:
    """The first `n_runs` runs of the traversals `idx` of a simulation result."""
    fields = {name: getattr(sim, name)[idx, :n_runs] for name in (
        "near_counts", "valid", "collisions", "duration_s", "stalled", "min_gap_m", "max_speed",
        "n_pedestrians")}
    return TraversalResult(**fields, grid=grid, fps=sim.fps)


@dataclass(frozen=True)
class DrivingStats:
    """One driver on the chosen traversals (T traversals x R runs)."""

    driver: str
    runs: int
    collisions: int  # pedestrians that started touching the car, all runs together
    runs_with_collision: int
    near_misses: int  # runs whose closest approach was under NEAR_MISS_M without contact
    speeding: int  # runs whose top speed exceeded the speed limit
    timeouts: int  # runs that did not reach the end within the horizon
    mean_duration_s: float
    mean_risk: float  # dollars per run
    risk: np.ndarray  # f64[T] mean risk of each chosen traversal

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "risk"}
        d["risk_per_traversal"] = [float(x) for x in self.risk]
        return d


def driving_stats(name: str, sim: TraversalResult, run_risk: np.ndarray,
                  speed_limit: float) -> DrivingStats:
    """Counts of one driver's runs; `run_risk` f[T, R] dollars of the same runs."""
    touched = sim.collisions > 0
    return DrivingStats(
        driver=name,
        runs=int(sim.collisions.size),
        collisions=int(sim.collisions.sum()),
        runs_with_collision=int(touched.sum()),
        near_misses=int(np.sum((sim.min_gap_m < NEAR_MISS_M) & ~touched)),
        speeding=int(np.sum(sim.max_speed > speed_limit)),
        timeouts=int(sim.stalled.sum()),
        mean_duration_s=float(sim.duration_s.mean()),
        mean_risk=float(np.mean(run_risk)),
        risk=np.asarray(run_risk, np.float64).mean(axis=1),
    )


@dataclass(frozen=True)
class DrivingResult:
    """The chosen traversals and each driver's statistics on them."""

    chosen: np.ndarray  # i64[C] grid indices
    labels: list  # "A Mon 07:00" per chosen traversal
    stats: dict  # driver name -> DrivingStats
    primary: str  # the driver that drives the decisions (--driver)
    comparison: dict | None = None  # compare_decisions() of both drivers (--compare-risk)

    def to_dict(self) -> dict:
        return {"chosen": self.labels, "primary": self.primary,
                "drivers": {k: s.to_dict() for k, s in self.stats.items()},
                "comparison": self.comparison}


def compare_decisions(run_risk: dict, shape) -> dict:
    """How the driver changes risk and decisions, from the same runs driven by each driver.

    `run_risk`: driver -> f[T, R] dollars (every traversal of the grid, the same R runs).
    Returns {"drivers": [a, b], "risk_ratio": {path index -> mean risk b / a}, "experiments":
    {experiment -> {"accuracy": {a: .., b: ..}, "changed": folds whose predicted option differs,
    "folds": n}}}.
    """
    (a, ra), (b, rb) = run_risk.items()
    cube_a = np.asarray(ra, np.float64).mean(axis=1).reshape(shape)
    cube_b = np.asarray(rb, np.float64).mean(axis=1).reshape(shape)
    out = {"drivers": [a, b],
           "risk_ratio": [float(cube_b[p].mean() / max(cube_a[p].mean(), 1e-12))
                          for p in range(shape[0])],
           "experiments": {}}
    for e in loo.EXPERIMENTS:
        fa, fb = loo.leave_one_out(cube_a, e), loo.leave_one_out(cube_b, e)
        out["experiments"][e] = {
            "accuracy": {a: fa.accuracy, b: fb.accuracy},
            "changed": int(np.sum(fa.predicted != fb.predicted)),
            "folds": int(len(fa.predicted)),
        }
    return out
