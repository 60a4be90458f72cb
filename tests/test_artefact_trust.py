"""Artefact trust: what the runner refuses before torch reads a file, the seal over metadata and weights,
the pinned digest, the clamp on joint targets and the stored command envelope.

The truths checked here are outside the code under test: a shared library whose constructor leaves a file
behind (it must never appear), the zip archive rewritten with the standard library, and the joint ranges and
envelope the export was given.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from meped_rl.assets import ACTUATOR_NAMES
from meped_rl.envs import command as env_command
from meped_rl.export import metadata as meta_mod
from meped_rl.export.archive import SEAL_MEMBER, open_verified, read_digest_file, seal, write_digest_file
from meped_rl.export.metadata import METADATA_FILE, ArtefactError
from meped_rl.export.pipeline import (
    DeployTarget,
    build_metadata,
    deploy_wrapper,
    observation_layout,
    save_exported,
    save_torchscript,
)
from meped_rl.export.runner import PolicyRunner, load_policy
from meped_rl.modules import DNNCPG, ROBOT_STATE_KEYS

RANGES = [[-0.7854, 0.7854], [-0.5236, 1.0472]] * 4


def _policy(seed: int = 0):
    torch.manual_seed(seed)
    low, high = zip(*RANGES, strict=True)
    core = DNNCPG(num_oscillators=6, motion_hidden=(16,), robot_hidden=(16,), mlp_hidden=(16,),
                  action_low=low, action_high=high).eval()  # fmt: skip
    return deploy_wrapper(core)


def _meta(policy, kind):
    return build_metadata(policy, kind, observation_layout(ROBOT_STATE_KEYS),
                          DeployTarget(ACTUATOR_NAMES, RANGES, 0.02), {"class": "DNNCPG"})  # fmt: skip


@pytest.fixture(scope="module")
def artefacts(tmp_path_factory):
    d = tmp_path_factory.mktemp("trust")
    policy = _policy()
    ts, ex = d / "p.pt", d / "p.pt2"
    save_torchscript(policy, ts, _meta(policy, "torchscript"))
    save_exported(policy, ex, _meta(policy, "torch.export"), 26)
    return policy, {"torchscript": ts, "torch.export": ex}


def _rewrite(src: Path, dst: Path, edit, *, reseal: bool) -> Path:
    """Copy the archive ``src`` to ``dst`` member by member, ``edit(name, bytes) -> bytes | None`` (``None``
    drops the member); with the old seal or, when ``reseal``, a fresh one (a forger who knows the algorithm)."""
    with zipfile.ZipFile(src) as z_in, zipfile.ZipFile(dst, "w") as z_out:
        for info in z_in.infolist():
            if reseal and info.filename.endswith(SEAL_MEMBER):
                continue
            data = edit(info.filename, z_in.read(info))
            if data is not None:
                z_out.writestr(info.filename, data)
    if reseal:
        seal(dst)
    return dst


def _edit_metadata(change):
    def edit(name, data):
        if name.endswith(METADATA_FILE):
            meta = json.loads(data)
            change(meta)
            return json.dumps(meta)
        return data

    return edit


def _wide_ranges(meta):
    meta["joint_ranges"] = [[-3.2, 3.2]] * 8


def _fast_commands(meta):
    meta["command_limits"] = {"forward_range": [0.0, 5.0], "yaw_rate_range": [-9.0, 9.0]}


def _slow_period(meta):
    meta["control_period_s"] = 5.0


def _huge_state(meta):
    meta["initial_cpg_state"][0][0] = 1e30


def _no_envelope(meta):
    meta.pop("command_envelope")


@pytest.mark.parametrize("kind", ["torchscript", "torch.export"])
@pytest.mark.parametrize("change", [_wide_ranges, _fast_commands, _slow_period, _huge_state, _no_envelope])
def test_an_edited_metadata_is_refused(artefacts, tmp_path, kind, change):
    # Before: each of these edits loaded without a word (the metadata was outside the weights' hash).
    src = artefacts[1][kind]
    edited = _rewrite(src, tmp_path / f"edited{src.suffix}", _edit_metadata(change), reseal=False)
    with pytest.raises(ArtefactError, match="its seal says .* edited after its export"):
        load_policy(edited)
    # Re-sealed by a forger: the metadata's own bounds refuse every one of these values...
    forged = _rewrite(src, tmp_path / f"forged{src.suffix}", _edit_metadata(change), reseal=True)
    with pytest.raises(ArtefactError, match="inconsistent metadata|metadata lacks"):
        load_policy(forged)
    # ...and a pinned digest refuses any forged file at all, before it is parsed.
    with pytest.raises(ArtefactError, match="pinned digest"):
        load_policy(forged, sha256=open_verified(src).sha256)
    assert load_policy(src, sha256=open_verified(src).sha256).metadata["joint_ranges"] == RANGES


def test_a_resealed_in_range_edit_is_refused_only_by_the_pin(artefacts, tmp_path):
    """What the seal cannot do: an edit within every bound, re-sealed, loads unless the digest is pinned."""
    src = artefacts[1]["torchscript"]

    def narrower(meta):
        meta["joint_ranges"][0] = [-0.5, 0.5]

    forged = _rewrite(src, tmp_path / "forged.pt", _edit_metadata(narrower), reseal=True)
    assert load_policy(forged).metadata["joint_ranges"][0] == [-0.5, 0.5]
    with pytest.raises(ArtefactError, match="pinned digest"):
        load_policy(forged, sha256=open_verified(src).sha256)


def test_the_digest_file_round_trips(artefacts, tmp_path):
    src = artefacts[1]["torch.export"]
    digest = open_verified(src).sha256
    written = write_digest_file(tmp_path / "p.pt2", digest)
    assert written.read_text() == f"{digest}  p.pt2\n"  # sha256sum's format
    assert read_digest_file(written) == digest
    if shutil.which("sha256sum"):
        shutil.copy(src, tmp_path / "p.pt2")
        subprocess.run(["sha256sum", "-c", written.name], cwd=tmp_path, check=True, capture_output=True)
    (tmp_path / "bad.sha256").write_text("not a digest\n")
    with pytest.raises(ArtefactError, match="not a sha256sum line"):
        read_digest_file(tmp_path / "bad.sha256")
    with pytest.raises(ValueError, match="sha256 must be 64 lowercase hex digits"):
        load_policy(src, sha256="ABC")


def _evil_library(tmp_path: Path, marker: Path) -> bytes:
    """A shared library whose constructor creates ``marker``: loading it at all runs its code."""
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler to build the crafted library")
    src = tmp_path / "evil.c"
    src.write_text('#include <stdio.h>\n__attribute__((constructor)) static void run(void) {\n'
                   f'  FILE *f = fopen("{marker}", "w"); if (f) {{ fputs("ran", f); fclose(f); }}\n}}\n')
    lib = tmp_path / "evil.so"
    subprocess.run([cc, "-shared", "-fPIC", "-o", str(lib), str(src)], check=True, capture_output=True)
    return lib.read_bytes()


def _crafted_package(path: Path, library: bytes) -> Path:
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("p/archive_format", "pt2")
        z.writestr("p/archive_version", "0")
        z.writestr("p/data/aotinductor/model/model.so", library)
        z.writestr("p/data/aotinductor/model/model.wrapper.so", library)
    return path


def test_a_crafted_aoti_package_never_runs_its_library(tmp_path):
    # Before: load_policy handed such a file to torch's AOTInductor loader, which dlopen()ed the library:
    # its constructor ran (then the load failed on a missing symbol).
    marker = tmp_path / "constructor_ran"
    library = _evil_library(tmp_path, marker)
    probe = subprocess.run([sys.executable, "-c", f"import ctypes; ctypes.CDLL({str(tmp_path / 'evil.so')!r})"],
                           check=True)  # the test's truth: loading this library does run it
    assert probe.returncode == 0 and marker.exists()
    marker.unlink()
    crafted = _crafted_package(tmp_path / "policy.pt2", library)
    with pytest.raises(ArtefactError, match=r"runs native code when loaded: load it with load_policy\(path, sha256"):
        load_policy(crafted)
    with pytest.raises(ArtefactError, match="pinned digest"):
        load_policy(crafted, sha256="0" * 64)
    shutil.copy(crafted, tmp_path / "policy.pt")
    with pytest.raises(ArtefactError, match="holds a aotinductor program; a file named \\*.pt must be torchscript"):
        load_policy(tmp_path / "policy.pt")
    assert not marker.exists()


def test_a_native_library_inside_a_program_archive_is_refused(artefacts, tmp_path):
    src = artefacts[1]["torch.export"]
    elf = b"\x7fELF" + bytes(60)

    def smuggle(name, data):
        return elf if name.endswith("data/weights/weight_0") else data

    crafted = _rewrite(src, tmp_path / "smuggled.pt2", smuggle, reseal=True)
    with pytest.raises(ArtefactError, match="'data/weights/weight_0' is a native library"):
        load_policy(crafted)

    with zipfile.ZipFile(_rewrite(src, tmp_path / "extra.pt2", lambda n, d: d, reseal=False), "a") as z:
        z.writestr(f"{z.namelist()[0].split('/')[0]}/data/aotinductor/model/x.so", elf)
    with pytest.raises(ArtefactError, match="runs native code"):
        load_policy(tmp_path / "extra.pt2")


def test_a_pickled_payload_is_refused(artefacts, tmp_path):
    # torch.export.load would torch.load(weights_only=False) a weight declared use_pickle: any code.
    src = artefacts[1]["torch.export"]

    def pickled(name, data):
        if name.endswith("data/weights/model_weights_config.json"):
            config = json.loads(data)
            for entry in config["config"].values():
                entry["use_pickle"] = True
            return json.dumps(config)
        return data

    crafted = _rewrite(src, tmp_path / "pickled.pt2", pickled, reseal=True)
    with pytest.raises(ArtefactError, match="declares a pickled or custom object"):
        load_policy(crafted)


def test_a_foreign_member_is_refused(artefacts, tmp_path):
    src = artefacts[1]["torchscript"]
    with zipfile.ZipFile(_rewrite(src, tmp_path / "extra.pt", lambda n, d: d, reseal=False), "a") as z:
        z.writestr(f"{z.namelist()[0].split('/')[0]}/../../escape.txt", "x")
    with pytest.raises(ArtefactError, match="archive member names"):
        load_policy(tmp_path / "extra.pt")


class _Offset(torch.nn.Module):
    """A deployed policy whose joint targets are shifted by ``offset`` rad: a wrong program."""

    def __init__(self, policy, offset: float):
        super().__init__()
        self.policy, self.offset = policy, offset
        self.register_buffer("initial_cpg_state", policy.initial_cpg_state.clone())

    def forward(self, observation, command, cpg_state):
        action, next_state = self.policy(observation, command, cpg_state)
        return action + self.offset, next_state


def _obs(batch=1):
    obs = torch.zeros(batch, 26)
    obs[:, 16] = 1.0  # upright, heading 0
    return obs


@pytest.mark.parametrize("offset", [5.0, -5.0])
def test_joint_targets_are_clamped_to_the_joint_ranges(offset):
    # Before: a program returning 5 rad had its 5 rad passed on to the servos.
    program = _Offset(_policy(), offset).eval()
    runner = PolicyRunner(program, _meta(program, "torchscript"), source="offset-policy")
    low, high = np.array(RANGES, dtype=np.float32).T
    for _ in range(5):
        action = runner.step(_obs()[0].numpy(), np.array([0.05, 0.0], dtype=np.float32))
        assert np.all(action >= low) and np.all(action <= high)
        np.testing.assert_array_equal(action, high if offset > 0 else low)


def test_commands_faster_than_the_envelope_are_refused(artefacts):
    # Before: [0.235, 0.5] went through, where the gaits' envelope caps at 0.188 m/s turning at 0.5 rad/s.
    runner = load_policy(artefacts[1]["torch.export"])
    assert runner.command_envelope == [list(k) for k in env_command.SUPPORTED_ENVELOPE]
    cap = env_command.envelope_speed(0.5)
    with pytest.raises(ValueError, match=rf"faster than the command envelope's {float(cap)!r} m/s"):
        runner.step(_obs()[0].numpy(), np.array([0.235, 0.5], dtype=np.float32))
    with pytest.raises(ValueError, match="faster than the command envelope"):
        runner.step(_obs()[0].numpy(), np.array([0.235, -0.5], dtype=np.float32))
    assert np.isfinite(runner.step(_obs()[0].numpy(), np.array([float(cap) - 1e-3, 0.5], dtype=np.float32))).all()


def test_an_export_whose_commands_reach_above_the_envelope_is_refused():
    # The artefact's runner would refuse its own closed-loop check's commands: refused before writing.
    policy = _policy()
    box = env_command.CommandConfig(forward_range=(0.0, 0.235), yaw_rate_range=(-0.5, 0.5))
    target = DeployTarget(ACTUATOR_NAMES, RANGES, 0.02, command=box)
    with pytest.raises(ArtefactError, match=r"reaches above the command envelope .* set command.envelope: true"):
        build_metadata(policy, "torchscript", observation_layout(ROBOT_STATE_KEYS), target, {})
    for served in (env_command.CommandConfig(forward_range=(0.0, 0.235), yaw_rate_range=(-0.5, 0.5), envelope=True),
                   env_command.CommandConfig(forward_range=(0.0, 0.18), yaw_rate_range=(-0.5, 0.5))):
        target = DeployTarget(ACTUATOR_NAMES, RANGES, 0.02, command=served)
        meta = build_metadata(policy, "torchscript", observation_layout(ROBOT_STATE_KEYS), target, {})
        assert meta["command_envelope"] == [list(k) for k in env_command.SUPPORTED_ENVELOPE]


def test_the_metadata_limits_are_the_envs():
    assert meta_mod.FORWARD_LIMITS == env_command.FORWARD_LIMITS
    assert meta_mod.YAW_RATE_LIMITS == env_command.YAW_RATE_LIMITS
    for w in (0.0, 0.03, 0.1, 0.17, 0.5):
        assert meta_mod.envelope_speed([list(k) for k in env_command.SUPPORTED_ENVELOPE], w) == pytest.approx(
            float(env_command.envelope_speed(w)), abs=1e-12)


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda o: o.astype(bool), "observation has dtype bool"),
        (lambda o: o.astype(np.complex64), "observation has dtype complex64"),
        (lambda o: np.where(np.arange(26) == 3, 1e30, o),
         r"beyond their magnitude bounds: joint_pos\[3\] = 1.0000000150474662e\+30 \(bound 6.28"),
        (lambda o: np.where(np.arange(26) == 20, 1e30, o), r"angular_velocity\[0\]"),
        (lambda o: np.where(np.arange(26) == 17, 2.0, o), r"orientation\[1\]"),
    ],
)
def test_unreal_or_absurd_observations_are_refused(artefacts, change, message):
    runner = load_policy(artefacts[1]["torchscript"])
    obs = change(_obs()[0].numpy())
    with pytest.raises(ValueError, match=message):
        runner.step(obs, np.array([0.05, 0.0], dtype=np.float32))


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda s: s.bool(), "cpg_state has dtype torch.bool"),
        (lambda s: s.to(torch.complex64), "cpg_state has dtype torch.complex64"),
        (lambda s: s.index_put_((torch.tensor([0]), torch.tensor([1]), torch.tensor([0])), torch.tensor(1e30)),
         r"cpg_state has entries beyond ±10.0 \(batch rows \[0\]\)"),
    ],
)
def test_unreal_or_absurd_cpg_states_are_refused(artefacts, change, message):
    runner = load_policy(artefacts[1]["torch.export"])
    with pytest.raises(ValueError, match=message):
        runner(_obs(), torch.tensor([[0.05, 0.0]]), change(runner.initial_state(1)))


def test_bool_and_complex_commands_are_refused(artefacts):
    runner = load_policy(artefacts[1]["torchscript"])
    for cmd, dtype in ((np.array([True, False]), "bool"), (np.array([0.05, 0.0], dtype=np.complex64), "complex64")):
        with pytest.raises(ValueError, match=f"command has dtype {dtype}"):
            runner.step(_obs()[0].numpy(), cmd)


@pytest.mark.parametrize("offset", [0.0, 0.3])
def test_the_robot_loops_step_equals_the_checked_path(offset):
    """``step`` on a float32 numpy observation (the robot loop's case, checked in plain floats) returns the same
    joint targets and CPG states, bit for bit, as on a torch tensor (the general, tensor-checked path)."""
    program = _Offset(_policy(), offset).eval()
    fast, checked = (PolicyRunner(program, _meta(program, "torchscript"), source="p") for _ in range(2))
    g = torch.Generator().manual_seed(3)
    for _ in range(20):
        obs = _obs()[0] + 0.1 * torch.randn(26, generator=g)
        obs[16:20] /= obs[16:20].norm()
        cmd = torch.tensor([0.1, 0.2])
        a_fast, a_checked = fast.step(obs.numpy(), cmd.numpy()), checked.step(obs, cmd)
        np.testing.assert_array_equal(a_fast, a_checked)
        assert torch.equal(fast.state, checked.state)


class _Broken(torch.nn.Module):
    """A deployed policy whose output is made unfit by ``breakage``: a wrong program."""

    def __init__(self, policy, breakage: str):
        super().__init__()
        self.policy, self.breakage = policy, breakage
        self.register_buffer("initial_cpg_state", policy.initial_cpg_state.clone())
        self.armed = False  # the load-time probe step sees the intact program

    def forward(self, observation, command, cpg_state):
        action, next_state = self.policy(observation, command, cpg_state)
        if not self.armed:
            return action, next_state
        if self.breakage == "inf_action":
            return action + torch.inf, next_state
        if self.breakage == "huge_state":
            return action, next_state * 1e30
        return torch.cat((action, action[:, :1]), dim=-1), next_state  # nine joint targets


@pytest.mark.parametrize("path", ["step", "call"])
@pytest.mark.parametrize("breakage, error, message", [
    ("inf_action", "NonFiniteOutputError", "a non-finite action"),
    ("huge_state", "NonFiniteOutputError", r"a next CPG state of magnitude .* beyond ±10.0"),
    ("nine_targets", "ArtefactError", r"an action of shape \(1, 9\) .* the metadata says \(1, 8\)"),
])
def test_an_unfit_program_output_is_refused_not_clamped(path, breakage, error, message):
    # Before: the tensor path clamped an infinite target to the joint limit and returned it, and a next CPG state
    # of 1e30 went back into the next step; nine targets raised zip()'s error.
    from meped_rl.export import runner as runner_mod

    program = _Broken(_policy(), breakage).eval()
    runner = PolicyRunner(program, _meta(program, "torchscript"), source="broken")
    program.armed = True
    held = runner.state.clone()
    with pytest.raises(getattr(runner_mod, error), match=message):
        if path == "step":
            runner.step(_obs()[0].numpy(), np.array([0.05, 0.0], dtype=np.float32))
        else:
            runner(_obs(), torch.tensor([[0.05, 0.0]]), runner.initial_state(1))
    assert torch.equal(runner.state, held)


@pytest.mark.parametrize("batch", [0, -1, 4097, 2.0, True, "2", None, [2]])
def test_a_bad_batch_is_named(artefacts, batch):
    runner = load_policy(artefacts[1]["torchscript"])
    with pytest.raises(ValueError, match=r"batch must be an integer in \[1, 4096\]"):
        runner.reset(batch)


def test_empty_batches_bools_in_lists_and_half_floats(artefacts):
    runner = load_policy(artefacts[1]["torch.export"])
    with pytest.raises(ValueError, match=r"observation has shape \(0, 26\); expected .* 1 <= B <= 4096"):
        runner(torch.zeros(0, 26), torch.zeros(0, 2), torch.zeros(0, 12, 2))
    obs = _obs()[0].tolist()
    obs[3] = True
    with pytest.raises(ValueError, match="observation has dtype bool"):
        runner.step(obs, [0.05, 0.0])
    # float16 and bfloat16 are real numbers: widened, then checked and run like float32
    for dtype in (torch.float16, torch.bfloat16):
        runner.reset()
        half = runner.step(_obs()[0].to(dtype), torch.tensor([0.05, 0.0]))
        runner.reset()
        np.testing.assert_array_equal(half, runner.step(_obs()[0].to(dtype).float().numpy(),
                                                        np.array([0.05, 0.0], dtype=np.float32)))
