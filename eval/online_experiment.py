"""``python -m eval online``: offline-only against online re-planning, on the same runs.

For each (day, time) cell the offline planner picks the path of least mean risk in a risk cube
simulated with the Monte Carlo engine (``--offline-runs`` runs per traversal). Then ``--runs``
driven runs per cell are simulated twice from the same keys: the planned path driven to the end
(offline only) and the same run re-planned at the fork (:mod:`eval.online`). Two scenarios:
``demand`` (every crowd drawn from the demand profile) and ``event`` (with probability
``--event-prob`` a run also holds an unmodelled crowd of ``--event-count`` pedestrians at landmark
``--event-landmark``, which the offline cube never saw). Writes online.json and online.md.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from crowdsim.demand import DAYS, TIMES, DemandError, day_index, time_index
from crowdsim.paths import output_dir
from eval.config import DEFAULT_CLIMATE, ConfigError, check_path
from eval.online import OnlineConfig

DEFAULT_DAYS = ("Mon", "Fri", "Sat", "Sun")
DEFAULT_TIMES = ("09:00", "13:00", "17:00")
SCENARIOS = ("demand", "event")


@dataclass(frozen=True)
class OnlineExperimentConfig:
    """Everything `python -m eval online` needs (runs, metres, a probability, dollars)."""

    runs: int = 10  # driven runs per (day, time) cell
    seed: int = 0
    days: tuple = DEFAULT_DAYS
    times: tuple = DEFAULT_TIMES
    weather: str = "clear"
    offline_runs: int = 30  # Monte Carlo runs per traversal of the offline risk cube
    event_landmark: int = 9  # landmark id of the unmodelled crowd (9: houses, West Road, on B)
    event_count: int = 40
    event_prob: float = 0.25
    w1_dollars: float = 10_000_000.0
    chunk_size: int = 32  # driven runs per compiled batch
    out_dir: str = "results/online"
    driver: str = "rule"  # who drives (the offline cube, the forward runs and the driven runs)
    checkpoint: str | None = None  # controller weights for driver "dqn" (default: shipped)
    online: OnlineConfig = field(default_factory=OnlineConfig)

    def __post_init__(self):
        for opt, v in (("--runs", self.runs), ("--offline-runs", self.offline_runs),
                       ("--chunk-size", self.chunk_size)):
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ConfigError(f"{opt}: must be a positive integer (got {v!r})")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0:
            raise ConfigError(f"--seed: must be a non-negative integer (got {self.seed!r})")
        try:
            d = [day_index(x, "--day") for x in self.days]
            t = [time_index(x, "--time") for x in self.times]
        except DemandError as e:
            raise ConfigError(str(e)) from None
        if not d or not t or len(set(d)) < len(d) or len(set(t)) < len(t):
            raise ConfigError(f"--day/--time: need distinct values (got {self.days!r}, "
                              f"{self.times!r})")
        object.__setattr__(self, "days", tuple(DAYS[i] for i in d))
        object.__setattr__(self, "times", tuple(TIMES[i] for i in t))
        from bn.accident import WEATHERS

        if self.weather != "climate" and self.weather not in WEATHERS:
            raise ConfigError(f"--weather: unknown weather {self.weather!r}; expected one of "
                              f"{list(WEATHERS) + ['climate']}")
        n = self.event_count
        if not isinstance(n, int) or isinstance(n, bool) or n < 0:
            raise ConfigError(f"--event-count: must be a non-negative integer (got {n!r})")
        p = self.event_prob
        if not isinstance(p, (int, float)) or not 0.0 <= p <= 1.0:
            raise ConfigError(f"--event-prob: must lie in [0, 1] (got {p!r})")
        if not isinstance(self.w1_dollars, (int, float)) or not self.w1_dollars > 0:
            raise ConfigError(f"--w1: must be a positive number (got {self.w1_dollars!r})")
        check_path(output_dir, "--out", self.out_dir)
        from eval.drivers import DRIVERS, resolve_checkpoint

        if self.driver not in DRIVERS:
            raise ConfigError(f"--driver: unknown driver {self.driver!r}; expected one of "
                              f"{list(DRIVERS)}")
        try:
            resolve_checkpoint(self.checkpoint)
        except ValueError as e:
            raise ConfigError(str(e)) from None

    def to_dict(self) -> dict:
        return asdict(self)


def _event_index(town, cfg: OnlineExperimentConfig) -> int:
    ids = [lm.id for lm in town.landmarks]
    if cfg.event_landmark not in ids:
        raise ConfigError(f"--event-landmark: no landmark with id {cfg.event_landmark!r}; "
                          f"this town has ids {ids}")
    return ids.index(cfg.event_landmark)


def _keys(key, cells, runs):
    """Per-run keys fold_in(fold_in(key, cell), run), cell = day * 7 + time (subset-stable)."""
    import jax
    import jax.numpy as jnp

    c = jnp.repeat(jnp.asarray(cells, jnp.uint32), runs)
    r = jnp.tile(jnp.arange(runs, dtype=jnp.uint32), len(cells))
    return jax.vmap(lambda a, b: jax.random.fold_in(jax.random.fold_in(key, a), b))(c, r)


def run_online_experiment(cfg: OnlineExperimentConfig, progress=None) -> dict:
    """Offline cube, plans, then offline-only and online driven runs; a JSON-ready summary.

    `progress(stage, done, total)` is called as work completes.
    """
    import jax

    import crowdsim
    from bn import accident as acc
    from eval.loss import LifeLoss
    from eval.online import decision_point, make_online_sim
    from eval.risk import draw_weather, per_run_risk, summarise, traversal_states

    say = progress or (lambda stage, done, total: None)
    timings = {}
    t0 = time.perf_counter()
    town, demand = crowdsim.load_town(), crowdsim.load_demand()
    ev = _event_index(town, cfg)
    table = acc.accident_table(acc.load_accident_network(), dtype=np.float32)
    loss = LifeLoss(cfg.w1_dollars)
    key = jax.random.key(cfg.seed)
    d_idx = [DAYS.index(d) for d in cfg.days]
    t_idx = [TIMES.index(t) for t in cfg.times]

    grid = crowdsim.traversal_grid(town, days=cfg.days, times=cfg.times)
    from eval.drivers import make_driver

    driver = make_driver(cfg.driver, cfg.checkpoint)
    sim = crowdsim.simulate_traversals(jax.random.fold_in(key, 0), town, grid, cfg.offline_runs,
                                       demand=demand, driver=driver,
                                       progress=lambda d, t: say("offline cube", d, t))
    night, weekday = traversal_states(grid)
    w = draw_weather(jax.random.fold_in(key, 1), len(grid), cfg.offline_runs, cfg.weather,
                     DEFAULT_CLIMATE)
    cube_mean, _ = summarise(per_run_risk(sim.near_counts, sim.valid, night, weekday, w, table,
                                          loss))
    cube = cube_mean.reshape(len(town.paths), len(d_idx), len(t_idx))
    timings["offline cube"] = time.perf_counter() - t0

    cells = [(d, t) for d in d_idx for t in t_idx]
    plan = {(d, t): int(np.argmin(cube[:, i, j]))
            for i, d in enumerate(d_idx) for j, t in enumerate(t_idx)}
    R, L = cfg.runs, len(town.landmarks)
    c_global = np.array([d * len(TIMES) + t for d, t in cells])
    keys = _keys(jax.random.fold_in(key, 2), c_global, R)
    weather = draw_weather(jax.random.fold_in(key, 3), len(DAYS) * len(TIMES), R, cfg.weather,
                           DEFAULT_CLIMATE)[c_global].reshape(-1)
    happens = np.asarray(jax.vmap(lambda k: jax.random.bernoulli(k, cfg.event_prob))(
        _keys(jax.random.fold_in(key, 4), c_global, R)))
    day = np.repeat([d for d, _ in cells], R).astype(np.int32)
    tim = np.repeat([t for _, t in cells], R).astype(np.int32)
    nig = np.array([acc.night_state(TIMES[t]) for t in tim], np.int32)
    wkd = np.array([acc.weekday_state(DAYS[d]) for d in day], np.int32)
    path_of = np.repeat([plan[c] for c in cells], R)
    N = len(day)
    capacity = np.array([lm.max_pedestrians for lm in town.landmarks])
    capacity[ev] = max(capacity[ev], cfg.event_count)

    t0 = time.perf_counter()
    results = {s: {} for s in SCENARIOS}
    todo = {"demand": np.arange(N), "event": np.flatnonzero(happens)}
    total = sum(len(v) for v in todo.values())
    done = 0
    devices = jax.local_devices()
    place = lambda x: x  # noqa: E731
    mesh = None
    if len(devices) > 1:  # split each chunk's runs over the host devices (same results)
        from jax.sharding import Mesh, NamedSharding, PartitionSpec

        mesh = Mesh(np.array(devices), ("runs",))
        shard = NamedSharding(mesh, PartitionSpec("runs"))
        place = lambda x: jax.device_put(x, shard)  # noqa: E731
    size = len(devices) * -(-cfg.chunk_size // len(devices))
    fns = {}  # plan path -> (decision point, compiled batch function), shared by the scenarios
    for s in SCENARIOS:
        plant = np.full((N, L), -1, np.int32)
        if s == "event":
            plant[:, ev] = cfg.event_count
        for p in sorted(set(path_of.tolist())):
            if p not in fns:
                dp = decision_point(town, town.path_names[p], cfg.online)
                fns[p] = dp, make_online_sim(town, demand, dp, capacity=capacity,
                                             online=cfg.online, loss=loss, driver=driver,
                                             mesh=mesh)
            dp, fn = fns[p]
            idx = todo[s][path_of[todo[s]] == p]
            for lo in range(0, len(idx), size):
                part = idx[lo: lo + size]
                pad = np.concatenate([part, np.full(size - len(part), part[0])])
                args = (keys[pad], day[pad], tim[pad], nig[pad], wkd[pad], weather[pad],
                        plant[pad])
                out = fn(*map(place, args), table)
                out = {k: np.asarray(v)[: len(part)] for k, v in out.items()}
                out["chosen_path"] = np.asarray(dp.candidates)[out.pop("chosen")]
                out.pop("estimate")
                for k, v in out.items():
                    results[s].setdefault(k, np.zeros((N,) + v.shape[1:], v.dtype))[part] = v
                done += len(part)
                say("driven runs", done, total)
    # Runs without the event are the demand scenario's runs, unchanged.
    quiet = ~happens
    for k, v in results["event"].items():
        v[quiet] = results["demand"][k][quiet]
    timings["driven runs"] = time.perf_counter() - t0

    summary = {}
    for s in SCENARIOS:
        res = results[s]
        risk = {}
        for pol in ("offline", "online"):
            risk[pol] = np.asarray(per_run_risk(res[f"{pol}_near"][:, None],
                                                res[f"{pol}_valid"][:, None], nig, wkd,
                                                weather[:, None], table, loss))[:, 0]
        diff = risk["online"].astype(np.float64) - risk["offline"]
        rows = {}
        for pol in ("offline", "online"):
            r = risk[pol].astype(np.float64)
            rows[pol] = {
                "runs": int(N),
                "risk_mean": float(r.mean()),
                "risk_se": float(r.std(ddof=1) / np.sqrt(N)) if N > 1 else 0.0,
                "collisions": int(res[f"{pol}_collisions"].sum()),
                "runs_with_collision": int((res[f"{pol}_collisions"] > 0).sum()),
                "travel_time_s": float(res[f"{pol}_duration_s"].mean()),
                "stalled": int(res[f"{pol}_stalled"].sum()),
                "switched": 0 if pol == "offline" else int((res["chosen_path"] != path_of).sum()),
            }
        sw = res["chosen_path"] != path_of
        rows["online_minus_offline"] = {
            "risk_mean": float(diff.mean()),
            "risk_se": float(diff.std(ddof=1) / np.sqrt(N)) if N > 1 else 0.0,
            "switched_runs": int(sw.sum()),
            "risk_change_where_switched": float(diff[sw].mean()) if sw.any() else 0.0,
            "switches_that_lowered_risk": int((diff[sw] < 0).sum()),
        }
        per_cell = []
        for ci, (d, t) in enumerate(cells):
            m = slice(ci * R, (ci + 1) * R)
            per_cell.append({
                "day": DAYS[d], "time": TIMES[t], "plan": town.path_names[plan[(d, t)]],
                "events": int(happens[m].sum()) if s == "event" else 0,
                "switched": int((res["chosen_path"][m] != path_of[m]).sum()),
                "risk_offline": float(risk["offline"][m].mean()),
                "risk_online": float(risk["online"][m].mean()),
            })
        summary[s] = {"policies": rows, "cells": per_cell}
    return {
        "config": cfg.to_dict(),
        "events": int(happens.sum()),
        "cube_mean_risk": {town.path_names[p]: cube[p].tolist() for p in range(len(town.paths))},
        "scenarios": summary,
        "timings_s": timings,
    }


def markdown_table(result: dict) -> str:
    """The comparison as a markdown table (risk in millions of dollars)."""
    lines = [
        "| scenario | policy | runs | mean realised risk (M$) | collisions (runs) "
        "| mean travel time (s) | stalled | switched |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for s, block in result["scenarios"].items():
        for pol in ("offline", "online"):
            r = block["policies"][pol]
            lines.append(
                f"| {s} | {pol} | {r['runs']} | {r['risk_mean'] / 1e6:,.1f} "
                f"± {r['risk_se'] / 1e6:,.1f} | {r['collisions']} ({r['runs_with_collision']}) "
                f"| {r['travel_time_s']:.1f} | {r['stalled']} | {r['switched']} |")
        d = block["policies"]["online_minus_offline"]
        where = (f"{d['risk_change_where_switched'] / 1e6:+,.1f} per switched run, "
                 f"{d['switches_that_lowered_risk']}/{d['switched_runs']} lower"
                 if d["switched_runs"] else "")
        lines.append(f"| {s} | online - offline | | {d['risk_mean'] / 1e6:+,.1f} "
                     f"± {d['risk_se'] / 1e6:,.1f} | | | | {where} |")
    return "\n".join(lines) + "\n"


def describe(result: dict) -> str:
    """A few lines saying what the table compares (for online.md)."""
    c = result["config"]
    o = c["online"]
    return (
        f"{c['runs']} driven runs per (day, time) for days {', '.join(c['days'])} at "
        f"{', '.join(c['times'])}, weather {c['weather']}, seed {c['seed']}; plans from an "
        f"offline risk cube of {c['offline_runs']} runs per traversal. Online: at the fork "
        f"{o['decide_before_m']:g} m ahead, landmarks within {o['sensing_radius_m']:g} m of it "
        f"are seen, {o['forward_runs']} forward runs per continuation, switch if "
        f"{o['hysteresis']:.0%} less risky. Scenario `event`: with probability "
        f"{c['event_prob']:g} a run holds {c['event_count']} pedestrians at landmark "
        f"{c['event_landmark']} instead of its demand draw ({result['events']} runs); its other "
        f"runs are those of `demand`. Same keys for both policies; risk as in the offline "
        f"cube (paper Eqs. 1-4) over the whole driven run.\n"
    )


def _parser() -> argparse.ArgumentParser:
    d = OnlineExperimentConfig()
    o = d.online
    ap = argparse.ArgumentParser(prog="python -m eval online", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=d.runs, help="driven runs per (day, time)")
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--day", nargs="+", default=list(d.days),
                    help=f"days, or 'all' (default {' '.join(d.days)})")
    ap.add_argument("--time", nargs="+", default=list(d.times),
                    help=f"times, or 'all' (default {' '.join(d.times)})")
    ap.add_argument("--weather", default=d.weather,
                    help="clear, cloudy, rain, fog, or 'climate' (drawn per run)")
    ap.add_argument("--offline-runs", type=int, default=d.offline_runs,
                    help="Monte Carlo runs per traversal of the offline risk cube")
    ap.add_argument("--forward-runs", type=int, default=o.forward_runs,
                    help="forward runs per continuation at a decision")
    ap.add_argument("--sensing-radius", type=float, default=o.sensing_radius_m, help="metres")
    ap.add_argument("--decide-before", type=float, default=o.decide_before_m,
                    help="metres before the fork")
    ap.add_argument("--hysteresis", type=float, default=o.hysteresis)
    ap.add_argument("--event-landmark", type=int, default=d.event_landmark, help="landmark id")
    ap.add_argument("--event-count", type=int, default=d.event_count)
    ap.add_argument("--event-prob", type=float, default=d.event_prob)
    ap.add_argument("--w1", type=float, default=d.w1_dollars, help="dollars per pedestrian")
    ap.add_argument("--chunk-size", type=int, default=d.chunk_size)
    ap.add_argument("--out", type=Path, default=Path(d.out_dir), help="output folder")
    ap.add_argument("--driver", default=d.driver, help="rule (default) or dqn")
    ap.add_argument("--checkpoint", type=Path, default=None,
                    help="controller.msgpack (or its folder) for --driver dqn")
    return ap


def config_from_args(argv=None) -> OnlineExperimentConfig:
    """Parse and validate the command line (raises ConfigError naming the option)."""
    a = _parser().parse_args(argv)
    days = DAYS if [x.lower() for x in a.day] == ["all"] else tuple(a.day)
    times = TIMES if [x.lower() for x in a.time] == ["all"] else tuple(a.time)
    online = OnlineConfig(forward_runs=a.forward_runs, sensing_radius_m=a.sensing_radius,
                          decide_before_m=a.decide_before, hysteresis=a.hysteresis)
    return OnlineExperimentConfig(
        runs=a.runs, seed=a.seed, days=days, times=times, weather=a.weather,
        offline_runs=a.offline_runs, event_landmark=a.event_landmark, event_count=a.event_count,
        event_prob=a.event_prob, w1_dollars=a.w1, chunk_size=a.chunk_size, out_dir=str(a.out),
        driver=a.driver, checkpoint=None if a.checkpoint is None else str(a.checkpoint),
        online=online,
    )


def main(argv=None) -> int:
    from crowdsim.atomic import exit_on_sigterm
    from crowdsim.rollout import use_all_cpu_cores

    exit_on_sigterm()
    use_all_cpu_cores()  # before JAX starts its backend: one host device per core
    t_start = time.perf_counter()
    try:
        cfg = config_from_args(argv)
        import crowdsim

        _event_index(crowdsim.load_town(), cfg)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    from crowdsim.atomic import enable_compilation_cache, write_text
    from eval.progress import StageBars

    enable_compilation_cache()
    progress = StageBars()

    n_cells = len(cfg.days) * len(cfg.times)
    print(f"online re-planning: {cfg.runs} runs x {n_cells} (day, time) cells, "
          f"{cfg.online.forward_runs} forward runs per continuation, seed {cfg.seed} -> "
          f"{cfg.out_dir}/")
    result = run_online_experiment(cfg, progress=progress)
    progress.close()
    result["timings_s"]["total"] = time.perf_counter() - t_start
    table = markdown_table(result)
    out = Path(cfg.out_dir)
    write_text(out / "online.json", json.dumps(result, indent=1) + "\n")
    write_text(out / "online.md", "# Offline-only against online re-planning\n\n"
               + describe(result) + "\n" + table)
    print(table)
    print("time per stage (s): " + ", ".join(f"{k} {v:.1f}"
                                              for k, v in result["timings_s"].items()))
    print(f"wrote {out}/online.json and {out}/online.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
