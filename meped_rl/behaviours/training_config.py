"""The config schemas of the behaviour trainings and their cross-key checks: :data:`OBSTACLE_SCHEMA` /
:func:`check_obstacle_config` of ``recipes/train_behaviour.py`` (the obstacle behaviour) and :data:`SEARCH_SCHEMA`
/ :func:`check_search_config` of ``recipes/train_search.py`` (the camera search). The update options they share
(TD3's, behaviour cloning, checkpoints, resume) are :mod:`meped_rl.behaviours.training`'s; the training seeds are
checked against :data:`meped_rl.envs.seeds.TRAINING_SEEDS`."""

from __future__ import annotations

from typing import Any

from meped_rl.behaviours.env import check_command_box
from meped_rl.behaviours.policy import KEY_SETS
from meped_rl.behaviours.training import CHECKPOINT_EVERY, RESUME, TD3_CRITIC, TD3_OPTIM, check_sections
from meped_rl.envs.arena import OBSTACLE_REWARD_TERMS, REWARD_TERMS
from meped_rl.envs.seeds import (
    DETECTOR_SEEDS,
    DETECTOR_VALIDATION_OFFSET,
    MAX_RUN_SEED,
    SELECTION_SEEDS,
    check_training_seeds,
)
from meped_rl.training.config import Config, Field

_pos = Field(float, gt=0.0)
_widths = Field(list, item=int, low=1, min_length=1)
_weight = Field(float, low=0.0)

#: The ``env`` keys both behaviours share (each adds its reward terms and options).
_ENV: dict[str, Any] = {
        "variant": Field(str, choices=("simplified", "meped")),
        "num_envs": Field(int, low=1, high=1024),
        "seconds": _pos,
        "hold_steps": Field(int, low=1, high=100),
        "command_low": Field(list, item=float, length=2),
        "command_high": Field(list, item=float, length=2),
}

#: The learner's sections, the same for both behaviours: exploration, collector, replay buffer, the DDPG / TD3
#: update and the logger.
_LEARNER: dict[str, Any] = {
    "exploration": {
        "kind": Field(str, choices=("gaussian", "ou")), "sigma_init": Field(float, low=0.0),
        "sigma_end": Field(float, low=0.0), "annealing_iterations": Field(int, low=1), "ou_theta": _pos,
    },
    "collector": {
        "total_frames": Field(int, low=1), "warmup_frames": Field(int, low=0),
        "warmup_policy": Field(str, choices=("policy", "random")),
    },
    "replay_buffer": {"size": Field(int, low=1)},
    "optim": {
        "batch_size": Field(int, low=1), "utd_ratio": Field(float, gt=0.0), "actor_lr": _pos, "critic_lr": _pos,
        "weight_decay": Field(float, low=0.0), "gamma": Field(float, gt=0.0, high=1.0),
        "tau": Field(float, gt=0.0, high=1.0), "max_grad_norm": _pos,
        "loss_function": Field(str, choices=("l2", "smooth_l1", "l1")), "critic_warmup_updates": Field(int, low=0),
        "compile": Field(bool, help="torch.compile the update's losses (ddpg.update)"),
        "bc_weight": Field(float, low=0.0, help="weight of the squared distance to the initial actor's actions"),
        **TD3_OPTIM,
    },
    "logger": {"eval_every": Field(int, low=1), "eval_episodes": Field(int, low=1, high=256), "progress": Field(bool),
               "checkpoint_every": CHECKPOINT_EVERY},
}


#: ``recipes/train_behaviour.py``: DDPG / TD3 of the obstacle behaviour over the frozen locomotion DNN-CPG.
OBSTACLE_SCHEMA: dict[str, Any] = {
    "run": Field(str),
    "behaviour": Field(str, choices=("obstacles", "search")),
    "seed": Field(int, low=0, high=MAX_RUN_SEED),
    "threads": Field(int, low=1, high=256),
    "resume": RESUME,
    "env": {
        **_ENV,
        "reward_weights": {k: _weight for k in OBSTACLE_REWARD_TERMS},
        "collision_ends_episode": Field(bool),
        "contact_curriculum": Field(float, low=0.0, high=1.0, help="fraction of the frames after which training "
                                    "episodes run on after a contact (1.0: never)"),
    },
    "locomotion": {"checkpoint": Field(str)},
    "actor": {"hidden": _widths, "prior": Field(str, choices=("homing", "none")),
              "inputs": Field(str, choices=tuple(KEY_SETS), help="the actor's observation keys (policy.KEY_SETS)")},
    "critic": {"mlp_hidden": _widths, **TD3_CRITIC},
    **_LEARNER,
}

#: ``recipes/train_search.py``: the search's detector CNN, then DDPG / TD3 of the search behaviour.
SEARCH_SCHEMA: dict[str, Any] = {
    "run": Field(str),
    "seed": Field(int, low=0, high=MAX_RUN_SEED),
    "threads": Field(int, low=1, high=256),
    "resume": RESUME,
    "env": {
        **_ENV,
        "reward_weights": {k: _weight for k in REWARD_TERMS},
        "collision_ends_episode": Field(bool),
    },
    "locomotion": {"checkpoint": Field(str)},
    "detector": {
        "checkpoint": Field(str, nullable=True, help="a trained detector.pt (null: collect frames and train one)"),
        "robots": Field(int, low=1, high=256), "steps": Field(int, low=1), "validation_steps": Field(int, low=1),
        "episode_seconds": _pos, "epochs": Field(int, low=1), "batch_size": Field(int, low=1), "lr": _pos,
        "embedding": Field(int, low=1, high=1024),
    },
    "actor": {"hidden": _widths, "prior": Field(str, choices=("search", "none"))},
    "critic": {"mlp_hidden": _widths, **TD3_CRITIC},
    **_LEARNER,
}


def check_obstacle_config(cfg: Config) -> None:
    """Cross-key checks of an :data:`OBSTACLE_SCHEMA` config (``ValueError`` naming the keys), the training seeds
    among them."""
    if cfg.behaviour != "obstacles":
        raise ValueError("behaviour=search is not trained by this recipe: the camera search has its own, "
                         "recipes/train_search.py; train behaviour=obstacles here")
    check_command_box(cfg.env.command_low, cfg.env.command_high)
    check_sections(cfg)
    check_training_seeds(cfg.seed, cfg.env.num_envs)
    check_training_seeds(cfg.seed + SELECTION_SEEDS, cfg.logger.eval_episodes)


def check_search_config(cfg: Config) -> None:
    """Cross-key checks of a :data:`SEARCH_SCHEMA` config (``ValueError`` naming the keys), the training seeds (the
    detector's frames' among them)."""
    check_command_box(cfg.env.command_low, cfg.env.command_high)
    check_sections(cfg)
    check_training_seeds(cfg.seed, cfg.env.num_envs)
    check_training_seeds(cfg.seed + SELECTION_SEEDS, cfg.logger.eval_episodes)
    check_training_seeds(cfg.seed + DETECTOR_SEEDS, cfg.detector.robots + DETECTOR_VALIDATION_OFFSET)
