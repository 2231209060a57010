"""How each driver drove: every run of the risk table, and the traversals the decisions chose.

The risk table's runs are driven by one driver (``--risk-driver``, the learned controller by
default, as in the paper). Its report is a view of those very runs, nothing is simulated again:
collisions with pedestrians, near misses (closest approach of a pedestrian to the car body under
``NEAR_MISS_M`` = 1 m, no contact), speed-limit violations (top speed above the 10 m/s limit),
time-outs (the end not reached within the engine's horizon), mean travel time and mean risk
(the accident network on the per-second pedestrian counts), over all runs and over the
traversals that a leave-one-out decision chose; and the list of runs with a collision, by
traversal and run index, so that any of them can be replayed
(``python -m crowdsim render --path .. --day .. --time .. --run .. --seed ..``).
With ``--compare`` the other driver drives every traversal on the same keys (so the same
crowds at the start) and gets the same report.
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
    """One driver's counts over T traversals x R runs."""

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


def collision_runs(sim: TraversalResult) -> list[dict]:
    """The runs with a collision, per traversal: [{"traversal": "A Mon 07:00", "path", "day",
    "time", "runs": [run indices], "collisions": [pedestrians touched in each]}], in grid order.
    Run r of traversal t is replayed by its key ``crowdsim.rollout.run_key(key, t, r)``."""
    out = []
    for t in np.flatnonzero((sim.collisions > 0).any(axis=1)):
        runs = np.flatnonzero(sim.collisions[t] > 0)
        path, day, time = sim.grid.label(int(t)).split()
        out.append({"traversal": sim.grid.label(int(t)), "path": path, "day": day, "time": time,
                    "runs": [int(r) for r in runs],
                    "collisions": [int(c) for c in sim.collisions[t, runs]]})
    return out


@dataclass(frozen=True)
class DriverReport:
    """One driver's runs: all of them, those of the chosen traversals, the colliding ones."""

    driver: str
    all_runs: DrivingStats  # every traversal x every run it drove
    chosen: DrivingStats  # the chosen traversals' runs (a view of the same runs)
    collision_runs: list  # collision_runs() of its simulation

    def to_dict(self) -> dict:
        return {"all_runs": self.all_runs.to_dict(), "chosen_traversals": self.chosen.to_dict(),
                "collision_runs": self.collision_runs}


def driver_report(name: str, sim: TraversalResult, run_risk: np.ndarray, chosen: np.ndarray,
                  speed_limit: float) -> DriverReport:
    """The report of simulation `sim` of the whole grid (run_risk f[T, R] dollars of its runs);
    `chosen` i64[C] grid indices of the chosen traversals."""
    view = take_runs(sim, chosen, sim.collisions.shape[1], subgrid(sim.grid, chosen))
    return DriverReport(
        driver=name,
        all_runs=driving_stats(name, sim, run_risk, speed_limit),
        chosen=driving_stats(name, view, np.asarray(run_risk)[chosen], speed_limit),
        collision_runs=collision_runs(sim),
    )


@dataclass(frozen=True)
class DrivingResult:
    """The chosen traversals and each driver's report."""

    chosen: np.ndarray  # i64[C] grid indices
    labels: list  # "A Mon 07:00" per chosen traversal
    drivers: dict  # driver name -> DriverReport; the risk table's driver first
    primary: str  # the risk table's driver (--risk-driver)
    comparison: dict | None = None  # compare_decisions() of both drivers (--compare)

    def to_dict(self) -> dict:
        return {"chosen": self.labels, "primary": self.primary,
                "drivers": {k: r.to_dict() for k, r in self.drivers.items()},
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
