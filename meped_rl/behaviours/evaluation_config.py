"""The config schema of the behaviours' evaluation (``recipes/evaluate_behaviours.py``, run by
:mod:`meped_rl.behaviours.evaluation`) and the scripted baseline of each behaviour it evaluates."""

from __future__ import annotations

from typing import Any

from meped_rl.assets import VARIANTS
from meped_rl.behaviours.baselines import BraitenbergAvoidance, RandomWalkSearch
from meped_rl.envs.arena import ARENA_FAMILIES
from meped_rl.training.config import Field

#: The scripted baseline of each behaviour (``behaviours`` picks among these keys).
BASELINES = {"obstacles": BraitenbergAvoidance, "search": RandomWalkSearch}

SCHEMA: dict[str, Any] = {
    "run": Field(str),
    "seed_offset": Field(int, low=0, high=1_000_000),
    "threads": Field(int, low=1, high=256),
    "variant": Field(str, choices=VARIANTS),
    "behaviours": Field(list, item=str, choices=tuple(BASELINES), min_length=1),
    "episodes": Field(int, low=1, high=1024),
    "seconds": Field(float, gt=0.0),
    "plot_episodes": Field(int, low=0, high=64),
    "strip_every": Field(float, low=0.0),
    "video": Field(bool, help="search entries: robot 0's camera at every decision as an mp4"),
    "baselines": Field(bool, help="run the scripted baselines on the gait controller (false: only the learned)"),
    "learned_obstacles": Field(str, nullable=True, help="behaviour checkpoint of recipes/train_behaviour.py"),
    "learned_search": Field(str, nullable=True, help="search checkpoint of recipes/train_search.py"),
    "search_prior": Field(bool, help="with learned_search or learned_explorer: also run the search prior alone on "
                          "its detector (search_prior)"),
    "learned_explorer": Field(str, nullable=True, help="explorer checkpoint of recipes/train_search.py "
                              "learner=explorer (explorer.pt)"),
    "explorer_longest": Field(bool, help="with learned_explorer: also run its cycle choosing the longest range "
                              "(search_explorer_longest: nothing learned)"),
    "random_walk_combined": Field(bool, help="with learned_obstacles: run search_combined (the random-walk layer)"),
    "locomotion": Field(str, nullable=True, help="DNN-CPG checkpoint under the learned behaviour (null: its own)"),
    "arena_family": Field(str, choices=ARENA_FAMILIES, help="the search layouts' arena family "
                          "(meped_rl.envs.arena: open, or occluded with walls hiding the ball and distractors)"),
}
