"""The torch-only runner: loading both artefact kinds, metadata, stepping, and clear errors."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from meped_rl.assets import ACTUATOR_NAMES
from meped_rl.export._jit import jit_deprecation_acknowledged
from meped_rl.export.metadata import METADATA_FILE, ArtefactError
from meped_rl.export.pipeline import (
    build_metadata,
    deploy_wrapper,
    observation_layout,
    save_exported,
    save_torchscript,
    weights_hash,
)
from meped_rl.export.runner import load_policy
from meped_rl.modules import DNNCPG, ROBOT_STATE_KEYS

RANGES = [[-0.7854, 0.7854], [-0.5236, 1.0472]] * 4
REPO = Path(__file__).resolve().parents[1]


def _core(seed=0):
    torch.manual_seed(seed)
    low, high = zip(*RANGES, strict=True)
    return DNNCPG(num_oscillators=6, motion_hidden=(16,), robot_hidden=(16,), mlp_hidden=(16,),
                  action_low=low, action_high=high).eval()  # fmt: skip


@pytest.fixture(scope="module")
def artefacts(tmp_path_factory):
    d = tmp_path_factory.mktemp("artefacts")
    policy = deploy_wrapper(_core())
    layout = observation_layout(ROBOT_STATE_KEYS)
    paths = {}
    for kind, path in (("torchscript", d / "p.pt"), ("torch.export", d / "p.pt2")):
        meta = build_metadata(policy, kind, layout, ACTUATOR_NAMES, RANGES, 0.02, {"class": "DNNCPG"})
        if kind == "torchscript":
            save_torchscript(policy, path, meta)
        else:
            save_exported(policy, path, meta, 26)
        paths[kind] = path
    return policy, paths


def _inputs(batch, seed=1):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(batch, 26, generator=g) * 0.3
    obs[:, 16] += 1.0  # roughly upright quaternion
    cmd = torch.tensor([[1.0, 0.0, 0.1, 0.0]]).repeat(batch, 1)
    return obs, cmd


@pytest.mark.parametrize("kind", ["torchscript", "torch.export"])
def test_actions_equal_eager_over_steps_and_batches(artefacts, kind):
    policy, paths = artefacts
    runner = load_policy(paths[kind])
    for batch in (1, 5):
        obs, cmd = _inputs(batch)
        s_run, s_eager = runner.initial_state(batch), policy.initial_state(batch)
        for _ in range(20):
            a_run, s_run = runner(obs, cmd, s_run)
            with torch.no_grad():
                a_eager, s_eager = policy(obs, cmd, s_eager)
            torch.testing.assert_close(a_run, a_eager, rtol=0, atol=1e-6)
    # step() carries the state: three steps equal three chained pure calls.
    obs, cmd = _inputs(1)
    runner.reset()
    stepped = [runner.step(obs[0].numpy(), cmd[0].numpy()) for _ in range(3)]
    s = policy.initial_state(1)
    for a in stepped:
        with torch.no_grad():
            ref, s = policy(obs, cmd, s)
        np.testing.assert_allclose(a, ref[0].numpy(), atol=1e-6)
    assert np.all(np.abs(stepped[-1]) <= 1.0472 + 1e-6)


@pytest.mark.parametrize("kind", ["torchscript", "torch.export"])
def test_metadata_round_trips(artefacts, kind):
    policy, paths = artefacts
    meta = load_policy(paths[kind]).metadata
    assert meta["artefact"] == kind
    assert [(f["name"], f["size"]) for f in meta["observation"]] == list(ROBOT_STATE_KEYS)
    assert meta["observation"][0]["unit"].startswith("rad")
    assert meta["joint_names"] == list(ACTUATOR_NAMES) and meta["joint_ranges"] == RANGES
    assert meta["control_period_s"] == 0.02 and meta["cpg_state_shape"] == [6, 2]
    assert meta["weights_sha256"] == weights_hash(policy)
    assert meta["project_version"] == __import__("meped_rl").__version__


def test_weights_hash_sees_any_weight_change():
    a, b = deploy_wrapper(_core(0)), deploy_wrapper(_core(0))
    assert weights_hash(a) == weights_hash(b)
    with torch.no_grad():
        next(b.parameters()).view(-1)[0] += 1e-7
    assert weights_hash(a) != weights_hash(b)


def test_runs_where_torchrl_and_tensordict_cannot_be_imported(artefacts, tmp_path):
    policy, paths = artefacts
    obs, cmd = _inputs(4, seed=3)
    np.save(tmp_path / "obs.npy", obs.numpy())
    np.save(tmp_path / "cmd.npy", cmd.numpy())
    script = textwrap.dedent(
        f"""
        import sys
        BLOCKED = ("torchrl", "tensordict", "mujoco", "dm_control", "pytorch_kinematics", "serial")

        class Blocker:
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in BLOCKED:
                    raise ImportError(f"{{name}} is not installed here")

        sys.meta_path.insert(0, Blocker())
        import numpy as np
        from meped_rl.export.runner import load_policy

        obs, cmd = np.load(r"{tmp_path}/obs.npy"), np.load(r"{tmp_path}/cmd.npy")
        for kind, path in (("ts", r"{paths["torchscript"]}"), ("ep", r"{paths["torch.export"]}")):
            r = load_policy(path)
            r.reset(4)
            acts = [r.step(obs, cmd) for _ in range(10)]
            np.save(rf"{tmp_path}/{{kind}}.npy", np.stack(acts))
        loaded = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
        assert not loaded, loaded
        """
    )
    r = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    s = policy.initial_state(4)
    expected = []
    for _ in range(10):
        with torch.no_grad():
            a, s = policy(obs, cmd, s)
        expected.append(a.numpy())
    for kind in ("ts", "ep"):
        np.testing.assert_allclose(np.load(tmp_path / f"{kind}.npy"), np.stack(expected), atol=1e-6)


def test_wrong_shapes_and_values_name_the_layout(artefacts):
    runner = load_policy(artefacts[1]["torch.export"])
    with pytest.raises(ValueError, match=r"expected \(26,\) or \(B, 26\) laid out as joint_pos\[0:8\] \(rad"):
        runner.step(np.zeros(25), np.zeros(4))
    with pytest.raises(ValueError, match=r"command .* heading\[0:2\]"):
        runner.step(np.zeros(26), np.zeros(3))
    bad = np.zeros(26)
    bad[17] = np.nan
    with pytest.raises(ValueError, match=r"non-finite entries: orientation\[1\]"):
        runner.step(bad, np.zeros(4))
    with pytest.raises(ValueError, match="batch mismatch"):
        runner(np.zeros((2, 26)), np.zeros((3, 4)), runner.initial_state(2))
    runner.reset(3)
    with pytest.raises(ValueError, match="holds a batch of 3"):
        runner.step(np.zeros(26), np.zeros(4))


def test_missing_truncated_and_foreign_files(artefacts, tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_policy(tmp_path / "nope.pt")
    for kind, suffix in (("torchscript", ".pt"), ("torch.export", ".pt2")):
        data = artefacts[1][kind].read_bytes()
        cut = tmp_path / f"cut{suffix}"
        cut.write_bytes(data[: len(data) // 2])
        with pytest.raises(ArtefactError, match="truncated, corrupt"):
            load_policy(cut)
    # A plain checkpoint (state dict) is not an artefact.
    sd = tmp_path / "state_dict.pt"
    torch.save(_core().state_dict(), sd)
    with pytest.raises(ArtefactError, match="cannot load as a torchscript artefact"):
        load_policy(sd)
    # TorchScript without our metadata.
    with jit_deprecation_acknowledged("script"), jit_deprecation_acknowledged("save"):
        torch.jit.save(torch.jit.script(torch.nn.Linear(2, 2)), str(tmp_path / "other.pt"))
    with pytest.raises(ArtefactError, match=f"no {METADATA_FILE}"):
        load_policy(tmp_path / "other.pt")
    # A .pt2 renamed to .pt is refused with the reason.
    renamed = tmp_path / "renamed.pt"
    renamed.write_bytes(artefacts[1]["torch.export"].read_bytes())
    with pytest.raises(ArtefactError):
        load_policy(renamed)


def test_only_the_jit_deprecation_warning_is_silenced(artefacts, tmp_path):
    policy, paths = artefacts
    meta = json.loads(json.dumps(load_policy(paths["torchscript"]).metadata))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any other warning would fail the export
        save_torchscript(policy, tmp_path / "again.pt", meta)
        load_policy(tmp_path / "again.pt")
    with pytest.warns(DeprecationWarning, match="something else"), jit_deprecation_acknowledged("script"):
        warnings.warn("something else is deprecated", DeprecationWarning, stacklevel=1)
