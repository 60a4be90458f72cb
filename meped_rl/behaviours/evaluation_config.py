"""The config schema of the behaviours' evaluation (``recipes/evaluate_behaviours.py``, run by
:mod:`meped_rl.behaviours.evaluation`) and the scripted baseline of each behaviour it evaluates."""

from __future__ import annotations

from typing import Any

from meped_rl.assets import VARIANTS
from meped_rl.behaviours.baselines import BraitenbergAvoidance, RandomWalkSearch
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
    "search_prior": Field(bool, help="with learned_search: also run its prior alone (search_prior)"),
    "random_walk_combined": Field(bool, help="with learned_obstacles: run search_combined (the random-walk layer)"),
    "locomotion": Field(str, nullable=True, help="DNN-CPG checkpoint under the learned behaviour (null: its own)"),
}
