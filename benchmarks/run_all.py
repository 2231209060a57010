"""Every benchmark in one go: the engine's roofline, simulator, env, BN, trainer, controller
decisions and the whole experiment. Not a test.

Runs bench_roofline, bench_sim, bench_env, bench_bn, bench_controller and bench_engine_driver in
this process
(their ``run`` functions), bench_train and ``python -m eval`` as subprocesses (timed, their
output kept; a failure is recorded, not raised), then writes ``benchmarks/results.json``
(machine, jax, devices, date, load average, per benchmark: sizes, figures, baseline, ratio,
targets met or missed) and ``benchmarks/results.md`` (the table), both atomically.

Sizes: the default finishes in about 10-15 minutes on a 2-core CPU; ``--quick`` in about 3;
``--full`` uses the full sizes (147 traversals x 100 runs, the experiment at 100 runs).

Run: .venv/bin/python benchmarks/run_all.py [--quick | --full]
     [--only roofline sim env bn train controller engine_driver eval]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import subprocess
import sys
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from crowdsim.paths import check_or_exit, output_dir  # noqa: E402
from crowdsim.rollout import use_all_cpu_cores  # noqa: E402  (imports jax, starts no backend)

use_all_cpu_cores()  # before any JAX computation: one host device per core

import jax  # noqa: E402

from crowdsim.atomic import write_text  # noqa: E402

SIZES = {
    "quick": {
        "roofline": {"runs": 32, "repeats": 3},
        "sim": {"n_runs": 2, "numpy_runs": 2},
        "env": {"work": 20_000, "batches": (64, 1024), "numpy_steps": 1000},
        "bn": {"steps": 1_000_000, "rows": 2_000, "sample": 50},
        "train": ["--iterations", "100"],
        "controller": {"batch": 1024, "repeats": 5},
        "engine_driver": {"runs": 16, "repeats": 3},
        "eval": ["--runs", "1"],
    },
    "default": {
        "roofline": {"runs": 64, "repeats": 5},
        "sim": {"n_runs": 20, "numpy_runs": 4},
        "env": {"work": 50_000, "batches": (1, 64, 1024, 4096), "numpy_steps": 3000},
        "bn": {"steps": 10_000_000, "rows": 10_000, "sample": 200},
        "train": ["--iterations", "200"],
        "controller": {"batch": 1024, "repeats": 20},
        "engine_driver": {"runs": 64, "repeats": 10},
        "eval": ["--runs", "5"],
    },
    "full": {
        "roofline": {"runs": 256, "repeats": 5},
        "sim": {"n_runs": 100, "numpy_runs": 6},
        "env": {"work": 50_000, "batches": (1, 64, 1024, 4096), "numpy_steps": 3000},
        "bn": {"steps": 10_000_000, "rows": 10_000, "sample": 200},
        "train": ["--iterations", "400"],
        "controller": {"batch": 1024, "repeats": 20},
        "engine_driver": {"runs": 256, "repeats": 10},
        "eval": ["--runs", "100"],
    },
}
ORDER = ("roofline", "sim", "env", "bn", "train", "controller", "engine_driver", "eval")


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine() -> dict:
    return {
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def target(name: str, met) -> dict:
    return {"target": name, "met": None if met is None else bool(met)}


# --------------------------------------------------------------------------------------------
# One function per benchmark: (sizes, list of table rows); a row holds the headline figure,
# the baseline measured in the same run, the ratio, the targets and the raw figures.
# --------------------------------------------------------------------------------------------
def bench_sim(sizes: dict) -> list[dict]:
    import bench_sim

    d = bench_sim.run(**sizes)
    j, n = d["jax"], d["numpy"]
    return [{
        "name": "simulator (bench_sim)",
        "sizes": f"{j['traversals']} traversals x {j['runs']} runs, {j['fps']} FPS; NumPy on "
                 f"{n['runs']} sampled runs",
        "figure": f"{j['pedestrian_steps_per_s']:.3g} pedestrian-steps/s ({j['run_s']:.1f} s "
                  f"after {j['compile_s']:.1f} s compile)",
        "baseline": f"NumPy, one run at a time: {n['pedestrian_steps_per_s']:.3g} "
                    "pedestrian-steps/s",
        "ratio": d["ratio"],
        "targets": [target(k, v) for k, v in d["targets"].items()],
        "figures": d,
    }]


def bench_env(sizes: dict) -> list[dict]:
    import bench_env

    d = bench_env.run(**sizes)
    b, n = d["best"], d["numpy"]
    return [{
        "name": "env (bench_env)",
        "sizes": f"{d['scenario']}, batches {', '.join(str(x) for x in sizes['batches'])}, "
                 f"{sizes['work']} env steps per call",
        "figure": f"{b['env_steps_per_s']:.3g} env steps/s with observations "
                  f"(B={b['batch']}, {b['devices']} device(s))",
        "baseline": f"NumPy env in a Python loop: {n['env_steps_per_s']:.4g} env steps/s",
        "ratio": d["ratio"],
        "targets": [target(">= 1e5 env steps/s", b["env_steps_per_s"] >= 1e5)],
        "figures": d,
    }]


def bench_bn(sizes: dict) -> list[dict]:
    import bench_bn

    d = bench_bn.run(**sizes)
    a, al = d["accident"], d["alarm"]
    per_row = [q["us_per_row"] for q in al["queries"]]
    pg = [q["pgmpy_ms_per_query"] for q in al["queries"]]
    ratios = [q["ratio"] for q in al["queries"]]
    return [{
        "name": "BN: accident probability + risk (bench_bn)",
        "sizes": f"{a['steps']:.3g} timesteps; pgmpy on {a['pgmpy_queries']}",
        "figure": f"{a['per_s']:.3g} per s",
        "baseline": f"pgmpy VariableElimination: {a['pgmpy_ms_per_query']:.3g} ms per query",
        "ratio": a["ratio"],
        "targets": [target(">= 1e8 per s", a["per_s"] >= 1e8)],
        "figures": a,
    }, {
        "name": "BN: alarm posteriors (bench_bn)",
        "sizes": f"{al['rows']} evidence rows, 3/8/14 evidence; pgmpy on {al['pgmpy_queries']}",
        "figure": f"{min(per_row):.3g}-{max(per_row):.3g} us per row",
        "baseline": f"pgmpy: {min(pg):.3g}-{max(pg):.3g} ms per query",
        "ratio": min(ratios),
        "ratio_range": [min(ratios), max(ratios)],
        "targets": [target(">= 1000x pgmpy per query", min(ratios) >= 1000)],
        "figures": al,
    }]


def bench_controller(sizes: dict) -> list[dict]:
    import bench_controller

    d = bench_controller.run(**sizes)
    return [{
        "name": "controller decisions (bench_controller)",
        "sizes": f"batch {d['batch']}, {d['network']} network, grid {d['grid']}, "
                 f"{d['mean_pedestrians_in_grid']:.1f} pedestrians per grid",
        "figure": f"{d['engine_decisions_per_s']:.4g} decisions/s from the state, no grid "
                  f"built (same actions: {100 * d['same_actions']:.1f}%)",
        "baseline": f"grid + network: {d['baseline_decisions_per_s']:.4g} decisions/s",
        "ratio": d["ratio"],
        "targets": [target(">= 50,000 decisions/s at batch 1024", d["target_met"])],
        "figures": d,
    }]


def bench_engine_driver(sizes: dict) -> list[dict]:
    import bench_engine_driver

    d = bench_engine_driver.run(**sizes)
    k = d["kernels"]
    return [{
        "name": "learned controller inside the engine (bench_engine_driver)",
        "sizes": f"{', '.join(d['traversals'])} x {d['runs_per_traversal']} runs; kernels on "
                 f"{k['batch']} runs, {k['pedestrian_slots']} pedestrian slots",
        "figure": f"{d['learned']['decisions_per_s']:.4g} decisions/s inside the engine; "
                  f"decisions {100 * k['decision_share']:.0f}% of an engine second",
        "baseline": f"rule driver: {d['rule']['run_seconds_per_s']:.4g} run-seconds/s "
                    f"(learned: {d['learned']['run_seconds_per_s']:.4g}; with its weights as "
                    f"constants of the program: "
                    f"{d['learned_weights_as_constants']['run_seconds_per_s']:.4g})",
        "ratio": d["ratio_rule_over_learned"],
        "targets": [],
        "figures": d,
    }]


def bench_roofline(sizes: dict) -> list[dict]:
    import bench_roofline

    args = argparse.Namespace(runs=sizes["runs"], repeats=sizes["repeats"],
                               traversal="A Fri 17:00", bandwidth_mib=256, matmul_n=1024,
                               experiment_runs=14_700, mean_travel_s=None)
    d = bench_roofline.run(args)
    rows = []
    for name, unit in (("rule", "pedestrian_step"), ("learned", "decision")):
        r = d[name]["roofline"]
        rows.append({
            "name": f"roofline, {name} driver (bench_roofline)",
            "sizes": f"{d['traversal']}, {d['runs']} runs, {d[name]['slots']} pedestrian slots",
            "figure": f"{r[unit + '_per_s']:.4g} {unit.replace('_', '-')}s/s, "
                      f"{100 * r['fraction_of_cache_roofline']:.1f}% of the in-cache roofline",
            "baseline": f"limit {r[unit + '_limit_cache']:.4g}/s in cache "
                        f"({r['cache_bound']}-bound), {r[unit + '_limit_dram']:.4g}/s from DRAM",
            "ratio": r["fraction_of_cache_roofline"],
            "targets": ([target(">= 30% of the roofline", r["fraction_of_cache_roofline"] >= 0.3)]
                        if name == "rule" else []),
            "figures": {"limits": d["limits"], name: d[name]},
        })
    f = d["floor"]
    rows.append({
        "name": "the learned driver's floor (bench_roofline)",
        "sizes": f"the network's {f['network_flops_per_decision']:.4g} FLOP per decision, "
                 f"{d['learned']['cost']['decisions_per_second']} decisions per run-second, "
                 f"each frame at its roofline",
        "figure": f"learned engine at most {f['learned_run_seconds_per_s_limit']:.4g} "
                  f"run-seconds/s; {f['experiment_runs']} runs at the speed limit at least "
                  f"{f['experiment_floor_s']['speed_limit']:.1f} s of network arithmetic",
        "baseline": f"rule driver: {f['rule_run_seconds_per_s']:.4g} run-seconds/s (same run)",
        "ratio": f["learned_over_rule_limit"],
        "targets": [],
        "figures": f,
    })
    m = d["measured_floor"]
    rows.append({
        "name": "the learned driver's floor as this machine runs (bench_roofline)",
        "sizes": f"{d['traversal']}, {m['runs']} runs, one device: the frames and samples of a "
                 f"driver that decides nothing + the network's products of "
                 f"{m['decisions_per_run_second']} decisions (XLA's dots, "
                 f"{m['products_flops_per_s'] / 1e9:.1f} GFLOP/s)",
        "figure": f"learned engine at most {m['learned_run_seconds_per_s_limit']:.4g} "
                  f"run-seconds/s (now {m['learned_run_seconds_per_s']:.4g}); "
                  f"{m['experiment_runs']} runs at the speed limit at least "
                  f"{m['experiment_floor_s']['speed_limit']:.1f} s of engine time",
        "baseline": f"rule driver: {m['rule_run_seconds_per_s']:.4g} run-seconds/s (interleaved "
                    f"with the others)",
        "ratio": m["learned_over_rule_limit"],
        "targets": [target("0.7x the rule driver within reach",
                           m["learned_over_rule_limit"] >= 0.7)],
        "figures": m,
    })
    return rows


def _subprocess(cmd: list[str], timeout_s: float) -> dict:
    """Run `cmd` from the repository root; wall time, exit status and the end of its output."""
    env = dict(os.environ, RISKAWARE_JAX_CACHE="0")  # no compiled programs from earlier runs
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True,
                           timeout=timeout_s)
        rc, out = p.returncode, p.stdout + p.stderr
    except subprocess.TimeoutExpired as e:
        rc, out = "timeout", f"{e.stdout or ''}{e.stderr or ''}"
        out = out.decode() if isinstance(out, bytes) else out
    wall = time.perf_counter() - t0
    for line in out.strip().splitlines()[-12:]:
        print(f"    | {line}")
    return {"command": " ".join(cmd[1:] if cmd[0] == sys.executable else cmd),
            "returncode": rc, "wall_s": wall, "output_tail": out[-4000:]}


def train_row(args: list[str], doc: dict, run: dict) -> dict:
    """The trainer's table row from bench_train's JSON (either of its layouts)."""
    row = {"name": "trainer (bench_train)", "sizes": " ".join(args), "figures": doc,
           "run": run, "targets": [], "ratio": None}
    if run["returncode"] != 0 or not doc:
        row.update(figure=f"failed (exit {run['returncode']})", baseline="",
                   error=run["output_tail"][-1500:],
                   targets=[target(">= 10x the plain loop", None)])
        return row
    nan = float("nan")
    jit = doc.get("jitted", {})
    plain = doc.get("plain_single_env", doc.get("plain", {}))
    ratio = doc.get("ratio_vs_plain", doc.get("ratio", {}))
    ratio = ratio.get("env_steps_per_s") if isinstance(ratio, dict) else ratio
    baseline = (f"plain Python loop, 1 env: {plain.get('env_steps_per_s', nan):.4g} "
                "env steps/s")
    vec = doc.get("plain_vectorised")
    if vec:
        r_vec = doc.get("ratio_vs_vectorised", {}).get("env_steps_per_s", nan)
        baseline += (f" (plain loop over vmapped envs: {vec.get('env_steps_per_s', nan):.4g},"
                     f" ratio {r_vec:.2g}x)")
    row.update(
        figure=f"{jit.get('env_steps_per_s', nan):.4g} env steps/s, "
               f"{jit.get('updates_per_s', nan):.3g} updates/s (jitted scan)",
        baseline=baseline,
        ratio=ratio,
        targets=[target(">= 10x the plain loop", None if ratio is None else ratio >= 10)],
    )
    return row


def bench_train(args: list[str]) -> list[dict]:
    out = ROOT / "benchmarks/results/run_all_train.json"
    out.unlink(missing_ok=True)
    cmd = [sys.executable, "benchmarks/bench_train.py", *args, "--out", str(out.relative_to(ROOT))]
    run = _subprocess(cmd, timeout_s=1800)
    doc = json.loads(out.read_text()) if out.exists() else {}
    return [train_row(args, doc, run)]


def eval_row(args: list[str], run: dict) -> dict:
    """The experiment's table row: wall time, and its own time per stage where it prints one."""
    ok = run["returncode"] == 0
    stages = [ln.split(":", 1)[1].strip() for ln in run["output_tail"].splitlines()
              if ln.startswith("time per stage")]
    figure = f"{run['wall_s']:.0f} s wall" if ok else f"failed (exit {run['returncode']})"
    if ok and stages:
        figure += f" (stages, s: {stages[-1]})"
    return {
        "name": "whole experiment (python -m eval)",
        "sizes": " ".join(args) + " (147 traversals), compilation included",
        "figure": figure, "baseline": "", "ratio": None, "run": run, "targets": [],
        **({} if ok else {"error": run["output_tail"][-1500:]}),
    }


def bench_eval(args: list[str]) -> list[dict]:
    cmd = [sys.executable, "-m", "eval", *args, "--out", "benchmarks/results/run_all_eval"]
    return [eval_row(args, _subprocess(cmd, timeout_s=3600))]


BENCHES = {"sim": bench_sim, "env": bench_env, "bn": bench_bn, "train": bench_train,
           "controller": bench_controller, "engine_driver": bench_engine_driver,
           "roofline": bench_roofline,
           "eval": bench_eval}


def verdict(t: dict) -> str:
    return {True: "met", False: "MISSED", None: "not measured"}[t["met"]]


def markdown(doc: dict) -> str:
    m = doc["machine"]
    la = doc["loadavg_start"]
    lines = [
        f"Machine: {m['cpu']}, {m['cpu_count']} CPUs, {m['platform']}; python {m['python']}, "
        f"jax {m['jax']} ({m['backend']}, {len(m['devices'])} devices). {doc['date']}, "
        f"`{doc['command']}` ({doc['mode']} sizes), {doc['wall_s'] / 60:.1f} min in all. "
        f"Load average (1/5/15 min) {la[0]:.2f}/{la[1]:.2f}/{la[2]:.2f} at the start, "
        f"{'/'.join(f'{x:.2f}' for x in doc['loadavg_end'])} at the end: the machine was "
        f"shared with other jobs.",
        "",
        "| benchmark | sizes | figure | baseline (same run) | ratio | targets |",
        "|---|---|---|---|---|---|",
    ]
    for r in doc["benchmarks"]:
        if r.get("ratio_range"):
            lo, hi = r["ratio_range"]
            ratio = f"{lo:.3g}-{hi:.3g}x"
        else:
            ratio = "" if r.get("ratio") is None else f"{r['ratio']:.3g}x"
        targets = "; ".join(f"{t['target']}: {verdict(t)}" for t in r["targets"]) or "-"
        lines.append(f"| {r['name']} | {r['sizes']} | {r['figure']} | {r['baseline'] or '-'} | "
                     f"{ratio or '-'} | {targets} |")
    return "\n".join(lines) + "\n"


def _plain(x):
    """JSON for NumPy scalars and the like."""
    if hasattr(x, "item"):
        return x.item()
    if isinstance(x, (tuple, set)):
        return list(x)
    return str(x)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    size = ap.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true", help="small sizes, about 3 minutes")
    size.add_argument("--full", action="store_true", help="147 traversals x 100 runs (long)")
    ap.add_argument("--only", nargs="+", choices=ORDER, default=list(ORDER))
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks",
                    help="folder for results.json and results.md")
    a = ap.parse_args(argv)
    check_or_exit(output_dir, "--out", a.out)  # before any measurement
    mode = "quick" if a.quick else "full" if a.full else "default"
    names = [n for n in ORDER if n in a.only]
    doc = {"date": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
           "command": "python benchmarks/run_all.py" + ("" if mode == "default" else f" --{mode}")
           + ("" if names == list(ORDER) else " --only " + " ".join(names)),
           "mode": mode, "machine": machine(), "loadavg_start": list(os.getloadavg()),
           "benchmarks": []}
    m = doc["machine"]
    print(f"run_all ({mode}): {m['cpu']}, {m['cpu_count']} CPUs, jax {m['jax']} on "
          f"{', '.join(m['devices'])}; load average {doc['loadavg_start'][0]:.2f}")
    t_all = time.perf_counter()
    for i, name in enumerate(names, 1):
        sizes = SIZES[mode][name]
        print(f"\n[{i}/{len(names)}] {name} {sizes} (load average {os.getloadavg()[0]:.2f})",
              flush=True)
        load = os.getloadavg()
        t0 = time.perf_counter()
        try:
            rows = BENCHES[name](sizes)
        except Exception as e:  # record and go on: one broken benchmark must not hide the rest
            traceback.print_exc()
            rows = [{"name": name, "sizes": str(sizes), "figure": f"failed: {e!r}"[:200],
                     "baseline": "", "ratio": None, "targets": [],
                     "error": traceback.format_exc()[-1500:]}]
        wall = time.perf_counter() - t0
        for r in rows:
            r.update(key=name, size_args=sizes, wall_s=wall, loadavg_before=list(load))
        doc["benchmarks"] += rows
        print(f"[{i}/{len(names)}] {name} done in {wall:.0f} s", flush=True)
    doc["wall_s"] = time.perf_counter() - t_all
    doc["loadavg_end"] = list(os.getloadavg())
    md = markdown(doc)
    write_text(a.out / "results.json", json.dumps(doc, indent=2, default=_plain) + "\n")
    write_text(a.out / "results.md", md)
    print("\n" + md)
    print(f"wrote {a.out / 'results.json'} and {a.out / 'results.md'} "
          f"({doc['wall_s'] / 60:.1f} min)")


if __name__ == "__main__":
    main()
