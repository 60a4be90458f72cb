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
from meped_rl.export.archive import read_digest_file
from meped_rl.export.metadata import METADATA_FILE, ArtefactError
from meped_rl.export.pipeline import (
    DeployTarget,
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
        meta = build_metadata(policy, kind, layout, DeployTarget(ACTUATOR_NAMES, RANGES, 0.02), {"class": "DNNCPG"})
        if kind == "torchscript":
            save_torchscript(policy, path, meta)
        else:
            save_exported(policy, path, meta, 26)
        paths[kind] = path
    return policy, paths


def _inputs(batch, seed=1):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(batch, 26, generator=g) * 0.3
    obs[:, 16] += 1.0  # roughly upright quaternion, normalised
    obs[:, 16:20] /= obs[:, 16:20].norm(dim=1, keepdim=True)
    cmd = torch.tensor([[0.05, 0.1]]).repeat(batch, 1)  # [v_forward (m/s), yaw_rate (rad/s)]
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
    with pytest.raises(ValueError,
                       match=r"expected \(26,\) or \(B, 26\) with 1 <= B <= 4096, laid out as joint_pos\[0:8\] \(rad"):
        runner.step(np.zeros(25), np.zeros(2))
    with pytest.raises(ValueError, match=r"command .* v_forward\[0:1\]"):
        runner.step(np.zeros(26), np.zeros(3))
    bad = np.zeros(26)
    bad[17] = np.nan
    with pytest.raises(ValueError, match=r"non-finite entries: orientation\[1\]"):
        runner.step(bad, np.zeros(2))
    with pytest.raises(ValueError, match="batch mismatch"):
        runner(np.zeros((2, 26)), np.zeros((3, 2)), runner.initial_state(2))
    runner.reset(3)
    with pytest.raises(ValueError, match="holds a batch of 3"):
        runner.step(np.zeros(26), np.zeros(2))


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
    with pytest.raises(ArtefactError, match="'.format_version' is not one a torchscript artefact holds"):
        load_policy(sd)
    # TorchScript without our metadata (and so without the seal over it).
    with jit_deprecation_acknowledged("script"), jit_deprecation_acknowledged("save"):
        torch.jit.save(torch.jit.script(torch.nn.Linear(2, 2)), str(tmp_path / "other.pt"))
    with pytest.raises(ArtefactError, match=f"no {METADATA_FILE}|no extra/meped_rl_integrity.json"):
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


def _meta(policy, kind="torchscript", **changes):
    meta = build_metadata(policy, kind, observation_layout(ROBOT_STATE_KEYS),
                          DeployTarget(ACTUATOR_NAMES, RANGES, 0.02), {"class": "DNNCPG"})  # fmt: skip
    meta.update(changes)
    return meta


def _save(policy, path, meta):
    if path.suffix == ".pt2":
        return save_exported(policy, path, meta, 26)
    return save_torchscript(policy, path, meta)


def _member_offset(path, member_suffix):
    """File offset of the data of the largest zip member whose name ends with ``member_suffix``."""
    import zipfile

    with zipfile.ZipFile(path) as z:
        info = max((i for i in z.infolist() if member_suffix in i.filename), key=lambda i: i.file_size)
    raw = path.read_bytes()
    name_len = int.from_bytes(raw[info.header_offset + 26 : info.header_offset + 28], "little")
    extra_len = int.from_bytes(raw[info.header_offset + 28 : info.header_offset + 30], "little")
    return info.header_offset + 30 + name_len + extra_len, info.file_size


@pytest.mark.parametrize("kind, member", [("torchscript", "/data/"), ("torch.export", "/data/weights/weight_")])
def test_a_flipped_byte_in_the_weights_is_refused(artefacts, tmp_path, kind, member):
    # Before: the artefact loaded and gave different actions for about half of such flips.
    src = artefacts[1][kind]
    offset, size = _member_offset(src, member)
    for k, at in enumerate((offset + size // 2, offset + size - 1)):
        raw = bytearray(src.read_bytes())
        raw[at] ^= 0x04
        bad = tmp_path / f"flip{k}{src.suffix}"
        bad.write_bytes(bytes(raw))
        with pytest.raises(ArtefactError, match="fails its CRC-32 check"):
            load_policy(bad)


@pytest.mark.parametrize("suffix", [".pt", ".pt2"])
def test_weights_that_do_not_match_weights_sha256_are_refused(tmp_path, suffix):
    kind = "torchscript" if suffix == ".pt" else "torch.export"
    policy, other = deploy_wrapper(_core(0)), deploy_wrapper(_core(1))
    # The metadata of one export written with the weights of another, and a made-up hash.
    _save(other, tmp_path / f"swapped{suffix}", _meta(policy, kind))
    with pytest.raises(ArtefactError, match="weights hash to .* weights_sha256 says"):
        load_policy(tmp_path / f"swapped{suffix}")
    _save(policy, tmp_path / f"made_up{suffix}", _meta(policy, kind, weights_sha256="0" * 64))
    with pytest.raises(ArtefactError, match="weights_sha256 says 0000"):
        load_policy(tmp_path / f"made_up{suffix}")


def _inverted(meta):
    meta["joint_ranges"][3] = [1.0, -1.0]


def _nan_range(meta):
    meta["joint_ranges"][0] = [float("nan"), 1.0]


def _nan_initial_state(meta):
    meta["initial_cpg_state"][2][1] = float("nan")


def _obs_size(meta):
    meta["observation"][0]["size"] = 7


def _duplicate_field(meta):
    meta["observation"][1]["name"] = meta["observation"][0]["name"]


def _seven_joints(meta):
    meta["joint_names"], meta["joint_ranges"] = meta["joint_names"][:7], meta["joint_ranges"][:7]


def _forward_range(meta):
    meta["command_limits"]["forward_range"] = [0.1, 0.02]


@pytest.mark.parametrize(
    "mutate, message",
    [
        (_inverted,
         r"joint_ranges must be finite \[low, high\] with -pi <= low < high <= pi rad: BR_knee \[1.0, -1.0\]"),
        (_nan_range, r"low < high <= pi rad: FR_hip \[nan, 1.0\]"),
        (lambda m: m.update(control_period_s=-0.02), r"control_period_s must be a number in \(0, 0.1\] s, got -0.02"),
        (lambda m: m.update(control_period_s=float("inf")), "control_period_s must be a number in"),
        (lambda m: m.update(control_period_s=5.0), r"control_period_s must be a number in \(0, 0.1\] s, got 5.0"),
        (_nan_initial_state, "initial_cpg_state must be 6 finite"),
        (lambda m: m.update(cpg_state_shape=[6, 3]), r"cpg_state_shape must be \[n >= 1, 2\]"),
        (_obs_size, "does not run on the metadata's layouts"),
        (_duplicate_field, "repeats field names"),
        (_seven_joints, r"action of shape \(1, 8\) .* metadata says 7 joints"),
        (_forward_range, r"forward_range must be finite with 0.0 <= low <= high <= 0.3 m/s, got \[0.1, 0.02\]"),
        (lambda m: m.update(format_version=1), "v1; this runner reads 'meped_rl.policy' v3 only: re-export"),
        (lambda m: m.pop("command_limits"), "metadata lacks command_limits"),
    ],
)
def test_inconsistent_metadata_is_refused_on_load(tmp_path, mutate, message):
    # Before: inverted ranges, a negative period, a NaN initial state and a wrong action width loaded,
    # and step() then returned NaN actions or actions for the wrong joints without an error.
    policy = deploy_wrapper(_core())
    meta = _meta(policy)
    mutate(meta)
    _save(policy, tmp_path / "bad.pt", meta)
    with pytest.raises(ArtefactError, match=message):
        load_policy(tmp_path / "bad.pt")


def test_build_metadata_refuses_what_the_runner_would():
    with pytest.raises(ArtefactError, match="low < high"):
        build_metadata(deploy_wrapper(_core()), "torchscript", observation_layout(ROBOT_STATE_KEYS),
                       DeployTarget(ACTUATOR_NAMES, [[1.0, -1.0]] * 8, 0.02), {})  # fmt: skip


def test_non_finite_cpg_state_is_refused(artefacts):
    runner = load_policy(artefacts[1]["torchscript"])
    obs, cmd = _inputs(2)
    state = runner.initial_state(2)
    state[1, 3, 0] = float("nan")
    with pytest.raises(ValueError, match=r"cpg_state has non-finite entries \(batch rows \[1\]\)"):
        runner(obs, cmd, state)


class _NaNWhenTilted(torch.nn.Module):
    """A deployed policy that breaks (NaN action) when orientation[1] exceeds 0.5."""

    def __init__(self, policy):
        super().__init__()
        self.policy = policy
        self.register_buffer("initial_cpg_state", policy.initial_cpg_state.clone())

    def forward(self, observation, command, cpg_state):
        action, next_state = self.policy(observation, command, cpg_state)
        return torch.where(observation[:, 17:18] > 0.5, torch.nan, action), next_state


def test_a_non_finite_action_is_never_returned():
    from meped_rl.export.runner import NonFiniteOutputError, PolicyRunner

    program = _NaNWhenTilted(deploy_wrapper(_core())).eval()
    runner = PolicyRunner(program, _meta(program), source="nan-policy")
    obs, cmd = _inputs(1)
    obs[0, 17] = 0.0
    runner.step(obs[0].numpy(), cmd[0].numpy())  # finite: fine
    held = runner.state.clone()
    obs[0, 17] = 0.9
    with pytest.raises(NonFiniteOutputError, match="non-finite action .* no joint target is returned"):
        runner.step(obs[0].numpy(), cmd[0].numpy())
    torch.testing.assert_close(runner.state, held, rtol=0, atol=0)  # the held state is not advanced


@pytest.mark.parametrize(
    "command, why",
    [
        ([1e6, 0.0], r"v_forward 1e\+06 m/s outside forward_range \[0.0, 0.235\] m/s"),
        ([-0.01, 0.0], "v_forward -0.01 m/s outside forward_range"),
        ([0.05, 2.0], r"yaw_rate 2.0 rad/s outside yaw_rate_range \[-0.5, 0.5\] rad/s"),
        ([0.05, -0.6], "yaw_rate -0.6 rad/s outside yaw_rate_range"),
    ],
)
def test_commands_the_env_would_refuse_are_refused(artefacts, command, why):
    # Before: a 1e6 m/s command went through to the policy.
    runner = load_policy(artefacts[1]["torch.export"])
    assert runner.metadata["command_limits"] == {"forward_range": [0.0, 0.235], "yaw_rate_range": [-0.5, 0.5]}
    obs, _ = _inputs(1)
    with pytest.raises(ValueError, match=why):
        runner.step(obs[0].numpy(), np.array(command))
    # the limits themselves, as float32, are accepted, up to the envelope's speed at the yaw rate
    for limit in ([0.0, -0.5], [0.235, 0.0], [0.188, 0.5], [0.188, -0.5]):
        assert np.isfinite(runner.step(obs[0].numpy(), np.array(limit, dtype=np.float32))).all()


def test_load_sets_the_thread_count(artefacts):
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        load_policy(artefacts[1]["torchscript"])
        assert torch.get_num_threads() == 1  # one thread unless told otherwise
        load_policy(artefacts[1]["torchscript"], threads=None)
        assert torch.get_num_threads() == 1
        torch.set_num_threads(2)
        load_policy(artefacts[1]["torch.export"], threads=None)
        assert torch.get_num_threads() == 2  # None leaves torch's setting alone
        with pytest.raises(ValueError, match="threads must be an integer >= 1"):
            load_policy(artefacts[1]["torchscript"], threads=0)
    finally:
        torch.set_num_threads(before)


@pytest.mark.slow  # the AOTInductor build compiles C++ (about 30 s here)
def test_aoti_package_steps_like_the_eager_policy(artefacts, tmp_path):
    from meped_rl.export.runner import compile_aoti_package

    policy, paths = artefacts
    pkg = compile_aoti_package(paths["torch.export"], tmp_path / "p_aoti.pt2")
    with pytest.raises(ArtefactError, match="runs native code when loaded"):
        load_policy(pkg)  # the package's library is loaded only against the digest its build wrote
    runner = load_policy(pkg, sha256=read_digest_file(f"{pkg}.sha256"))
    assert runner.metadata["artefact"] == "aotinductor"
    assert runner.metadata["weights_sha256"] == load_policy(paths["torch.export"]).metadata["weights_sha256"]
    obs, cmd = _inputs(1)
    state = policy.initial_state(1)
    for _ in range(50):
        with torch.no_grad():
            ref, state = policy(obs, cmd, state)
        np.testing.assert_allclose(runner.step(obs[0].numpy(), cmd[0].numpy()), ref[0].numpy(), atol=1e-5)
    (tmp_path / "ts.pt2").write_bytes(paths["torchscript"].read_bytes())
    with pytest.raises(ArtefactError, match="holds a torchscript program; a file named"):
        compile_aoti_package(tmp_path / "ts.pt2", tmp_path / "x.pt2")
    assert not (tmp_path / "x.pt2").exists()


def _yawed(obs, psi):
    """``obs`` with its orientation (entries 16:20, after joint_pos and joint_pos_delta) a yaw of ``psi``."""
    out = obs.clone()
    out[:, 16:20] = torch.tensor([np.cos(psi / 2), 0.0, 0.0, np.sin(psi / 2)], dtype=torch.float32)
    return out


def test_heading_hold_steps_like_the_loop_in_front_of_the_eager_policy(artefacts):
    from meped_rl.modules.heading_hold import HeadingHold

    policy, paths = artefacts
    runner = load_policy(paths["torchscript"])
    hold = runner.enable_heading_hold(k_p=1.5, k_i=0.3)
    assert (hold.k_p, hold.k_i, hold.low, hold.high) == (1.5, 0.3, *runner.yaw_rate_range)
    reference = HeadingHold(0.02, 1.5, 0.3, runner.yaw_rate_range)
    obs, cmd = _inputs(1)
    runner.reset()
    s, h = policy.initial_state(1), reference.initial_state(_yawed(obs, 0.4)[:, 16:20])
    for k in range(6):  # the robot turns right of the target: the loop asks for more yaw rate
        o = _yawed(obs, 0.4 - 0.05 * k)
        a = runner.step(o[0].numpy(), cmd[0].numpy())
        with torch.no_grad():
            held, h = reference(cmd, o[:, 16:20], h)
            ref, s = policy(o, held, s)
        np.testing.assert_allclose(a, ref[0].numpy(), atol=1e-6)
        assert float(held[0, 1]) > float(cmd[0, 1]) or k == 0
    # a command the artefact refuses is refused before the loop, which keeps its state
    state = runner._hold_state.clone()
    with pytest.raises(ValueError, match="yaw_rate"):
        runner.step(obs[0].numpy(), np.array([0.05, 3.0], dtype=np.float32))
    assert torch.equal(runner._hold_state, state)
    with pytest.raises(ValueError, match="batch mismatch"):  # checked before the loop, as without it
        runner.step(torch.cat([obs, obs]), cmd)
    runner.reset()  # a new episode: the target restarts at the next step's heading (1 rad, not the old target)
    first = runner.step(_yawed(obs, 1.0)[0].numpy(), cmd[0].numpy())
    e = 0.1 * 0.02  # the first step's error: the target moved by the commanded yaw rate over one step
    with torch.no_grad():
        ref, _ = policy(_yawed(obs, 1.0), torch.tensor([[0.05, 0.1 + 1.5 * e + 0.3 * e * 0.02]]),
                        policy.initial_state(1))
    np.testing.assert_allclose(first, ref[0].numpy(), atol=1e-6)


def test_speed_loop_steps_like_the_policy_the_evaluation_measures(artefacts, tmp_path):
    """The runner's speed loop and heading hold in front of the exported program give the targets the TensorDict
    policy (with_speed_loop) gives in the simulator, step for step, from the same observations and commands."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from meped_rl.envs import make_env
    from meped_rl.envs.command import SUPPORTED_ENVELOPE
    from meped_rl.modules.actor import with_speed_loop
    from meped_rl.modules.heading_hold import HeadingHold
    from meped_rl.modules.speed_loop import SpeedEstimator, SpeedLoop
    from meped_rl.training.speed_estimation import SpeedEstimationConfig, save_speed_estimator

    policy, paths = artefacts
    torch.manual_seed(3)
    estimator = SpeedEstimator(window=6)
    with torch.no_grad():  # an estimate that moves with what the robot senses, so that the gain moves
        estimator.net[-1].weight.mul_(20.0)
    file = save_speed_estimator(tmp_path / "estimator.pt", estimator, {}, SpeedEstimationConfig())
    runner = load_policy(paths["torchscript"])
    runner.enable_speed_loop(file, tau=0.5)
    runner.enable_heading_hold()
    core = _core()
    env = make_env("walk", "simplified", seed=11, num_envs=1, time_limit=2.0, command={"fixed": (0.1, 0.2)})
    reference = with_speed_loop(core, estimator, SpeedLoop(0.02, tau=0.5, envelope=SUPPORTED_ENVELOPE),
                                HeadingHold(0.02, yaw_rate_range=runner.yaw_rate_range))
    env.append_transform(reference.make_tensordict_primer())
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(40, reference, break_when_any_done=False)
    env.close()
    obs = torch.cat([td[k][0].reshape(40, -1) for k, _ in ROBOT_STATE_KEYS], -1)  # the artefact's observation
    runner.reset()
    for t in range(40):
        target = runner.step(obs[t].numpy(), td["command"][0, t].numpy())
        np.testing.assert_allclose(target, td["action"][0, t].numpy(), atol=2e-5, err_msg=f"step {t}")
    gains = td["next", "speed_loop", "gain"][0, :, 0]
    assert float(gains[-1]) != 1.0  # the loop acted
    assert torch.allclose(runner._speed_state["gain"], gains[-1:], atol=1e-6)
    runner.reset()  # a new episode restarts the loop
    assert runner._speed_state is None
    with pytest.raises(ValueError, match="speed_loop|tau"):
        runner.enable_speed_loop(file, tau=0.0)


def test_stance_gate_steps_like_the_policy_the_evaluation_measures(artefacts):
    """The runner's stance gate after the exported program (behind the heading hold) gives the targets the TensorDict
    policy (with_stance) gives in the simulator, step for step, through a walk, a stop and the stand pose."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from meped_rl.envs import make_env
    from meped_rl.modules.actor import with_heading_hold, with_stance
    from meped_rl.modules.heading_hold import HeadingHold
    from meped_rl.modules.stance import StanceGate

    policy, paths = artefacts
    runner = load_policy(paths["torchscript"])
    runner.enable_heading_hold()
    gate = runner.enable_stance(blend_time=0.3)
    assert torch.equal(gate.pose, torch.zeros(8))  # every joint's range holds 0
    env = make_env("walk", "simplified", seed=11, num_envs=1, time_limit=2.0,
                   command={"sequence": ((0.4, 0.1, 0.0), (1.6, 0.0, 0.0)), "ramp_duration": 0.0})
    reference = with_stance(with_heading_hold(_core(), HeadingHold(0.02, yaw_rate_range=runner.yaw_rate_range)),
                            StanceGate(0.02, blend_time=0.3))
    env.append_transform(reference.make_tensordict_primer())
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(50, reference, break_when_any_done=False)
    env.close()
    obs = torch.cat([td[k][0].reshape(50, -1) for k, _ in ROBOT_STATE_KEYS], -1)
    runner.reset()
    for t in range(50):
        target = runner.step(obs[t].numpy(), td["command"][0, t].numpy())
        np.testing.assert_allclose(target, td["action"][0, t].numpy(), atol=2e-5, err_msg=f"step {t}")
    assert np.array_equal(target, np.zeros(8, dtype=np.float32))  # 0.3 s after the stop: the stand pose
    assert float(td["action"][0, 10].abs().max()) > 0.01  # it was walking before
    runner.reset()  # a new episode restarts the blend from its first command
    assert runner._stance_blend is None
    with pytest.raises(ValueError, match="blend_time"):
        runner.enable_stance(blend_time=0.0)
