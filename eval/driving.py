"""How each driver drove: every run of the risk table, and the traversals the decisions chose.

The risk table's runs are driven by one driver (``--risk-driver``, the learned controller by
default, as in the paper). Its report is a view of those very runs, nothing is simulated again:
collisions with pedestrians; near-miss seconds (the engine's ``near_miss_s``: seconds at whose
sample the car's front would touch some walker not touching it yet within
``SimConfig.near_miss_ttc_s`` = 1.5 s, the time-to-collision surrogate safety measure of traffic
engineering, see :mod:`crowdsim.ttc`) and the runs with one; collisions and near-miss seconds
per 1000 km driven;
speed-limit violations (top speed above the 10 m/s limit), time-outs (the end not reached within
the engine's horizon), mean travel time and mean risk (the accident network on the per-second
pedestrian counts), over all runs and over the traversals that a leave-one-out decision chose;
and the list of runs with a collision, by traversal and run index, so that any of them can be
replayed
(``python -m eval render --path .. --day .. --time .. --run .. --seed .. --driver ..``).
With ``--compare`` the other driver drives every traversal on the same keys (so the same
crowds at the start) and gets the same report.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crowdsim.rollout import TraversalGrid, TraversalResult
from eval import loo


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
                         grid.path_names, grid.path_length_m)


def take_runs(sim: TraversalResult, idx: np.ndarray, n_runs: int,
              grid: TraversalGrid) -> TraversalResult:
    """The first `n_runs` runs of the traversals `idx` of a simulation result."""
    fields = {name: getattr(sim, name)[idx, :n_runs] for name in (
        "near_counts", "valid", "collisions", "duration_s", "stalled", "min_gap_m", "max_speed",
        "n_pedestrians", "near_miss_s")}
    return TraversalResult(**fields, grid=grid, fps=sim.fps, near_miss_ttc_s=sim.near_miss_ttc_s)


def run_distance_km(sim: TraversalResult) -> np.ndarray:
    """f64[T, R] km: each run's route length (its path's ``length_m`` in the town); a run that
    timed out counts its whole route too, though it stopped short of the end."""
    lengths = np.asarray(sim.grid.path_length_m, np.float64)
    if lengths.shape != (len(sim.grid.path_names),):
        raise ValueError(f"grid.path_length_m: needs one length per path of "
                         f"{sim.grid.path_names} (got {sim.grid.path_length_m!r})")
    per_traversal = lengths[sim.grid.path_idx] / 1000.0
    return np.broadcast_to(per_traversal[:, None], sim.collisions.shape)


def per_1000_km(count: float, km: float) -> float:
    """`count` events over `km` kilometres, per 1000 km (0 when nothing was driven)."""
    return float(count) * 1000.0 / km if km > 0 else 0.0


@dataclass(frozen=True)
class DrivingStats:
    """One driver's counts over T traversals x R runs."""

    driver: str
    runs: int
    collisions: int  # pedestrians that started touching the car, all runs together
    runs_with_collision: int
    near_miss_s: int  # near-miss seconds (the car's front within near_miss_ttc_s of a walker)
    runs_with_near_miss: int
    near_miss_ttc_s: float  # s, the TTC threshold of a near miss
    distance_km: float  # route length of every run together (a time-out counts its whole route)
    collisions_per_1000_km: float
    near_miss_s_per_1000_km: float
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
    """Counts of one driver's runs; `run_risk` f[T, R] dollars of the same runs.

    Rates per 1000 km divide by the route length of every run (:func:`run_distance_km`: a
    time-out counts its whole route).
    """
    touched = sim.collisions > 0
    collisions, near_miss_s = int(sim.collisions.sum()), int(sim.near_miss_s.sum())
    km = float(run_distance_km(sim).sum())
    return DrivingStats(
        driver=name,
        runs=int(sim.collisions.size),
        collisions=collisions,
        runs_with_collision=int(touched.sum()),
        near_miss_s=near_miss_s,
        runs_with_near_miss=int(np.sum(sim.near_miss_s > 0)),
        near_miss_ttc_s=float(sim.near_miss_ttc_s),
        distance_km=km,
        collisions_per_1000_km=per_1000_km(collisions, km),
        near_miss_s_per_1000_km=per_1000_km(near_miss_s, km),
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
