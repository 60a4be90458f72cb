"""Export with the closed-loop check in the simulator: published only when it passes."""

from __future__ import annotations

import copy
import hashlib
import json
import os

import numpy as np
import pytest
import torch
from recipe_helpers import load_recipe

from meped_rl.assets import ACTUATOR_NAMES, actuator_ranges
from meped_rl.export.archive import read_digest_file
from meped_rl.export.pipeline import DeployTarget, deploy_wrapper, export_policy
from meped_rl.export.runner import load_policy
from meped_rl.export.simulate import ExportValidationError, simulate
from meped_rl.modules import DNNCPG

envs = pytest.importorskip("meped_rl.envs")


def _core(seed=0):
    torch.manual_seed(seed)
    r = actuator_ranges("simplified")
    return DNNCPG(num_oscillators=6, motion_hidden=(16,), robot_hidden=(16,), mlp_hidden=(16,),
                  action_low=r[:, 0].tolist(), action_high=r[:, 1].tolist()).eval()  # fmt: skip


def _env():
    return envs.make_env("walk", variant="simplified", seed=0, command={"envelope": True})


def _export(core, out, **kw):
    return export_policy(core, out, _env, DeployTarget.of_variant("simplified"), **kw)


def test_export_validates_1000_closed_loop_steps_and_publishes(tmp_path):
    core = _core()
    paths = _export(core, tmp_path, steps=1000)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dnn_cpg.pt", "dnn_cpg.pt.json", "dnn_cpg.pt.sha256",
                                                         "dnn_cpg.pt2", "dnn_cpg.pt2.json", "dnn_cpg.pt2.sha256"]
    for kind, path in paths.items():
        side = json.loads(path.with_name(path.name + ".json").read_text())
        v = side["validation"]
        assert v["closed_loop_steps"] == 1000 and v["max_abs_action_diff"] <= 1e-5 and side["artefact"] == kind
        # the digest beside it is the published file's own (sha256sum's), and pins it on load
        pin = read_digest_file(f"{path}.sha256")
        assert pin == side["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
        assert load_policy(path, sha256=pin).metadata["artefact"] == kind
        # The sidecar is the embedded metadata plus the measured check and the file's digest.
        inside = load_policy(path).metadata
        assert {k: x for k, x in side.items() if k not in ("validation", "sha256")} == {
            k: x for k, x in inside.items() if k != "validation"
        }
    # The simulator loop around the runner: the robot actually moves its joints under the policy.
    res = simulate(load_policy(paths["torch.export"]), _env(), steps=50)
    assert res.actions.shape == (50, 8) and torch.isfinite(res.rewards).all()
    assert float(res.actions.std(dim=0).max()) > 1e-3


def test_export_refuses_an_artefact_that_does_not_match(tmp_path):
    core = _core()
    wrong = deploy_wrapper(copy.deepcopy(core))
    with torch.no_grad():  # a reference that differs by a small weight change
        for p in wrong.core.mlp.parameters():
            p.add_(1e-3)
    with pytest.raises(ExportValidationError, match=r"differ from the eager policy .* not written"):
        _export(core, tmp_path, steps=20, reference=wrong)
    assert list(tmp_path.iterdir()) == []


def test_bad_export_arguments(tmp_path):
    with pytest.raises(ValueError, match="unknown export formats"):
        _export(_core(), tmp_path, formats=("onnx",))
    vision = DNNCPG(num_oscillators=4, vision_channels=3)
    with pytest.raises(ValueError, match="vision encoder"):
        _export(vision, tmp_path)
    np.testing.assert_equal(list(tmp_path.iterdir()), [])


def _pretrain_checkpoint(path, core):
    from meped_rl.training.pretrain import RunResult, save_checkpoint

    return save_checkpoint(path, RunResult("exp9", core, {}, {}, {}))


def test_recipe_exports_a_pretraining_checkpoint(tmp_path, capsys):
    ckpt = _pretrain_checkpoint(tmp_path / "ckpt.pt", _core())
    out = tmp_path / "export"
    args = [f"checkpoint={ckpt}", f"out_dir={out}", "steps=30", "command.forward_range=[0.03,0.05]"]
    assert load_recipe("export").main(args) == 0
    assert sorted(p.name for p in out.iterdir()) == ["dnn_cpg.pt", "dnn_cpg.pt.json", "dnn_cpg.pt.sha256",
                                                     "dnn_cpg.pt2", "dnn_cpg.pt2.json", "dnn_cpg.pt2.sha256"]
    assert "closed loop 30 steps" in capsys.readouterr().out
    # The env's command ranges are the artefact's command limits: the runner refuses a faster command.
    runner = load_policy(out / "dnn_cpg.pt2")
    assert runner.metadata["command_limits"]["forward_range"] == [0.03, 0.05]
    with pytest.raises(ValueError, match="v_forward 0.08 m/s outside forward_range"):
        runner.step(np.zeros(26), np.array([0.08, 0.0]))


@pytest.mark.parametrize("name", ["../../x", "sub/x", "/tmp/x", ".hidden", "", "a\\b", "x" * 101])
def test_export_name_must_be_a_plain_file_stem(tmp_path, name):
    out = tmp_path / "a" / "b"
    with pytest.raises(ValueError, match="plain file stem"):
        _export(_core(), out, name=name, steps=1)
    assert not any(p.is_file() for p in tmp_path.rglob("*"))


def test_recipe_refuses_a_name_that_leaves_out_dir(tmp_path, capsys):
    # Before: name=../../x wrote x.pt two levels above out_dir.
    ckpt = _pretrain_checkpoint(tmp_path / "ckpt.pt", _core())
    out = tmp_path / "a" / "b"
    args = [f"checkpoint={ckpt}", f"out_dir={out}", "name=../../x", "steps=5", "formats=[torchscript]"]
    assert load_recipe("export").main(args) == 2
    assert "plain file stem" in capsys.readouterr().err
    assert [p.name for p in tmp_path.rglob("*")] == ["ckpt.pt"]


def test_recipe_names_the_bad_command_key(tmp_path, capsys):
    """The command section is the env's CommandConfig, refused under the recipe's key (before any checkpoint is
    read)."""
    recipe = load_recipe("export")
    assert recipe.main([f"checkpoint={tmp_path / 'nope.pt'}", f"out_dir={tmp_path}",
                        "command.forward_range=[0.2, 0.1]"]) == 2
    assert "config key 'command.forward_range': command.forward_range must satisfy" in capsys.readouterr().err
    assert recipe.main([f"checkpoint={tmp_path / 'nope.pt'}", "task=obstacles"]) == 2
    assert "config key 'task'" in capsys.readouterr().err


def test_recipe_refuses_missing_foreign_and_corrupt_checkpoints(tmp_path, capsys):
    recipe = load_recipe("export")
    assert recipe.main([f"checkpoint={tmp_path / 'nope.pt'}", f"out_dir={tmp_path}"]) == 2
    assert "does not exist" in capsys.readouterr().err
    torch.save({"format": "something else", "state_dict": {}}, tmp_path / "foreign.pt")
    assert recipe.main([f"checkpoint={tmp_path / 'foreign.pt'}", f"out_dir={tmp_path}"]) == 2
    assert "not a usable DNN-CPG checkpoint" in capsys.readouterr().err
    from meped_rl.modules import SimpleDNNCPG

    _pretrain_checkpoint(tmp_path / "simple.pt", SimpleDNNCPG(num_oscillators=4, hidden=(8,), dt=0.001))
    assert recipe.main([f"checkpoint={tmp_path / 'simple.pt'}", f"out_dir={tmp_path}"]) == 2
    assert "not the full DNN-CPG" in capsys.readouterr().err
    (tmp_path / "trunc.pt").write_bytes((tmp_path / "simple.pt").read_bytes()[:100])
    assert recipe.main([f"checkpoint={tmp_path / 'trunc.pt'}", f"out_dir={tmp_path}"]) == 2
    assert "not a readable checkpoint" in capsys.readouterr().err
    assert recipe.main(["steps=0"]) == 2
    assert "config key 'steps'" in capsys.readouterr().err


def test_recipe_refuses_a_checkpoint_of_another_architecture_before_any_work(tmp_path, capsys):
    # a three-number command and a vision encoder are DNN-CPGs too, but not the robot's policy: refused up front,
    # naming the checkpoint and the sizes, not deep inside the export
    r = actuator_ranges("simplified")
    torch.manual_seed(0)
    wide = DNNCPG(num_oscillators=4, motion_dim=3, motion_hidden=(8,), robot_hidden=(8,), mlp_hidden=(8,),
                  action_low=r[:, 0].tolist(), action_high=r[:, 1].tolist()).eval()  # fmt: skip
    ckpt = _pretrain_checkpoint(tmp_path / "wide.pt", wide)
    out = tmp_path / "export"
    assert load_recipe("export").main([f"checkpoint={ckpt}", f"out_dir={out}", "steps=5"]) == 2
    err = capsys.readouterr().err
    assert f"checkpoint {str(ckpt)!r} holds a DNN-CPG of another architecture" in err
    assert "motion_dim 3 (the deploy signature's command [v_forward, yaw_rate]: 2)" in err
    assert len(err.strip().splitlines()) == 1 and not out.exists()


def test_recipe_refuses_an_out_dir_it_cannot_write(tmp_path, capsys):
    ckpt = _pretrain_checkpoint(tmp_path / "ckpt.pt", _core())
    (tmp_path / "taken").write_text("a file")
    assert load_recipe("export").main([f"checkpoint={ckpt}", f"out_dir={tmp_path / 'taken'}", "steps=5"]) == 2
    err = capsys.readouterr().err
    assert err == f"export: out_dir {str(tmp_path / 'taken')!r} is a file, not a folder\n"
    under = tmp_path / "taken" / "sub"
    assert load_recipe("export").main([f"checkpoint={ckpt}", f"out_dir={under}", "steps=5"]) == 2
    assert f"out_dir {str(under)!r} is not a writable folder" in capsys.readouterr().err
    assert (tmp_path / "taken").read_text() == "a file"


def test_a_failing_c_compiler_is_one_line_and_exit_status_2(tmp_path, capsys, monkeypatch):
    fake = tmp_path / "bin"
    fake.mkdir()
    (fake / "cc").write_text("#!/bin/sh\necho 'In function main:' >&2\necho 'dnn_cpg.c:7:3: error: boom' >&2\nexit 1\n")
    (fake / "cc").chmod(0o755)
    monkeypatch.setenv("PATH", f"{fake}:{os.environ['PATH']}")
    ckpt = _pretrain_checkpoint(tmp_path / "ckpt.pt", _core())
    out = tmp_path / "export"
    args = [f"checkpoint={ckpt}", f"out_dir={out}", "formats=[c]", "steps=5", "c.calibration_steps=5"]
    assert load_recipe("export").main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("export: the C compiler cc failed (exit status 1) on dnn_cpg.c: dnn_cpg.c:7:3: error: boom")
    assert len(err.strip().splitlines()) == 1 and list(out.iterdir()) == []  # nothing of the C export left


def test_default_config_points_at_the_pretraining_checkpoint():
    # recipes/pretrain.py writes <--out, default "outputs">/<run>/pretrain/checkpoint.pt. Only its
    # config's `run` is read (plain YAML), so this does not depend on the rest of the pre-training schema.
    from pathlib import Path

    import yaml

    from meped_rl.training.config import load_config

    recipe = load_recipe("export")
    cfg = load_config(recipe.DEFAULT_CONFIG, recipe.SCHEMA)  # the default export config validates
    run = yaml.safe_load(recipe.DEFAULT_CONFIG.with_name("pretrain.yaml").read_text())["run"]
    assert Path(cfg["checkpoint"]) == Path("outputs") / run / "pretrain" / "checkpoint.pt"


def test_recipe_exports_c_validated_in_closed_loop(tmp_path):
    import shutil

    if shutil.which("cc") is None and shutil.which("gcc") is None:
        pytest.skip("no host C compiler (cc/gcc) to validate the C export")
    ckpt = _pretrain_checkpoint(tmp_path / "ckpt.pt", _core())
    out = tmp_path / "export"
    args = [f"checkpoint={ckpt}", f"out_dir={out}", "formats=[c]", "steps=60", "c.calibration_steps=40"]
    assert load_recipe("export").main(args) == 0
    assert sorted(p.name for p in out.iterdir()) == ["dnn_cpg_c", "dnn_cpg_c.json"]
    side = json.loads((out / "dnn_cpg_c.json").read_text())
    assert side["artefact"] == "c" and side["validation"]["closed_loop_steps"] == 60
    assert 0 < side["validation"]["max_abs_action_diff"] <= 0.01
    from meped_rl.export.pipeline import COMMAND_LAYOUT

    assert side["joint_names"] == list(ACTUATOR_NAMES) and side["command"] == COMMAND_LAYOUT
    assert sorted(p.name for p in (out / "dnn_cpg_c").iterdir()) == [
        "SHA256SUMS", "dnn_cpg.c", "dnn_cpg.h", "dnn_cpg_model.h", "dnn_cpg_pgm.h"]  # fmt: skip
    # The published metadata holds every source's SHA-256; the host build and the policy's checks follow it.
    assert side["c"]["sources_sha256"] == {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
                                           for p in (out / "dnn_cpg_c").iterdir() if p.suffix in (".c", ".h")}
    from meped_rl.export.c.host import load_host_policy

    policy = load_host_policy(out / "dnn_cpg_c")
    low, high = side["command_limits"]["forward_range"]
    with pytest.raises(ValueError, match=rf"command v_forward = 5\.0 is outside its range \[{low!r}, {high!r}\]"):
        policy.step(np.zeros(26), np.array([5.0, 0.0]))
    for p in (out / "dnn_cpg_c").glob("*.so"):
        p.unlink()
    # A tolerance the fixed-point policy cannot meet: refused, nothing published.
    strict = tmp_path / "strict"
    with pytest.raises(ExportValidationError, match="not written"):
        load_recipe("export").main([f"checkpoint={ckpt}", f"out_dir={strict}", "formats=[c]", "steps=20",
                        "c.calibration_steps=20", "c.tolerance=1.0e-7"])  # fmt: skip
    assert list(strict.iterdir()) == []
