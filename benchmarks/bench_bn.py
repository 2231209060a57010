"""Speed of the bn package against pgmpy (one query at a time). A benchmark, not a test.

(a) accident probabilities for 1e7 timesteps: discretise the pedestrian count, gather
    P(Accident=yes | inputs) from the exact table and form the per-step risk Q_i * W1 * P;
    pgmpy answers the same queries one by one on a sample.
(b) batched posteriors on the bnlearn ``alarm`` network for 10,000 evidence rows (drawn by
    ancestral sampling, so every row is possible) against pgmpy one by one on a sample.

Run: .venv/bin/python benchmarks/bench_bn.py [--steps N] [--rows N] [--sample N]
Targets: >= 1e8 accident probabilities per second; >= 1000x pgmpy per query on alarm.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import bn  # noqa: E402
from bn import accident as acc  # noqa: E402

W1 = 0.5
"""Stand-in for the paper's risk weight W1 (any constant; it only scales the risk)."""

ALARM_EVIDENCE = {
    # (query, evidence variables): a diagnostic query from the monitored quantities
    "3 evidence": ("LVFAILURE", ("HRBP", "BP", "CVP")),
    "8 evidence": ("HYPOVOLEMIA", ("HRBP", "HREKG", "HRSAT", "CVP", "PCWP", "BP", "EXPCO2",
                                   "MINVOL")),
    "14 evidence": ("PULMEMBOLUS", ("HRBP", "HREKG", "HRSAT", "CVP", "PCWP", "BP", "EXPCO2",
                                    "MINVOL", "SAO2", "PRESS", "ARTCO2", "HISTORY", "FIO2",
                                    "VENTALV")),
}


def best_of(fn, repeats: int) -> float:
    """Smallest wall time of ``repeats`` calls of fn (which must block until done), seconds."""
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def pgmpy_per_query(ve, query: str, rows: list[dict], state: str | None = None):
    """Time pgmpy's VariableElimination on each evidence dict; (seconds per query, answers)."""
    answers = []
    t = time.perf_counter()
    for ev in rows:
        res = ve.query([query], evidence=ev, show_progress=False)
        answers.append(res.get_value(**{query: state}) if state is not None else
                       np.asarray(res.values))
    return (time.perf_counter() - t) / len(rows), answers


def bench_accident(steps: int, sample: int, rng: np.random.Generator) -> dict:
    from pgmpy.inference import VariableElimination

    print(f"\n(a) accident probabilities, {steps:.3g} timesteps")
    net = acc.load_accident_network()
    t = time.perf_counter()
    table = acc.accident_table(net)  # f32[4, 2, 4, 4], exact (float64 then cast)
    t_table = time.perf_counter() - t
    flat = jnp.asarray(table.reshape(-1))

    @jax.jit
    def risk(count, night, weekday, weather, q):
        ped = acc.pedestrian_bin(count)
        idx = ((ped * 2 + night) * 4 + weekday) * 4 + weather
        p = flat[idx]
        return p, q * W1 * p

    count = jnp.asarray(rng.integers(0, 30, steps, dtype=np.int32))
    night = jnp.asarray(rng.integers(0, 2, steps, dtype=np.int32))
    weekday = jnp.asarray(rng.integers(0, 4, steps, dtype=np.int32))
    weather = jnp.asarray(rng.integers(0, 4, steps, dtype=np.int32))
    q = jnp.asarray(rng.random(steps, dtype=np.float32))
    args = (count, night, weekday, weather, q)
    t = time.perf_counter()
    jax.block_until_ready(risk(*args))
    t_compile = time.perf_counter() - t
    t_run = best_of(lambda: jax.block_until_ready(risk(*args)), 5)
    p, r = risk(*args)

    # pgmpy: the same queries, one by one, on a sample of the timesteps
    model = bn.to_pgmpy(net)
    ve = VariableElimination(model)
    pick = rng.choice(steps, size=sample, replace=False)
    cols = {v: np.asarray(a)[pick] for v, a in (("count", count), ("Night", night),
                                                ("Weekday", weekday), ("Weather", weather))}
    peds = acc.pedestrian_bin(cols["count"])
    rows = [{"Pedestrians": net.states["Pedestrians"][peds[i]],
             "Night": net.states["Night"][cols["Night"][i]],
             "Weekday": net.states["Weekday"][cols["Weekday"][i]],
             "Weather": net.states["Weather"][cols["Weather"][i]]} for i in range(sample)]
    t_pg, ans = pgmpy_per_query(ve, "Accident", rows, "yes")
    ref_risk = np.asarray(q)[pick] * W1 * np.array(ans)
    err_p = np.abs(np.asarray(p)[pick] - np.array(ans)).max()
    err_r = np.abs(np.asarray(r)[pick] - ref_risk).max()

    # the generic engine on the same network (exact inference per row, no table), 1e6 rows
    n_eng = min(steps, 1_000_000)
    ev = {"Night": night[:n_eng], "Weekday": weekday[:n_eng], "Weather": weather[:n_eng],
          "Pedestrians": acc.pedestrian_bin(count[:n_eng])}
    jax.block_until_ready(bn.posterior(net, "Accident", ev))
    t_eng = best_of(lambda: jax.block_until_ready(bn.posterior(net, "Accident", ev)), 3)

    rate = steps / t_run
    per_step = t_run / steps
    print(f"  exact table f32{list(table.shape)} built in {t_table * 1e3:.1f} ms")
    print(f"  jit compile + first call: {t_compile * 1e3:.1f} ms")
    print(f"  bn gather + risk: {t_run * 1e3:.2f} ms for {steps:.3g} steps = "
          f"{rate:.3g} accident probabilities / s ({per_step * 1e9:.2f} ns per step)")
    print(f"  (bn.posterior, batched variable elimination without the table: {n_eng:.3g} "
          f"rows in {t_eng * 1e3:.1f} ms = {n_eng / t_eng:.3g} / s)")
    print(f"  pgmpy VariableElimination, {sample} queries one by one: "
          f"{t_pg * 1e3:.3f} ms per query")
    print(f"  ratio pgmpy / bn per query: {t_pg / per_step:.3g}x")
    print(f"  max |P_bn - P_pgmpy| on the sample: {err_p:.2e}; max |risk diff| {err_r:.2e}")
    print(f"  target >= 1e8 / s: {'MET' if rate >= 1e8 else 'NOT MET'}")
    return {"steps": steps, "table_ms": t_table * 1e3, "compile_ms": t_compile * 1e3,
            "run_s": t_run, "per_s": rate, "engine_rows": n_eng, "engine_rows_per_s": n_eng / t_eng,
            "pgmpy_queries": sample, "pgmpy_ms_per_query": t_pg * 1e3,
            "ratio": t_pg / per_step, "max_err_p": float(err_p), "max_err_risk": float(err_r)}


def bench_alarm(rows: int, sample: int, rng: np.random.Generator) -> dict:
    from pgmpy.inference import VariableElimination

    alarm = Path(__import__("pgmpy").__file__).parent / "utils/example_models/alarm.bif.gz"
    print(f"\n(b) batched posteriors on alarm ({alarm.name}), {rows} evidence rows")
    t = time.perf_counter()
    net = bn.read_bif(alarm)
    print(f"  bn.read_bif: {(time.perf_counter() - t) * 1e3:.1f} ms, {net}")
    model = bn.to_pgmpy(net)
    ve = VariableElimination(model)
    data = bn.forward_sample(net, rows, rng)
    ratios, queries = [], []
    for label, (query, ev_vars) in ALARM_EVIDENCE.items():
        ev = {v: jnp.asarray(data[v]) for v in ev_vars}
        t = time.perf_counter()
        jax.block_until_ready(bn.posterior(net, query, ev))
        t_first = time.perf_counter() - t
        t_run = best_of(lambda ev=ev, query=query: jax.block_until_ready(
            bn.posterior(net, query, ev)), 7)
        post = np.asarray(bn.posterior(net, query, ev))
        pick = rng.choice(rows, size=sample, replace=False)
        pg_rows = [{v: net.states[v][int(data[v][i])] for v in ev_vars} for i in pick]
        t_pg, ans = pgmpy_per_query(ve, query, pg_rows)
        err = np.abs(post[pick] - np.array(ans)).max()
        per_row = t_run / rows
        ratio = t_pg / per_row
        ratios.append(ratio)
        queries.append({"evidence": label, "query": query, "first_call_ms": t_first * 1e3,
                        "us_per_row": per_row * 1e6, "pgmpy_ms_per_query": t_pg * 1e3,
                        "ratio": ratio, "max_err": float(err)})
        print(f"  P({query} | {label}): plan + compile + first call {t_first * 1e3:.0f} ms; "
              f"{rows} rows in {t_run * 1e3:.2f} ms = {per_row * 1e6:.3f} us per row; "
              f"pgmpy {t_pg * 1e3:.3f} ms per query; ratio {ratio:.3g}x; "
              f"max |diff| {err:.1e} (float32)")
    print(f"  target >= 1000x pgmpy per query: "
          f"{'MET' if min(ratios) >= 1000 else 'NOT MET'} (smallest ratio {min(ratios):.3g}x)")
    return {"rows": rows, "pgmpy_queries": sample, "queries": queries, "min_ratio": min(ratios)}


def run(steps: int = 10_000_000, rows: int = 10_000, sample: int = 200, seed: int = 0) -> dict:
    """Both measurements, printed as they go; their figures as a dict."""
    warnings.filterwarnings("ignore", category=FutureWarning)  # pgmpy deprecation notes
    import pgmpy

    print(f"bn benchmark: jax {jax.__version__} on {jax.devices()[0].platform}, "
          f"pgmpy {pgmpy.__version__}, numpy {np.__version__}, python {platform.python_version()}, "
          f"{os.cpu_count()} CPUs, float32 (jax_enable_x64={jax.config.jax_enable_x64})")
    rng = np.random.default_rng(seed)
    return {"accident": bench_accident(int(steps), sample, rng),
            "alarm": bench_alarm(rows, sample, rng), "pgmpy": pgmpy.__version__}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=float, default=1e7, help="accident timesteps")
    ap.add_argument("--rows", type=int, default=10_000, help="alarm evidence rows")
    ap.add_argument("--sample", type=int, default=200, help="pgmpy queries per measurement")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    run(a.steps, a.rows, a.sample, a.seed)


if __name__ == "__main__":
    main()
