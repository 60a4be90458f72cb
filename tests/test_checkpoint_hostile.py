"""Hostile and broken DDPG checkpoints, resume windows and the recipe's exit codes.

Every case is built from a real tiny training run, then damaged as an attacker or an unlucky user would:
a pickle that runs code, a deleted or truncated file, nonsense counters or RNG states, a stop between
the two renames of the atomic write, a kill after the last checkpoint, a changed config.
"""

import hashlib
import json
import pickle
import shutil
from pathlib import Path

import pytest
import torch
from recipe_helpers import TINY_DDPG, forge_action_bounds, load_recipe
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from meped_rl.training.checkpoint import CheckpointError, read_checkpoint
from meped_rl.training.config import ConfigError, load_config
from meped_rl.training.ddpg_run import diverged

RECIPE = load_recipe("train_ddpg")


def _cfg(*overrides):
    return load_config(RECIPE.DEFAULT_CONFIG, RECIPE.SCHEMA, [*TINY_DDPG, *overrides])


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """A run of 40 frames (2 iterations, 4 updates, a checkpoint after each iteration)."""
    out = tmp_path_factory.mktemp("trained")
    RECIPE.train(_cfg("collector.total_frames=40"), out)
    return out


@pytest.fixture
def run(trained, tmp_path) -> Path:
    """A private copy of the trained run's output folder."""
    return Path(shutil.copytree(trained, tmp_path / "run"))


def _rehash(ckpt: Path) -> None:
    """Rewrite the manifest's hashes, as a forger (or a buggy writer) would, where there is a manifest."""
    manifest = ckpt / "manifest.json"
    if manifest.is_file():
        data = json.loads(manifest.read_text())
        data["files"] = {n: hashlib.sha256((ckpt / n).read_bytes()).hexdigest() for n in data["files"]}
        manifest.write_text(json.dumps(data))


def _edit_state(ckpt: Path, edit) -> None:
    state = torch.load(ckpt / "state.pt", weights_only=True)
    edit(state)
    torch.save(state, ckpt / "state.pt")
    _rehash(ckpt)


class _WritesMarker:
    """Unpickling this writes ``path``: the payload of a hostile checkpoint."""

    def __init__(self, path: Path):
        self.path = str(path)

    def __reduce__(self):
        return exec, (f"open({self.path!r}, 'w').write('code ran')",)


def _old_format_replay_with_pickle(ckpt: Path, marker: Path) -> None:
    """Turn ``ckpt`` into a checkpoint of the old layout (state.pt + TorchRL's memmap replay dump) whose
    replay storage names a NonTensorStack entry with a pickle.pkl that writes ``marker``."""
    state = torch.load(ckpt / "state.pt", weights_only=True)
    state = {k: v for k, v in state.items() if k != "replay"} | {"format": "meped_rl.ddpg/1", "has_replay": True}
    for child in ckpt.iterdir():
        shutil.rmtree(child) if child.is_dir() else child.unlink()
    torch.save(state, ckpt / "state.pt")
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(8), batch_size=2)
    rb.extend(TensorDict({"x": torch.zeros(4, 2)}, batch_size=[4]))
    rb.dumps(ckpt / "replay")
    (ckpt / "replay" / "prefetch.pkl").unlink(missing_ok=True)
    storage = ckpt / "replay" / "storage"
    meta = json.loads((storage / "meta.json").read_text())
    meta["evil"] = {"type": "NonTensorStack"}
    (storage / "meta.json").write_text(json.dumps(meta))
    (storage / "evil").mkdir()
    (storage / "evil" / "meta.json").write_text(json.dumps({
        "_type": "<class 'tensordict.tensorclass.NonTensorStack'>", "_format_version": 1,
        "_class": "tensordict:NonTensorStack", "stack_dim": 0, "device": None, "data": "pickle.pkl"}))
    (storage / "evil" / "pickle.pkl").write_bytes(pickle.dumps(_WritesMarker(marker)))


# ---- 1. no load path executes code -------------------------------------------------------------------
def test_a_pickled_replay_entry_is_refused_and_never_run(run):
    marker = run.parent / "marker"
    _old_format_replay_with_pickle(run / "checkpoint", marker)
    with pytest.raises(CheckpointError, match="old format 'meped_rl.ddpg/1'"):
        RECIPE.train(_cfg("collector.total_frames=80", "resume=true"), run)
    assert not marker.exists()


def test_pickles_in_a_current_checkpoint_are_refused_and_never_run(run, trained):
    marker = run.parent / "marker"
    ckpt = run / "checkpoint"
    _old_format_replay_with_pickle(ckpt, marker)  # a replay/ dump planted beside a current checkpoint's files
    for name in ("state.pt", "replay.pt", "manifest.json"):
        shutil.copy(trained / "checkpoint" / name, ckpt / name)
    with pytest.raises(CheckpointError, match="does not list.*replay"):
        RECIPE.train(_cfg("collector.total_frames=80", "resume=true"), run)
    shutil.rmtree(ckpt / "replay")
    (ckpt / "replay.pt").write_bytes(pickle.dumps(_WritesMarker(marker)))  # a replay file that is a pickle
    _rehash(ckpt)
    with pytest.raises(CheckpointError, match="replay.pt' is not a readable checkpoint"):
        RECIPE.train(_cfg("collector.total_frames=80", "resume=true"), run)
    assert not marker.exists()


# ---- 2. no silent data loss --------------------------------------------------------------------------
def _largest_replay_file(ckpt: Path) -> Path:
    files = [f for f in ckpt.rglob("*") if f.is_file() and f.name not in ("state.pt", "manifest.json")]
    return max(files, key=lambda f: f.stat().st_size)


def test_a_truncated_replay_file_is_an_error_naming_it(run):
    victim = _largest_replay_file(run / "checkpoint")
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])
    with pytest.raises(CheckpointError, match=victim.name):
        RECIPE.train(_cfg("collector.total_frames=80", "resume=true"), run)


def test_a_deleted_replay_file_is_an_error_naming_it(run):
    victim = _largest_replay_file(run / "checkpoint")
    victim.unlink()
    with pytest.raises(CheckpointError, match=victim.name):
        RECIPE.train(_cfg("collector.total_frames=80", "resume=true"), run)


def test_a_broken_checkpoint_exits_2_with_one_line_naming_the_file(run, capsys):
    outputs = run.parent / "outputs"
    (outputs / "r").mkdir(parents=True)
    run = run.rename(outputs / "r" / "ddpg")  # where main() looks for run=r
    victim = _largest_replay_file(run / "checkpoint")
    victim.unlink()
    assert RECIPE.main(["--out", str(outputs), "run=r", *TINY_DDPG, "collector.total_frames=80", "resume=true"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("train_ddpg: ") and victim.name in err and "\n" not in err


def test_a_replay_file_that_disagrees_with_the_layout_is_an_error_naming_the_column(run):
    ckpt = run / "checkpoint"
    data = torch.load(ckpt / "replay.pt", weights_only=True)
    del data["columns"]["next/reward"]
    torch.save(data, ckpt / "replay.pt")
    _rehash(ckpt)  # hashes that match: only the layout check can tell
    with pytest.raises(CheckpointError, match="next/reward"):
        RECIPE.train(_cfg("collector.total_frames=80", "resume=true"), run)
    data = torch.load(ckpt / "replay.pt", weights_only=True)
    data["columns"]["next/reward"] = torch.zeros(39, 1)  # one row short of the 40 frames collected
    torch.save(data, ckpt / "replay.pt")
    _rehash(ckpt)
    with pytest.raises(CheckpointError, match=r"column 'next/reward' must be float32 \[40, 1\]"):
        RECIPE.train(_cfg("collector.total_frames=80", "resume=true"), run)


def test_a_consistently_forged_replay_without_a_column_is_refused_before_training(run):
    ckpt = run / "checkpoint"
    data = torch.load(ckpt / "replay.pt", weights_only=True)
    del data["columns"]["next/reward"]
    torch.save(data, ckpt / "replay.pt")
    _edit_state(ckpt, lambda s: s["replay"]["columns"].pop("next/reward"))  # layout, file and hashes agree
    with pytest.raises(CheckpointError, match=r"columns \['next/reward'\] do not match the transitions"):
        RECIPE.train(_cfg("collector.total_frames=80", "resume=true"), run)
    assert read_checkpoint(ckpt)["counters"]["iteration"] == 2  # nothing trained on it, nothing saved


# ---- 3. every field of state.pt is checked -----------------------------------------------------------
@pytest.mark.parametrize(("edit", "field"), [
    (lambda s: s["counters"].update(frames=-20), "counters.frames"),
    (lambda s: s["counters"].update(frames=10**18), "counters.frames"),
    (lambda s: s["counters"].update(updates="4"), "counters.updates"),
    (lambda s: s["counters"].pop("iteration"), r"counters lacks \['iteration'\]"),
    (lambda s: s["counters"].update(iteration=1), "counters.frames must be iteration x frames per batch"),
    (lambda s: s["rng"].update(torch=s["rng"]["torch"][:100]), "rng.torch"),
    (lambda s: s["rng"]["python"]["state"].pop(), "rng.python.state"),
    (lambda s: s["rng"]["env"][0].update(pos=-1), r"rng.env\[0\].pos"),
    (lambda s: s.pop("optimizers"), r"state lacks \['optimizers'\]"),
    (lambda s: s["modules"]["noise"].update(sigma_init=torch.tensor(float("nan"))), "modules.noise.sigma_init"),
    (lambda s: s["config"]["optim"].update(batch_size="many"), "config is not a valid train_ddpg config"),
])
def test_a_nonsense_field_of_state_pt_is_an_error_naming_it(run, edit, field):
    _edit_state(run / "checkpoint", edit)
    with pytest.raises(CheckpointError, match=field):
        read_checkpoint(run / "checkpoint")


@pytest.mark.parametrize("key", ["actor_network_params.core.action_half_range",
                                 "target_actor_network_params.core.action_center",
                                 "value_network_params.core.action_norm.scale"])
def test_resumed_action_bounds_must_be_the_built_models(run, key):
    """Finite, consistently rehashed action-bound buffers x100: the resumed actor would command the joints far past
    their servos' ranges (and the critic would judge actions in another box); refused naming the tensor."""
    _edit_state(run / "checkpoint", lambda s: s["modules"]["loss"].update({key: 100.0 * s["modules"]["loss"][key]}))
    with pytest.raises(CheckpointError, match=rf"checkpoint'?: modules.loss\['{key}'\]\[\d\] .* is .*, the model's "
                                              "action bounds give"):
        RECIPE.train(_cfg("collector.total_frames=80", "resume=true"), run)


def test_resumed_optimiser_hyperparameters_must_be_the_configs(run):
    _edit_state(run / "checkpoint", lambda s: s["optimizers"]["actor"]["param_groups"][0].update(lr=1e6))
    with pytest.raises(CheckpointError, match=r"checkpoint '.*checkpoint': optimizers.actor.param_groups\[0\].lr of "
                                              "optimiser 'actor' is 1000000.0, the config gives 1e-05"):
        RECIPE.train(_cfg("collector.total_frames=80", "resume=true"), run)


def test_resumed_weights_beyond_a_trained_weights_size_name_the_tensor(run):
    key = "value_network_params.core.head.0.weight"
    _edit_state(run / "checkpoint", lambda s: s["modules"]["loss"][key].fill_(1e9))  # finite: read_checkpoint passes it
    with pytest.raises(CheckpointError, match=rf"modules.loss\['{key}'\] holds \|value\| 1000000000.0, beyond the "
                                              "bound 1000000.0"):
        RECIPE.train(_cfg("collector.total_frames=80", "resume=true"), run)


# ---- 4. resume windows -------------------------------------------------------------------------------
def test_a_stop_between_the_two_renames_resumes_from_the_newer_checkpoint(run, capsys):
    older = run.parent / "iteration2"
    shutil.copytree(run / "checkpoint", older)
    RECIPE.train(_cfg("collector.total_frames=60", "resume=true"), run)  # checkpoint of iteration 3
    (run / "checkpoint").rename(run / "checkpoint.tmp")  # the write of iteration 3 stopped after its first rename
    older.rename(run / "checkpoint.old")
    result = RECIPE.train(_cfg("collector.total_frames=80", "resume=true"), run)
    assert "resuming from" in capsys.readouterr().err
    assert (result["iteration"], result["updates"]) == (4, 8)
    assert read_checkpoint(run / "checkpoint")["counters"]["iteration"] == 4
    assert not (run / "checkpoint.tmp").exists() and not (run / "checkpoint.old").exists()


def _csv_rows(run: Path) -> dict[str, list[tuple[int, float]]]:
    rows = {}
    for f in sorted((run / "logs").rglob("*.csv")):
        rows[str(f.relative_to(run))] = [(int(a), float(b)) for a, b in
                                         (line.split(",") for line in f.read_text().splitlines())]
    return rows


def test_resuming_after_a_kill_past_the_last_checkpoint_duplicates_no_log_rows(run):
    kept = run.parent / "iteration2"
    shutil.copytree(run / "checkpoint", kept)
    RECIPE.train(_cfg("collector.total_frames=60", "resume=true"), run)  # iteration 3 logged ...
    shutil.rmtree(run / "checkpoint")
    kept.rename(run / "checkpoint")  # ... but killed before its checkpoint
    logged_before = _csv_rows(run)
    RECIPE.train(_cfg("collector.total_frames=60", "resume=true"), run)  # iteration 3 again
    evals = [json.loads(line)["iteration"] for line in (run / "eval.jsonl").read_text().splitlines()]
    assert evals == [0, 2, 3]
    rows = _csv_rows(run)
    assert rows.keys() == logged_before.keys()
    for name, series in rows.items():
        steps = [s for s, _ in series]
        assert steps == sorted(set(steps)), name  # each step once, in order
        assert series == logged_before[name], name  # and the repeated iteration logged the same values


@pytest.mark.parametrize("change", ["seed=1", "env.variant=meped", "critic.history=3", "optim.actor_lr=1.0e-3",
                                    "critic.twin=true", "optim.policy_delay=2"])
def test_resuming_with_a_different_config_names_the_changed_key(run, change):
    key = change.split("=")[0]
    with pytest.raises(CheckpointError, match=f"different config: {key} "):
        RECIPE.train(_cfg("collector.total_frames=80", "resume=true", change), run)


def test_a_checkpoint_from_before_td3s_options_resumes_as_ddpg(run):
    """A checkpoint whose config lacks critic.twin / optim.policy_delay / target_noise / noise_clip (written before
    they existed) reads as the DDPG it ran: it resumes with those values and refuses a twin critic by name."""
    def drop(state):
        del state["config"]["critic"]["twin"]
        for key in ("policy_delay", "target_noise", "noise_clip"):
            del state["config"]["optim"][key]

    _edit_state(run / "checkpoint", drop)
    config = read_checkpoint(run / "checkpoint")["config"]
    assert config["critic"]["twin"] is False and config["optim"]["policy_delay"] == 1
    assert config["optim"]["target_noise"] == 0.0
    with pytest.raises(CheckpointError, match=r"different config: critic.twin \(False -> True\)"):
        RECIPE.train(_cfg("collector.total_frames=60", "resume=true", "critic.twin=true"), run)
    ddpg = ("critic.twin=false", "optim.policy_delay=1", "optim.target_noise=0.0", "optim.noise_clip=0.1")
    result = RECIPE.train(_cfg("collector.total_frames=60", "resume=true", *ddpg), run)
    assert result["status"] == "done" and result["iteration"] == 3


def test_resuming_a_finished_run_says_there_is_nothing_left(run):
    with pytest.raises(CheckpointError, match="nothing left to do"):
        RECIPE.train(_cfg("collector.total_frames=40", "resume=true"), run)


# ---- 5. exit codes and start-up checks ---------------------------------------------------------------
def _main(tmp_path, *overrides, config=None):
    argv = ["--out", str(tmp_path), "run=t", *TINY_DDPG, *overrides]
    return RECIPE.main(argv if config is None else ["--config", str(config), *argv])


def test_an_exploding_update_exits_3_and_keeps_the_last_good_checkpoint(tmp_path, capsys):
    # the first iteration's 2 updates train the critic only; the actor's first step (lr 1e12) explodes it
    code = _main(tmp_path, "collector.total_frames=200", "collector.warmup_frames=0", "optim.critic_warmup_updates=2",
                 "optim.bc_weight=0.0", "optim.actor_lr=1.0e12", "optim.max_grad_norm=1.0e6")
    err = capsys.readouterr().err
    assert code == 3 and "last good checkpoint kept" in err
    out = tmp_path / "t" / "ddpg"
    kept = read_checkpoint(out / "checkpoint")  # finite weights (read_checkpoint checks them)
    assert kept["counters"]["iteration"] == 1 and not (out / "actor_final.pt").exists()


def test_the_actors_non_finite_omega_error_counts_as_diverged():
    from meped_rl.envs import make_env
    from meped_rl.modules.actor import make_dnn_cpg_actor

    env = make_env("walk", num_envs=1, seed=0, time_limit=0.1)
    actor = make_dnn_cpg_actor(env)
    with torch.no_grad():
        next(actor.core.motion_encoder.parameters()).fill_(float("inf"))  # inf x 0 inputs: NaN omega0
    env.append_transform(actor.make_tensordict_primer())
    td = env.reset()
    with pytest.raises(ValueError, match="omega0 contains non-finite values") as info:
        actor(td)
    assert diverged(info.value)


def test_an_unreadable_actor_checkpoint_exits_2_with_one_line(tmp_path, capsys):
    bad = tmp_path / "actor.pt"
    bad.write_bytes(b"\x00not a checkpoint")
    assert _main(tmp_path, "actor.init=pretrained", f"actor.checkpoint={bad}") == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("train_ddpg: actor.checkpoint:") and str(bad) in err and "\n" not in err


@pytest.mark.parametrize(("scale", "shift"), [(100.0, 0.0), (1.0, 5.0)], ids=["x100", "+5rad"])
def test_a_pretrained_actor_with_action_bounds_outside_the_joint_ranges_exits_2(tmp_path, capsys, scale, shift):
    from meped_rl.assets import actuator_ranges
    from meped_rl.modules import DNNCPG
    from meped_rl.training.pretrain import RunResult, save_checkpoint

    ranges = actuator_ranges()
    core = DNNCPG(num_oscillators=4, action_low=ranges[:, 0].tolist(), action_high=ranges[:, 1].tolist())
    good = save_checkpoint(tmp_path / "good.pt", RunResult("exp9", core, {}, {}, {}))
    forged = forge_action_bounds(good, tmp_path / "forged.pt", scale, shift)
    assert _main(tmp_path, "actor.init=pretrained", f"actor.checkpoint={forged}", "collector.total_frames=20") == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"train_ddpg: actor.checkpoint: {str(forged)!r}") and "\n" not in err
    assert "action bounds of joint FR_hip" in err and "outside the simplified model's actuator range" in err


def test_a_pretraining_checkpoint_with_huge_sizes_is_refused_before_allocating(tmp_path):
    from meped_rl.modules import DNNCPG
    from meped_rl.training.pretrain import CHECKPOINT_FORMAT, load_pretrained_core

    core = DNNCPG()
    config = dict(core.config) | {"mlp_hidden": [10**12]}
    path = tmp_path / "huge.pt"
    torch.save({"format": CHECKPOINT_FORMAT, "kind": "DNNCPG", "config": config, "state_dict": core.state_dict()}, path)
    with pytest.raises(ValueError, match="'mlp_hidden' exceeds the size limit"):
        load_pretrained_core(path)


def test_a_binary_config_file_is_a_clear_error_naming_it(tmp_path, capsys):
    binary = tmp_path / "config.yaml"
    binary.write_bytes(bytes(range(128, 256)) * 4)
    with pytest.raises(ConfigError, match="config.yaml' is not a UTF-8 text"):
        load_config(binary, RECIPE.SCHEMA)
    assert _main(tmp_path, config=binary) == 2
    assert str(binary) in capsys.readouterr().err


def test_a_replay_buffer_smaller_than_the_batch_is_refused_at_start_up(tmp_path, capsys):
    assert _main(tmp_path, "replay_buffer.size=4", "collector.total_frames=40") == 2
    err = capsys.readouterr().err
    assert "replay_buffer.size" in err and "optim.batch_size" in err


def test_a_fresh_run_into_a_used_folder_starts_its_logs_afresh(run):
    before = (run / "eval.jsonl").read_text().splitlines()
    RECIPE.train(_cfg("collector.total_frames=20"), run)  # resume=false: a new run in the same folder
    after = [json.loads(line)["frames"] for line in (run / "eval.jsonl").read_text().splitlines()]
    assert len(before) >= 2 and after == sorted(after) and after[0] == 0 and max(after) <= 20
