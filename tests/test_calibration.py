"""Closed-loop command calibration (meped_rl.training.calibration): the map's interpolation, the damped
correction, the motion-encoder fit, the measurement in MuJoCo, the checkpoint and the recipe's errors."""

import dataclasses
import math

import pytest
import torch
from recipe_helpers import forge_action_bounds, load_recipe

from meped_rl.assets import actuator_ranges
from meped_rl.envs import make_env
from meped_rl.envs.config import DomainRandomization
from meped_rl.modules import DNNCPG
from meped_rl.training.calibration import (
    CalibrationConfig,
    _encoder_outputs,
    calibrate,
    corrected_commands,
    fit_motion_encoder,
    fit_sources,
    interpolate_command_map,
    measure_command_map,
    peak_speeds,
    save_calibrated,
)
from meped_rl.training.pretrain import load_pretrained_core

RANGES = torch.as_tensor(actuator_ranges(), dtype=torch.float32)
LOW, HIGH = torch.tensor([0.0, -0.5], dtype=torch.float64), torch.tensor([0.24, 0.5], dtype=torch.float64)


def _core(seed=0):
    torch.manual_seed(seed)
    return DNNCPG(num_oscillators=4, motion_hidden=[16], mlp_hidden=[16], robot_hidden=[16],
                  action_low=RANGES[:, 0].tolist(), action_high=RANGES[:, 1].tolist())


def _linear_plant(matrix, offset):
    """achieved = M c + b: a linear 'robot' with cross-coupling, for the algorithm's own tests."""
    return lambda c: c @ matrix.T + offset


def test_the_spline_reproduces_a_linear_map_between_the_grid_points():
    plant = _linear_plant(torch.tensor([[0.8, 0.01], [0.05, 0.6]], dtype=torch.float64),
                          torch.tensor([0.003, -0.02], dtype=torch.float64))
    grid = CalibrationConfig().grid().double()
    queries = LOW + (HIGH - LOW) * torch.rand(50, 2, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    predicted = interpolate_command_map(grid, plant(grid), queries, LOW, HIGH, smoothing=0.0)
    torch.testing.assert_close(predicted, plant(queries), atol=1e-9, rtol=0)  # the spline's linear part is exact


def test_the_damped_correction_moves_each_command_by_a_fraction_of_its_error_and_stays_in_the_box():
    c = torch.tensor([[0.1, 0.2], [0.2, 0.45], [0.0, 0.0]], dtype=torch.float64)
    achieved = torch.tensor([[0.12, 0.15], [0.1, 0.3], [0.0, 0.0]], dtype=torch.float64)
    out = corrected_commands(c, achieved, 0.5, LOW, HIGH)
    torch.testing.assert_close(out[0], torch.tensor([0.09, 0.225], dtype=torch.float64))
    torch.testing.assert_close(out[1], torch.tensor([0.24, 0.5], dtype=torch.float64))  # 0.25, 0.525 clipped
    torch.testing.assert_close(out[2], torch.zeros(2, dtype=torch.float64))  # standing still stays put


def test_the_motion_encoder_fit_moves_only_the_motion_encoder():
    core = _core()
    inputs = LOW.float() + (HIGH - LOW).float() * torch.rand(256, 2, generator=torch.Generator().manual_seed(2))
    sources = inputs * torch.tensor([1.3, 0.7])  # ask for the gaits of other commands
    new, loss = fit_motion_encoder(core, inputs, sources, iterations=300, lr=3e-3)
    with torch.no_grad():
        want = torch.cat(core.motion_encoder(sources)[:2], -1)
        got = torch.cat(new.motion_encoder(inputs)[:2], -1)
    assert loss < 1e-3 and float((got - want).abs().max()) < 0.05 * float(want.abs().max())
    for name, p in core.state_dict().items():
        if not name.startswith("motion_encoder."):
            assert torch.equal(p, new.state_dict()[name]), name  # oscillators, MLP, robot encoder untouched
    assert not torch.equal(core.motion_encoder.head.weight, new.motion_encoder.head.weight)


def test_iterated_rounds_shrink_the_error_of_a_linear_plant_geometrically():
    """A network commanded c walks A(G(c)), G the command its motion encoder has learnt to serve c with; each
    round G <- G(c + lambda (c - A(G(c)))). For A = 0.8 I the error shrinks by (1 - 0.8 lambda) a round."""
    gain, scale = 0.5, 0.8
    # the box alone: the envelope's flat region above its cap is another test's
    config = CalibrationConfig(rounds=3, gain=gain, samples=400, iterations=800, episodes=1, envelope=False)
    grid = config.grid()
    plant = _linear_plant(scale * torch.eye(2, dtype=torch.float64), torch.zeros(2, dtype=torch.float64))

    def measure(core, commands, _config):
        with torch.no_grad():  # the command the motion encoder's (omega0, mu) come from, read back through
            served = _served(core, commands)  # the original encoder: G(c)
        walked = plant(served.double())
        return {"forward_speed": walked[:, 0], "yaw_rate": walked[:, 1], "fell": torch.zeros(len(commands), dtype=bool)}

    original = _core()

    def _served(core, commands):
        # G(c): the command whose original encoding is nearest to core's encoding of c (a dense search)
        dense = torch.cartesian_prod(torch.linspace(0, 0.24, 97), torch.linspace(-0.5, 0.5, 81))
        ref = _encoder_outputs(original, dense)
        enc = _encoder_outputs(core, commands.float())
        return dense[torch.cdist(enc, ref).argmin(-1)]

    _, history = calibrate(original, config, measure)
    inner = (grid[:, 0] >= 0.03) & (grid[:, 0] <= 0.14) & (grid[:, 1].abs() <= 0.25)  # not clipped at the box
    errors = [float((torch.tensor(h["achieved"], dtype=torch.float64)[inner, 0] / grid[inner, 0] - 1).abs().mean())
              for h in history]
    assert errors[0] == pytest.approx(1 - scale, abs=0.01)
    for r in range(1, 4):  # within the dense search's resolution
        assert errors[r] == pytest.approx((1 - scale) * (1 - scale * gain) ** r, abs=0.025), errors


def test_with_the_envelope_the_grid_ends_at_its_cap_and_faster_commands_get_the_caps_gait():
    """The supported envelope (0.240 m/s straight, 0.188 m/s at |yaw rate| >= 0.15 rad/s): every grid column ends
    at its cap, and the encoder fit serves a command above the envelope what it serves its nearest supported
    command (the cap at its yaw rate)."""
    config = CalibrationConfig(speeds=(0.0, 0.06, 0.14, 0.18, 0.24), yaw_rates=(-0.5, 0.0, 0.5))
    grid = config.grid()
    for w, cap in ((-0.5, 0.188), (0.0, 0.24), (0.5, 0.188)):
        column = sorted(float(v) for v, rate in grid.tolist() if rate == w)
        assert column[-1] == pytest.approx(cap, abs=1e-6) and column[-2] < cap - 0.02  # 0.18 left out at 0.188
    assert CalibrationConfig(envelope=False).grid().shape == (40, 2)  # 8 speeds x 5 yaw rates
    with pytest.raises(ValueError, match="calibration.speeds / yaw_rates.*yaw_rate_range"):
        CalibrationConfig(yaw_rates=(-0.8, 0.0, 0.8))  # the envelope is measured up to 0.5 rad/s

    # the fit's sources: commands above the envelope get exactly those of their nearest supported command
    plant = _linear_plant(torch.tensor([[0.8, 0.01], [0.05, 0.6]], dtype=torch.float64),
                          torch.tensor([0.003, -0.02], dtype=torch.float64))
    achieved = plant(grid.double())
    measured = {"forward_speed": achieved[:, 0], "yaw_rate": achieved[:, 1], "fell": torch.zeros(len(grid), dtype=bool)}
    asked = torch.tensor([[0.24, 0.4], [0.22, -0.3], [0.1, 0.2], [0.2, 0.0]], dtype=torch.float64)
    nearest = torch.tensor([[0.188, 0.4], [0.188, -0.3], [0.1, 0.2], [0.2, 0.0]], dtype=torch.float64)
    sources = fit_sources(config, grid, measured, asked)
    torch.testing.assert_close(sources, fit_sources(config, grid, measured, nearest), atol=1e-12, rtol=0)
    # and those are the damped corrections of the (linear, so exactly interpolated) plant, inside the box and, the
    # plant rising in every column, not past the column's top at the source's yaw rate (linear between the
    # columns at 0, +-0.5 rad/s: 0.24 and 0.188 m/s)
    low, high = config.box()
    want = (nearest + config.gain * (nearest - plant(nearest))).clamp(low.double(), high.double())
    tops = 0.24 - want[:, 1].abs() / 0.5 * (0.24 - 0.188)
    want[:, 0] = torch.minimum(want[:, 0], tops)
    torch.testing.assert_close(sources, want, atol=1e-6, rtol=0)
    free = fit_sources(dataclasses.replace(config, past_peak=True), grid, measured, asked)
    assert float(free[0, 0]) > 0.2 > 0.188 + 1e-6 >= float(sources[0, 0])  # past_peak: it may leave the column


def test_no_correction_asks_past_the_commanded_speed_the_map_walks_fastest_at():
    """A map that rises to 0.22 m/s at the command 0.18 m/s and falls beyond (the pre-trained network's shape
    above 0.2 m/s): the plain correction of the slow top command pushes it on to the box's edge; capped, the
    fastest commands are served the 0.18 m/s command's gait, the fastest the map has."""
    config = CalibrationConfig(speeds=(0.0, 0.06, 0.12, 0.18, 0.24), yaw_rates=(-0.5, 0.0, 0.5), envelope=False)
    grid = config.grid().double()

    def walked(c):  # a tent in the speed: up to the command 0.18 m/s at 1.22 times it, then down to 0.15 m/s
        v = torch.where(c[:, 0] <= 0.18, 1.22 * c[:, 0], 0.2196 - (c[:, 0] - 0.18) * (0.0696 / 0.06))
        return torch.stack([v, c[:, 1]], -1)

    achieved = walked(grid)
    measured = {"forward_speed": achieved[:, 0], "yaw_rate": achieved[:, 1], "fell": torch.zeros(len(grid), dtype=bool)}
    asked = torch.tensor([[0.24, 0.0], [0.22, 0.3], [0.1, -0.2]], dtype=torch.float64)
    torch.testing.assert_close(peak_speeds(grid, achieved, asked[:, 1]), torch.full((3,), 0.18, dtype=torch.float64),
                               atol=1e-7, rtol=0)
    capped = fit_sources(config, grid, measured, asked)
    free = fit_sources(dataclasses.replace(config, past_peak=True), grid, measured, asked)
    assert float(free[0, 0]) == pytest.approx(0.24, abs=1e-7)  # 0.24 + 0.7 (0.24 - 0.15), clipped at the box
    assert capped[:2, 0].tolist() == pytest.approx([0.18, 0.18], abs=1e-7)
    torch.testing.assert_close(capped[2], free[2])  # below the peak the correction is the plain one
    torch.testing.assert_close(capped[:, 1], free[:, 1])  # and the yaw rate is never capped


@pytest.mark.smoke
def test_measurement_reads_the_robots_own_motion_in_mujoco():
    config = CalibrationConfig(episodes=2, seconds=1.5, settle=0.5, seed=3)
    core = _core()
    commands = torch.tensor([[0.0, 0.0], [0.1, 0.3]])
    first = measure_command_map(core, commands, config)
    again = measure_command_map(core, commands, config)
    for key in ("forward_speed", "yaw_rate", "fell"):
        assert first[key].shape == (2,)
        torch.testing.assert_close(first[key], again[key])  # same seeds, same numbers
    assert all(math.isfinite(float(x)) for x in torch.cat([first["forward_speed"], first["yaw_rate"]]))
    with pytest.raises(ValueError, match="commands"):
        measure_command_map(core, torch.tensor([0.1, 0.0]), config)


def test_the_measurement_under_randomisation_measures_the_randomised_robots():
    # a payload of the robot's whole mass and half the friction: the same gait on the same seeds moves differently
    heavy = DomainRandomization(payload=(1.0, 1.0), friction=(0.5, 0.5))
    nominal = CalibrationConfig(episodes=2, seconds=1.5, settle=0.5, seed=3)
    randomised = dataclasses.replace(nominal, randomization=heavy)
    core = _core()
    commands = torch.tensor([[0.1, 0.0], [0.1, 0.3]])
    plain, loaded = measure_command_map(core, commands, nominal), measure_command_map(core, commands, randomised)
    assert not torch.allclose(plain["forward_speed"], loaded["forward_speed"])
    again = measure_command_map(core, commands, randomised)
    torch.testing.assert_close(loaded["forward_speed"], again["forward_speed"])  # drawn from the robots' seeds
    with pytest.raises(ValueError, match="calibration.randomization"):
        CalibrationConfig(randomization={"payload": (0.0, 0.5)})


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="calibration.gain"):
        CalibrationConfig(gain=0.0)
    with pytest.raises(ValueError, match="calibration.speeds"):
        CalibrationConfig(speeds=(0.1, 0.1))
    with pytest.raises(ValueError, match="calibration.yaw_rates"):
        CalibrationConfig(yaw_rates=(-2.0, 0.0))
    with pytest.raises(ValueError, match="calibration.settle"):
        CalibrationConfig(seconds=2.0, settle=2.5)
    with pytest.raises(ValueError, match="calibration.rounds"):
        CalibrationConfig(rounds=0)
    with pytest.raises(ValueError, match="calibration.joint_feedback"):
        CalibrationConfig(joint_feedback="imu")


def test_the_measurement_observes_the_joints_as_the_config_says(monkeypatch):
    # the measuring env gets the config's joint feedback (the env's targets observation: tests/test_envs.py)
    import meped_rl.training.calibration as calibration

    built = []

    def spy(*args, **kwargs):
        env = make_env(*args, **kwargs)
        built.append(env)
        return env

    monkeypatch.setattr(calibration, "make_env", spy)
    targets = CalibrationConfig(episodes=1, seconds=1.2, settle=0.2, seed=3, joint_feedback="targets")
    measure_command_map(_core(), torch.tensor([[0.1, 0.0]]), targets)
    assert [env.config.joint_feedback for env in built] == ["targets"]


def test_the_measurement_stays_on_training_seeds_and_locomotion_tasks():
    # the evaluation's layouts and terrain stay unseen: every measuring robot is seeded from TRAINING_SEEDS
    from meped_rl.envs.seeds import EVALUATION_SEEDS, TRAINING_SEEDS

    for seed in (EVALUATION_SEEDS.start, TRAINING_SEEDS.stop - 5, True, -1):
        with pytest.raises(ValueError, match=rf"calibration.seed {seed!r} \(\d+ measuring robots"):
            CalibrationConfig(seed=seed)
    with pytest.raises(ValueError, match="calibration.task must be a locomotion task .* got 'obstacles'"):
        CalibrationConfig(task="obstacles")
    config = CalibrationConfig(seed=TRAINING_SEEDS.stop - 200)  # the grid's robots fit, 150 x 2 do not
    with pytest.raises(ValueError, match=r"calibration.seed .* \(300 measuring robots.* kept for evaluation"):
        measure_command_map(_core(), torch.zeros(150, 2), config)


def test_the_calibrated_checkpoint_loads_like_a_pretraining_one(tmp_path):
    from meped_rl.training.pretrain import RunResult, save_checkpoint

    core = _core()
    source = save_checkpoint(tmp_path / "pre.pt", RunResult("exp9", core, {"final": {}}, {}, {}))
    calibrated = _core(seed=5)
    history = [{"round": 0, "speed_error_mean": 0.2, "achieved": [[0.0, 0.0]]}]
    path = save_calibrated(source, calibrated, history, CalibrationConfig(), tmp_path / "cal" / "checkpoint.pt")
    loaded = load_pretrained_core(path)
    for name, p in calibrated.state_dict().items():
        assert torch.equal(loaded.state_dict()[name], p)
    payload = torch.load(path, weights_only=True)
    assert payload["experiment"] == "exp9+calibration"
    assert payload["metrics"]["calibration"]["rounds"][0]["speed_error_mean"] == 0.2


def test_saving_a_calibration_refuses_unsafe_sources_cores_and_targets(tmp_path, capsys):
    """A source with action bounds x100 or shifted 5 rad (refused by the recipe's load too), a core of another
    architecture or with a NaN weight, a symlinked or directory target: a ValueError naming the file, and nothing
    written (nor through the link)."""
    from meped_rl.training.pretrain import RunResult, save_checkpoint

    core = _core()
    source = save_checkpoint(tmp_path / "pre.pt", RunResult("exp9", core, {"final": {}}, {}, {}))
    history, config = [{"round": 0, "achieved": [[0.0, 0.0]]}], CalibrationConfig()
    out = tmp_path / "cal.pt"
    for scale, shift in ((100.0, 0.0), (1.0, 5.0)):
        forged = forge_action_bounds(source, tmp_path / "forged.pt", scale, shift)
        with pytest.raises(ValueError, match="forged.pt'.*action bounds of joint FR_hip .* outside"):
            save_calibrated(forged, core, history, config, out)
        assert load_recipe("calibrate").main([f"checkpoint={forged}", "--out", str(tmp_path)]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"calibrate: checkpoint: {str(forged)!r}") and "action bounds of joint FR_hip" in err
    other = DNNCPG(num_oscillators=4, motion_hidden=[8], mlp_hidden=[16], robot_hidden=[16],
                   action_low=RANGES[:, 0].tolist(), action_high=RANGES[:, 1].tolist())
    with pytest.raises(ValueError, match=r"config differs from that of '.*pre.pt' in \['motion_hidden'\]"):
        save_calibrated(source, other, history, config, out)
    diverged = _core()
    with torch.no_grad():
        next(diverged.mlp.parameters()).fill_(float("nan"))
    with pytest.raises(ValueError, match=r"calibrated core's 'mlp\..*' holds NaN or inf: refusing to save it as"):
        save_calibrated(source, diverged, history, config, out)
    assert not out.exists()
    victim = tmp_path / "victim.pt"
    victim.write_bytes(b"someone else's")
    out.symlink_to(victim)
    with pytest.raises(ValueError, match="cal.pt' is a symlink .*: refusing to write a checkpoint file through it"):
        save_calibrated(source, core, history, config, out)
    assert victim.read_bytes() == b"someone else's" and out.is_symlink()
    (tmp_path / "dir.pt").mkdir()
    with pytest.raises(ValueError, match="dir.pt' is a directory, not a checkpoint file"):
        save_calibrated(source, core, history, config, tmp_path / "dir.pt")


def test_recipe_refuses_bad_values_naming_the_key(capsys):
    calibrate_recipe = load_recipe("calibrate")
    assert calibrate_recipe.main(["calibration.gain=2.0"]) == 2
    assert "calibration.gain" in capsys.readouterr().err
    assert calibrate_recipe.main(["checkpoint=missing.pt", "calibration.rounds=1"]) == 2
    assert "missing.pt" in capsys.readouterr().err
