"""risk.csv recomputed by hand: the experiment's (run_experiment, write_outputs) risk_mean and
risk_se of a few traversals from their near counts, the accident network's CPTs (pgmpy's BIF
reader and variable elimination, not bn's), and the (day, hour) -> Night / Weekday mapping
written out here; and the experiment's cube is indexed [path, day, time].

The Monte Carlo simulation is replaced by known near counts (random, distinct per traversal
and run, with runs of different lengths), so that the test is about what the experiment makes
of them: the simulator has tests of its own (tests/crowdsim)."""

import csv
import warnings

import jax
import numpy as np
import pytest

import crowdsim
import eval.experiment as experiment
from crowdsim import rollout
from eval.config import ExperimentConfig
from eval.report import write_outputs

pytest.importorskip("pgmpy")
pytestmark = pytest.mark.filterwarnings("ignore::FutureWarning")  # pgmpy deprecation notes

RUNS = 3
W1 = 10_000_000.0  # dollars per pedestrian near the car (the default LifeLoss)
# (path, day, time): a weekend night, a weekday day at the first hour of the day (07:00 is
# day), a Friday night and a Sunday day.
CASES = [("B", "Sat", "19:00"), ("A", "Tue", "07:00"), ("C", "Fri", "19:00"),
         ("A", "Sun", "11:00")]


class _FakeSimulation:
    """Stands in for crowdsim.simulate_traversals: a TraversalResult of the grid it is given
    (every field the engine returns, zero), with random near counts in [0, 30) over a random
    number of valid seconds per run."""

    def __init__(self):
        self.grid = None
        self.near = self.valid = None

    def __call__(self, key, town, grid, n_runs, *, demand=None, driver=None, chunk_size=1024,
                 progress=None, config=None, **kw):
        config = config or rollout.SimConfig()
        world = rollout.build_world(town, demand or crowdsim.load_demand(), config)
        n_sec = rollout.horizon_seconds(town, config)
        # The per-run outputs of the engine, traced only (nothing is simulated or compiled).
        per_run = jax.eval_shape(lambda k: rollout.simulate_one(
            k, 0, 0, 0, world, driver=crowdsim.make_rule_based_driver(), config=config,
            n_seconds=n_sec, n_slots=8), jax.random.key(0))
        shape = (len(grid), n_runs)
        out = {k: np.zeros(shape + v.shape, v.dtype) for k, v in per_run.items()}
        rng = np.random.default_rng(7)
        length = rng.integers(20, n_sec, size=shape)
        valid = np.arange(n_sec) < length[..., None]
        near = np.where(valid, rng.integers(0, 30, size=shape + (n_sec,)), 0)
        out.update(near_counts=near.astype(np.int32), valid=valid,
                   duration_s=length.astype(np.float32))
        self.grid, self.near, self.valid = grid, out["near_counts"], valid
        return crowdsim.TraversalResult(**out, grid=grid, fps=config.fps)


def _pgmpy_p_accident():
    """P(Accident = yes | Pedestrians, Night, Weekday, Weather) by state names, from the BIF
    file read by pgmpy and its variable elimination (the hidden variables summed out)."""
    from pathlib import Path

    from pgmpy.inference import VariableElimination
    from pgmpy.readwrite import BIFReader

    import bn

    bif = Path(bn.__file__).parent / "data" / "accident.bif"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ve = VariableElimination(BIFReader(str(bif)).get_model())

    def p(pedestrians, night, weekday, weather):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = ve.query(["Accident"], evidence={
                "Pedestrians": pedestrians, "Night": night, "Weekday": weekday,
                "Weather": weather}, show_progress=False)
        return float(res.values[res.state_names["Accident"].index("yes")])

    return p


def _states(count, day, time):
    """BIF state names of one second, written out from the network's documentation: counts
    0-2, 3-7, 8-15, 16+; night before 07:00 or from 19:00; Mon-Thu, Fri, Sat, Sun."""
    ped = "0to2" if count <= 2 else "3to7" if count <= 7 else "8to15" if count <= 15 else "16plus"
    hour = int(time.split(":")[0])
    night = "true" if hour < 7 or hour >= 19 else "false"
    weekday = {"Mon": "MonThu", "Tue": "MonThu", "Wed": "MonThu", "Thu": "MonThu"}.get(day, day)
    return ped, night, weekday


def test_risk_csv_is_the_risk_of_the_near_counts_under_the_accident_network(
        tmp_path, monkeypatch):
    fake = _FakeSimulation()
    monkeypatch.setattr(crowdsim, "simulate_traversals", fake)
    config = ExperimentConfig(runs=RUNS, bootstrap=20, weather="rain", runs_curve=(2,),
                              out_dir=str(tmp_path))
    result = experiment.run_experiment(config, driver=crowdsim.make_rule_based_driver())
    assert fake.grid is not None and len(fake.grid) == 147
    write_outputs(result, tmp_path)
    rows = {(r["path"], r["day"], r["time"]): r
            for r in csv.DictReader((tmp_path / "risk.csv").open())}
    assert len(rows) == 147

    p_yes = _pgmpy_p_accident()
    cube = result.cube(result.risk_mean)
    names = result.town.path_names
    days = ("Mon", "Tue", "Wed", "Thu", "Fri", "Sat", "Sun")
    times = ("07:00", "09:00", "11:00", "13:00", "15:00", "17:00", "19:00")
    assert cube.shape == (3, 7, 7)
    seen_night = set()
    for path, day, time in CASES:
        t = fake.grid.index(path, day, time)  # where the simulation put this traversal
        per_run = np.zeros(RUNS)
        for r in range(RUNS):
            for s in np.flatnonzero(fake.valid[t, r]):
                q = int(fake.near[t, r, s])
                ped, night, weekday = _states(q, day, time)
                per_run[r] += q * W1 * p_yes(ped, night, weekday, "rain")
        seen_night.add(_states(0, day, time)[1])
        mean = per_run.mean()
        se = per_run.std(ddof=1) / np.sqrt(RUNS)
        row = rows[(path, day, time)]
        assert float(row["risk_mean"]) == pytest.approx(mean, rel=2e-5), (path, day, time)
        assert float(row["risk_se"]) == pytest.approx(se, rel=1e-4)
        assert int(row["runs"]) == RUNS
        # The experiment's cube (the leave-one-out decisions' input) is [path, day, time].
        c = cube[names.index(path), days.index(day), times.index(time)]
        assert c == pytest.approx(mean, rel=2e-5)
    assert seen_night == {"true", "false"}
    # The traversals differ: a mix-up of rows would not go unseen.
    risks = [float(rows[c]["risk_mean"]) for c in CASES]
    assert len(set(risks)) == len(CASES)

