"""The one behaviour env over pluggable sensors (meped_rl.behaviours.env.BehaviourLayerEnv): a sensor of its own
runs through the same constructor, reset, hold and step as the obstacle and search sensors, and the search env
checks the training seeds as the obstacle env does."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torchrl.data import Unbounded
from torchrl.envs.utils import check_env_specs

from meped_rl.behaviours.env import BehaviourEnv, BehaviourLayerEnv, RangeSensor, Sensor
from meped_rl.behaviours.search import CameraSensor, SearchEnv
from meped_rl.envs import make_env
from meped_rl.envs.arena import REWARD_TERMS
from meped_rl.envs.seeds import EVALUATION_SEEDS
from meped_rl.modules.actor import DNNCPGActor, make_dnn_cpg_actor


@pytest.fixture(scope="module")
def core():
    torch.manual_seed(0)
    return make_dnn_cpg_actor(make_env("obstacles", num_envs=1)).core


class GyroSensor(Sensor):
    """The gyro at each robot's last control step, and the number of control steps each robot's behaviour
    step ran."""

    task, goal, reward_terms, latched = "obstacles", "beacon", REWARD_TERMS, ("angular_velocity",)

    def bind(self, inner):
        self.n = inner.batch_size[0]
        self.steps = np.zeros(self.n, dtype=np.float32)
        self.calls: list[str] = []

    def specs(self):
        return {"gyro": Unbounded(shape=(self.n, 3)), "held": Unbounded(shape=(self.n, 1))}

    def reset(self, rows, latched):
        self.calls.append("reset")
        self.steps[rows] = 0.0

    def start_step(self):
        self.calls.append("start")
        self.steps[:] = 0.0

    def hold_step(self, nxt, live, command):
        self.steps += live

    def end_step(self, action, latched):
        assert action.min() >= -1.0 and action.max() <= 1.0
        self.calls.append("end")

    def observation(self, latched):
        return {"gyro": latched["angular_velocity"].clone(), "held": torch.from_numpy(self.steps[:, None].copy())}


def test_a_sensor_of_its_own_runs_through_the_one_env(core):
    sensor = GyroSensor()
    env = BehaviourLayerEnv(sensor, DNNCPGActor(core), num_envs=2, seed=3, hold_steps=5, time_limit=0.5)
    check_env_specs(env, seed=3)
    sensor.calls.clear()
    td = env.reset()
    nxt = env.step(td.set("action", torch.full((2, 2), 3.0)))["next"]  # clamped before the sensor sees it
    assert sensor.calls == ["reset", "start", "end"]
    assert nxt["held"][:, 0].tolist() == [5.0, 5.0]
    assert set(nxt["reward_terms"].keys()) == set(REWARD_TERMS)
    assert {"gyro", "progress", "success", "collision", "reward", "done"} <= set(nxt.keys())
    env.close()


def test_the_obstacle_and_search_envs_are_the_one_env_on_their_sensors(core):
    obstacle = BehaviourEnv("obstacles", DNNCPGActor(core), num_envs=2, seed=5)
    search = SearchEnv(DNNCPGActor(core), None, num_envs=2, seed=5)
    assert isinstance(obstacle.sensor, RangeSensor) and obstacle.collision_onsets
    assert isinstance(search.sensor, CameraSensor) and not search.collision_onsets
    assert search.cameras is search.sensor.cameras and search.memory is search.sensor.memory
    check_env_specs(search, seed=5)
    obstacle.close()
    search.close()


def test_the_search_env_refuses_evaluation_seeds_unless_it_serves_an_evaluation(core):
    with pytest.raises(ValueError, match="kept for evaluation"):
        SearchEnv(DNNCPGActor(core), None, seed=EVALUATION_SEEDS.start)
    with pytest.raises(ValueError, match="training must be true or false"):
        SearchEnv(DNNCPGActor(core), None, training=1)
    env = SearchEnv(DNNCPGActor(core), None, seed=5)
    with pytest.raises(ValueError, match="kept for evaluation"):
        env.set_seed(EVALUATION_SEEDS.start)
    env.close()
    evaluation = SearchEnv(DNNCPGActor(core), None, seed=EVALUATION_SEEDS.start, training=False)
    evaluation.set_seed(EVALUATION_SEEDS.start + 1)
    evaluation.close()
