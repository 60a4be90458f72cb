"""Supervised pre-training (report sec. 3.3.2): loss goes down, checkpoints load safely, the recipe runs."""

import json
import sys
from pathlib import Path

import pytest
import torch
from recipe_helpers import forge_action_bounds, load_recipe

from meped_rl.assets import actuator_ranges
from meped_rl.gaits.library import load_gait_library
from meped_rl.modules import DNNCPG
from meped_rl.training.config import load_config
from meped_rl.training.pretrain import (
    PROCEDURES,
    RunResult,
    full_datasets,
    load_pretrained_core,
    save_checkpoint,
    train_full,
    train_simple,
)
from meped_rl.training.pretrain_run import SCHEMA, ddpg_checkpoint_note, run_pretraining, write_comparison

ROOT = Path(__file__).resolve().parents[1]
RANGES = torch.as_tensor(actuator_ranges(), dtype=torch.float32)


def config(*overrides):
    base = ["progress=false", "figures=false", "log_every=5"]
    return load_config(ROOT / "recipes" / "configs" / "pretrain.yaml", SCHEMA, [*base, *overrides])


@pytest.mark.smoke
def test_short_simple_run_lowers_the_loss():
    torch.manual_seed(0)
    result = train_simple("id1", config("simple.iterations=60"), progress=False)
    hist = result.history["trajectory"]
    assert hist[-1] < 0.5 * hist[0]
    assert result.metrics["omega0_fft_rel_error"] < 1e-3


def test_library_pretraining_holds_out_gaits_between_library_points():
    cfg = config("full.iterations=30", "full.encoder_iterations=30")
    train, held = full_datasets(cfg.full)
    assert "stand" in train.names and not any("_s0.38_" in n or "_s0.62_" in n for n in train.names)
    assert held.names and all("_s0.38_" in n or "_s0.62_" in n for n in held.names)
    rows = {m.gait.name: m for m in load_gait_library("simplified")[0]}
    for data in (train, held):  # each gait with the command it achieves in MuJoCo
        measured = torch.tensor([[rows[n].forward_speed, rows[n].yaw_rate] for n in data.names], dtype=torch.float64)
        assert torch.allclose(data.command.double(), measured, atol=1e-7)
    torch.manual_seed(0)
    result = train_full("exp9", cfg, RANGES, progress=False)
    assert result.history["omega"][-1] < 0.5 * result.history["omega"][0]
    assert set(result.metrics["heldout"]) == {"trajectory_nmse", "omega_max_rel_error", "mu_max_rel_error"}
    assert result.metrics["data"] == {"source": "library", "train_gaits": len(train), "heldout_gaits": len(held),
                                      "heldout_names": list(held.names)}


@pytest.mark.smoke
@pytest.mark.parametrize("experiment", ["exp9", "exp8", "exp7", "exp6"])  # procedures 2, 3, 1, 4
def test_short_full_run_lowers_the_loss(experiment):
    torch.manual_seed(0)
    cfg = config("full.iterations=40", "full.encoder_iterations=20", "full.source=schedule", "full.train_points=4",
                 "full.window=80")
    result = train_full(experiment, cfg, RANGES, progress=False)
    hist = result.history
    assert hist["omega"][-1] < hist["omega"][0]
    if experiment != "exp6":  # Exp. 6 (LR 0.1 on the complex MLP alone) need not improve in 40 steps
        assert hist["trajectory"][-1] < hist["trajectory"][0]
    assert all(torch.isfinite(torch.tensor(hist[k])).all() for k in ("trajectory", "omega", "mu"))
    assert set(result.metrics["heldout"]) == {"trajectory_nmse", "omega_max_rel_error", "mu_max_rel_error"}
    assert len(PROCEDURES[result.metrics["procedure"]]) == (2 if experiment == "exp9" else 1)


def tiny_result():
    core = DNNCPG(num_oscillators=4, action_low=RANGES[:, 0].tolist(), action_high=RANGES[:, 1].tolist())
    return RunResult("exp9", core, {"kind": "full", "wall_time_s": 1.0}, {}, {})


def test_checkpoint_roundtrip_with_weights_only(tmp_path):
    result = tiny_result()
    path = save_checkpoint(tmp_path / "ck.pt", result)
    payload = torch.load(path, weights_only=True)
    assert payload["config"] == result.model.config and payload["kind"] == "DNNCPG"
    core = load_pretrained_core(path)
    x = (torch.randn(2, 2), torch.randn(2, 26), torch.zeros(2, 4, 2))
    assert torch.equal(core(*x)[0], result.model(*x)[0])


def test_checkpoint_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no pre-trained"):
        load_pretrained_core(tmp_path / "none.pt")
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a torch file at all")
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        load_pretrained_core(corrupt)
    good = save_checkpoint(tmp_path / "good.pt", tiny_result())
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[:200])
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        load_pretrained_core(truncated)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(ValueError, match="not a pre-trained DNN-CPG checkpoint .format 'meped_rl.weights/1' of kind "
                                         "'DNNCPG', or the older 'meped_rl.pretrain/1'"):
        load_pretrained_core(foreign)
    payload = torch.load(good, weights_only=True)
    payload["state_dict"]["mlp.layers.0.weight_real"] = torch.zeros(3, 3)
    torch.save(payload, tmp_path / "wrong.pt")
    with pytest.raises(ValueError, match="state_dict does not fit the model"):
        load_pretrained_core(tmp_path / "wrong.pt")
    payload = torch.load(good, weights_only=True)
    payload["config"]["num_oscillators"] = 0
    torch.save(payload, tmp_path / "badcfg.pt")
    with pytest.raises(ValueError, match="config is invalid"):
        load_pretrained_core(tmp_path / "badcfg.pt")
    simple = torch.load(good, weights_only=True)
    simple["kind"] = "SimpleDNNCPG"
    torch.save(simple, tmp_path / "simple.pt")
    with pytest.raises(ValueError, match="not the full DNN-CPG"):
        load_pretrained_core(tmp_path / "simple.pt")


@pytest.mark.parametrize(("scale", "shift", "joint"), [(100.0, 0.0, "FR_hip"), (1.0, 5.0, "FR_hip"),
                                                       (1.0, -5.0, "FR_hip")], ids=["x100", "+5rad", "-5rad"])
def test_action_bounds_outside_the_actuator_ranges_are_refused(tmp_path, scale, shift, joint):
    good = save_checkpoint(tmp_path / "good.pt", tiny_result())
    forged = forge_action_bounds(good, tmp_path / "forged.pt", scale, shift)
    with pytest.raises(ValueError, match=rf"forged.pt'.*action bounds of joint {joint} are .* outside the simplified "
                                         r"model's actuator range \[-0.785"):
        load_pretrained_core(forged)
    narrower = forge_action_bounds(good, tmp_path / "narrower.pt", 0.5)  # inside the ranges: still safe
    assert torch.equal(load_pretrained_core(narrower).action_half_range, 0.5 * RANGES.diff(dim=1)[:, 0] / 2)


def test_unbounded_cores_and_bound_buffers_that_differ_from_the_stored_bounds_are_refused(tmp_path):
    unbounded = save_checkpoint(tmp_path / "unbounded.pt", RunResult("exp9", DNNCPG(num_oscillators=4), {}, {}, {}))
    with pytest.raises(ValueError, match="unbounded.pt'.*has no action bounds"):
        load_pretrained_core(unbounded)
    payload = torch.load(save_checkpoint(tmp_path / "good.pt", tiny_result()), weights_only=True)
    payload["state_dict"]["action_center"] = payload["state_dict"]["action_center"] + 5.0  # the config stays right
    torch.save(payload, tmp_path / "shifted.pt")
    with pytest.raises(ValueError, match=r"shifted.pt': state_dict\['action_center'\]\[0\] \(joint FR_hip\) is 5.0, "
                                         r"the model's action bounds give 0.0"):
        load_pretrained_core(tmp_path / "shifted.pt")


@pytest.mark.parametrize(("value", "why"), [(float("nan"), "holds NaN or inf"), (float("inf"), "holds NaN or inf"),
                                            (1e7, r"holds \|value\| 10000000.0, beyond the bound 1000000.0")])
def test_non_finite_or_absurd_weights_are_refused_naming_the_tensor(tmp_path, value, why):
    payload = torch.load(save_checkpoint(tmp_path / "good.pt", tiny_result()), weights_only=True)
    key = next(k for k, v in payload["state_dict"].items() if v.is_floating_point() and "weight" in k)
    payload["state_dict"][key][0] = value
    torch.save(payload, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match=rf"bad.pt': state_dict\['{key}'\] {why}"):
        load_pretrained_core(tmp_path / "bad.pt")


def test_integer_weights_are_refused_not_cast(tmp_path):
    # Before: load_state_dict cast an int64 tensor into the float parameter, truncating every weight.
    payload = torch.load(save_checkpoint(tmp_path / "good.pt", tiny_result()), weights_only=True)
    key = next(k for k, v in payload["state_dict"].items() if v.is_floating_point() and "weight" in k)
    payload["state_dict"][key] = (payload["state_dict"][key] * 10).to(torch.int64)
    torch.save(payload, tmp_path / "ints.pt")
    with pytest.raises(ValueError, match=rf"ints.pt': state_dict\['{key}'\] has dtype torch.int64, the model's is "
                                         "torch.float32"):
        load_pretrained_core(tmp_path / "ints.pt")


def test_a_flipped_byte_in_a_weight_is_refused(tmp_path):
    # Before: torch's reader does not check the archive's CRC-32s: the file loaded with one weight changed.
    import zipfile

    good = save_checkpoint(tmp_path / "good.pt", tiny_result())
    with zipfile.ZipFile(good) as archive:
        info = max((i for i in archive.infolist() if "/data/" in i.filename), key=lambda i: i.file_size)
    raw = bytearray(good.read_bytes())
    name_len = int.from_bytes(raw[info.header_offset + 26: info.header_offset + 28], "little")
    extra_len = int.from_bytes(raw[info.header_offset + 28: info.header_offset + 30], "little")
    raw[info.header_offset + 30 + name_len + extra_len + info.file_size // 2] ^= 0x01  # one bit of a float
    (tmp_path / "flipped.pt").write_bytes(bytes(raw))
    with pytest.raises(ValueError, match=r"flipped.pt' is corrupt: archive member .* fails its CRC-32 check"):
        load_pretrained_core(tmp_path / "flipped.pt")


def test_missing_or_mistyped_entries_name_the_entry(tmp_path):
    payload = torch.load(save_checkpoint(tmp_path / "good.pt", tiny_result()), weights_only=True)
    torch.save({k: v for k, v in payload.items() if k != "config"}, tmp_path / "noconfig.pt")
    with pytest.raises(ValueError, match="noconfig.pt' lacks the 'config' entry"):
        load_pretrained_core(tmp_path / "noconfig.pt")
    torch.save(payload | {"state_dict": list(payload["state_dict"].values())}, tmp_path / "list.pt")
    with pytest.raises(ValueError, match="list.pt': entry 'state_dict' must be a dict, got list"):
        load_pretrained_core(tmp_path / "list.pt")


def test_directories_links_and_saving_through_a_symlink(tmp_path):
    (tmp_path / "dir.pt").mkdir()
    with pytest.raises(ValueError, match="dir.pt' is a directory, not a pre-trained DNN-CPG checkpoint file"):
        load_pretrained_core(tmp_path / "dir.pt")
    with pytest.raises(ValueError, match="dir.pt' is a directory, not a checkpoint file: refusing to replace it"):
        save_checkpoint(tmp_path / "dir.pt", tiny_result())
    (tmp_path / "dangling.pt").symlink_to(tmp_path / "gone.pt")
    with pytest.raises(FileNotFoundError, match="dangling.pt' \\(a symlink to the missing '.*gone.pt'\\)"):
        load_pretrained_core(tmp_path / "dangling.pt")
    good = save_checkpoint(tmp_path / "good.pt", tiny_result())
    before = good.read_bytes()
    (tmp_path / "link.pt").symlink_to(good)
    assert isinstance(load_pretrained_core(tmp_path / "link.pt"), DNNCPG)  # reading through a link is harmless
    with pytest.raises(ValueError, match="link.pt' is a symlink .*: refusing to write a checkpoint file through it"):
        save_checkpoint(tmp_path / "link.pt", tiny_result())
    assert (tmp_path / "link.pt").is_symlink() and good.read_bytes() == before  # neither the link nor its target
    (tmp_path / "good.pt.tmp").symlink_to(tmp_path / "victim")  # a planted link where the partial write goes
    (tmp_path / "victim").write_text("keep")
    save_checkpoint(good, tiny_result())
    assert (tmp_path / "victim").read_text() == "keep" and not (tmp_path / "good.pt.tmp").exists()
    assert isinstance(load_pretrained_core(good), DNNCPG)


@pytest.mark.smoke
def test_recipe_writes_its_outputs(tmp_path, capsys):
    recipe = load_recipe("pretrain")
    assert "pretrain" not in sys.modules and str(ROOT / "recipes") not in sys.path  # nothing leaks to other tests
    args = ["--out", str(tmp_path), "run=t", "full.iterations=10", "full.encoder_iterations=5",
            "full.train_points=3", "progress=false"]
    assert recipe.main(args) == 0
    out = tmp_path / "t" / "pretrain"
    for name in ("checkpoint.pt", "metrics.json", "exp9/loss.png", "exp9/trajectories.png", "exp9/checkpoint.pt"):
        assert (out / name).is_file(), name
    assert list((out / "logs").rglob("train_trajectory.csv"))
    metrics = json.loads((out / "metrics.json").read_text())
    assert {"final", "best", "heldout", "wall_time_s"} <= set(metrics["exp9"])
    assert isinstance(load_pretrained_core(out / "checkpoint.pt"), DNNCPG)
    table = write_comparison(metrics, out)
    assert "exp9" in table and (out / "comparison.csv").is_file()
    assert recipe.main(["--out", str(tmp_path), "full.dt=-1"]) == 2  # bad config fails at start-up
    assert f"DDPG checkpoint: {out / 'checkpoint.pt'} (exp9)" in capsys.readouterr().out


@pytest.mark.smoke
def test_a_single_experiment_job_writes_the_ddpg_checkpoint_for_that_experiment(tmp_path):
    tiny = ["full.iterations=2", "full.encoder_iterations=1", "full.train_points=2", "simple.iterations=2",
            "simple.steps=20", "figures=false"]
    top = tmp_path / "checkpoint.pt"

    def experiment():
        return torch.load(top, weights_only=True)["experiment"]

    run_pretraining(config(*tiny, "experiment=exp7"), ["exp7"], tmp_path, RANGES)
    assert experiment() == "exp7" and isinstance(load_pretrained_core(top), DNNCPG)
    assert ddpg_checkpoint_note(tmp_path) == f"DDPG checkpoint: {top} (exp7)"
    run_pretraining(config(*tiny, "experiment=id1"), ["id1"], tmp_path, RANGES)  # DDPG cannot load a simple run
    assert experiment() == "exp7"
    run_pretraining(config(*tiny, "select=exp9"), ["exp10"], tmp_path, RANGES)  # an explicit select wins
    assert experiment() == "exp7"
    run_pretraining(config(*tiny), ["exp10", "exp9"], tmp_path, RANGES)  # several runs: Exp. 9 by default
    assert experiment() == "exp9"
    assert ddpg_checkpoint_note(tmp_path / "nowhere").startswith("no DDPG checkpoint")


@pytest.mark.slow
def test_quality_bars_of_table_3_2_and_experiment_9():
    """Table 3.2 ID 1 and Experiment 9 at the recipe's default budget (the full numbers: the recipe).

    Experiment 9 trains on the measured gait library (trot family + stand, steering included): held out,
    every gait at two schedule positions between library points; measured 0.025-0.027 normalised MSE and
    4.2 % omega_0 error (the eq. 3.12 walk schedule of before, straight only, met 0.02 and 5 %)."""
    torch.manual_seed(0)
    cfg = config()
    assert train_simple("id1", cfg, progress=False).metrics["final"]["trajectory_nmse"] <= 0.01
    held = train_full("exp9", cfg, RANGES, progress=False).metrics["heldout"]
    assert held["trajectory_nmse"] <= 0.03 and held["omega_max_rel_error"] <= 0.05
