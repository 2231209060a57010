"""The observation-only shield: the grid read back exactly, nothing hidden read, never faster."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import crowdsim
from crowdsim.observation import ObsConfig, ego_grid, footprint_mask
from train.lookahead import LookaheadParams
from train.shield import (
    SHIELD_GRID,
    Shield,
    attach_shield,
    check_grid,
    decode_grid,
    rebuilt_state,
    shielded_action,
)

ENV, PARAMS = crowdsim.make("intersection-3way")
PARAMS = PARAMS.replace(obs=SHIELD_GRID)
VP = PARAMS.sim.vehicle
FOOTPRINT = footprint_mask(SHIELD_GRID, VP.length_m, VP.width_m)
SHIELD = Shield(lookahead=LookaheadParams(margin_m=0.1, margin_s=0.15, margin_above_mps=0.0,
                                          creep=4.0))


MAX_PLACED = 40
_decode = jax.jit(lambda grid: decode_grid(grid, SHIELD_GRID, FOOTPRINT, 64))
_placed_grid = jax.jit(lambda car, yaw, pos, vel, active: ego_grid(
    car, yaw, jnp.float32(3.0), pos, vel, vel, active, SHIELD_GRID, FOOTPRINT).grid)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, MAX_PLACED))
def test_decoding_gives_back_every_pedestrian_alone_in_its_cell(seed, n):
    """NumPy reference: positions and velocities of pedestrians placed at random in the ROI
    (each in its own cell, outside the ego footprint) come back to float32 rounding."""
    rng = np.random.default_rng(seed)
    yaw = rng.uniform(-np.pi, np.pi)
    car = rng.uniform(-50, 50, 2)
    cfg = SHIELD_GRID
    cells = rng.choice(cfg.n_rows * cfg.n_cols, size=3 * n, replace=False)
    cells = [k for k in cells if not FOOTPRINT.reshape(-1)[k]][:n]
    r, c = np.divmod(np.array(cells), cfg.n_cols)
    local = np.stack([cfg.ahead_m - (r + rng.uniform(0.05, 0.95, len(r))) * cfg.cell_m,
                      0.5 * cfg.width_m - (c + rng.uniform(0.05, 0.95, len(c))) * cfg.cell_m], 1)
    rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    world = car + local @ rot.T
    vel_local = rng.uniform(-1.8, 1.8, (len(r), 2))
    vel = vel_local @ rot.T
    pad = ((0, MAX_PLACED - len(r)), (0, 0))  # one compiled program for every n
    vel_p = jnp.asarray(np.pad(vel, pad), jnp.float32)
    grid = _placed_grid(jnp.asarray(car, jnp.float32), jnp.float32(yaw),
                        jnp.asarray(np.pad(world, pad), jnp.float32), vel_p,
                        jnp.arange(MAX_PLACED) < len(r))
    seen = _decode(grid)
    assert int(seen.valid.sum()) == len(r)
    got_pos = np.asarray(seen.pos)[np.asarray(seen.valid)]
    got_vel = np.asarray(seen.vel)[np.asarray(seen.valid)]
    order = [int(np.argmin(np.sum((local - p) ** 2, 1))) for p in got_pos]
    assert sorted(order) == list(range(len(r)))
    np.testing.assert_allclose(got_pos, local[order], atol=2e-4)
    np.testing.assert_allclose(got_vel, vel_local[order], atol=2e-4)
    # nearest first
    d = np.hypot(got_pos[:, 0], got_pos[:, 1])
    assert np.all(np.diff(d) >= -1e-5)


def test_decoding_an_empty_grid_finds_nobody_and_a_short_grid_is_refused():
    _, st0 = ENV.reset(jax.random.key(0), PARAMS)
    empty = st0.replace(peds=st0.peds.replace(active=jnp.zeros_like(st0.peds.active)))
    obs = ENV.get_obs(empty, PARAMS)
    assert not bool(decode_grid(obs.grid, SHIELD_GRID, FOOTPRINT, 16).valid.any())
    with pytest.raises(ValueError, match="subcell=True, velocity=False"):
        check_grid(ObsConfig(subcell=True))


def _scene(gap_m, speed_mps, lateral_m=0.0):
    """The 3-way env, its car at `speed_mps` on the approach, one pedestrian standing
    `gap_m` metres in front of the bumper and `lateral_m` to its left; nobody else."""
    _, s = ENV.reset(jax.random.key(0), PARAMS)
    car = s.car.replace(speed=jnp.float32(speed_mps))
    fwd = jnp.array([jnp.cos(car.yaw), jnp.sin(car.yaw)])
    left = jnp.array([-jnp.sin(car.yaw), jnp.cos(car.yaw)])
    where = car.pos + (0.5 * VP.length_m + 0.3 + gap_m) * fwd + lateral_m * left
    only = jnp.zeros_like(s.peds.active).at[0].set(True)
    peds = s.peds.replace(pos=s.peds.pos.at[0].set(where),
                          dest=s.peds.dest.at[0].set(where + 5.0 * left),
                          speed=s.peds.speed.at[0].set(0.0), active=only, present=only)
    return s.replace(car=car, peds=peds)


shielded = jax.jit(shielded_action, static_argnums=(0, 1))


EXACT = Shield(lookahead=LookaheadParams(margin_m=0.1, margin_s=0.1, margin_above_mps=0.0,
                                         creep=4.0, model="exact"))


@pytest.mark.parametrize("shield", [SHIELD, EXACT], ids=["both", "exact"])
def test_the_shield_brakes_for_somebody_in_the_lane_and_lets_a_clear_road_be(shield):
    blocked = _scene(3.0, 6.0)
    a, over = shielded(shield, ENV, ENV.get_obs(blocked, PARAMS), blocked.car, PARAMS,
                       jnp.int32(3))
    assert bool(over) and int(a) == 0  # full brake: 3 m at 6 m/s is 0.5 s away
    clear = _scene(3.0, 6.0, lateral_m=7.0)  # 7 m to the side, standing
    a, over = shielded(shield, ENV, ENV.get_obs(clear, PARAMS), clear.car, PARAMS, jnp.int32(2))
    assert not bool(over) and int(a) == 2


def _busy_state(seed, at_least=3):
    """A state of the 3-way env (throttle 0.2 from reset) once the grid shows `at_least`
    pedestrians."""
    _, s = ENV.reset(jax.random.key(seed), PARAMS)
    step = jax.jit(ENV.step_env)
    grid_of = jax.jit(lambda s: ENV.get_obs(s, PARAMS).grid)
    for _ in range(600):
        _, s, *_ = step(jax.random.key(0), s, jnp.int32(2), PARAMS)
        seen = _decode(grid_of(s))
        if int(seen.valid.sum()) >= at_least:
            return s
    raise AssertionError(f"seed {seed}: the grid never showed {at_least} pedestrians")


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_shield_never_speeds_up_and_reads_nothing_the_grid_hides(seed):
    """Invariants on busy states: the shielded action is at most the proposed one; changing
    what the grid does not show (everybody's future destinations, and the pedestrians outside
    the ROI) changes neither the grid nor the shield's answer."""
    s = _busy_state(seed)
    obs = ENV.get_obs(s, PARAMS)
    local_x = jnp.cos(s.car.yaw) * (s.peds.pos[:, 0] - s.car.pos[0]) + jnp.sin(s.car.yaw) * (
        s.peds.pos[:, 1] - s.car.pos[1])
    local_y = -jnp.sin(s.car.yaw) * (s.peds.pos[:, 0] - s.car.pos[0]) + jnp.cos(s.car.yaw) * (
        s.peds.pos[:, 1] - s.car.pos[1])
    outside = (local_x > SHIELD_GRID.ahead_m) | (local_x < SHIELD_GRID.ahead_m - 20.0) | (
        jnp.abs(local_y) > 0.5 * SHIELD_GRID.width_m)
    hidden = s.replace(peds=s.peds.replace(
        seed=s.peds.seed ^ jnp.uint32(0xABCDEF),
        pos=jnp.where(outside[:, None], s.peds.pos + 3.0, s.peds.pos)))
    np.testing.assert_array_equal(np.asarray(ENV.get_obs(hidden, PARAMS).grid),
                                  np.asarray(obs.grid))
    for proposed in range(4):
        a, _ = shielded(SHIELD, ENV, obs, s.car, PARAMS, jnp.int32(proposed))
        b, _ = shielded(SHIELD, ENV, obs, hidden.car, PARAMS, jnp.int32(proposed))
        assert int(a) <= proposed
        assert int(a) == int(b)


def test_the_rebuilt_world_holds_the_grid_s_pedestrians_at_their_places():
    s = _busy_state(4)
    rebuilt, params = rebuilt_state(SHIELD, ENV.get_obs(s, PARAMS), s.car, PARAMS)
    got = np.asarray(rebuilt.peds.pos)[np.asarray(rebuilt.peds.active)]
    true = np.asarray(s.peds.pos)[np.asarray(s.peds.active)]
    assert params.scene.slot_arrival_step.shape == (SHIELD.n_slots,)
    assert len(got) >= 3
    for p in got:  # every rebuilt pedestrian is one of the true ones
        assert np.min(np.hypot(*(true - p).T)) < 1e-3


def test_a_shield_travels_with_the_controller(tmp_path):
    from train.controller import DEFAULT_CONTROLLER, load_controller

    dst = tmp_path / "shielded.msgpack"
    attach_shield(DEFAULT_CONTROLLER, dst, SHIELD)
    ctrl = load_controller(dst)
    assert ctrl.shield == Shield.from_meta(SHIELD.as_meta(), ctrl.action_repeat)
    assert ctrl.shield.lookahead.margin_s == 0.15
    assert ctrl.grid_config == SHIELD_GRID
    with pytest.raises(ValueError, match="needs the env"):
        ctrl.policy()
    meta = json.loads(dst.with_suffix(".json").read_text())
    meta["shield"]["margin"] = 1.0
    with pytest.raises(ValueError, match="unknown fields \\['margin'\\]"):
        Shield.from_meta(meta["shield"], 3)
    with pytest.raises(ValueError, match="wait_speed"):
        Shield(lookahead=LookaheadParams(), wait_speed=-1.0)
    # the network's action rule travels too: set, then kept when re-shielded without one
    attach_shield(DEFAULT_CONTROLLER, dst, SHIELD, q_tolerance=0.5)
    assert load_controller(dst).q_tolerance == 0.5
    again = tmp_path / "again.msgpack"
    attach_shield(dst, again, SHIELD)
    assert load_controller(again).q_tolerance == 0.5
    with pytest.raises(ValueError, match="q_tolerance"):
        attach_shield(dst, again, SHIELD, q_tolerance=-0.5)


def test_training_behind_the_shield_stores_its_answers_and_exports_it(tmp_path):
    """Exploration that always floors it (epsilon 1, all mass on full throttle): without the
    shield every stored action is 3; behind it some are not (it braked), and the run's
    controllers carry the shield (and the acting rule). A shield on a grid without velocities
    is refused."""
    from train.config import TrainConfig
    from train.dqn import make_train

    base = dict(network="light", num_envs=2, total_steps=120, chunk_steps=120, buffer_size=120,
                learning_starts=16, batch_size=8, action_repeat=3, obs_subcell=True,
                obs_velocity=True, eps_start=1.0, eps_end=1.0, explore_probs="0,0,0,1")
    tr = make_train(TrainConfig(**base, shield=False))
    state, _ = jax.jit(tr.run_chunk)(tr.init(jax.random.key(5)))
    assert np.all(np.asarray(state.replay.storage.action) == 3)
    from train.controller import load_controller
    from train.run import run

    # behind the shield (one run, which also exports the controllers)
    state, _ = run(TrainConfig(**base, shield=True, checkpoint_every_chunks=1,
                               act_q_tolerance=0.25), tmp_path / "run", make_figure=False)
    assert np.any(np.asarray(state.replay.storage.action) < 3)
    ctrl = load_controller(tmp_path / "run" / "controller.msgpack")
    assert ctrl.shield is not None and ctrl.shield.lookahead.margin_s == 0.1
    assert ctrl.q_tolerance == 0.25  # the acting rule it trained with travels with it
    with pytest.raises(ValueError, match="^shield: must be False unless obs_subcell"):
        TrainConfig(**{**base, "obs_velocity": False}, shield=True)


def test_the_command_line_writes_the_shield_and_action_rule_it_names(tmp_path, capsys):
    from train.controller import DEFAULT_CONTROLLER, load_controller
    from train.shield import main

    dst = tmp_path / "cli.msgpack"
    assert main([str(DEFAULT_CONTROLLER), "--out", str(dst), "--model", "exact", "--margin-m",
                 "0.2", "--margin-s", "0.05", "--q-tolerance", "0.8"]) == 0
    ctrl = load_controller(dst)
    lp = ctrl.shield.lookahead
    assert (lp.model, lp.margin_m, lp.margin_s, ctrl.q_tolerance) == ("exact", 0.2, 0.05, 0.8)
    assert main([str(DEFAULT_CONTROLLER), "--out", str(dst), "--q-tolerance", "-1"]) == 2
    assert "q_tolerance" in capsys.readouterr().err
    assert main([str(tmp_path / "none.msgpack"), "--out", str(dst)]) == 2
    assert "no weights" in capsys.readouterr().err
