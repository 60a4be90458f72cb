"""The seed policy (meped_rl.envs.seeds): training, model selection, detector frames and evaluation never share a
seed, and the training checks refuse anything outside the training range."""

import numpy as np
import pytest
from recipe_helpers import load_recipe

from meped_rl.envs import arena
from meped_rl.envs.config import MAX_SEED
from meped_rl.envs.seeds import (
    DETECTOR_SEED_RANGE,
    DETECTOR_SEEDS,
    DETECTOR_VALIDATION_OFFSET,
    EVALUATION_SEEDS,
    GAIT_ANALYSIS_SEED,
    MAX_RUN_SEED,
    ROBOT_SEED_RANGE,
    SELECTION_SEED_RANGE,
    SELECTION_SEEDS,
    TRAINING_SEEDS,
    WORKER_SEED_STRIDE,
    check_training_seeds,
)
from meped_rl.training.ddpg import SCHEMA as DDPG_SCHEMA


def _disjoint(*ranges: range) -> bool:
    spans = sorted((r.start, r.stop) for r in ranges)
    return all(stop <= start for (_, stop), (start, _) in zip(spans, spans[1:], strict=False))


def test_training_and_evaluation_ranges_are_disjoint_and_numpy_seeds():
    assert _disjoint(TRAINING_SEEDS, EVALUATION_SEEDS)
    assert TRAINING_SEEDS.start == 0 and EVALUATION_SEEDS.stop - 1 <= MAX_SEED
    assert TRAINING_SEEDS.stop <= EVALUATION_SEEDS.start


def test_the_training_range_is_split_into_disjoint_parts_that_tile_it():
    parts = (ROBOT_SEED_RANGE, SELECTION_SEED_RANGE, DETECTOR_SEED_RANGE)
    assert _disjoint(*parts, EVALUATION_SEEDS)
    assert [p.start for p in parts] == [TRAINING_SEEDS.start, SELECTION_SEEDS, DETECTOR_SEEDS]
    assert parts[-1].stop == TRAINING_SEEDS.stop
    assert all(a.stop == b.start for a, b in zip(parts, parts[1:], strict=False))


def test_every_use_stays_inside_its_part_at_the_configs_bounds():
    """The largest seed each use reaches, with the recipes' own bounds, lies in its part of the training range."""
    behaviour, search = load_recipe("train_behaviour").SCHEMA, load_recipe("train_search").SCHEMA
    for schema in (DDPG_SCHEMA, behaviour, search):
        assert schema["seed"].low == 0 and schema["seed"].high == MAX_RUN_SEED
    workers, robots = DDPG_SCHEMA["collector"]["num_workers"].high, DDPG_SCHEMA["env"]["num_envs"].high
    assert MAX_RUN_SEED + WORKER_SEED_STRIDE * (workers - 1) + robots - 1 in ROBOT_SEED_RANGE
    for schema in (behaviour, search):
        assert MAX_RUN_SEED + schema["env"]["num_envs"].high - 1 in ROBOT_SEED_RANGE
        assert MAX_RUN_SEED + SELECTION_SEEDS + schema["logger"]["eval_episodes"].high - 1 in SELECTION_SEED_RANGE
    detector_robots = search["detector"]["robots"].high
    assert MAX_RUN_SEED + DETECTOR_SEEDS + DETECTOR_VALIDATION_OFFSET + detector_robots - 1 in DETECTOR_SEED_RANGE
    assert DETECTOR_VALIDATION_OFFSET >= detector_robots  # validation frames are not training frames


def test_the_evaluations_start_inside_the_evaluation_range():
    grid = load_recipe("evaluate").SCHEMA["seed"]
    assert grid.low == EVALUATION_SEEDS.start and grid.high in EVALUATION_SEEDS
    assert GAIT_ANALYSIS_SEED in EVALUATION_SEEDS
    offsets = load_recipe("evaluate_behaviours").SCHEMA["seed_offset"]
    assert EVALUATION_SEEDS.start + offsets.low in EVALUATION_SEEDS
    assert EVALUATION_SEEDS.start + offsets.high in EVALUATION_SEEDS


def test_the_arena_module_re_exports_the_same_policy():
    assert arena.TRAINING_SEEDS is TRAINING_SEEDS and arena.EVALUATION_SEEDS is EVALUATION_SEEDS
    assert arena.check_training_seeds is check_training_seeds


def test_training_seeds_never_reach_the_evaluation_range():
    check_training_seeds(0, 64)
    with pytest.raises(ValueError, match="kept for evaluation"):
        check_training_seeds(EVALUATION_SEEDS.start - 10, 64)
    with pytest.raises(ValueError, match="kept for evaluation"):
        check_training_seeds(EVALUATION_SEEDS.start + 5, 1)


@pytest.mark.parametrize(("seed", "num_envs", "match"), [
    (True, 1, "training seed must be an integer"), (1.0, 1, "training seed must be an integer"),
    ("3", 1, "training seed must be an integer"), (0, True, "number of training robots"),
    (0, 2.0, "number of training robots"), (0, 0, "number of training robots"), (0, -3, "number of training robots"),
])
def test_training_seed_checks_refuse_bools_floats_and_empty_counts(seed, num_envs, match):
    # a bool seed is seed 1 to numpy, a float one its truncation, a count <= 0 no robots: none of them a seed range
    with pytest.raises(ValueError, match=match):
        check_training_seeds(seed, num_envs)
    check_training_seeds(np.int64(5), np.int32(2))  # numpy integers are integers
