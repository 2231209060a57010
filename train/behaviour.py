"""How often a controller collides in a recipe's training episodes, exploring as the trainer
does and greedily: whether exploration or the network is what collides while it trains.

The env and its worlds are the trainer's (:func:`train.dqn.make_env` of the recipe: the
training reward, decision interval and, for a mixed-world recipe, its pool of 3-way and town
stretch worlds). ``n_envs`` episodes start at once and run for ``decisions`` decisions each
(auto-reset, as in training); an exploratory decision (probability ``epsilon``) is the creeping
guide's action with the recipe's ``guide_prob``, else uniformly random
(:func:`train.dqn.epsilon_greedy`, as the trainer's ``act``). Episodes start from
``fold_in(key(seed), TAG)``, a root neither the trainer nor the experiment uses.

Command line::

    python -m train.behaviour CONTROLLER [--config RECIPE.json]
                              [--epsilon 0.05 0] [--envs 64] [--decisions 6000] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp

TAG = 0x6265_6876  # "behv": the episodes' root, folded into key(seed)
STAGE3_RECIPE = Path(__file__).resolve().parent / "configs" / "town_stage3.json"


def training_world_collisions(network, params, config, epsilon: float, n_envs: int = 64,
                              decisions: int = 6000, seed: int = 0, env=None,
                              env_params=None) -> dict:
    """The episodes that ended within ``decisions`` decisions of ``n_envs`` envs driven by
    `network` / `params` (a flax module and its parameters, grid observations) at exploration
    `epsilon`, in the training env of `config` (a TrainConfig; `env`, `env_params` override as
    in :func:`train.dqn.make_env`). Returns ``{"episodes", "collisions", "town_episodes",
    "town_collisions", "collision_rate", "collision_rate_low", "collision_rate_high"}`` (the
    rate's Wilson 95% interval in %)."""
    from crowdsim.evaluate import wilson_interval_pct
    from train.dqn import epsilon_greedy, greedy_actions, make_env, make_guide

    if not 0.0 <= epsilon <= 1.0:
        raise ValueError(f"epsilon: must be in [0, 1] (got {epsilon!r})")
    for name, v in (("n_envs", n_envs), ("decisions", decisions)):
        if not (isinstance(v, int) and v >= 1):
            raise ValueError(f"{name}: must be a positive integer (got {v!r})")
    env, env_params = make_env(config, env, env_params)
    v_reset = jax.vmap(env.reset, in_axes=(0, None))
    v_step = jax.vmap(env.step, in_axes=(0, 0, 0, None))
    v_guide = (jax.vmap(make_guide(config, env), in_axes=(0, None))
               if config.guide_prob > 0 else None)

    def decide(obs, state, key):
        greedy = greedy_actions(network, params, obs, config.critic_threshold)
        guide = v_guide(state, env_params) if v_guide is not None else None
        return epsilon_greedy(greedy, key, epsilon, env.num_actions, guide, config.guide_prob)

    def body(carry, key):
        obs, state, counts = carry
        k_act, k_step = jax.random.split(key)
        action = decide(obs, state, k_act)
        obs, state, _, terminated, truncated, info = v_step(
            jax.random.split(k_step, n_envs), state, action, env_params)
        done = terminated | truncated
        no = jnp.zeros_like(done)
        hit = done & info.get("collision", no)
        town = done & info.get("town", no)
        new = jnp.stack([done.sum(), hit.sum(), town.sum(), (hit & town).sum()])
        return (obs, state, counts + new.astype(jnp.int32)), None

    @jax.jit
    def drive(key):
        k_reset, k_run = jax.random.split(key)
        obs, state = v_reset(jax.random.split(k_reset, n_envs), env_params)
        carry = (obs, state, jnp.zeros(4, jnp.int32))
        (_, _, counts), _ = jax.lax.scan(body, carry, jax.random.split(k_run, decisions))
        return counts

    episodes, collisions, town, town_hit = (
        int(x) for x in drive(jax.random.fold_in(jax.random.key(seed), TAG)))
    low, high = wilson_interval_pct(collisions, episodes) if episodes else (float("nan"),) * 2
    return {"episodes": episodes, "collisions": collisions, "town_episodes": town,
            "town_collisions": town_hit,
            "collision_rate": collisions / episodes if episodes else float("nan"),
            "collision_rate_low": low, "collision_rate_high": high}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m train.behaviour", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("controller", help="a controller .msgpack (python -m train, train.select)")
    ap.add_argument("--config", default=str(STAGE3_RECIPE),
                    help="the recipe whose training episodes are driven (default: stage 3)")
    ap.add_argument("--epsilon", type=float, nargs="+", default=[0.05, 0.0],
                    help="exploration rates, one line each (default: 0.05 and 0, greedy)")
    ap.add_argument("--envs", type=int, default=64)
    ap.add_argument("--decisions", type=int, default=6000, help="decisions per env")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    from crowdsim.paths import input_file
    from train.config import load_config
    from train.controller import load_controller

    try:
        input_file("controller", args.controller)
        config = load_config(input_file("--config", args.config), {"replay_obs": "grid"})
        for e in args.epsilon:  # every value checked before any work
            if not 0.0 <= e <= 1.0:
                raise ValueError(f"--epsilon: must be in [0, 1] (got {e!r})")
        ctrl = load_controller(args.controller)
        for e in args.epsilon:
            row = training_world_collisions(ctrl.network, ctrl.params, config, e, args.envs,
                                            args.decisions, args.seed)
            print(json.dumps({"controller": args.controller, "epsilon": e, **row}), flush=True)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
