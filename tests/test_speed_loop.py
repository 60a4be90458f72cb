"""The speed loop (meped_rl.modules.speed_loop, its TensorDict modules in meped_rl.modules.actor) and the fitting of
its estimator (meped_rl.training.speed_estimation): the features against the rollout they come from, the window's
statistics against NumPy, the gain's integral against its closed form, the cap and its anti-windup, the estimator
fit against a known map, the weights file, and the state's restart at an episode's start."""

import math

import numpy as np
import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from meped_rl.envs import make_env
from meped_rl.envs.command import SUPPORTED_ENVELOPE, envelope_speed
from meped_rl.modules import DNNCPG
from meped_rl.modules.actor import SPEED_COMMAND_KEY, SPEED_GAIN_KEY, SPEED_WINDOW_KEY, with_speed_loop
from meped_rl.modules.heading_hold import HeadingHold
from meped_rl.modules.speed_loop import (
    STEP_FEATURES,
    SpeedEstimator,
    SpeedLoop,
    load_speed_estimator,
    window_statistics,
)
from meped_rl.training.evaluation import heading_steps
from meped_rl.training.speed_estimation import (
    SpeedEstimationConfig,
    collect_windows,
    fit_speed_estimator,
    save_speed_estimator,
    window_rows,
)

DT = 0.02


def _core():
    torch.manual_seed(0)
    from meped_rl.assets import actuator_ranges

    ranges = torch.as_tensor(actuator_ranges(), dtype=torch.float32)
    return DNNCPG(num_oscillators=4, motion_hidden=[16], mlp_hidden=[16], robot_hidden=[16],
                  action_low=ranges[:, 0].tolist(), action_high=ranges[:, 1].tolist())


class ConstantEstimator(SpeedEstimator):
    """Estimates ``value`` m/s whatever it reads (the loop's own behaviour, apart from the estimator)."""

    def __init__(self, value, window=5):
        super().__init__(window)
        self.value = value

    def forward(self, window):
        return torch.full(window.shape[:-2], float(self.value))


def test_window_statistics_are_the_rows_mean_and_population_standard_deviation():
    x = torch.randn(3, 7, 5, dtype=torch.float64)
    out = window_statistics(x).numpy()
    np.testing.assert_allclose(out[..., :5], x.numpy().mean(-2), rtol=1e-12)
    np.testing.assert_allclose(out[..., 5:], x.numpy().std(-2), rtol=1e-12)


def test_the_gain_integrates_the_relative_speed_error_at_dt_over_tau():
    loop = SpeedLoop(DT, tau=2.0, gain_range=(0.5, 2.0))
    command = torch.tensor([[0.1, 0.2], [0.1, 0.0]])
    gain = torch.ones(2)
    for _ in range(10):  # the robot reads 20 % slower than asked: the gain grows by dt/tau x 0.2 a step
        out, gain = loop(command, torch.tensor([0.08, 0.08]), gain, torch.tensor([True, False]))
    assert float(gain[0]) == pytest.approx(1 + 10 * DT / 2.0 * 0.2, rel=1e-6)
    assert float(gain[1]) == 1.0  # the window not yet full: no adaptation
    torch.testing.assert_close(out[0], torch.tensor([0.1 * float(gain[0]), 0.2]))  # the yaw rate passes through
    # a slow command's error is divided by v_floor, not by the command itself
    slow, g = loop(torch.tensor([[0.03, 0.0]]), torch.tensor([0.0]), torch.ones(1), torch.tensor([True]))
    assert float(g) == pytest.approx(1 + DT / 2.0 * 0.03 / 0.06, rel=1e-6)
    # standing (below v_min): the gain holds
    _, g = loop(torch.tensor([[0.01, 0.0]]), torch.tensor([0.2]), torch.ones(1), torch.tensor([True]))
    assert float(g) == 1.0
    # clipped to the gain range
    _, g = loop(torch.tensor([[0.1, 0.0]]), torch.tensor([10.0]), torch.ones(1), torch.tensor([True]))
    assert float(g) == 0.5


def test_the_cap_is_the_envelope_and_the_gain_does_not_wind_up_against_it():
    loop = SpeedLoop(DT, envelope=SUPPORTED_ENVELOPE)
    rates = torch.linspace(-0.5, 0.5, 41)
    np.testing.assert_allclose(loop.cap(rates).numpy(), envelope_speed(rates.numpy()), atol=1e-6)
    gain = torch.ones(1)
    for _ in range(200):  # asked the cap itself and walking slower: the command stays at the cap, the gain at 1
        out, gain = loop(torch.tensor([[0.24, 0.0]]), torch.tensor([0.2]), gain, torch.tensor([True]))
    assert float(out[0, 0]) == pytest.approx(0.24)
    assert float(gain) == 1.0
    # above the cap the asked speed is passed on as it is
    out, _ = loop(torch.tensor([[0.3, 0.0]]), torch.tensor([0.2]), torch.ones(1), torch.tensor([True]))
    assert float(out[0, 0]) == pytest.approx(0.3)


def test_bad_settings_are_refused_naming_them():
    with pytest.raises(ValueError, match="tau"):
        SpeedLoop(DT, tau=0.0)
    with pytest.raises(ValueError, match="gain_range"):
        SpeedLoop(DT, gain_range=(1.1, 1.2))
    with pytest.raises(ValueError, match="envelope"):
        SpeedLoop(DT, envelope=((0.1, 0.2), (0.0, 0.3)))
    with pytest.raises(ValueError, match="window"):
        SpeedEstimator(window=1)
    with pytest.raises(ValueError, match="shape"):
        SpeedEstimator(window=4)(torch.zeros(2, 5, STEP_FEATURES))
    with pytest.raises(ValueError, match="speed_estimation.tasks"):
        SpeedEstimationConfig(tasks=("obstacles",))
    with pytest.raises(ValueError, match="seed"):
        SpeedEstimationConfig(seed=10**9)  # an evaluation seed


def _rollout(policy, steps=40, robots=3, seed=7, command=(0.1, 0.0), time_limit=10.0):
    env = make_env("walk", "simplified", seed=seed, num_envs=robots, time_limit=time_limit, command={"fixed": command})
    env.append_transform(policy.make_tensordict_primer())
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(steps, policy, break_when_any_done=False)
    env.close()
    return td


@pytest.mark.smoke
def test_the_window_holds_what_the_robot_sensed_and_sent_and_the_fit_reads_the_same_rows():
    policy = with_speed_loop(_core(), ConstantEstimator(0.1), SpeedLoop(DT), HeadingHold(DT))
    td = _rollout(policy)
    window = td["next", *SPEED_WINDOW_KEY]  # after step s: rows of steps s - 4 .. s
    # the rows a plain rollout gives (window_rows), with the command the DNN-CPG received (the hold's output)
    plain = td.clone()
    plain["command"] = td["heading_hold", "command"]
    rows = window_rows(plain)
    for s in (5, 17, 39):
        torch.testing.assert_close(window[:, s], rows[:, s - 4:s + 1])
    # the row of step s: the IMU observed at s, the targets of s - 1 and their change, the command of s - 1
    s = 20
    row = window[0, s, -1]
    torch.testing.assert_close(row[:4], td["orientation"][0, s])
    torch.testing.assert_close(row[10:18], td["action"][0, s - 1])
    torch.testing.assert_close(row[18:26], td["action"][0, s - 1] - td["action"][0, s - 2])
    torch.testing.assert_close(row[26:], td["heading_hold", "command"][0, s - 1])
    # the window is empty at the start and fills one row a step from the second step
    assert float(td[SPEED_GAIN_KEY][0, 0, 1]) == 0.0
    assert td["next", *SPEED_GAIN_KEY][0, :8, 1].tolist() == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 5.0, 5.0]


@pytest.mark.smoke
def test_an_estimate_above_the_command_slows_the_command_and_a_new_episode_restarts_the_loop():
    policy = with_speed_loop(_core(), ConstantEstimator(0.15), SpeedLoop(DT, tau=1.0), HeadingHold(DT))
    td = _rollout(policy, steps=60, time_limit=0.6)  # episodes of 30 steps: a reset at step 30
    gain = td["next", *SPEED_GAIN_KEY][0, :, 0]
    assert float(gain[4]) == 1.0  # the window fills at step 5 (rows from step 1)
    # from then on the relative error (0.1 - 0.15) / 0.1 = -0.5 lowers it by dt / tau x 0.5 a step
    assert float(gain[10]) == pytest.approx(1 - 6 * DT * 0.5, rel=1e-5)
    assert float(td[SPEED_COMMAND_KEY][0, 10, 0]) == pytest.approx(0.1 * float(gain[10]), rel=1e-5)  # updated gain
    assert bool(td["is_init"][0, 30])
    assert float(gain[30]) == 1.0 and float(td["next", *SPEED_GAIN_KEY][0, 30, 1]) == 0.0


def test_the_estimator_fit_recovers_a_known_speed_map_and_its_file_round_trips(tmp_path):
    # a synthetic "robot" whose speed is a smooth function of two window statistics
    generator = torch.Generator().manual_seed(0)
    stats = torch.randn(8000, 2 * STEP_FEATURES, generator=generator)
    speed = 0.1 + 0.03 * torch.tanh(stats[:, 3]) - 0.02 * stats[:, 40].clamp(-1, 1)
    config = SpeedEstimationConfig(robots=40, iterations=3000, seed=11)  # the default MLP
    data = {"statistics": stats, "speed": speed, "robot": torch.arange(8000) % 80}
    estimator, report = fit_speed_estimator(data, config)
    assert report["heldout_rmse"] < 0.003  # against a 0.023 m/s spread of the speeds
    assert report["heldout_bias_within_5pct"] == 1.0
    path = save_speed_estimator(tmp_path / "estimator.pt", estimator, report, config)
    again = load_speed_estimator(path)
    window = torch.randn(3, estimator.window, STEP_FEATURES)
    torch.testing.assert_close(again(window), estimator(window))
    path.write_bytes(path.read_bytes()[:200])
    with pytest.raises(ValueError, match="estimator.pt"):
        load_speed_estimator(path)


def test_a_statistic_constant_in_the_data_never_moves_the_estimate():
    generator = torch.Generator().manual_seed(1)
    stats = torch.randn(2000, 2 * STEP_FEATURES, generator=generator)
    stats[:, -1] = 0.0  # the fixed commands' standard deviation
    speed = 0.1 + 0.01 * stats[:, 0]
    config = SpeedEstimationConfig(robots=20, iterations=200, seed=3)
    estimator, _ = fit_speed_estimator({"statistics": stats, "speed": speed, "robot": torch.arange(2000) % 40},
                                       config)
    window = torch.zeros(1, estimator.window, STEP_FEATURES)
    moved = window.clone()
    moved[..., -1] = 0.01 * (-1.0) ** torch.arange(estimator.window)  # the command moves, its mean stays 0
    with torch.no_grad():
        assert math.isclose(float(estimator(window)), float(estimator(moved)), abs_tol=1e-6)


@pytest.mark.smoke
def test_collected_targets_are_the_bases_own_speed_along_its_heading():
    config = SpeedEstimationConfig(tasks=("walk",), robots=4, seconds=1.4, window=10, stride=7, nominal_share=0.5,
                                   seed=5)
    core = _core()
    data = collect_windows(core, config)
    ends = range(10, 70, 7)
    assert data["statistics"].shape == (4 * len(ends), 2 * STEP_FEATURES)
    assert sorted(data["robot"].unique().tolist()) == [0, 1, 2, 3]
    # robot 0 is nominal, seeded 5, with the first command the config's seed draws; its first window holds the rows
    # of steps 1..10 and its target is the base's displacement along its heading from step 1 to step 10
    generator = np.random.default_rng(5)
    commands = np.stack([generator.uniform(*config.speed_range, 4), generator.uniform(*config.yaw_rate_range, 4)], -1)
    from meped_rl.envs.command import FORWARD_LIMITS, YAW_RATE_LIMITS
    from meped_rl.modules.actor import make_dnn_cpg_actor
    from meped_rl.training.evaluation import set_fixed_commands

    env = make_env("walk", "simplified", seed=5, num_envs=2, time_limit=2.4,
                   command={"forward_range": FORWARD_LIMITS, "yaw_rate_range": YAW_RATE_LIMITS,
                            "fixed": tuple(map(float, commands[0]))})
    set_fixed_commands(env, commands[:2].tolist())
    actor = make_dnn_cpg_actor(env, core=core)
    env.append_transform(actor.make_tensordict_primer())
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(70, actor, break_when_any_done=False)
    env.close()
    along = heading_steps(td)[0]
    assert float(data["speed"][0]) == pytest.approx(float(along[0, 1:10].sum() / (9 * DT)), rel=1e-5)
    torch.testing.assert_close(data["statistics"][0], window_statistics(window_rows(td)[0, 1:11]))


def test_the_recipe_writes_an_estimator_the_evaluation_loads_and_refuses_bad_values(tmp_path, capsys):
    from recipe_helpers import load_recipe

    from meped_rl.training.pretrain import RunResult, save_checkpoint

    recipe = load_recipe("train_speed_estimator")
    source = save_checkpoint(tmp_path / "pre.pt", RunResult("exp9", _core(), {"final": {}}, {}, {}))
    tiny = [f"checkpoint={source}", "run=tiny", "estimation.tasks=[walk]", "estimation.robots=4",
            "estimation.seconds=1.0", "estimation.window=10", "estimation.iterations=5"]
    assert recipe.main(["--out", str(tmp_path), *tiny]) == 0
    estimator = load_speed_estimator(tmp_path / "tiny" / "speed_estimator" / "estimator.pt")
    assert estimator.window == 10
    assert recipe.main(["--out", str(tmp_path), *tiny, "estimation.window=1"]) == 2
    assert "estimation.window" in capsys.readouterr().err
    assert recipe.main(["--out", str(tmp_path), *tiny, "checkpoint=missing.pt"]) == 2
    assert "missing.pt" in capsys.readouterr().err
