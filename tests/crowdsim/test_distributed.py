"""crowdsim.distributed: the runs split over processes, gathered, equal one whole run."""

import os
import socket
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

import crowdsim
from crowdsim import distributed

FIELDS = ("near_counts", "near_miss_s", "valid", "collisions", "duration_s", "stalled", "min_gap_m",
          "max_speed", "n_pedestrians")
N_RUNS = 5
CHUNK = 32  # one chunk size for every call, so the calls share their compiled programs


@pytest.fixture(scope="module")
def town():
    return crowdsim.load_town()


@pytest.fixture(scope="module")
def grid(town):
    return crowdsim.traversal_grid(town, days=["Sat"], times=["09:00", "19:00"])


@pytest.fixture(scope="module")
def whole(town, grid):
    return crowdsim.simulate_traversals(jax.random.key(3), town, grid, N_RUNS, chunk_size=CHUNK)


def assert_same(a, b):
    for f in FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        assert x.dtype == y.dtype and x.shape == y.shape, f
        assert np.array_equal(x, y), f


@pytest.mark.parametrize("n_runs", [1, 5, 7, 100])
@pytest.mark.parametrize("n_proc", [1, 2, 3, 8])
def test_run_ranges_cover_every_run_once_and_are_balanced(n_runs, n_proc):
    ranges = [distributed.run_range(n_runs, p, n_proc) for p in range(n_proc)]
    runs = [r for first, count in ranges for r in range(first, first + count)]
    assert runs == list(range(n_runs))
    sizes = [count for _, count in ranges]
    assert max(sizes) - min(sizes) <= 1 and sizes == sorted(sizes, reverse=True)


def test_bad_process_arguments_fail_clearly():
    with pytest.raises(ValueError, match="process_index"):
        distributed.run_range(10, 3, 3)
    with pytest.raises(ValueError, match="process_count"):
        distributed.run_range(10, 0, 0)
    with pytest.raises(ValueError, match="give both"):
        distributed.simulate_share(None, None, None, 3, process_index=0)
    with pytest.raises(ValueError, match="first_run"):
        crowdsim.simulate_traversals(jax.random.key(0), crowdsim.load_town(),
                                     crowdsim.traversal_grid(crowdsim.load_town()), 2,
                                     first_run=-1)


def test_first_run_gives_the_same_runs_as_a_longer_simulation(town, grid, whole):
    part = crowdsim.simulate_traversals(jax.random.key(3), town, grid, 2, first_run=2,
                                        chunk_size=CHUNK)
    for f in FIELDS:
        assert np.array_equal(getattr(part, f), getattr(whole, f)[:, 2:4]), f


@pytest.mark.parametrize("n_proc", [3, 7])  # 7 > N_RUNS: two processes have no run
def test_shares_of_fake_processes_assemble_to_the_whole_run(town, grid, whole, n_proc):
    pieces = [
        distributed.simulate_share(jax.random.key(3), town, grid, N_RUNS, process_index=p,
                                   process_count=n_proc, chunk_size=CHUNK)
        for p in range(n_proc)
    ]
    assert_same(distributed.assemble(pieces, N_RUNS), whole)


def test_one_process_gather_and_wrapper_equal_simulate_traversals(town, grid, whole):
    assert jax.process_count() == 1
    res = distributed.simulate_traversals_distributed(jax.random.key(3), town, grid, N_RUNS,
                                                      chunk_size=CHUNK)
    assert_same(res, whole)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_real_processes_on_localhost_equal_one_process(whole, tmp_path):
    """Two CPU processes joined by jax.distributed on localhost (gloo collectives)."""
    script = textwrap.dedent(f"""
        import sys, numpy as np
        from crowdsim import distributed
        try:
            distributed.initialize()
        except Exception as e:  # no distributed runtime here: the test is skipped
            print("INIT-FAILED", type(e).__name__, e)
            sys.exit(3)
        import jax, crowdsim
        assert jax.process_count() == 2, jax.process_count()
        town = crowdsim.load_town()
        grid = crowdsim.traversal_grid(town, days=["Sat"], times=["09:00", "19:00"])
        res = distributed.simulate_traversals_distributed(jax.random.key(3), town, grid,
                                                          {N_RUNS}, chunk_size={CHUNK})
        out = {str(tmp_path)!r} + f"/p{{jax.process_index()}}.npz"
        np.savez(out, **{{f: getattr(res, f) for f in {FIELDS!r}}})
        jax.distributed.shutdown()
    """)
    port = _free_port()
    procs = []
    for pid in range(2):
        env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}",
                   JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(pid),
                   XLA_FLAGS="--xla_force_host_platform_device_count=1")
        procs.append(subprocess.Popen([sys.executable, "-c", script], env=env,
                                      stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                      text=True))
    outs = []
    try:
        for p in procs:
            outs.append(p.communicate(timeout=600)[0])
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    joined = " | ".join(outs)
    assert "must be called before any JAX calls" not in joined, joined[-1000:]
    if any(p.returncode == 3 for p in procs):
        pytest.skip("jax.distributed did not start on localhost: " + " | ".join(outs)[-500:])
    for p, out in zip(procs, outs):
        assert p.returncode == 0, out[-3000:]
    for pid in range(2):
        got = np.load(tmp_path / f"p{pid}.npz")
        for f in FIELDS:
            assert np.array_equal(got[f], getattr(whole, f)), (pid, f)


def test_importing_the_packages_leaves_the_jax_backend_uninitialised():
    """jax.distributed.initialize() must still be possible after `import crowdsim` (the env,
    whose gymnax import starts the backend, is imported on first use)."""
    script = ("import crowdsim, crowdsim.distributed, crowdsim.rollout\n"
              "import jax._src.xla_bridge as xb\n"
              "print('BACKENDS', sorted(xb._backends))\n")
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         env=dict(os.environ, JAX_PLATFORMS="cpu"), timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "BACKENDS []" in out.stdout, out.stdout
