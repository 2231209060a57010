"""Where the engine's per-second step spends its time, per source line. Not a test.

Compiles the engine's while-loop body (``rollout._lane_second`` vmapped over ``--runs`` fresh
runs of one traversal, as ``benchmarks/bench_roofline.py`` builds it), traces ``--calls`` calls
with ``jax.profiler`` (a Perfetto JSON trace), and attributes each XLA kernel's own time (its
duration less the kernels nested in it, e.g. a while loop's body) to the source line that the
optimised HLO's metadata names for it (the ``stack_frame_id`` of the instruction, resolved
through the module's FileNames / FunctionNames / FileLocations / StackFrames tables). Prints the
lines and the functions of the project that cost most, in milliseconds per call and as a share
of the traced kernel time, with the kernels (fusions) behind each line.

A fusion is attributed to the line of its root operation: a pass that fuses several lines
shows under one of them. Timings on a shared machine vary; compare variants in one process.

Run: .venv/bin/python benchmarks/profile_step.py [--driver rule|learned] [--runs 256]
     [--traversal "A Fri 17:00"] [--warm-seconds 20] [--calls 5] [--top 25]
"""

from __future__ import annotations

import argparse
import gzip
import json
import re
import sys
import tempfile
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
ROOT = Path(__file__).resolve().parents[1]

_INSTRUCTION = re.compile(r"^\s*(?:ROOT )?%([^\s=]+) = .*?stack_frame_id=(\d+)", re.M)
_TABLE_ROW = re.compile(r"^(\d+) (.*)$")
_FIELD = re.compile(r"(\w+)=(\d+)")


def _tables(hlo: str) -> dict[str, dict[int, str]]:
    """The HLO text's FileNames, FunctionNames, FileLocations and StackFrames tables, each
    ``{id: row text}``."""
    tables: dict[str, dict[int, str]] = {}
    current = None
    for line in hlo.splitlines():
        if line in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
            current = tables.setdefault(line, {})
        elif current is not None and (m := _TABLE_ROW.match(line)):
            current[int(m.group(1))] = m.group(2)
        else:
            current = None
    return tables


def source_lines(hlo: str) -> dict[str, tuple[str, str, int]]:
    """``{instruction name: (file, function, line)}`` of every instruction of the optimised
    HLO text that carries a stack frame: the innermost frame, i.e. the operation's own line.
    Files are relative to the repository where they lie in it."""
    t = _tables(hlo)
    files = {i: s.strip('"') for i, s in t.get("FileNames", {}).items()}
    funcs = {i: s.strip('"') for i, s in t.get("FunctionNames", {}).items()}
    locs = {i: dict((k, int(v)) for k, v in _FIELD.findall(s))
            for i, s in t.get("FileLocations", {}).items()}
    frames = {i: dict((k, int(v)) for k, v in _FIELD.findall(s))
              for i, s in t.get("StackFrames", {}).items()}

    def where(frame_id: int) -> tuple[str, str, int]:
        loc = locs[frames[frame_id]["file_location_id"]]
        path = files[loc["file_name_id"]]
        try:
            path = str(Path(path).relative_to(ROOT))
        except ValueError:
            pass
        return path, funcs[loc["function_name_id"]], loc["line"]

    return {name: where(int(fid)) for name, fid in _INSTRUCTION.findall(hlo)
            if int(fid) in frames}


def self_times(events: list[dict], names: set[str]) -> dict[str, float]:
    """``{kernel name: microseconds}``: each complete trace event of a kernel in `names`, its
    duration less that of the kernels nested in it on the same thread, summed by name."""
    out: dict[str, float] = defaultdict(float)
    by_thread: dict[tuple, list[dict]] = defaultdict(list)
    for e in events:
        if e.get("ph") == "X" and e.get("name") in names:
            by_thread[(e.get("pid"), e.get("tid"))].append(e)
    for evs in by_thread.values():
        evs.sort(key=lambda e: (e["ts"], -e["dur"]))
        stack: list[list] = []  # [event, time of its children]
        for e in evs:
            while stack and e["ts"] >= stack[-1][0]["ts"] + stack[-1][0]["dur"]:
                done, child = stack.pop()
                out[done["name"]] += done["dur"] - child
            if stack:
                stack[-1][1] += e["dur"]
            stack.append([e, 0.0])
        for done, child in stack:
            out[done["name"]] += done["dur"] - child
    return dict(out)


def profile(compiled, args_, calls: int) -> tuple[dict[str, float], dict]:
    """(kernel self times in microseconds over `calls` calls, source lines) of a compiled
    function called on `args_`."""
    import jax

    hlo = compiled.as_text()
    lines = source_lines(hlo)
    names = set(re.findall(r"^\s*(?:ROOT )?%([^\s=]+) = ", hlo, re.M))
    jax.block_until_ready(compiled(*args_))
    with tempfile.TemporaryDirectory() as tmp:
        with jax.profiler.trace(tmp, create_perfetto_trace=True):
            for _ in range(calls):
                jax.block_until_ready(compiled(*args_))
        trace = sorted(Path(tmp).rglob("*.trace.json.gz"))[-1]
        doc = json.loads(gzip.open(trace).read())
    events = doc["traceEvents"] if isinstance(doc, dict) else doc
    return self_times(events, names), lines


def report(times: dict[str, float], lines: dict, calls: int, top: int) -> str:
    """The table of the `top` costliest source lines and of the project's functions."""
    total = sum(times.values())
    per_line: dict[tuple, float] = defaultdict(float)
    kernels: dict[tuple, list[str]] = defaultdict(list)
    for name, us in times.items():
        key = lines.get(name, ("(no source line)", "", 0))
        per_line[key] += us
        kernels[key].append(name)
    out = [f"traced kernel time {total / calls / 1e3:.2f} ms per call ({calls} calls)",
           f"{'ms/call':>8} {'share':>6}  source line (function): kernels"]
    for key, us in sorted(per_line.items(), key=lambda kv: -kv[1])[:top]:
        path, func, line = key
        ks = sorted(kernels[key], key=lambda k: -times[k])
        more = f" +{len(ks) - 3}" if len(ks) > 3 else ""
        out.append(f"{us / calls / 1e3:8.3f} {100 * us / total:5.1f}%  {path}:{line} ({func}): "
                   f"{', '.join(ks[:3])}{more}")
    per_func: dict[tuple, float] = defaultdict(float)
    for (path, func, _), us in per_line.items():
        per_func[(path, func)] += us
    out.append(f"\n{'ms/call':>8} {'share':>6}  function")
    for (path, func), us in sorted(per_func.items(), key=lambda kv: -kv[1])[:top]:
        out.append(f"{us / calls / 1e3:8.3f} {100 * us / total:5.1f}%  {path} {func}")
    return "\n".join(out)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--driver", choices=("rule", "learned"), default="rule")
    ap.add_argument("--runs", type=int, default=256, help="lanes in the batch (runs)")
    ap.add_argument("--traversal", default="A Fri 17:00", help='e.g. "A Fri 17:00"')
    ap.add_argument("--calls", type=int, default=5, help="traced calls of the step")
    ap.add_argument("--warm-seconds", type=int, default=20,
                    help="seconds simulated before the traced calls (from fresh runs)")
    ap.add_argument("--top", type=int, default=25, help="rows of each table")
    args = ap.parse_args(argv)
    if args.warm_seconds < 0:
        ap.error(f"--warm-seconds: must be >= 0 (got {args.warm_seconds})")
    for name in ("runs", "calls", "top"):
        if getattr(args, name) < 1:
            ap.error(f"--{name}: must be a positive integer (got {getattr(args, name)})")

    import jax
    from bench_roofline import fresh_lanes, second_step
    from common import machine

    import crowdsim
    from crowdsim import rollout
    from crowdsim.driver import make_rule_based_driver

    info = machine()
    config = rollout.SimConfig()
    town = crowdsim.load_town()
    world = rollout.build_world(town, crowdsim.load_demand(), config)
    lanes, slots = fresh_lanes(town, world, config, args.traversal, args.runs)
    if args.driver == "rule":
        driver = make_rule_based_driver(config.rule_driver, config.vehicle)
    else:
        from train.driver import make_dqn_driver

        driver = make_dqn_driver(None, config)
    print(f"machine: {info['cpu']}, {info['cores']} cores, jax {info['jax']}, load average "
          f"{info['load_average']}")
    print(f"sizes: {args.traversal}, {args.runs} runs, {slots} pedestrian slots, "
          f"{args.driver} driver, one engine second per call, traced from second "
          f"{args.warm_seconds}")
    compiled = jax.jit(second_step(driver, config)).lower(lanes, world).compile()
    for _ in range(args.warm_seconds):
        lanes = compiled(lanes, world)
    times, lines = profile(compiled, (lanes, world), args.calls)
    print(report(times, lines, args.calls, args.top))


if __name__ == "__main__":
    main()
