"""DDPG checkpoints: resume reproduces the uninterrupted run exactly; RNG round trip; bad checkpoints; NaN stop."""

import hashlib
import json
import random
from pathlib import Path

import pytest
import torch
from recipe_helpers import TINY_DDPG, load_recipe

from meped_rl.envs import make_env
from meped_rl.training.checkpoint import (
    FORMAT,
    CheckpointError,
    capture_rng,
    load_checkpoint,
    read_checkpoint,
    restore_rng,
)
from meped_rl.training.config import load_config


def _cfg(recipe, *overrides):
    return load_config(recipe.DEFAULT_CONFIG, recipe.SCHEMA, [*TINY_DDPG, *overrides])


@pytest.mark.parametrize("replay", [(), ("replay_buffer.memmap=true", "replay_buffer.sampler=slice",
                                           "replay_buffer.slice_len=4")], ids=["memory-random", "memmap-slice"])
def test_resume_reproduces_the_uninterrupted_run(tmp_path, replay):
    recipe = load_recipe("train_ddpg")
    full = recipe.train(_cfg(recipe, "collector.total_frames=80", *replay), tmp_path / "full")
    recipe.train(_cfg(recipe, "collector.total_frames=40", *replay), tmp_path / "split")
    resumed = recipe.train(_cfg(recipe, "collector.total_frames=80", "resume=true", *replay), tmp_path / "split")
    for key in ("iteration", "frames", "updates"):
        assert full[key] == resumed[key]
    assert full["updates"] == 8  # 2 updates (20 frames x 0.1) after each of the 4 iterations (20-frame warm-up)
    a, b = read_checkpoint(tmp_path / "full" / "checkpoint"), read_checkpoint(tmp_path / "split" / "checkpoint")
    for name in ("loss", "noise", "bc_reference"):
        sa, sb = a["modules"][name], b["modules"][name]
        assert sa.keys() == sb.keys()
        for k in sa:
            assert torch.equal(sa[k], sb[k]), (name, k)
    for name in ("actor", "critic"):
        sa, sb = a["optimizers"][name]["state"], b["optimizers"][name]["state"]
        for i in sa:
            for k in sa[i]:
                assert torch.equal(torch.as_tensor(sa[i][k]), torch.as_tensor(sb[i][k])), (name, i, k)
    fa = torch.load(tmp_path / "full" / "actor_final.pt", weights_only=True)["state_dict"]
    fb = torch.load(tmp_path / "split" / "actor_final.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(fa[k], fb[k]) for k in fa)
    # the replay buffer was restored too: the resumed buffer holds all 80 frames
    replays = [torch.load(tmp_path / run / "checkpoint" / "replay.pt", weights_only=True)["columns"]
               for run in ("full", "split")]
    assert replays[0].keys() == replays[1].keys() and replays[0]["next/reward"].shape == (80, 1)
    for key in replays[0].keys() - {"collector/traj_ids"}:  # the collector numbers trajectories anew on resume
        assert torch.equal(replays[0][key], replays[1][key]), key


def test_rng_round_trip_includes_the_env_tasks():
    env = make_env("walk", num_envs=2, seed=5, time_limit=0.1)
    state = capture_rng(env)
    draws = (torch.rand(3), random.random(), [r.uniform() for r in env.base_env.randoms])
    torch.rand(5)
    random.random()
    for r in env.base_env.randoms:
        r.uniform(size=7)
    restore_rng(state, env)
    again = (torch.rand(3), random.random(), [r.uniform() for r in env.base_env.randoms])
    assert torch.equal(draws[0], again[0]) and draws[1] == again[1] and draws[2] == again[2]
    with pytest.raises(CheckpointError, match="env RNG states"):
        restore_rng(state, make_env("walk", num_envs=3, seed=5, time_limit=0.1))


class Evil:
    """An arbitrary pickled object: ``torch.load(weights_only=True)`` refuses to build it."""


def _with_manifest(ckpt: Path) -> Path:
    """Give ``ckpt`` a manifest whose hash matches its state.pt (so that only the content is wrong)."""
    digest = hashlib.sha256((ckpt / "state.pt").read_bytes()).hexdigest()
    (ckpt / "manifest.json").write_text(json.dumps({"format": FORMAT, "files": {"state.pt": digest}}))
    return ckpt


def test_missing_incomplete_corrupt_and_foreign_checkpoints_are_clear_errors(tmp_path):
    with pytest.raises(CheckpointError, match="no DDPG checkpoint"):
        read_checkpoint(tmp_path / "nothing")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "state.pt").write_bytes(b"not a torch file")
    with pytest.raises(CheckpointError, match="missing manifest.json: an interrupted write"):
        read_checkpoint(bad)
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        read_checkpoint(_with_manifest(bad))
    torch.save({"format": "something/else"}, bad / "state.pt")
    with pytest.raises(CheckpointError, match="SHA-256 does not match"):
        read_checkpoint(bad)
    with pytest.raises(CheckpointError, match="not a meped_rl DDPG checkpoint"):
        read_checkpoint(_with_manifest(bad))
    torch.save({"format": FORMAT, "x": Evil()}, bad / "state.pt")
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        read_checkpoint(_with_manifest(bad))


def test_weights_that_do_not_fit_name_the_part(tmp_path):
    recipe = load_recipe("train_ddpg")
    recipe.train(_cfg(recipe, "collector.total_frames=40"), tmp_path)
    with pytest.raises(CheckpointError, match="'loss' weights do not fit"):
        load_checkpoint(tmp_path / "checkpoint", modules={"loss": torch.nn.Linear(2, 2)})


def test_nan_loss_stops_with_a_message_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch, capsys):
    recipe = load_recipe("train_ddpg")
    real_update = recipe.update
    calls = {"n": 0}

    def failing_update(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] > 2:  # the second iteration's updates
            raise recipe.NonFiniteLossError("non-finite DDPG loss: loss_value=nan")
        return real_update(*args, **kwargs)

    monkeypatch.setattr(recipe, "update", failing_update)
    cfg = _cfg(recipe, "collector.total_frames=80", "collector.warmup_frames=0")
    result = recipe.train(cfg, tmp_path)
    assert result["status"].startswith("stopped: non-finite DDPG loss")
    assert "last good checkpoint kept" in capsys.readouterr().err
    kept = read_checkpoint(tmp_path / "checkpoint")
    assert kept["counters"]["iteration"] == 1 and kept["counters"]["updates"] == 2
