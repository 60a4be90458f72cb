"""Recipe config loader: YAML + key.sub=value overrides + typed, ranged validation naming the key."""

from pathlib import Path

import pytest

from meped_rl.training.config import ConfigError, Field, load_config
from meped_rl.training.pretrain_run import SCHEMA, check_consistency

RECIPE_CONFIG = Path(__file__).resolve().parents[1] / "recipes" / "configs" / "pretrain.yaml"

SMALL = {
    "name": Field(str),
    "lr": Field(float, gt=0.0, high=1.0),
    "optim": {"steps": Field(int, low=1), "betas": Field(list, item=float, length=2, low=0.0, high=1.0)},
    "mode": Field(str, choices=("a", "b")),
    "flag": Field(bool),
    "maybe": Field(int, nullable=True),
}


@pytest.fixture
def cfg_file(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text(
        "name: run\nlr: 0.01\noptim:\n  steps: 10\n  betas: [0.9, 0.99]\nmode: a\nflag: true\nmaybe: null\n"
    )
    return path


def test_load_and_override(cfg_file):
    cfg = load_config(cfg_file, SMALL, ["lr=1e-4", "optim.steps=20", "optim.betas=[0.5, 0.6]", "flag=false"])
    assert cfg.lr == pytest.approx(1e-4) and isinstance(cfg.lr, float)
    assert cfg.optim.steps == 20 and cfg.optim.betas == [0.5, 0.6] and cfg.flag is False
    assert cfg.maybe is None and cfg.to_dict()["optim"]["steps"] == 20


@pytest.mark.parametrize(
    "override,match",
    [
        ("lr=2.0", r"'lr'.*<= 1.0"),
        ("lr=0", r"'lr'.*> 0.0"),
        ("lr=fast", r"'lr'.*number"),
        ("optim.steps=0", r"'optim.steps'.*>= 1"),
        ("optim.steps=2.5", r"'optim.steps'.*integer"),
        ("optim.betas=[0.5]", r"'optim.betas'.*2 items"),
        ("optim.betas=[0.5, 2.0]", r"'optim.betas\[1\]'"),
        ("mode=c", r"'mode'.*one of"),
        ("flag=3", r"'flag'.*true or false"),
        ("optim.lr=0.1", r"unknown config key 'optim.lr'.*valid keys here: \['betas', 'steps'\]"),
        ("nope=1", r"unknown config key 'nope'"),
        ("optim=3", r"'optim' is a section"),
        ("lr", r"key.sub=value"),
        ("name=", r"'name'.*required"),
    ],
)
def test_bad_values_name_the_key(cfg_file, override, match):
    with pytest.raises(ConfigError, match=match):
        load_config(cfg_file, SMALL, [override])


def test_file_errors(tmp_path, cfg_file):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.yaml", SMALL)
    bad = tmp_path / "bad.yaml"
    bad.write_text("a: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(bad, SMALL)
    partial = tmp_path / "partial.yaml"
    partial.write_text(cfg_file.read_text().replace("mode: a\n", ""))
    with pytest.raises(ConfigError, match="'mode' is missing"):
        load_config(partial, SMALL)
    extra = tmp_path / "extra.yaml"
    extra.write_text(cfg_file.read_text() + "surprise: 1\n")
    with pytest.raises(ConfigError, match="unknown config key"):
        load_config(extra, SMALL)


def test_recipe_config_is_valid_and_consistent():
    cfg = load_config(RECIPE_CONFIG, SCHEMA)
    check_consistency(cfg)
    assert cfg.experiment == "exp9" and cfg.full.dt == 0.02 and cfg.simple.dt == 0.001
    with pytest.raises(ConfigError, match="'experiment'"):
        load_config(RECIPE_CONFIG, SCHEMA, ["experiment=exp11"])
    with pytest.raises(ValueError, match="full.window"):
        check_consistency(load_config(RECIPE_CONFIG, SCHEMA, ["full.window=20"]))
    with pytest.raises(ValueError, match="omega_range"):
        check_consistency(load_config(RECIPE_CONFIG, SCHEMA, ["full.model.omega_range=[6.0, 20.0]"]))  # trot: 5.2
    with pytest.raises(ValueError, match="omega_range"):
        check_consistency(load_config(RECIPE_CONFIG, SCHEMA, ["full.source=schedule", "full.window=80",
                                                              "full.model.omega_range=[5.0, 20.0]"]))


def test_mu_targets_must_fit_the_model_mu_range():
    # theta_ref = 0.1 asks mu up to (0.49 / 0.1)^2 = 24, beyond the bounded encoder's 8
    with pytest.raises(ValueError, match=r"full\.model\.mu_range.*full\.theta_ref"):
        check_consistency(load_config(RECIPE_CONFIG, SCHEMA, ["full.theta_ref=0.1"]))
    with pytest.raises(ValueError, match=r"full\.model\.mu_range"):
        check_consistency(load_config(RECIPE_CONFIG, SCHEMA, ["full.model.mu_range=[1.5, 8.0]"]))  # trot from 1.44
    with pytest.raises(ValueError, match=r"full\.model\.mu_range"):
        check_consistency(load_config(RECIPE_CONFIG, SCHEMA, ["full.source=schedule", "full.window=80",
                                                              "full.model.mu_range=[0.5, 8.0]"]))  # from 0.36


def test_schedule_peak_joint_speeds_match_the_drive_function_and_the_servo_limit():
    import torch

    from meped_rl.gaits import drive_function
    from meped_rl.training.pretrain_run import peak_joint_speeds

    cfg = load_config(RECIPE_CONFIG, SCHEMA)
    sched = cfg.full.schedule
    hip, knee = peak_joint_speeds(sched)
    # independent truth: finite differences of the ideal gait at the schedule's fast end
    period, beta = sched.period[1], sched.duty_factor[1]
    t = torch.arange(0.0, 2 * period, 1e-5, dtype=torch.float64)
    q = drive_function(t, beta * period, (1 - beta) * period, sched.theta_hip[1], sched.theta_knee[1])
    rate = (q[1:] - q[:-1]).abs().amax(0) / 1e-5
    assert rate[0::2].max().item() == pytest.approx(hip, rel=1e-3)
    assert rate[1::2].max().item() == pytest.approx(knee, rel=1e-3)
    assert max(hip, knee) <= sched.max_joint_speed
    with pytest.raises(ValueError, match=r"full\.schedule\.max_joint_speed"):
        check_consistency(load_config(RECIPE_CONFIG, SCHEMA, ["full.source=schedule", "full.window=80",
                                                              "full.schedule.theta_hip=[0.15, 0.6]"]))  # 12.6 rad/s


def test_default_library_set_covers_the_env_command_ranges():
    from meped_rl.envs.command import CommandConfig
    from meped_rl.training.pretrain import full_datasets

    train, _ = full_datasets(load_config(RECIPE_CONFIG, SCHEMA).full)
    (v_lo, v_hi), (w_lo, w_hi) = CommandConfig().forward_range, CommandConfig().yaw_rate_range
    v, w = train.command[:, 0], train.command[:, 1]
    assert float(v.min()) <= v_lo + 1e-3 and float(v.max()) >= v_hi - 1e-3  # stand .. the fastest trot
    assert float(w.min()) <= w_lo and float(w.max()) >= w_hi


def test_dataclass_fields_take_their_kinds_from_the_dataclass():
    from meped_rl.envs.config import DomainRandomization, TaskConfig
    from meped_rl.modules.critic import CriticConfig
    from meped_rl.training.config import dataclass_fields

    fields = dataclass_fields(DomainRandomization, {"friction": "friction", "delay": "action_delay"}, delay="steps")
    assert fields == {"friction": Field(list, item=float, length=2, nullable=True),
                      "delay": Field(list, item=int, length=2, help="steps")}
    assert dataclass_fields(CriticConfig, ["state_hidden", "kind"]) == {"state_hidden": Field(list, item=int),
                                                                        "kind": Field(str)}
    with pytest.raises(TypeError, match="TaskConfig.command"):
        dataclass_fields(TaskConfig, ["command"])
    with pytest.raises(TypeError, match="no field"):
        dataclass_fields(TaskConfig, ["speed"])


def test_a_dataclass_section_is_checked_by_the_dataclass_under_the_config_keys(tmp_path):
    """The dataclass's own checks (CommandConfig's ranges) are the only ones, run by load_config and reported under
    the config's keys; build gives the dataclass."""
    from meped_rl.envs.command import FORWARD_LIMITS, CommandConfig
    from meped_rl.training.config import Section, build, builds, dataclass_fields, dataclass_section

    keys = {"speed_range": "forward_range", "segments": "segment_duration"}
    schema = {"env": dataclass_section(CommandConfig, keys, {"steps": Field(int)}), "ramp": Field(float)}
    path = tmp_path / "c.yaml"
    path.write_text("env:\n  speed_range: [0.0, 0.1]\n  segments: [2.0, 4.0]\n  steps: 3\nramp: 0.5\n")
    cfg = load_config(path, schema)
    command = build(CommandConfig, cfg.env, keys, "env.", ramp_duration=cfg.ramp)
    assert command.forward_range == (0.0, 0.1) and command.segment_duration == (2.0, 4.0) and cfg.env.steps == 3
    for override, match in [
        (f"env.speed_range=[0.0, {FORWARD_LIMITS[1] + 0.1}]", r"config key 'env.speed_range': command.forward_range "
                                                              "must satisfy"),
        ("env.speed_range=[0.1, 0.0]", r"config key 'env.speed_range'"),  # low > high
        ("env.segments=[0.2, 1.0]", r"config key 'env.segments': command.ramp_duration \(0.5 s\)"),  # the default ramp
        ("env.speed_range=[0.1]", r"'env.speed_range'.*expected 2 items"),  # the kind, from the dataclass's field type
    ]:
        with pytest.raises(ConfigError, match=match):
            load_config(path, schema, [override])
    # a combination refused (each value alone is allowed): every key of the section named
    kinds = ["p_stand", "p_straight"]
    mix = {"mix": Section(dataclass_fields(CommandConfig, kinds), builds(CommandConfig, kinds))}
    path.write_text("mix:\n  p_stand: 0.5\n  p_straight: 0.2\n")
    assert load_config(path, mix).mix.p_stand == 0.5
    with pytest.raises(ConfigError, match=r"config keys \['mix.p_stand', 'mix.p_straight'\]: .* must be <= 1"):
        load_config(path, mix, ["mix.p_straight=0.6"])
