"""One world: the env's town episode is the engine's run; a mixed batch of params follows each
world; the intersections and the town share the walker model and the frame step."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import crowdsim
from crowdsim import rollout, world
from crowdsim.driver import DriverInput
from crowdsim.scenarios import make_params, stack

KEY = jax.random.key(11)
TRAVERSALS = [("A", "Mon", "17:00"), ("C", "Sat", "13:00")]
N_RUNS = 3


@pytest.fixture(scope="module")
def town():
    return crowdsim.load_town()


@pytest.fixture(scope="module")
def engine(town):
    grid = crowdsim.traversal_grid(town, paths=["A", "C"], days=["Mon", "Sat"],
                                   times=["13:00", "17:00"])
    labels = [grid.label(t) for t in range(len(grid))]
    ids = [labels.index(f"{p} {d} {t}") for p, d, t in TRAVERSALS]
    res = crowdsim.simulate_traversals(KEY, town, grid, n_runs=N_RUNS)
    return ids, res


@functools.cache
def _episode_fn(n_steps: int):
    """jit: an env episode from a run key, the rule driver choosing every frame's action; per
    step the car position, contacts, speed, whether it still drives, and the near count."""
    env = crowdsim.IntersectionEnv("town")
    driver = crowdsim.make_rule_based_driver()

    def run(key, params):
        _, state = env.reset_env(key, params)

        def frame(state, _):
            near = rollout.near_count(state.car, state.peds, params.sim)
            action = driver(DriverInput(car=state.car, route=params.route, peds=state.peds))
            driving = ~state.car.arrived
            _, nxt, _, _, info = env.step_env(key, state, action, params)
            return nxt, (state.time, near, info["contacts"], nxt.car.pos, nxt.car.speed,
                         driving)

        _, out = jax.lax.scan(frame, state, None, length=n_steps)
        return out

    return jax.jit(run)


@pytest.mark.parametrize("which", range(len(TRAVERSALS)))
def test_env_town_episode_is_the_engines_run(town, engine, which):
    ids, res = engine
    t = ids[which]
    path, day, time = TRAVERSALS[which]
    params = make_params("town", path=path, day=day, time=time)
    n_steps = int(params.max_steps_in_episode)
    assert n_steps == res.near_counts.shape[-1] * params.sim.fps  # the engine's horizon
    for r in range(N_RUNS):
        key = rollout.run_keys(KEY, np.array([t]), np.array([r]))[0]
        steps, near, contacts, _, speed, driving = (
            np.asarray(x) for x in _episode_fn(n_steps)(key, params))
        frames = int(driving.sum())
        assert frames == round(float(res.duration_s[t, r]) * params.sim.fps)
        assert int(contacts[driving].sum()) == int(res.collisions[t, r])
        assert float(speed[driving].max()) == float(res.max_speed[t, r])
        seconds = steps[driving] % params.sim.fps == 0
        n_sec = int(res.valid[t, r].sum())
        assert np.array_equal(near[driving][seconds][:n_sec], res.near_counts[t, r, :n_sec])


def test_the_env_and_the_engine_share_one_car_trajectory(town):
    """The same frames by the engine's own per-frame function (rollout.frame_step) and by the
    env's step: identical car positions and pedestrian states for 200 frames."""
    params = make_params("town", path="B", day="Fri", time="09:00")
    wld = rollout.build_world(town, crowdsim.load_demand(), params.sim)
    key = jax.random.key(5)
    # Each set-up jitted on its own (one program each rather than one per jnp op).
    init_run = jax.jit(rollout.init_run, static_argnums=(1, 2, 3))
    car, peds, scene = init_run(key, 1, 4, 1, wld)
    env = crowdsim.IntersectionEnv("town")
    _, state = jax.jit(env.reset_env)(key, params)
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(peds),
                                                    jax.tree.leaves(state.peds)))
    driver = crowdsim.make_rule_based_driver()

    @jax.jit
    def both(carry, state):
        def frame(c, _):
            carry, state = c
            carry = rollout.frame_step(carry, scene, driver, params.sim)
            action = driver(DriverInput(car=state.car, route=params.route, peds=state.peds))
            _, state, _, _, _ = env.step_env(key, state, action, params)
            return (carry, state), (carry.car.pos, state.car.pos, carry.peds.pos, state.peds.pos)

        _, out = jax.lax.scan(frame, (carry, state), None, length=200)
        return out

    car_e, car_v, ped_e, ped_v = both(rollout.start_carry(car, peds), state)
    assert np.array_equal(np.asarray(car_e), np.asarray(car_v))
    assert np.array_equal(np.asarray(ped_e), np.asarray(ped_v))
    car_e = np.asarray(car_e)
    assert float(np.linalg.norm(car_e[-1] - car_e[0])) > 20.0  # the car did move


def test_a_mixed_batch_of_params_follows_each_world():
    """3-way, 4-way and town params stacked (padded) in one vmapped batch: each env steps as it
    does in a batch of its own world only, with its own unpadded params (batches of the same
    width: XLA may contract a scalar program's arithmetic differently, by an ulp)."""
    names = [("intersection-3way", {}), ("intersection-4way", {}),
             ("town", {"path": "A", "day": "Sat", "time": "13:00"})]
    alone = [make_params(n, **kw) for n, kw in names]
    batch = stack(alone)
    env = crowdsim.IntersectionEnv()
    keys = jax.random.split(jax.random.key(2), len(alone))
    actions = jnp.array([3, 3, 2, 2, 1, 3, 0, 3] * 8, jnp.int32)

    def episode(key, params):
        obs, state = env.reset_env(key, params)

        def frame(state, a):
            obs, state, reward, done, info = env.step_env(key, state, a, params)
            return state, (obs.grid, obs.speed, reward, done, state.car.pos)

        return jax.lax.scan(frame, state, actions)[1]

    run = jax.jit(jax.vmap(episode))
    batched = run(keys, batch)
    for i, params in enumerate(alone):
        single = run(keys, stack([params] * len(alone)))
        for got, want in zip(batched, single):
            np.testing.assert_array_equal(np.asarray(got)[i], np.asarray(want)[i])
    grids = np.asarray(batched[0])
    assert all(grids[i].any() for i in range(len(alone)))  # every world has pedestrians in view


def test_stacking_params_with_different_static_settings_is_refused():
    from crowdsim.observation import ObsConfig

    a = make_params("intersection-3way")
    b = make_params("intersection-4way", obs=ObsConfig(velocity=True))
    with pytest.raises(ValueError, match="params: stacked params must share sim and obs"):
        stack([a, b])


def test_every_world_runs_one_walker_model():
    """The intersections' and the town's scenes carry carriageways; pedestrians of both stop at
    the kerb for the car (some wait during a rule-driven run)."""
    for name, kw in [("intersection-3way", {}), ("town", {"path": "A", "time": "17:00"})]:
        params = make_params(name, **kw)
        assert params.scene.roads.shape[-1] == 6 and params.scene.roads.shape[0] >= 2
    env, params = crowdsim.make("intersection-3way")
    driver = crowdsim.make_rule_based_driver()

    @jax.jit
    def waits(key):
        _, state = env.reset_env(key, params)

        def frame(state, _):
            action = driver(DriverInput(car=state.car, route=params.route, peds=state.peds))
            _, state, _, _, _ = env.step_env(key, state, action, params)
            return state, jnp.sum(state.peds.waiting & (state.peds.wait_s > 0))

        return jax.lax.scan(frame, state, None, length=300)[1]

    counts = jax.vmap(waits)(jax.random.split(jax.random.key(0), 8))
    assert int(counts.max()) > 0
    assert world.UNIFORM != world.DEMAND


# Per decision interval, a traversal of the engine fixture's grid and a run of it that the
# shipped learned controller drives into a pedestrian within its first N_SECONDS (found with
# train.diagnose.diagnose_town on runs 0-383 of every traversal of that grid, key(11): deciding
# every frame, A Sat 13:00 run 226 at 101.5 s, the only contact of those 3,072 runs; every 3
# frames, A Mon 17:00 run 264 at 60.5 s, the first). Run 0 of the same traversal is compared
# too.
LEARNED_RUNS = {1: (("A", "Sat", "13:00"), (226, 0)), 3: (("A", "Mon", "17:00"), (264, 0))}
N_SECONDS = 105


def _frame_record(car, peds):
    """What is compared frame by frame: the car's state and every pedestrian's."""
    return {"car_pos": car.pos, "car_yaw": car.yaw, "car_speed": car.speed,
            "car_progress": car.progress_m, "arrived": car.arrived, "pos": peds.pos,
            "speed": peds.speed, "dest": peds.dest, "active": peds.active,
            "waiting": peds.waiting, "wait_s": peds.wait_s, "leg": peds.leg}


@pytest.mark.parametrize("decision_frames", [1, 3])
def test_env_episode_and_engine_run_agree_frame_by_frame_under_the_learned_controller(
        town, decision_frames):
    """The env episode of a run key, the controller deciding on the env's own observation
    every `decision_frames` frames, and the engine's run of that key (its lane: the compacted
    pedestrian slots, its second loop, the DQN driver of the experiment) are one trajectory:
    car and pedestrian states equal, bit for bit, at every frame, and the same contacts at
    the same frames, with at least one contact among them. 1: the experiment's driver (a
    decision at every frame); 3: its training interval, each action held."""
    from eval.drivers import make_dqn_driver

    driver = make_dqn_driver(decision_frames=decision_frames)  # the shipped controller
    ctrl, hold = driver.controller, driver.frames_per_decision
    assert hold == ctrl.decision_frames == decision_frames
    (path, day, time), runs = LEARNED_RUNS[decision_frames]
    grid = crowdsim.traversal_grid(town, paths=["A", "C"], days=["Mon", "Sat"],
                                   times=["13:00", "17:00"])  # the engine fixture's grid
    t = grid.index(path, day, time)
    params = make_params("town", path=path, day=day, time=time, obs=ctrl.grid_config)
    config = params.sim
    world_ = rollout.build_world(town, crowdsim.load_demand(), config)
    p_i, d_i, h_i = int(grid.path_idx[t]), int(grid.day_idx[t]), int(grid.time_idx[t])
    env = crowdsim.IntersectionEnv("town")
    n_frames = N_SECONDS * config.fps

    def episode(key):
        obs, state = env.reset_env(key, params)

        # The controller decides on the env's observation, its action is held for `hold`
        # frames. Written as the engine's second is (a scan over decisions of a scan over
        # held frames): as one flat scan over frames, XLA contracts the car's speed update
        # (speed + accel * dt) into a fused multiply-add, and the car speed differs from the
        # engine's by 1 ulp in frames 4-9 (nothing else does).
        def decision(c, _):
            obs, state = c
            action = ctrl.act(obs)

            def frame(c, _):
                obs, state, _, _, info = env.step_env(key, c[1], action, params)
                return (obs, state), (_frame_record(state.car, state.peds), info["contacts"])

            return jax.lax.scan(frame, (obs, state), None, length=hold)

        out = jax.lax.scan(decision, (obs, state), None, length=n_frames // hold)[1]
        return state.peds.active, jax.tree.map(
            lambda x: x.reshape((n_frames,) + x.shape[2:]), out)

    def engine(key, n_slots):
        lane = rollout._init_lane(key, p_i, d_i, h_i, world_, n_slots=n_slots,
                                  n_seconds=N_SECONDS)
        scene = world_.scene(lane.path_i)

        def second(lane, _):
            _, frames = rollout.play_second_recorded(
                lane.carry, scene, driver, config,
                lambda c: (_frame_record(c.car, c.peds), c.collisions))
            nxt = rollout._lane_second(lane, world_, driver=driver, config=config)
            return nxt, (frames, nxt.carry)

        _, (frames, ends) = jax.lax.scan(second, lane, None, length=N_SECONDS)
        return jax.tree.map(lambda x: x.reshape((n_frames,) + x.shape[2:]), frames), ends

    both = jax.jit(lambda key, n_slots: (episode(key), engine(key, n_slots)), static_argnums=1)
    count = jax.jit(lambda k: jnp.sum(rollout.init_run(k, p_i, d_i, h_i, world_)[1].active))
    contacts_seen = 0
    for r in runs:
        key = rollout.run_keys(KEY, np.array([t]), np.array([r]))[0]
        n_active = int(count(key))
        n_slots = rollout.slot_bucket(n_active)  # as the engine picks it for this run
        (active0, (env_rec, contacts)), ((eng_rec, collisions), ends) = jax.device_get(
            both(key, n_slots))
        # The frames recorded are the engine's: its lane's state at the end of each second.
        last = np.arange(1, N_SECONDS + 1) * config.fps - 1
        for name, rec in _frame_record(ends.car, ends.peds).items():
            np.testing.assert_array_equal(eng_rec[name][last], rec, err_msg=name)
        # The engine keeps the pedestrians in the scene at the start, in slot order, first (and
        # nobody else enters a town run).
        order = np.argsort(~active0, kind="stable")[:n_active]
        assert n_active > 0 and active0.sum() == n_active
        assert not np.delete(env_rec["active"], order, axis=1).any()
        assert not eng_rec["active"][:, n_active:].any()
        for name in env_rec:
            want, got = env_rec[name], eng_rec[name]
            if not name.startswith("car") and name != "arrived":  # per pedestrian
                want, got = want[:, order], got[:, :n_active]
            np.testing.assert_array_equal(got, want, err_msg=f"run {r}: {name}")
        per_frame = np.diff(collisions, prepend=0)
        np.testing.assert_array_equal(per_frame, contacts, err_msg=f"run {r}: contacts")
        assert float(np.linalg.norm(env_rec["car_pos"][-1] - env_rec["car_pos"][0])) > 20.0
        contacts_seen += int(contacts.sum())
    assert contacts_seen > 0  # a collision is among the compared frames: not just 0 == 0
