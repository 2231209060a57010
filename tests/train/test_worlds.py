"""Mixed-world training (train.worlds): stretches, the pool, each env in its own world, keys."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from train.worlds import MixedWorldEnv, polyline_stretch, training_root, world_pool


def test_polyline_stretch_hand_computed():
    path = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    np.testing.assert_allclose(polyline_stretch(path, 4.0, 9.0),
                               [[4.0, 0.0], [10.0, 0.0], [10.0, 3.0]])
    np.testing.assert_allclose(polyline_stretch(path, 12.0, 100.0), [[10.0, 2.0], [10.0, 10.0]])
    with pytest.raises(ValueError, match="start_m"):
        polyline_stretch(path, 25.0, 5.0)


@pytest.fixture(scope="module")
def mixed():
    """A TrainingEnv ("safe" reward, 7-layer grid) and a pool of the 3-way and 3 town
    stretches of 60 m, half the episodes in the town."""
    import crowdsim
    from crowdsim.observation import ObsConfig
    from train.config import TrainConfig
    from train.dqn import make_env

    env, params = crowdsim.make("intersection-3way", obs=ObsConfig(subcell=True, velocity=True))
    cfg = TrainConfig(reward="safe", town_fraction=0.5, town_pool=3, town_stretch_m=60.0)
    wrapped, pool = make_env(cfg, env, params)
    return wrapped, pool, params


def test_pool_holds_the_scenario_and_town_stretches(mixed):
    env, pool, base = mixed
    assert isinstance(env, MixedWorldEnv)
    assert list(np.asarray(pool.is_town)) == [False, True, True, True]
    np.testing.assert_allclose(np.exp(np.asarray(pool.log_weight)), [0.5, 1 / 6, 1 / 6, 1 / 6],
                               rtol=1e-6)
    lengths = np.asarray(pool.worlds.scene.route.length_m)
    np.testing.assert_allclose(lengths[0], float(base.scene.route.length_m))
    np.testing.assert_allclose(lengths[1:], 60.0, atol=0.05)
    assert int(pool.worlds.path_i[0]) == -1
    assert all(0 <= p < 3 for p in np.asarray(pool.worlds.path_i)[1:])
    # The collision costs twice the best return on the longest path (the 3-way turn here).
    sr = env._env.safe
    want = 2.0 * (0.1 * lengths.max() + 5.0 + 0.25 / 1.5 * 13.5)
    np.testing.assert_allclose(sr.collision_cost, want, rtol=1e-5)


def test_each_env_follows_its_own_world(mixed):
    """A batch of mixed envs, stepped together, equals each env's TrainingEnv stepped alone
    in the world its state names, decision by decision, until its first episode ends."""
    env, pool, _ = mixed
    keys = jax.random.split(jax.random.key(3), 8)
    obs, st = jax.vmap(env.reset, in_axes=(0, None))(keys, pool)
    worlds = np.asarray(st.world)
    assert len(set(worlds.tolist()) & {0}) == 1 and len(set(worlds.tolist()) - {0}) >= 2
    step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))
    inner = env._env
    alone = jax.jit(lambda s, a, p: inner.play(s, a, p))
    singles = [jax.tree.map(lambda x, i=i: x[i], st.inner) for i in range(8)]
    ended = np.zeros(8, bool)
    actions = jnp.array([3, 2, 1, 3, 2, 3, 1, 2], jnp.int32)
    for t in range(12):
        obs, st, r, term, trunc, info = step(jax.random.split(jax.random.key(10 + t), 8), st,
                                             actions, pool)
        for i in range(8):
            if ended[i]:
                continue
            s_i, r_i, te_i, tr_i, _, o_i = alone(singles[i], actions[i], pool.world(worlds[i]))
            singles[i] = s_i
            np.testing.assert_array_equal(np.asarray(info["final_observation"].grid[i]),
                                          np.asarray(o_i.grid))
            np.testing.assert_array_equal(np.asarray(r[i]), np.asarray(r_i))
            assert bool(info["town"][i]) == (worlds[i] != 0)
            if bool(te_i | tr_i):
                ended[i] = True
            else:
                np.testing.assert_array_equal(np.asarray(st.inner.inner.car.pos[i]),
                                              np.asarray(s_i.inner.car.pos))
                assert int(st.world[i]) == worlds[i]


def test_no_training_episode_is_an_experiment_run(mixed):
    """The keys of 4096 training episodes (as MixedWorldEnv derives them) against every run key
    of the experiment's 147 traversals x 100 runs for seeds 0-2 (crowdsim.rollout.run_key),
    and the training root against every traversal root fold_in(key(s), t)."""
    from crowdsim.rollout import run_keys

    env, pool, _ = mixed
    train_keys = jax.vmap(lambda k: env.episode_key(k, pool)[1])(
        jax.random.split(jax.random.key(0), 4096))
    used = {tuple(k) for k in np.asarray(jax.random.key_data(train_keys)).tolist()}
    assert len(used) == 4096
    t, r = np.meshgrid(np.arange(147), np.arange(100), indexing="ij")
    for seed in range(3):
        runs = run_keys(jax.random.key(seed), t.ravel(), r.ravel())
        runs = {tuple(k) for k in np.asarray(jax.random.key_data(runs)).tolist()}
        assert not used & runs
        roots = jax.vmap(lambda i, s=seed: jax.random.fold_in(jax.random.key(s), i))(
            jnp.arange(147, dtype=jnp.uint32))
        roots = {tuple(k) for k in np.asarray(jax.random.key_data(roots)).tolist()}
        assert tuple(np.asarray(jax.random.key_data(training_root(0))).tolist()) not in roots
    # Without the training root the episode key would be the step key's own stream; with it,
    # the pool's root is training_root(seed) of the config (0 here).
    np.testing.assert_array_equal(np.asarray(pool.root),
                                  np.asarray(jax.random.key_data(training_root(0))))


def test_world_pool_refuses_a_zero_fraction():
    import crowdsim

    _, params = crowdsim.make("intersection-3way")
    with pytest.raises(ValueError, match="town_fraction"):
        world_pool(params, town_fraction=0.0, n_town=2, stretch_m=50.0, seed=0)


@pytest.mark.parametrize("town_teacher, at_intersections, on_road_only", [
    ("cautious", "none", False), ("cautious_lookahead", "none", False),
    ("cautious_lookahead", "guide_lookahead", True),
    ("guide_lookahead", "guide_lookahead", True)])
def test_a_training_chunk_on_the_mixed_pool_runs(town_teacher, at_intersections, on_road_only):
    """A short chunk of the trainer on the 3-way intersection and town stretches: finite
    losses, and town episodes counted. With the cautious teacher in the town (with the
    look-ahead's brakes: "cautious_lookahead") and none at the intersections the first
    iteration's stored labels are, in the envs that started in the town, the lower throttle of
    the rule driver and the guide (and the look-ahead driver) on that env's state, -1 in the
    others; with "guide_lookahead" at the intersections, there the lower throttle of the guide
    and the look-ahead (its clearance from walkers on the carriageway only, as configured), and
    with it in the town too, the same in every env (there with plans that hold each action
    two decisions, lookahead_reaction_frames)."""
    from train.config import TrainConfig
    from train.dqn import in_its_world, make_env, make_guide, make_train
    from train.teacher import env_teacher

    reaction = 6 if town_teacher == "guide_lookahead" else 0
    cfg = TrainConfig(num_envs=4, total_steps=400, chunk_steps=400, buffer_size=400,
                      learning_starts=64, batch_size=8, num_seeds=1, reward="safe",
                      town_fraction=0.5, town_pool=2, town_stretch_m=30.0,
                      checkpoint_every_chunks=0, teacher_weight=1.0,
                      teacher_in_town=town_teacher, teacher_at_intersections=at_intersections,
                      lookahead_clear_on_road_only=on_road_only,
                      lookahead_reaction_frames=reaction)
    tr = make_train(cfg)
    first = jax.jit(tr.init)(jax.random.key(0))
    state, m = jax.jit(tr.run_chunk)(first)
    assert int(m.n_updates) > 0 and np.isfinite(float(m.loss_sum))
    assert int(m.town_episodes) >= 1 and int(m.town_episodes) <= int(m.episodes)
    assert 0 in set(np.asarray(state.env_state.world).tolist())  # an env in the 3-way

    env, pool = make_env(cfg)
    in_town = np.asarray(pool.is_town)[np.asarray(first.env_state.world)]
    assert in_town.any() and not in_town.all()
    rule = np.asarray(jax.jit(jax.vmap(in_its_world(env, env_teacher), (0, None)))(
        first.env_state, pool))
    guide = np.asarray(jax.jit(jax.vmap(make_guide(cfg, env), (0, None)))(first.env_state, pool))
    want, elsewhere = np.minimum(rule, guide), np.full_like(rule, -1)
    if town_teacher != "cautious":
        from train.teacher import env_lookahead

        hold = max(cfg.action_repeat, reaction)
        look = np.asarray(jax.jit(jax.vmap(in_its_world(
            env, lambda st, p: env_lookahead(st, p, hold, on_road_only)),
            (0, None)))(first.env_state, pool))
        want = np.minimum(guide if town_teacher == "guide_lookahead" else want, look)
        if at_intersections == "guide_lookahead":
            elsewhere = np.minimum(guide, look)
    stored = np.asarray(state.replay.storage.teacher_action[:cfg.num_envs])
    np.testing.assert_array_equal(stored, np.where(in_town, want, elsewhere))
