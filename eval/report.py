"""Outputs of the experiment: risk.csv, folds.csv, accuracy.json, report.md (all atomic)."""

from __future__ import annotations

import csv
import io
import json
import platform
from pathlib import Path

import jax
import numpy as np

from crowdsim.atomic import write_text
from crowdsim.demand import DAYS, TIMES
from eval.loo import EXPERIMENTS

PAPER_ACCURACY = {"path": 0.98, "day": 0.88, "time": 0.72}
PAPER_LOW_RISK_SHARE = 0.92
# The paper's spikes (Section VI): traversals at about 2x their path's mean, and the Saturday
# 19:00 jump on the mall paths.
PAPER_SPIKES = {
    "A": {("Mon", "17:00"), ("Tue", "17:00"), ("Wed", "17:00"), ("Fri", "17:00"),
          ("Fri", "19:00"), ("Sat", "19:00")},
    "B": {("Mon", "17:00"), ("Tue", "17:00"), ("Wed", "17:00"), ("Fri", "17:00")},
    "C": {("Wed", "17:00"), ("Sat", "19:00")},
}
RISK_COLUMNS = ("path", "day", "time", "risk_mean", "risk_se", "risk_normalized", "near_mean",
                "near_max", "collisions", "runs_with_collision", "duration_s", "stalled_runs",
                "pedestrians_mean", "runs")


def _csv(rows: list[dict], columns) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(columns), lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def risk_rows(result) -> list[dict]:
    """One row per traversal (grid order)."""
    sim, grid = result.sim, result.grid
    rows = []
    for t in range(len(grid)):
        v = sim.valid[t]
        per_run_near = (sim.near_counts[t] * v).sum(-1) / np.maximum(v.sum(-1), 1)
        rows.append({
            "path": grid.path_names[grid.path_idx[t]], "day": DAYS[grid.day_idx[t]],
            "time": TIMES[grid.time_idx[t]], "risk_mean": f"{result.risk_mean[t]:.6g}",
            "risk_se": f"{result.risk_se[t]:.6g}",
            "risk_normalized": f"{result.risk_normalized[t]:.6f}",
            "near_mean": f"{per_run_near.mean():.4f}", "near_max": int(sim.near_counts[t].max()),
            "collisions": int(sim.collisions[t].sum()),
            "runs_with_collision": int((sim.collisions[t] > 0).sum()),
            "duration_s": f"{sim.duration_s[t].mean():.3f}",
            "stalled_runs": int(sim.stalled[t].sum()),
            "pedestrians_mean": f"{sim.n_pedestrians[t].mean():.3f}", "runs": sim.valid.shape[1],
        })
    return rows


def fold_rows(result) -> list[dict]:
    """One row per fold of every experiment."""
    names = {"path": list(result.town.path_names), "day": list(DAYS), "time": list(TIMES)}
    axes = ["path", "day", "time"]
    rows = []
    for e, f in result.folds.items():
        fixed_axes = [a for a in axes if a != e]
        for i in range(len(f.truth)):
            fixed = {a: names[a][f.fixed[i, j]] for j, a in enumerate(fixed_axes)}
            rows.append({
                "experiment": e, "path": fixed.get("path", ""), "day": fixed.get("day", ""),
                "time": fixed.get("time", ""), "truth": names[e][f.truth[i]],
                "predicted": names[e][f.predicted[i]], "correct": bool(f.correct[i]),
                "held_out_risk": ";".join(f"{x:.6g}" for x in f.held_out[i]),
                "predicted_risk": ";".join(f"{x:.6g}" for x in f.predicted_risk[i]),
            })
    return rows


def _spike_comparison(result) -> tuple[list[str], list[str], list[str]]:
    ours = {(s["path"], s["day"], s["time"]) for s in result.spikes}
    paper = {(p, d, t) for p, cells in PAPER_SPIKES.items() for d, t in cells}
    fmt = lambda s: [f"{p} {d} {t}" for p, d, t in sorted(s)]  # noqa: E731
    return fmt(ours & paper), fmt(paper - ours), fmt(ours - paper)


def _machine() -> str:
    import os

    return f"{platform.processor() or platform.machine()} x {os.cpu_count()} CPUs"


def report_markdown(result) -> str:
    c = result.config
    lines = ["# Risk-aware traversal decisions: reproduction of the paper's experiment", ""]
    lines += [
        f"{len(result.grid)} traversals ({len(result.town.paths)} paths x 7 days x 7 times) x "
        f"{c.runs} Monte Carlo runs, seed {c.seed}, weather `{c.weather}`, W1 = "
        f"${c.w1_dollars:,.0f}, town `{result.town.name}`. Machine: {_machine()}, "
        f"jax {jax.__version__} on {jax.default_backend()}.", "",
        "## Leave-one-out prediction accuracy (paper Table III)", "",
        "| experiment | ours | 95% bootstrap interval (runs resampled) | folds | paper |",
        "|---|---|---|---|---|",
    ]
    for e in EXPERIMENTS:
        a = result.accuracy[e]
        lines.append(
            f"| which {e}? | {a['accuracy']:.1%} | {a['ci_low']:.1%} - {a['ci_high']:.1%} | "
            f"{a['folds']} | {PAPER_ACCURACY[e]:.0%} |"
        )
    lines += ["", "The right answer (the least risky option of the held-out traversals):", ""]
    names = {"path": list(result.town.path_names), "day": list(DAYS), "time": list(TIMES)}
    for e, f in result.folds.items():
        counts = np.bincount(f.truth, minlength=len(names[e]))
        order = np.argsort(-counts, kind="stable")
        parts = [f"{names[e][i]} {counts[i]}/{len(f.truth)}" for i in order if counts[i]]
        lines.append(f"- which {e}: " + ", ".join(parts))
    share = float(np.mean(result.risk_normalized < c.low_risk_threshold))
    lines += ["", "## Normalised risk (paper Fig. 3)", "",
              f"Share of traversals with normalised risk below {c.low_risk_threshold:g}: "
              f"**{share:.1%}** (paper: about {PAPER_LOW_RISK_SHARE:.0%}). Each traversal's risk "
              "is divided by the sum over its path's 49 traversals (mean 1/49 = 0.0204).", "",
              "![normalised risk](normalized_risk.png)", "",
              "| path | length (m) | mean risk ($) | min | max | share of the three paths' total |",
              "|---|---|---|---|---|---|"]
    cube = result.cube(result.risk_mean)
    total = cube.sum()
    for p, path in enumerate(result.town.paths):
        lines.append(f"| {path.name} | {path.length_m:.0f} | {cube[p].mean():,.0f} | "
                     f"{cube[p].min():,.0f} | {cube[p].max():,.0f} | {cube[p].sum() / total:.1%} |")
    both, missed, extra = _spike_comparison(result)
    lines += ["", f"## Spikes (traversals at {c.spike_factor:g}x or more their path's mean)", "",
              "| traversal | normalised risk | x path mean | what drives it |", "|---|---|---|---|"]
    for s in sorted(result.spikes, key=lambda s: -s["ratio"]):
        lines.append(f"| {s['traversal']} | {s['risk_normalized']:.4f} | {s['ratio']:.2f} | "
                     f"{', '.join(s['drivers']) or '-'} |")
    if not result.spikes:
        lines.append("| (none) | | | |")
    lines += ["", "Against the paper's spikes (weekday 17:00 on A and B, Wednesday 17:00 on C, "
              "Friday 19:00 on A, the Saturday 19:00 jump on A and C):", "",
              f"- in both: {', '.join(both) or 'none'}",
              f"- the paper's, not ours: {', '.join(missed) or 'none'}",
              f"- ours, not the paper's: {', '.join(extra) or 'none'}", ""]
    if result.runs_curve:
        lines += ["## Accuracy against the number of Monte Carlo runs", "",
                  "| runs | which path? | which day? | which time? |", "|---|---|---|---|"]
        for n in sorted(result.runs_curve):
            cells = [f"{result.runs_curve[n][e]['accuracy']:.1%} "
                     f"({result.runs_curve[n][e]['ci_low']:.0%}-"
                     f"{result.runs_curve[n][e]['ci_high']:.0%})" for e in EXPERIMENTS]
            lines.append(f"| {n} | " + " | ".join(cells) + " |")
        skipped = [n for n in c.runs_curve if n > c.runs]
        if skipped:
            lines.append("")
            lines.append(f"(Not run: {', '.join(map(str, skipped))} runs; "
                         f"use `--runs {max(skipped)}` for them.)")
        lines += ["", "![accuracy against runs](accuracy_vs_runs.png)", ""]
    lines += driving_section(result)
    lines += ["## Where we agree with the paper and where we differ", ""]
    lines += _discussion(result, share, both, missed, extra)
    lines += ["", "## Resolved configuration", "", "```json",
              json.dumps(c.to_dict(), indent=2), "```", "",
              "## Time per stage (s)", "",
              "| " + " | ".join(result.timings) + " |",
              "|" + "---|" * len(result.timings),
              "| " + " | ".join(f"{v:.1f}" for v in result.timings.values()) + " |", ""]
    return "\n".join(lines)


DRIVER_NAMES = {"dqn": "learned controller (Double DQN/PER)", "rule": "rule-based driver (TTC)"}


LISTED_TRAVERSALS = 20  # colliding traversals listed in report.md (all are in driving.json)


def stats_header(near_miss_ttc_s: float) -> list[str]:
    """The two header lines of a driving table (near misses: TTC under `near_miss_ttc_s`)."""
    return [f"| driver | runs | collisions | runs with a collision | near-miss seconds (TTC < "
            f"{near_miss_ttc_s:g} s) | runs with a near miss | collisions per 1000 km | "
            "near-miss seconds per 1000 km | speeding runs (> 10 m/s) | time-outs | "
            "mean travel time (s) | mean risk ($) |", "|---" * 12 + "|"]


def _stats_row(st) -> str:
    return (f"| {DRIVER_NAMES.get(st.driver, st.driver)} | {st.runs} | {st.collisions} | "
            f"{st.runs_with_collision} | {st.near_miss_s} | {st.runs_with_near_miss} | "
            f"{st.collisions_per_1000_km:,.1f} | {st.near_miss_s_per_1000_km:,.1f} | "
            f"{st.speeding} | {st.timeouts} ({st.timeouts / max(st.runs, 1):.1%}) | "
            f"{st.mean_duration_s:.1f} | {st.mean_risk:,.0f} |")


def driving_section(result) -> list[str]:
    """Markdown lines: each driver over all its runs and over the chosen traversals, beside the
    paper's zero collisions; the runs with a collision, with the command that replays one."""
    c, d = result.config, result.driving
    reports = list(d.drivers.values())
    ttc_s = reports[0].all_runs.near_miss_ttc_s
    also = ""
    if len(reports) > 1:
        also = (f"; with `--compare`, the {DRIVER_NAMES.get(reports[1].driver)} drove every "
                f"traversal too ({d.comparison['runs']} runs each, the same keys)")
    lines = ["## Driving (paper: zero collisions)", "",
             f"Every run of the risk table was driven by the "
             f"{DRIVER_NAMES.get(c.risk_driver, c.risk_driver)} (`--risk-driver "
             f"{c.risk_driver}`){also}.", "",
             "A near-miss second is a second at whose sample (once per simulated second) the "
             "car's front would touch some pedestrian not touching it yet within "
             f"{ttc_s:g} s if both kept their velocities (time to collision, TTC, the surrogate "
             "safety measure of traffic engineering, counted where the car drives into the "
             "pedestrian: walkers never walk into a vehicle's body, so one walking at a standing "
             "car or into the side of a passing one is none); a pedestrian already touching it "
             "is a collision. Rates "
             "per 1000 km divide by the route length of every run (a time-out counts its whole "
             "route).", "", "All runs:", ""]
    header = stats_header(ttc_s)
    lines += header + [_stats_row(r.all_runs) for r in reports]
    lines += ["| paper (its trained controller) | 147 x 100 | 0 | 0 |" + " - |" * 8, "",
              f"The {len(d.chosen)} distinct traversals chosen by the leave-one-out decisions "
              "(the same runs):", ""]
    lines += header + [_stats_row(r.chosen) for r in reports]
    for r in reports:
        lines += ["", f"Runs with a collision, {r.driver} driver: " + (
            "none." if not r.collision_runs else
            f"{r.all_runs.runs_with_collision} runs of {len(r.collision_runs)} traversals"
            + (f" (the first {LISTED_TRAVERSALS} listed; all in driving.json)"
               if len(r.collision_runs) > LISTED_TRAVERSALS else "") + ":")]
        if r.collision_runs:
            lines += ["", "| traversal | runs (index) | collisions |", "|---|---|---|"]
            lines += [f"| {x['traversal']} | {', '.join(map(str, x['runs']))} | "
                      f"{sum(x['collisions'])} |" for x in r.collision_runs[:LISTED_TRAVERSALS]]
            x = r.collision_runs[0]
            lines += ["", "Replay one as a GIF (the same run, the same driver): `python -m "
                      f"eval render --path {x['path']} --day {x['day']} --time {x['time']} "
                      f"--seed {c.seed} --run {x['runs'][0]} --driver {r.driver}`"
                      + (f" --checkpoint {c.checkpoint}" if c.checkpoint and r.driver == "dqn"
                         else "") + "."]
    if d.comparison is not None:
        lines += _comparison_lines(d.comparison, result.town.path_names)
    else:
        other = "rule" if c.risk_driver == "dqn" else "dqn"
        lines += ["", f"(`--compare` drives every traversal with the {other} driver too and "
                  "says whether the decisions change with the driver.)"]
    return lines + [""]


def _comparison_lines(comp: dict, path_names) -> list[str]:
    a, b = comp["drivers"]
    n = comp.get("runs", "the same")
    lines = ["", f"### How the driver changes risk and decisions ({a} vs {b}, {n} runs per "
             "traversal, the same runs)", "",
             f"Mean risk with the {b} driver / with the {a} driver, per path: "
             + ", ".join(f"{p} {r:.3f}x" for p, r in zip(path_names, comp["risk_ratio"])) + ".",
             "", f"| experiment | accuracy ({a}) | accuracy ({b}) | folds whose decision "
             "changes |", "|---|---|---|---|"]
    for e, x in comp["experiments"].items():
        lines.append(f"| which {e}? | {x['accuracy'][a]:.1%} | {x['accuracy'][b]:.1%} | "
                     f"{x['changed']} of {x['folds']} |")
    return lines


def _discussion(result, share, both, missed, extra) -> list[str]:
    cube = result.cube(result.risk_mean)
    names = result.town.path_names
    best = names[int(np.argmin(cube.mean(axis=(1, 2))))]
    weekday = cube[:, :5].mean()
    weekend = cube[:, 5:].mean()
    out = [
        "- The method is the paper's: per-second risk Q_i x W1 x P(Accident | I_i) from the "
        "exact accident network, summed over the traversal, averaged over Monte Carlo runs; the "
        "same three leave-one-out experiments. The town, the demand profiles and the network's "
        "probabilities are our own (the paper's are not published), so numbers need not match.",
        "- Where one option is the right answer in (nearly) every fold, leave-one-out finds it "
        "from the other folds and accuracy is (nearly) 100%; the paper's lower day and time "
        "accuracies mean its least risky day and time changed from fold to fold more than ours "
        "(see the right answers above).",
        f"- Least risky path on average: **{best}** (the paper: B, which avoids the crowds). "
        f"Weekend mean risk is {weekend / weekday:.2f}x the weekday mean "
        f"(the paper: an overall drop at weekends).",
        "- Weekend / weekday mean risk per path: "
        + ", ".join(f"{n} {cube[i, 5:].mean() / cube[i, :5].mean():.2f}x" for i, n in
                    enumerate(names))
        + " (the paper: B higher at weekends, A and C lower but for Saturday 19:00).",
        f"- {share:.0%} of traversals lie below the 0.03 threshold (paper ~92%): the spread of "
        "our normalised risk is set by how strongly the demand profiles peak "
        "(crowdsim/data/demand.json).",
    ]
    from crowdsim.town import DEFAULT_TOWN

    b = names.index("B") if "B" in names else None
    if b is not None and result.town.source == str(DEFAULT_TOWN):
        if cube[b, 5:].mean() < cube[b, :5].mean():
            out.append("- Our path B is less risky at weekends, unlike the paper's: it passes an "
                       "office block (8) and a parking lot (12) whose weekday 09:00 and 17:00 "
                       "surges outweigh the weekend bazaar (11).")
    if both:
        out.append(f"- Spikes we share with the paper: {', '.join(both)}. They come from the "
                   "commercial/parking surge at 17:00 on weekdays and the malls' Friday and "
                   "Saturday 19:00 surges, which our profiles encode as the paper describes.")
    if missed:
        out.append(f"- The paper's spikes we do not reproduce at {result.config.spike_factor:g}x: "
                   f"{', '.join(missed)}. In our town these traversals are raised, but not to "
                   "twice their path's mean (see risk.csv).")
    if extra:
        out.append(f"- Spikes only we see: {', '.join(extra)} (see the drivers column above).")
    return out


def write_outputs(result, out_dir: str | Path) -> dict[str, Path]:
    """Write every output file atomically; returns name -> path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {
        "risk.csv": _csv(risk_rows(result), RISK_COLUMNS),
        "folds.csv": _csv(fold_rows(result), ("experiment", "path", "day", "time", "truth",
                                              "predicted", "correct", "held_out_risk",
                                              "predicted_risk")),
        "accuracy.json": json.dumps(result.accuracy, indent=2),
        "runs_curve.json": json.dumps({str(k): v for k, v in result.runs_curve.items()},
                                      indent=2),
        "spikes.json": json.dumps(result.spikes, indent=2),
        "config.json": json.dumps(result.config.to_dict(), indent=2),
    }
    files["driving.json"] = json.dumps(result.driving.to_dict(), indent=2)
    written = {}
    for name, text in files.items():
        write_text(out / name, text)
        written[name] = out / name
    return written


def write_report(result, out_dir: str | Path) -> Path:
    """Write report.md (call after the figures so its timings include them)."""
    path = Path(out_dir) / "report.md"
    write_text(path, report_markdown(result))
    return path
