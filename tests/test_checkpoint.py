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
    check_optimizer_hyperparameters,
    find_checkpoint,
    load_checkpoint,
    read_checkpoint,
    restore_rng,
    save_checkpoint,
)
from meped_rl.training.config import load_config


def _cfg(recipe, *overrides):
    return load_config(recipe.DEFAULT_CONFIG, recipe.SCHEMA, [*TINY_DDPG, *overrides])


TD3 = ("critic.twin=true", "optim.policy_delay=2", "optim.target_noise=0.05", "optim.noise_clip=0.1")
DDPG = ("critic.twin=false", "optim.policy_delay=1", "optim.target_noise=0.0")


@pytest.mark.parametrize("replay", [TD3, ("replay_buffer.memmap=true", "replay_buffer.sampler=slice",
                                          "replay_buffer.slice_len=4", *TD3), DDPG],
                         ids=["td3-memory-random", "td3-memmap-slice", "ddpg"])
def test_resume_reproduces_the_uninterrupted_run(tmp_path, replay):
    """TD3's twin critic, its delayed actor and target steps and its smoothing noise (drawn from torch's global
    generator, whose state the checkpoint holds), and DDPG's update."""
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
    with pytest.raises(CheckpointError, match="modules.loss does not fit the model"):
        load_checkpoint(tmp_path / "checkpoint", modules={"loss": torch.nn.Linear(2, 2)})


def test_a_twin_critic_checkpoint_does_not_load_into_a_single_critic(tmp_path):
    """The twin critic's weights (members.0, members.1) against a one-critic loss, either way round: the
    config check names critic.twin, and the weights themselves do not fit."""
    from meped_rl.training.checkpoint import check_resumable
    from meped_rl.training.ddpg import add_policy_transforms, make_actor, make_base_env, make_ddpg_critic, make_loss

    recipe = load_recipe("train_ddpg")
    for name, twin in (("twin", "true"), ("single", "false")):
        recipe.train(_cfg(recipe, "collector.total_frames=40", f"critic.twin={twin}"), tmp_path / name)
    twin_ckpt = read_checkpoint(tmp_path / "twin" / "checkpoint")
    assert any(".members.1." in k for k in twin_ckpt["modules"]["loss"])
    with pytest.raises(CheckpointError, match=r"different config: critic.twin \(True -> False\)"):
        check_resumable(twin_ckpt["config"], _cfg(recipe, "critic.twin=false").to_dict(), "twin")

    def loss_of(twin):
        cfg = _cfg(recipe, f"critic.twin={twin}")
        env = make_base_env(cfg.env, cfg.seed)
        actor = make_actor(cfg.actor, env)
        add_policy_transforms(env, actor, cfg.critic.history)
        return make_loss(cfg.optim, actor, make_ddpg_critic(cfg.critic, env))[0]

    for ckpt, other in (("twin", "false"), ("single", "true")):
        with pytest.raises(CheckpointError, match="modules.loss does not fit the model"):
            load_checkpoint(tmp_path / ckpt / "checkpoint", modules={"loss": loss_of(other)})
    load_checkpoint(tmp_path / "twin" / "checkpoint", modules={"loss": loss_of("true")})  # and it fits its own


def test_nan_loss_stops_with_a_message_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch, capsys):
    from meped_rl.training import ddpg_run, loop

    recipe = load_recipe("train_ddpg")
    real_update = loop.update
    calls = {"n": 0}

    def failing_update(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] > 2:  # the second iteration's updates
            raise ddpg_run.NonFiniteLossError("non-finite DDPG loss: loss_value=nan")
        return real_update(*args, **kwargs)

    monkeypatch.setattr(loop, "update", failing_update)  # the loop the recipe runs
    cfg = _cfg(recipe, "collector.total_frames=80", "collector.warmup_frames=0")
    result = recipe.train(cfg, tmp_path)
    assert result["status"].startswith("stopped: non-finite DDPG loss")
    assert "last good checkpoint kept" in capsys.readouterr().err
    kept = read_checkpoint(tmp_path / "checkpoint")
    assert kept["counters"]["iteration"] == 1 and kept["counters"]["updates"] == 2


@pytest.mark.parametrize(("key", "value", "shown"), [
    ("lr", 1e6, "1000000.0, the config gives 1e-05"),
    ("betas", (0.0, 0.999), r"\(0.0, 0.999\), the config gives \(0.9"),
    ("weight_decay", 0.5, "0.5, the config gives 0.0"), ("eps", 1, "1, the config gives 1e-08"),
    ("amsgrad", 1, "1, the config gives False"), ("lr", torch.tensor(1e-5), "tensor"),
])
def test_stored_optimiser_hyperparameters_must_be_the_configs(key, value, shown):
    adam = torch.optim.Adam(torch.nn.Linear(2, 2).parameters(), lr=1e-5, weight_decay=0.0)  # as make_optimizers
    state = adam.state_dict()
    state["param_groups"][0][key] = value
    with pytest.raises(CheckpointError, match=rf"checkpoint 'ck': optimizers.actor.param_groups\[0\].{key} of "
                                              rf"optimiser 'actor' is {shown}"):
        check_optimizer_hyperparameters(state, adam, "ck", "actor")
    state = adam.state_dict()
    state["param_groups"][0]["new_option"] = 1.0
    with pytest.raises(CheckpointError, match="new_option of optimiser 'actor' is not a hyper-parameter of the"):
        check_optimizer_hyperparameters(state, adam, "ck", "actor")
    state = adam.state_dict()
    del state["param_groups"][0]["decoupled_weight_decay"]  # written by a torch without it: the config's value
    check_optimizer_hyperparameters(state, adam, "ck", "actor")
    assert state["param_groups"][0]["decoupled_weight_decay"] is False
    check_optimizer_hyperparameters(adam.state_dict(), adam, "ck", "actor")


def _save(path):
    return save_checkpoint(path, config={}, modules={"m": torch.nn.Linear(1, 1)}, optimizers={}, replay_buffer=None,
                           counters={}, rng={})


@pytest.mark.parametrize("suffix", ["", ".tmp", ".old"])
def test_a_save_through_a_symlink_is_refused_and_touches_nothing(tmp_path, suffix):
    victim = tmp_path / "victim"
    _save(victim)
    before = {p.name: p.read_bytes() for p in victim.iterdir()}
    (tmp_path / f"checkpoint{suffix}").symlink_to(victim, target_is_directory=True)
    with pytest.raises(CheckpointError, match=f"checkpoint{suffix}' is a symlink .*: refusing to write a checkpoint "
                                              "directory through it"):
        _save(tmp_path / "checkpoint")
    assert {p.name: p.read_bytes() for p in victim.iterdir()} == before
    assert (tmp_path / f"checkpoint{suffix}").is_symlink()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["victim", f"checkpoint{suffix}"])


def test_a_file_given_as_a_checkpoint_directory_is_named_as_a_file(tmp_path):
    (tmp_path / "checkpoint").write_text("not a directory")
    for call in (read_checkpoint, find_checkpoint):
        with pytest.raises(CheckpointError, match="checkpoint' is a regular file, not a DDPG checkpoint "
                                                  r"\(a directory of state.pt, manifest.json\)"):
            call(tmp_path / "checkpoint")
    with pytest.raises(CheckpointError, match="checkpoint' is a regular file, not a checkpoint directory: refusing"):
        _save(tmp_path / "checkpoint")
    assert (tmp_path / "checkpoint").read_text() == "not a directory"
    (tmp_path / "dangling").symlink_to(tmp_path / "gone")
    with pytest.raises(CheckpointError, match="no DDPG checkpoint at '.*dangling' \\(a symlink to the missing"):
        read_checkpoint(tmp_path / "dangling")
