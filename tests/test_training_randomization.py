"""train_ddpg.yaml: domain randomisation on by default, off with env.randomization.enabled=false."""

from pathlib import Path

import pytest

from meped_rl.assets import total_mass
from meped_rl.training.config import load_config
from meped_rl.training.ddpg import SCHEMA, make_base_env

CONFIG = Path(__file__).resolve().parents[1] / "recipes" / "configs" / "train_ddpg.yaml"


def _robots(overrides):
    cfg = load_config(CONFIG, SCHEMA, ["env.num_envs=4", *overrides])
    return cfg, make_base_env(cfg.env, 0).base_env.robots


def test_training_episodes_are_randomised_by_default():
    cfg, robots = _robots([])
    dr = cfg.env.randomization
    assert dr.enabled and list(dr.payload) == [0.0, 0.5] and list(dr.action_delay) == [1, 2]
    nominal = total_mass("simplified")
    frictions, masses = set(), []
    for robot in robots:
        m = robot.physics.model.ptr
        masses.append(m.body_subtreemass[m.body("base").id] / nominal)
        frictions.add(float(m.geom_friction[0, 0]))
        assert robot.task.action_delay in (1, 2)
    # mass: each body x [0.8, 1.2], then + up to 50 % of the nominal total on the base
    assert all(0.8 <= x <= 1.2 + 0.5 for x in masses) and len(set(masses)) == 4
    assert len(frictions) == 4


def test_randomisation_can_be_switched_off():
    _, robots = _robots(["env.randomization.enabled=false"])
    for robot in robots:
        m = robot.physics.model.ptr
        assert m.body_subtreemass[m.body("base").id] == pytest.approx(total_mass("simplified"))
        assert robot.task.action_delay == 0
