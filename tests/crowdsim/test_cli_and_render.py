import jax
import numpy as np
import pytest
from PIL import Image

import crowdsim
from crowdsim.__main__ import main
from crowdsim.render import record_run, save_town_png, save_traversal_gif
from crowdsim.rollout import run_key


def test_render_town_and_traversal(tmp_path):
    town = crowdsim.load_town()
    png = save_town_png(town, tmp_path / "town.png")
    with Image.open(png) as im:
        assert im.size[0] > 500
    rec = record_run(jax.random.key(0), town, "B", "Sat", "11:00", seconds=4.0, every=5)
    assert rec["car_xy"].shape == (12, 2) and rec["ped_xy"].shape[0] == 12
    assert np.all(np.diff(rec["car_xy"][:, 1]) < 0.0)  # path B starts southwards
    gif = save_traversal_gif(town, rec, tmp_path / "t.gif", title="test")
    with Image.open(gif) as im:
        assert im.n_frames == 12


def test_a_replayed_run_is_the_engines_run():
    town = crowdsim.load_town()
    grid = crowdsim.traversal_grid(town, paths=["C"], days=["Sun"], times=["07:00"])
    key = jax.random.key(5)
    sim = crowdsim.simulate_traversals(key, town, grid, 2, chunk_size=32)
    for r in range(2):
        rec = record_run(run_key(key, 0, r), town, "C", "Sun", "07:00", every=15)
        assert rec["arrived"] == (not sim.stalled[0, r])
        assert rec["duration_s"] == pytest.approx(float(sim.duration_s[0, r]), abs=1e-4)  # frames
        assert rec["collisions"] == int(sim.collisions[0, r])
        # cut one second after arriving, one kept frame per second
        assert len(rec["car_xy"]) == int(np.ceil(rec["duration_s"])) + 1


def test_simulate_command_prints_a_summary(capsys):
    main(["simulate", "--path", "C", "--day", "Sun", "--time", "07:00", "--runs", "2"])
    out = capsys.readouterr().out
    assert "C Sun 07:00" in out and "collisions" in out


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["simulate", "--day", "Funday"], "Funday"),
        (["simulate", "--path", "Z"], "'Z'"),
        (["simulate", "--runs", "0"], "--runs"),
        (["render", "--time", "08:00"], "--time"),
        (["render", "--run", "-1"], "--run"),
        (["render", "--seconds", "0"], "--seconds"),
        (["render", "--checkpoint", "/no/such/controller.msgpack"], "--checkpoint"),
    ],
)
def test_bad_options_fail_with_one_message(argv, fragment, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    assert fragment in capsys.readouterr().err
