"""DDPG training of the obstacle behaviour over the frozen locomotion DNN-CPG (report §3.2.4, §4.4).

    .venv/bin/python recipes/train_behaviour.py                              # obstacles, ~30 min on 2 cores
    .venv/bin/python recipes/train_behaviour.py run=test collector.total_frames=4800 logger.eval_every=1
    .venv/bin/python recipes/evaluate_behaviours.py behaviours=[obstacles] \
        learned_obstacles=outputs/default/behaviour/obstacles/behaviour_best.pt

The env is ``meped_rl.behaviours.env.BehaviourEnv`` (a behaviour step holds the command
``env.hold_steps`` control steps while the frozen DNN-CPG of ``locomotion.checkpoint`` walks it); the
actor is ``meped_rl.behaviours.policy.BehaviourActor`` (an MLP on ``range_history``, ``action_history``,
``beacon``, ``angular_velocity`` and, with ``actor.inputs=echo_memory``, the default, the dead-reckoned
``echo_memory``), the critic an MLP on the same keys, the privileged
``obstacle_privileged`` (the nearest obstacles' bearings and clearances) and the action. Exploration,
collector, replay buffer, ``DDPGLoss``, soft target update, optimisers and the update step are the
locomotion recipe's builders (``meped_rl.training.ddpg``) and the loop its off-policy loop
(``meped_rl.training.loop``, through ``meped_rl.behaviours.training.train_behaviour``), one collector iteration
one episode per robot: DDPG by default, TD3 with ``critic.twin``, ``optim.policy_delay``, ``optim.target_noise``,
a pull toward the initial actor with ``optim.bc_weight``. Every ``logger.eval_every`` iterations the
deterministic actor runs ``logger.eval_episodes`` episodes on model-selection layouts (seeds ``seed +
SELECTION_SEEDS + k``, training range); the best by success rate, then return is kept. [choose] Return, not
fewer collisions, breaks ties: a selection episode ends at its first contact, so with no success yet "no
collision" picked an actor that stood still (over the calibrated DNN-CPG: iteration 5, return 0.02, no contact)
over one that walked toward the goal (iteration 10, return 4.5, 7 of 8 ending at a contact); the return already
charges each contact (``reward_weights.collision``).

**[choose] Contact curriculum** (``env.contact_curriculum``, default 0.5): while fewer than that fraction of
``collector.total_frames`` are collected, a training episode ends at its first contact (``env.
collision_ends_episode``): the actor learns to avoid, a contact costing the rest of the episode; from then
on episodes run on after contacts, each counted collision (``meped_rl.behaviours.evaluation``) paying
``reward_weights.collision``, so the actor meets what the evaluation meets -- the robot against an
obstacle, which it cannot back away from (the DNN-CPG has no reverse gait: -0.1..-0.02 m/s commands stand,
measured 0.0002 m/s) -- and learns to turn free. 1.0 keeps the first-contact end throughout (the earlier
recipe). Model selection always ends its episodes at the first contact.

Training seeds: robots ``seed .. seed + num_envs - 1`` and the model-selection seeds are checked against
``meped_rl.envs.seeds.TRAINING_SEEDS`` before anything runs (the 50 evaluation layouts stay unseen).

Writes outputs/<run>/behaviour/<behaviour>/: logs/ (CSV scalars), eval.jsonl, behaviour_best.pt,
behaviour_final.pt (``meped_rl.behaviours.policy.load_behaviour``), checkpoint/ (everything to resume, every
``logger.checkpoint_every`` updates and at the end: ``meped_rl.training.checkpoint``), summary.json, config.json.
``resume=true`` continues from the newest complete checkpoint with the same config (run, threads,
collector.total_frames, logger.progress / eval_every / checkpoint_every may change; the contact curriculum follows
the resumed run's total_frames), the same numbers as an uninterrupted run.
Exit status 0 done; 2 a bad config, locomotion checkpoint or a checkpoint that cannot be resumed; 3 the training
diverged (NaN/inf): the last good checkpoint is kept and no behaviour_final.pt written.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from meped_rl.behaviours.env import PRIVILEGED_KEYS, BehaviourEnv
from meped_rl.behaviours.policy import KEY_SETS, make_behaviour_actor, save_behaviour
from meped_rl.behaviours.training import run_kind, run_training, start_run, train_behaviour
from meped_rl.behaviours.training_config import OBSTACLE_SCHEMA as SCHEMA
from meped_rl.behaviours.training_config import check_obstacle_config as check_config
from meped_rl.envs.arena import OBSTACLE_REWARD_TERMS
from meped_rl.envs.seeds import SELECTION_SEEDS, check_training_seeds
from meped_rl.modules.critic import CriticConfig, make_critic
from meped_rl.training.config import Config, ConfigError, load_config
from meped_rl.training.console import quiet_libraries

DEFAULT_CONFIG = Path(__file__).resolve().parent / "configs" / "train_behaviour.yaml"
RUN = run_kind("train_behaviour", SCHEMA)


def make_behaviour_env(cfg: Config, seed: int, num_envs: int, selection: bool = False) -> BehaviourEnv:
    """A ``BehaviourEnv`` of ``cfg``'s task, robots seeded ``seed + i`` (checked to be training seeds); a
    ``selection`` env ends its episodes at the first contact."""
    check_training_seeds(seed, num_envs)
    e = cfg.env
    return BehaviourEnv(cfg.behaviour, cfg.locomotion.checkpoint, num_envs=num_envs, seed=seed, variant=e.variant,
                        hold_steps=e.hold_steps, time_limit=e.seconds, command_low=e.command_low,
                        command_high=e.command_high, weights=dict(e.reward_weights.items()),
                        collision_ends_episode=True if selection else e.collision_ends_episode, threads=1)


def train(cfg: Config, out: Path) -> dict[str, Any]:
    """The training run (:func:`meped_rl.behaviours.training.train_behaviour`); returns the summary written to
    ``out/summary.json``."""
    resume_from = start_run(cfg, out, RUN)
    start = time.perf_counter()
    env = make_behaviour_env(cfg, cfg.seed, cfg.env.num_envs)
    eval_env = make_behaviour_env(cfg, cfg.seed + SELECTION_SEEDS, cfg.logger.eval_episodes, selection=True)
    actor = make_behaviour_actor(env.observation_spec, cfg.actor.hidden, prior=cfg.actor.prior == "homing",
                                 keys=KEY_SETS[cfg.actor.inputs])
    critic = make_critic(env, CriticConfig(kind="mlp", mlp_hidden=tuple(cfg.critic.mlp_hidden), twin=cfg.critic.twin),
                         state_keys=[*actor.in_keys, *PRIVILEGED_KEYS])
    meta = {"hold_steps": cfg.env.hold_steps, "command_low": cfg.env.command_low,
            "command_high": cfg.env.command_high, "locomotion": cfg.locomotion.checkpoint}

    def batch_scalars(batch: Any) -> dict[str, float]:
        nxt = batch.reshape(-1)["next"]
        scalars = {"train/reward": float(nxt["reward"].mean()), "train/success": float(nxt["success"].sum()),
                   "train/collision_steps": float(nxt["collision"].sum()),
                   "train/ends_at_contact": float(env.collision_ends_episode)}
        return scalars | {f"train/{k}": float(nxt["reward_terms", k].mean()) for k in OBSTACLE_REWARD_TERMS}

    def curriculum(counters: dict[str, Any]) -> None:
        if counters["frames"] >= cfg.env.contact_curriculum * cfg.collector.total_frames:
            env.collision_ends_episode = False  # the next iteration's episodes run on after contacts

    return train_behaviour(
        cfg, out, RUN, env=env, eval_env=eval_env, actor=actor, critic=critic, resume_from=resume_from,
        score=lambda row: (row["success_rate"], row["return"]),
        save=lambda path, metrics: save_behaviour(path, actor, metrics=metrics, **meta),
        best_name="behaviour_best.pt", final_name="behaviour_final.pt", batch_scalars=batch_scalars,
        exp_name="behaviour", start=start, after_iteration=curriculum)


def main(argv: list[str] | None = None) -> int:
    quiet_libraries()
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=str(DEFAULT_CONFIG), help="YAML config file")
    parser.add_argument("--out", default="outputs", help="root of the outputs folder")
    parser.add_argument("overrides", nargs="*", help="key=value overrides, e.g. collector.total_frames=4800")
    args = parser.parse_intermixed_args(argv)
    try:
        cfg = load_config(args.config, SCHEMA, args.overrides)
        check_config(cfg)
    except (ConfigError, ValueError) as err:
        print(f"train_behaviour: {err}", file=sys.stderr)
        return 2
    return run_training("train_behaviour", train, cfg, Path(args.out) / cfg.run / "behaviour" / cfg.behaviour)


if __name__ == "__main__":
    raise SystemExit(main())
