"""The scripted command-following gait controller (meped_rl.gaits.controller) in MuJoCo."""

import numpy as np
import pytest
import torch

from meped_rl.envs import make_env
from meped_rl.envs.command import heading_yaw
from meped_rl.gaits.controller import SERVO_SPEED, GaitController
from meped_rl.gaits.dataset import gait_schedule
from meped_rl.gaits.drive import TROT_OFFSETS, drive_function, steering_hip_scale
from meped_rl.gaits.library import SCHEDULES

COMMANDS = torch.tensor([[0.05, 0.0], [0.15, 0.0], [0.0, 0.4], [0.08, -0.3], [0.0, 0.0], [0.22, 0.0]])
#: forward speed within 0.015 m/s and yaw rate within 0.05 rad/s of the command, measured over 5 s
SPEED_TOL, YAW_TOL = 0.015, 0.05


def test_follows_commands_in_mujoco():
    n, steps, settle = len(COMMANDS), 350, 100
    env = make_env("walk", num_envs=n, seed=3, time_limit=10.0)
    controller = GaitController(n)
    td = env.reset()
    pos, yaw = [], []
    for _ in range(steps):
        td["command"] = COMMANDS
        td = env.step(controller(td))["next"]
        assert not td["done"].any()
        pos.append(td["base_pos"].numpy().astype(np.float64))
        yaw.append(heading_yaw(td["base_quat"].numpy().astype(np.float64)))
    pos, yaw = np.array(pos)[settle:], np.unwrap(np.array(yaw), axis=0)[settle:]
    duration = (len(pos) - 1) * 0.02
    step = np.diff(pos[..., :2], axis=0)
    forward = (step[..., 0] * np.cos(yaw[:-1]) + step[..., 1] * np.sin(yaw[:-1])).sum(0) / duration
    yaw_rate = (yaw[-1] - yaw[0]) / duration
    np.testing.assert_allclose(forward, COMMANDS[:, 0].numpy(), atol=SPEED_TOL)
    np.testing.assert_allclose(yaw_rate, COMMANDS[:, 1].numpy(), atol=YAW_TOL)


def test_command_changes_stay_within_servo_speed_and_settle_on_the_library_gait():
    controller = GaitController(1)
    limit = SERVO_SPEED * controller.dt
    previous = torch.zeros(1, 8, dtype=torch.float64)
    for command in ([0.2, 0.0], [0.0, -0.6], [0.0, 0.0], [0.1, 0.3]):
        for _ in range(100):
            targets = controller.targets(torch.tensor([command]))
            assert float((targets - previous).abs().max()) <= limit + 1e-12
            previous = targets
    # held for 2 s the gait is the drive function of the chosen trot at the accumulated phase
    position, steer, _ = controller.inverse(torch.tensor([[0.1, 0.3]]))
    p = gait_schedule(position, **SCHEDULES["trot"])
    t = controller.phase[:, None] * (p.t_stance + p.t_swing).double()
    expected = drive_function(t, p.t_stance.double(), p.t_swing.double(), p.theta_hip.double(),
                              p.theta_knee.double(), TROT_OFFSETS, steering_hip_scale(steer))[:, 0]
    torch.testing.assert_close(targets, expected, atol=1e-9, rtol=0)


def test_resets_the_robots_marked_is_init_only():
    controller = GaitController(2)
    for _ in range(20):
        controller.targets(torch.tensor([[0.1, 0.0], [0.1, 0.0]]))
    controller.reset(torch.tensor([True, False]))
    assert float(controller.phase[0]) == 0.0 and float(controller.phase[1]) > 0.0
    assert float(controller.previous[0].abs().max()) == 0.0


def test_bad_command_is_refused():
    controller = GaitController(2)
    with pytest.raises(ValueError, match="command must be finite"):
        controller.targets(torch.zeros(3, 2))
    with pytest.raises(ValueError, match="command must be finite"):
        controller.targets(torch.tensor([[float("nan"), 0.0], [0.0, 0.0]]))
