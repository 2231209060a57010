"""One Monte Carlo simulation shared by several processes (hosts), each with its own devices.

Every process runs the same program. :func:`initialize` joins them into one JAX runtime; then
:func:`simulate_traversals_distributed` gives each process one range of runs of every traversal
(process p of P takes runs ``run_range(n_runs, p, P)``), simulates it on that process's local
devices (the engine shards the run axis over all of them) and all-gathers the pieces, so every
process ends with the whole :class:`~crowdsim.rollout.TraversalResult`. A run's randomness
comes from its (traversal, run) indices only, so the result is bit-identical to one process on
one device with the same key (on the same kind of device: CPU and GPU floats may differ).

Example, the same command on each of two hosts (host 0 listens on port 1234)::

    JAX_COORDINATOR_ADDRESS=host0:1234 JAX_NUM_PROCESSES=2 JAX_PROCESS_ID=0 python my_run.py
    JAX_COORDINATOR_ADDRESS=host0:1234 JAX_NUM_PROCESSES=2 JAX_PROCESS_ID=1 python my_run.py

with ``my_run.py`` calling ``distributed.initialize()`` first, then
``distributed.simulate_traversals_distributed(key, town, grid, n_runs)``.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

from crowdsim.rollout import TraversalGrid, TraversalResult, simulate_traversals

ENV_COORDINATOR = "JAX_COORDINATOR_ADDRESS"  # read by jax.distributed.initialize itself
ENV_NUM_PROCESSES = "JAX_NUM_PROCESSES"
ENV_PROCESS_ID = "JAX_PROCESS_ID"

_PER_RUN_FIELDS = ("near_counts", "valid", "collisions", "duration_s", "stalled", "min_gap_m",
                   "max_speed", "n_pedestrians", "near_miss_s")


def _env_int(name: str) -> int | None:
    value = os.environ.get(name)
    if value is None or value == "":
        return None
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"{name}: must be an integer (got {value!r})") from None


def initialize(
    coordinator_address: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    *,
    local_device_ids=None,
    **kwargs,
) -> None:
    """Join the multi-process JAX runtime: call once per process, before any other JAX work.

    Arguments left None come from the environment: JAX_COORDINATOR_ADDRESS ("host:port" of
    process 0, which listens there), JAX_NUM_PROCESSES and JAX_PROCESS_ID; where those are unset
    too, JAX detects the cluster itself (SLURM, Open MPI, Kubernetes, Cloud TPU). Further keyword
    arguments go to :func:`jax.distributed.initialize`. A second call does nothing.
    """
    import jax

    if jax.distributed.is_initialized():
        return
    num_processes = _env_int(ENV_NUM_PROCESSES) if num_processes is None else num_processes
    process_id = _env_int(ENV_PROCESS_ID) if process_id is None else process_id
    if num_processes is not None and num_processes < 1:
        raise ValueError(f"num_processes: must be at least 1 (got {num_processes!r})")
    if process_id is not None and num_processes is not None and not (
        0 <= process_id < num_processes
    ):
        raise ValueError(
            f"process_id: must lie in 0 .. {num_processes - 1} (got {process_id!r})"
        )
    jax.distributed.initialize(
        coordinator_address=coordinator_address,
        num_processes=num_processes,
        process_id=process_id,
        local_device_ids=local_device_ids,
        **kwargs,
    )


def run_range(n_runs: int, process_index: int, process_count: int) -> tuple[int, int]:
    """(first run, number of runs) of process `process_index` of `process_count`.

    Contiguous, as equal as can be (sizes differ by at most one), covering 0 .. n_runs - 1.
    """
    if process_count < 1:
        raise ValueError(f"process_count: must be at least 1 (got {process_count!r})")
    if not 0 <= process_index < process_count:
        raise ValueError(
            f"process_index: must lie in 0 .. {process_count - 1} (got {process_index!r})"
        )
    base, extra = divmod(int(n_runs), process_count)
    first = process_index * base + min(process_index, extra)
    return first, base + (process_index < extra)


def _processes(process_index, process_count) -> tuple[int, int]:
    if (process_index is None) != (process_count is None):
        raise ValueError("process_index, process_count: give both or neither")
    if process_index is None:
        import jax

        return jax.process_index(), jax.process_count()
    return int(process_index), int(process_count)


def simulate_share(
    key,
    town,
    grid: TraversalGrid,
    n_runs: int = 100,
    *,
    process_index: int | None = None,
    process_count: int | None = None,
    **kwargs,
) -> TraversalResult:
    """This process's share: runs ``run_range(n_runs, p, P)`` of every traversal.

    `process_index`/`process_count` default to JAX's (give both to simulate another process's
    share, e.g. to test the split on one machine). Other keyword arguments go to
    :func:`~crowdsim.rollout.simulate_traversals`. A process whose range is empty (fewer runs
    than processes) simulates run 0 only to know the shapes; :func:`gather` drops it.
    """
    p, n_proc = _processes(process_index, process_count)
    if not isinstance(n_runs, (int, np.integer)) or n_runs < 1:
        raise ValueError(f"n_runs: must be a positive integer (got {n_runs!r})")
    first, count = run_range(n_runs, p, n_proc)
    return simulate_traversals(
        key, town, grid, max(count, 1), first_run=first if count else 0, **kwargs
    )


def assemble(pieces: Sequence[TraversalResult], n_runs: int) -> TraversalResult:
    """The whole result from every process's share, in process order (0, 1, ...)."""
    n_proc = len(pieces)
    if n_proc == 0:
        raise ValueError("pieces: none given")
    keep = [run_range(n_runs, p, n_proc)[1] for p in range(n_proc)]
    for p, (piece, k) in enumerate(zip(pieces, keep)):
        if piece.collisions.shape[1] < k:
            raise ValueError(
                f"pieces[{p}]: holds {piece.collisions.shape[1]} runs, its share is {k}"
            )
    fields = {
        name: np.concatenate(
            [getattr(piece, name)[:, :k] for piece, k in zip(pieces, keep)], axis=1
        )
        for name in _PER_RUN_FIELDS
    }
    return TraversalResult(**fields, grid=pieces[0].grid, fps=pieces[0].fps,
                           near_miss_ttc_s=pieces[0].near_miss_ttc_s)


def gather(local: TraversalResult, n_runs: int) -> TraversalResult:
    """All-gather every process's share (from :func:`simulate_share`): the whole result, on
    every process. A collective: every process must call it."""
    import jax

    n_proc = jax.process_count()
    if n_proc == 1:
        return assemble([local], n_runs)
    from jax.experimental import multihost_utils

    width = run_range(n_runs, 0, n_proc)[1] or 1  # process 0 has the largest share
    padded = {}
    for name in _PER_RUN_FIELDS:
        x = getattr(local, name)
        if x.dtype == bool:  # collectives move numbers; bool goes as uint8 and comes back
            x = x.astype(np.uint8)
        pad = [(0, 0), (0, width - x.shape[1])] + [(0, 0)] * (x.ndim - 2)
        padded[name] = np.pad(x, pad)
    stacked = multihost_utils.process_allgather(padded, tiled=False)  # [P, T, width, ...]
    pieces = []
    for p in range(n_proc):
        fields = {}
        for name in _PER_RUN_FIELDS:
            x = np.asarray(stacked[name][p])
            fields[name] = x.astype(bool) if getattr(local, name).dtype == bool else x
        pieces.append(TraversalResult(**fields, grid=local.grid, fps=local.fps,
                                      near_miss_ttc_s=local.near_miss_ttc_s))
    return assemble(pieces, n_runs)


def simulate_traversals_distributed(
    key, town, grid: TraversalGrid, n_runs: int = 100, **kwargs
) -> TraversalResult:
    """:func:`~crowdsim.rollout.simulate_traversals` with the runs split over all processes.

    Every process must call it with the same arguments (after :func:`initialize`); each
    returns the whole result, identical to a one-process run with the same key. `progress`,
    if given, reports this process's share only. With one process it is simulate_traversals.
    """
    if {"process_index", "process_count"} & kwargs.keys():
        raise ValueError("process_index, process_count: taken from JAX here (see simulate_share)")
    local = simulate_share(key, town, grid, n_runs, **kwargs)
    return gather(local, n_runs)


def main(argv=None) -> None:
    """``python -m crowdsim.distributed``: the same command on every host (see module doc)."""
    import argparse
    import time
    from pathlib import Path

    from crowdsim.rollout import use_all_cpu_cores

    ap = argparse.ArgumentParser(
        prog="python -m crowdsim.distributed",
        description="Monte Carlo runs of the town's traversals split over every process and "
        "device; process 0 writes the whole result (.npz). Start the same command on every "
        "host with JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID set (or the "
        "flags below); with none set it runs as one process.",
    )
    ap.add_argument("--runs", type=int, default=100, help="Monte Carlo runs per traversal")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--path", nargs="+", default=None, help="path name(s) (default: all)")
    ap.add_argument("--day", nargs="+", default=None, help="day(s) (default: all)")
    ap.add_argument("--time", nargs="+", default=None, help="time(s) (default: all)")
    ap.add_argument("--out", type=Path, default=Path("results/traversals.npz"))
    ap.add_argument("--coordinator", default=None, help="host:port of process 0")
    ap.add_argument("--num-processes", type=int, default=None)
    ap.add_argument("--process-id", type=int, default=None)
    ap.add_argument("--detect-cluster", action="store_true",
                    help="join the cluster JAX detects (SLURM, Open MPI, Kubernetes) without "
                    "the variables above")
    a = ap.parse_args(argv)
    from crowdsim.paths import PathError, output_file

    try:
        output_file("--out", a.out)
    except PathError as e:
        ap.exit(2, f"error: {e}\n")
    use_all_cpu_cores()  # CPU only: one host device per core (GPUs are used as they are)
    multi = a.detect_cluster or a.coordinator or a.num_processes or any(
        os.environ.get(v) for v in (ENV_COORDINATOR, ENV_NUM_PROCESSES, ENV_PROCESS_ID)
    )
    if multi:
        initialize(a.coordinator, a.num_processes, a.process_id)
    import jax

    from crowdsim.atomic import atomic_path
    from crowdsim.rollout import traversal_grid
    from crowdsim.town import load_town

    town = load_town()
    grid = traversal_grid(town, paths=a.path, days=a.day, times=a.time)
    p, n_proc = jax.process_index(), jax.process_count()
    first, count = run_range(a.runs, p, n_proc)
    print(f"process {p} of {n_proc}: runs {first}..{first + count - 1} of {len(grid)} "
          f"traversals on {jax.local_device_count()} local device(s) "
          f"({jax.device_count()} in all)", flush=True)
    t0 = time.perf_counter()
    res = simulate_traversals_distributed(jax.random.key(a.seed), town, grid, a.runs)
    wall = time.perf_counter() - t0
    if p == 0:
        with atomic_path(a.out) as tmp, open(tmp, "wb") as f:
            np.savez(f, **{name: getattr(res, name) for name in _PER_RUN_FIELDS},
                     path_idx=grid.path_idx, day_idx=grid.day_idx, time_idx=grid.time_idx)
        print(f"{len(grid)} traversals x {a.runs} runs in {wall:.1f} s "
              f"(compilation included); {int(res.collisions.sum())} collisions; wrote {a.out}")
    if multi:
        jax.distributed.shutdown()


if __name__ == "__main__":
    main()
