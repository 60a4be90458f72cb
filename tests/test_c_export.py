"""The C export of the DNN-CPG: the host build against the torch core (open and closed loop), the
generated header against the layouts, refusals, and the AVR build in simavr against the host build."""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from meped_rl.assets import actuator_ranges
from meped_rl.export.c import avr, graph, host, quantize, render, table
from meped_rl.export.pipeline import observation_layout
from meped_rl.modules import DNNCPG, ROBOT_STATE_KEYS

OBS_LAYOUT = observation_layout(ROBOT_STATE_KEYS)
COMMAND_LAYOUT = [{"name": "heading", "size": 2, "unit": "unit vector"}, {"name": "velocity", "size": 2, "unit": "m/s"}]
TOL_RAD = 0.01  # joint targets within 0.01 rad of the reference (the export's C tolerance)


def _need_cc() -> None:
    if shutil.which("cc") is None and shutil.which("gcc") is None:
        why = "no host C compiler (cc/gcc) to build the C export"
        if os.environ.get("CI", "").lower() not in ("", "0", "false"):
            pytest.fail(why)
        pytest.skip(why)


def _core(seed: int = 0, motion_dim: int = 4, **kw) -> DNNCPG:
    torch.manual_seed(seed)
    r = actuator_ranges("simplified")
    core = DNNCPG(num_oscillators=6, motion_dim=motion_dim, motion_hidden=(16,), robot_hidden=(16,), mlp_hidden=(24,),
                  action_low=r[:, 0].tolist(), action_high=r[:, 1].tolist(), **kw).eval()  # fmt: skip
    with torch.no_grad():  # a robot-state encoder that is used (it starts at zero, as before RL)
        core.robot_encoder.net[-1].weight.normal_(0.0, 0.3)
    return core


def _inputs(steps: int, motion_dim: int = 4, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(steps, 26)) * np.r_[np.full(16, 0.3), np.ones(4), np.full(3, 2.0), np.full(3, 5.0)]
    cmd = np.zeros((steps, motion_dim))
    cmd[:, 0], cmd[: steps // 2, -1], cmd[steps // 2 :, -1] = 1.0, 0.05, 0.09  # the command changes mid-way
    return obs.astype(np.float32), cmd.astype(np.float32)


def _torch_actions(core: DNNCPG, obs: np.ndarray, cmd: np.ndarray) -> np.ndarray:
    state, out = torch.zeros(1, core.num_oscillators, 2), []
    with torch.no_grad():
        for o, c in zip(obs, cmd, strict=True):
            a, state, _, _ = core(torch.as_tensor(c[None]), torch.as_tensor(o[None]), state)
            out.append(a[0].numpy())
    return np.stack(out)


def _export(core, tmp_path, obs, cmd, cmd_layout=COMMAND_LAYOUT, **kw):
    return render.write_c_export(core, tmp_path / "c", (obs, cmd), OBS_LAYOUT, cmd_layout, **kw)


def _delayed(cmd: np.ndarray) -> np.ndarray:
    """The commands one step late (what a runtime whose commands took effect a step after they came would run)."""
    return np.concatenate([cmd[:1], cmd[:-1]])


@pytest.mark.parametrize(("weight_bits", "tol"), [(16, TOL_RAD), (8, 2 * TOL_RAD)])
def test_host_build_reproduces_the_torch_core_over_300_steps(tmp_path, weight_bits, tol):
    # A random core with a strongly used robot-state encoder and wide inputs: int16 weights meet the
    # 0.01 rad bound; int8 hidden weights stay within 0.02 rad here (the default core's rollout,
    # benchmarks/firmware_sim.py, is closer), the last layer being int16 in both. The command changes
    # half-way, between the two values of the calibration commands, which the motion table holds as
    # nodes: the C policy runs on it from that step on, as the torch core does.
    _need_cc()
    core = _core()
    obs, cmd = _inputs(300)
    d = _export(core, tmp_path, obs, cmd, weight_bits=weight_bits)
    policy = host.load_host_policy(d)
    assert policy.motion_table.counts == [1, 1, 1, table.MAX_NODES]  # one axis changes: the others hold one node
    ours = np.stack([policy.step(o, c) for o, c in zip(obs, cmd, strict=True)])
    ref = _torch_actions(core, obs, cmd)
    err = np.abs(ours - ref).max()
    assert err < tol, err
    assert np.abs(ref).std(0).min() > 0.02  # the targets move: the check is not on a constant
    if weight_bits == 16:  # the change counts at its step (with int8 weights the rounding hides a step's delay)
        late = _torch_actions(core, obs, _delayed(cmd))
        assert np.abs(ours - late)[150].max() > 3 * np.abs(ours - ref)[150].max()
    # reset() restarts the oscillators like a fresh episode
    policy.reset()
    np.testing.assert_allclose(policy.step(obs[0], cmd[0]), ours[0], atol=1e-12)


def test_a_new_command_changes_the_targets_at_the_next_step(tmp_path):
    # set_command then step: the step runs on the command it was given (command_in_effect), a ramp with a
    # new command every step included, and a restart; the targets follow the torch core with the C export's
    # motion table (table.tabulated_core) step for step, the change steps included.
    _need_cc()
    core = _core()
    obs, _ = _inputs(80)
    cmd = np.zeros((80, 4), np.float32)
    cmd[:, 0] = 1.0
    cmd[:, 3] = 0.05
    cmd[10:, 3] = 0.07  # a change
    cmd[30:50, 3] = 0.075 + 0.005 * np.arange(20)  # a ramp: a new command every step
    cmd[60:, 3] = 0.06
    restarts = np.zeros(80, bool)
    restarts[[0, 60]] = True  # a restart with a new command
    d = _export(core, tmp_path, obs, cmd, weight_bits=16)  # int16 weights: a step's delay stands out of the rounding
    policy = host.load_host_policy(d)
    spec = table.tabulated_core(core, policy.motion_table)
    ours, encoded = [], []
    for o, c, r in zip(obs, cmd, restarts, strict=True):
        if r:
            policy.reset()
        ours.append(policy.step(o, c))
        encoded.append(policy.encoded)
        np.testing.assert_array_equal(policy.command_in_effect(), c)
    ours = np.stack(ours)
    changed = np.r_[True, np.any(cmd[1:] != cmd[:-1], axis=1)]
    assert encoded == changed.tolist()  # encoded at the first step (after reset()'s clean state), then per change
    ref = np.concatenate([_torch_actions(spec, obs[:60], cmd[:60]), _torch_actions(spec, obs[60:], cmd[60:])])
    err = np.abs(ours - ref).max(axis=1)
    assert err.max() < TOL_RAD, err.max()
    late = np.concatenate([_torch_actions(spec, obs[:60], _delayed(cmd[:60])),
                           _torch_actions(spec, obs[60:], cmd[60:])])  # fmt: skip
    steps = np.flatnonzero(changed & ~restarts)  # at each change a command one step late is further off
    off = np.abs(ours - late).max(axis=1)[steps]
    assert np.all(off > err[steps]) and off.sum() > 3 * err[steps].sum(), (off, err[steps])


def test_motion_table_matches_the_float_encoder_within_the_interpolation_bound(tmp_path):
    # At its nodes the table holds the float encoder's outputs (omega0, mu in float32, the embedding to half a
    # count); between them its multilinear error stays within h^2 / 8 times the encoder's largest second
    # derivative along each axis, per cell (estimated by second differences on a grid of 8 points a cell). The C
    # build reads the same values as the specification (MotionTable.encode) on random commands.
    _need_cc()
    core = _core(motion_dim=2)
    g = graph.extract(core)
    box = np.array([[0.0, 0.235], [-0.5, 0.5]])
    tab = table.build_table(g, box, [9, 7])
    grid = np.stack(np.meshgrid(*tab.nodes, indexing="ij"), -1).reshape(-1, 2).astype(np.float64)
    omega, mu, memb = graph.motion_forward(g, grid)
    got = tab.encode(grid)
    np.testing.assert_allclose(got[0], omega, rtol=1e-6)
    np.testing.assert_allclose(got[1], mu, rtol=1e-6)
    assert np.abs(got[2] - memb).max() <= 0.5 * 2.0**-tab.memb_frac + 1e-12
    fine = [np.concatenate([np.linspace(a, b, 9)[:-1] for a, b in zip(n[:-1], n[1:], strict=True)] + [n[-1:]])
            for n in tab.nodes]  # fmt: skip
    pts = np.stack(np.meshgrid(*fine, indexing="ij"), -1)
    y = np.concatenate([np.stack(graph.motion_forward(g, pts.reshape(-1, 2))[:2], 1),
                        graph.motion_forward(g, pts.reshape(-1, 2))[2]], 1).reshape(*pts.shape[:2], -1)
    err = np.abs(np.concatenate([np.stack(tab.encode(pts.reshape(-1, 2))[:2], 1), tab.encode(pts.reshape(-1, 2))[2]],
                                1).reshape(y.shape) - y)  # fmt: skip
    for i in range(len(tab.nodes[0]) - 1):
        for j in range(len(tab.nodes[1]) - 1):
            cell = y[8 * i : 8 * i + 9, 8 * j : 8 * j + 9]
            hv, hw = np.diff(tab.nodes[0])[i], np.diff(tab.nodes[1])[j]
            fvv = np.abs(np.diff(cell, 2, axis=0)).max(axis=(0, 1)) / (hv / 8) ** 2
            fww = np.abs(np.diff(cell, 2, axis=1)).max(axis=(0, 1)) / (hw / 8) ** 2
            rounding = np.r_[1e-6, 1e-6, np.full(memb.shape[1], 2.0**-tab.memb_frac)]
            bound = 1.05 * (hv**2 * fvv + hw**2 * fww) / 8 + rounding
            assert np.all(err[8 * i : 8 * i + 9, 8 * j : 8 * j + 9] <= bound), (i, j)
    err_all = table.table_error(g, tab)
    assert 0 < err_all["omega0_max"] == pytest.approx(float(err[..., 0].max()), rel=1e-6)
    # the C build reads the table as the specification does
    obs, cmd = _inputs(20, motion_dim=2)
    from meped_rl.export.pipeline import COMMAND_LAYOUT

    d = _export(core, tmp_path, obs, cmd, cmd_layout=COMMAND_LAYOUT, command_limits=box, table_nodes=[9, 7])
    policy = host.load_host_policy(d)
    rng = np.random.default_rng(0)
    for c in np.c_[rng.uniform(0.0, 0.235, 50), rng.uniform(-0.5, 0.5, 50)].astype(np.float32):
        policy.step(obs[0], c)
        om, m, e = policy.motion()
        so, sm, se = policy.motion_table.encode(c[None])
        assert (om, m) == (float(so[0]), float(sm[0])) and np.array_equal(e, se[0])


def test_a_three_number_command_follows_the_core(tmp_path):
    # The command is about to become [v_x, v_y, yaw_rate]: the export takes its width from the core
    # and its layout from the metadata, nothing hard-coded.
    _need_cc()
    layout = [{"name": "velocity", "size": 2, "unit": "m/s, body frame"},
              {"name": "yaw_rate", "size": 1, "unit": "rad/s"}]  # fmt: skip
    core = _core(motion_dim=3)
    obs, cmd = _inputs(120, motion_dim=3)
    d = _export(core, tmp_path, obs, cmd, cmd_layout=layout)
    header = (d / render.MODEL_HEADER).read_text()
    assert "#define DNN_CPG_MOTION_DIM 3" in header and "#define DNN_CPG_CMD_YAW_RATE_AT 2" in header
    policy = host.load_host_policy(d)
    ours = np.stack([policy.step(o, c) for o, c in zip(obs, cmd, strict=True)])
    assert np.abs(ours - _torch_actions(core, obs, cmd)).max() < TOL_RAD


def test_the_joint_terms_prepared_between_steps_give_the_same_targets_to_the_bit(tmp_path):
    # The firmware computes the next step's terms of the robot's own joint fields between steps
    # (dnn_cpg_prepare, the first robot layer split by columns: render.split_own); a step after it gives the
    # targets of a step without it, count for count, and one whose observation's joint fields differ from those
    # prepared (a restart zeroes joint_pos_delta) computes them itself: the same targets again.
    _need_cc()
    core = _core()
    obs, cmd = _inputs(60)
    d = _export(core, tmp_path, obs, cmd)
    assert "#define DNN_CPG_OWN_DIM 16 " in (d / render.MODEL_HEADER).read_text()
    plain, prepared, stale = (host.load_host_policy(d) for _ in range(3))
    rng = np.random.default_rng(5)
    for o, c in zip(obs, cmd, strict=True):
        want = plain.step_q(o, c)
        prepared.prepare(o)
        other = o.copy()
        other[rng.integers(0, 16)] += 0.01
        stale.prepare(other)
        np.testing.assert_array_equal(prepared.step_q(o, c), want)
        np.testing.assert_array_equal(stale.step_q(o, c), want)
    head, rest = render.split_own(quantize.QLayer(np.ones((4, 5), np.int64), None, np.zeros(4, np.int64), "ELU", 8,
                                                  8), 2)  # fmt: skip
    assert (head.w.shape, head.act, head.b, rest.w.shape, rest.act) == ((4, 2), "RAW", None, (4, 3), "ELU")
    with pytest.raises(ValueError, match=r"own must lie in 1..2 \(the layer.s columns\), got 3"):
        render.split_own(rest, 3)
    assert render.own_dim(OBS_LAYOUT) == 16 and render.own_dim(OBS_LAYOUT[2:]) == 0
    assert render.own_dim(OBS_LAYOUT[:2]) == 0  # nothing left for the host's frame: no split


def test_header_offsets_follow_the_observation_layout(tmp_path):
    core = _core()
    obs, cmd = _inputs(10)
    header = (_export(core, tmp_path, obs, cmd) / render.MODEL_HEADER).read_text()
    at = 0
    for field in OBS_LAYOUT:
        name = field["name"].upper()
        assert re.search(rf"#define DNN_CPG_OBS_{name}_AT {at}\b", header)
        assert re.search(rf"#define DNN_CPG_OBS_{name}_SIZE {field['size']}\b", header)
        at += field["size"]
    assert f"#define DNN_CPG_OBS_DIM {at}" in header
    with pytest.raises(ValueError, match="do not match the core's inputs"):
        _export(core, tmp_path, obs, cmd, cmd_layout=[{"name": "v", "size": 3, "unit": "m/s"}])


def test_the_header_carries_the_stance_gate_of_the_torch_modules_settings(tmp_path):
    # The motion firmware's stance gate (motion_core.c) reads its settings from dnn_cpg_model.h, written from the
    # one definition of each (meped_rl.command_limits, meped_rl.modules.stance.DEFAULT_BLEND_TIME, the core's
    # control period); the host policy reads them back. A command without v_forward and yaw_rate has no gate; a
    # header without DNN_CPG_STANCE (an export from before the gate) or with other weights is refused.
    from meped_rl.command_limits import STAND_SPEED, STAND_YAW_RATE
    from meped_rl.export.pipeline import COMMAND_LAYOUT as DEPLOY_COMMAND
    from meped_rl.modules.stance import DEFAULT_BLEND_TIME

    _need_cc()
    torch.manual_seed(0)
    core = DNNCPG(num_oscillators=4, motion_dim=2, motion_hidden=(8,), robot_hidden=(8,), mlp_hidden=(8,)).eval()
    obs, _ = _inputs(10)
    d = _export(core, tmp_path, obs, np.full((10, 2), 0.1), cmd_layout=DEPLOY_COMMAND)
    header = (d / render.MODEL_HEADER).read_text()
    assert "#define DNN_CPG_STANCE 1" in header
    gate = host.load_host_policy(d).stance
    assert (gate.v_at, gate.w_at) == (0, 1)  # v_forward, yaw_rate in the deploy command
    assert gate.stand_speed == float(np.float32(STAND_SPEED))
    assert gate.stand_yaw_rate == float(np.float32(STAND_YAW_RATE))
    assert gate.steps == round(DEFAULT_BLEND_TIME / 0.02) == 25
    swapped = [DEPLOY_COMMAND[1], DEPLOY_COMMAND[0]]
    assert render.stance_gate(swapped, 0.02).v_at == 1
    with pytest.raises(ValueError, match="not a whole number of control steps"):
        render.stance_gate(DEPLOY_COMMAND, 0.03)
    (d / render.MODEL_HEADER).write_text(header.replace("#define DNN_CPG_STANCE 1", "#define DNN_CPG_STANCE 2"))
    with pytest.raises(ValueError, match="no DNN_CPG_STANCE 0 / 1"):
        host._stance((d / render.MODEL_HEADER).read_text(), "header")
    with pytest.raises(ValueError, match="not the stance gate's weights"):
        host._stance(header.replace("{65230, ", "{65231, "), "header")
    other = _export(_core(), tmp_path / "other", *_inputs(10))  # heading, velocity: nothing to tell a stop by
    assert "#define DNN_CPG_STANCE 0" in (other / render.MODEL_HEADER).read_text()
    assert host.load_host_policy(other).stance is None


@pytest.mark.parametrize(("bits", "low_products"), [(8, True), (16, True), (16, False)])
def test_kernel_tables_give_the_integer_layer(bits, low_products):
    # The runtime's tables (offset-binary weights in groups of four rows, biases with the offsets'
    # terms, dnn_cpg.c) read back as the kernels do, modulo 2^32, against the plain integer product;
    # without the low x low byte products within what their mean in the bias leaves.
    rng = np.random.default_rng(bits + low_products)
    rows, cols, qmax = 7, 19, 2 ** (bits - 1) - 1
    layer = quantize.QLayer(rng.integers(-qmax, qmax + 1, (rows, cols)), rng.integers(-(2**26), 2**26, rows),
                            np.zeros(rows, np.int64), "RAW", 0, bits, low_products)  # fmt: skip
    lim = 32768 if bits == 8 else 2048  # the true sums within int32, as quantize_layer bounds them
    x = rng.integers(-lim, lim, cols)
    data = quantize.kernel_tables(layer)
    width = bits // 8
    group = 16 + 4 * cols * width
    assert data.size == 2 * group  # rows padded to 8
    xo = (x + 32768).astype(np.uint64)
    corr = (-(1 << (bits - 1)) * int(xo.sum())) % 2**32
    got = []
    for g in range(2):
        block = data[g * group : (g + 1) * group].astype(np.uint64)
        acc = block[:16].reshape(4, 4) @ (np.uint64(1) << (8 * np.arange(4, dtype=np.uint64)))
        wb = block[16:].reshape(cols, 4, width)
        w = wb @ (np.uint64(1) << (8 * np.arange(width, dtype=np.uint64)))
        prod = w * xo[:, None]
        if not low_products:  # what the DNN_W16_HI kernel leaves out
            prod -= wb[..., 0] * (xo[:, None] & np.uint64(0xFF))
        got.append((acc + corr + prod.sum(0)) % 2**32)
    got = np.concatenate(got)[:rows].astype(np.int64)
    got = np.where(got >= 2**31, got - 2**32, got)
    exact = layer.w @ x + layer.b
    if low_products:
        np.testing.assert_array_equal(got, exact)
    else:
        low = (layer.w + 32768) & 0xFF
        assert np.all(np.abs(got - exact) <= 128 * low.sum(1) + 1) and not np.array_equal(got, exact)


def test_quantized_rows_use_the_width_and_cannot_overflow():
    rng = np.random.default_rng(0)
    w = rng.normal(size=(8, 64)) * np.logspace(-3, 1, 8)[:, None]
    for bits in quantize.WEIGHT_BITS:
        q = quantize.quantize_layer(w, rng.normal(size=8), np.full(64, 12), bits, "TANH")
        # any int16 input: the int32 accumulator stays in range
        assert np.all(np.abs(q.w).sum(1) * 32768 + np.abs(q.b) < 2**31)
        # the dequantised weights are the float ones within half a step of each row's scale
        deq = q.w * np.exp2(-q.facc)[:, None] * 2.0**12
        step = np.exp2(12 - q.facc)[:, None]
        assert np.all(np.abs(deq - w) <= 0.5 * step + 1e-12)
    q8 = quantize.quantize_layer(w, None, np.zeros(64), 8, "RAW")
    assert np.all(np.abs(q8.w).max(1) >= 64)  # the largest weight of each row uses the top bit


def test_refuses_what_it_does_not_implement(tmp_path):
    obs, cmd = _inputs(5)
    with pytest.raises(ValueError, match="vision encoder"):
        graph.extract(DNNCPG(num_oscillators=4, vision_channels=3))
    with pytest.raises(ValueError, match="exact Hopf step only"):
        graph.extract(DNNCPG(num_oscillators=4, integrator="rk4"))
    with pytest.raises(ValueError, match="split_tanh only"):
        graph.extract(DNNCPG(num_oscillators=4, activation="modrelu"))
    with pytest.raises(ValueError, match="weight_bits must be one of"):
        _export(_core(), tmp_path, obs, cmd, weight_bits=4)
    torch.manual_seed(0)
    wide = DNNCPG(num_oscillators=4, motion_dim=4, motion_hidden=(16,), robot_hidden=(16,), mlp_hidden=(128,)).eval()
    with pytest.raises(ValueError, match=r"MAIN0 8x256.*at most 252 x 255"):
        _export(wide, tmp_path, obs, cmd)

    class Shifted(DNNCPG):  # a forward the export's reading of the weights does not describe
        def forward(self, *args, **kw):
            action, *rest = super().forward(*args, **kw)
            return (action + 0.01, *rest)

    torch.manual_seed(0)
    with pytest.raises(ValueError, match="does not reproduce core.forward"):
        graph.extract(Shifted(num_oscillators=4).eval())


@pytest.mark.skipif(avr.avr_toolchain_missing() is not None, reason=str(avr.avr_toolchain_missing()))
def test_avr_build_in_simavr_matches_the_host_build(tmp_path):
    core = _core()
    obs, cmd = _inputs(30)
    cmd[15:, -1] = 0.09  # the command changes at step 15
    reset = np.zeros(30, bool)
    reset[[0, 24]] = True  # an episode restart
    d = _export(core, tmp_path, obs, cmd)
    sim = avr.simulate_avr(d, obs, cmd, reset)
    policy = host.load_host_policy(d)
    ours = []
    for o, c, r in zip(obs, cmd, reset, strict=True):
        if r:
            policy.reset()
        ours.append(policy.step_q(o, c))
    # the same integer pipeline; the float parts (Hopf radius, motion table) use avr-libc's libm
    assert np.abs(sim.targets_q.astype(int) - np.stack(ours).astype(int)).max() <= 2
    # the first command and the change are encoded in set_command, the steps cost the same with or without one
    assert np.flatnonzero(sim.encoded).tolist() == [0, 15]
    steady = np.median(sim.step_cycles[1:])
    assert np.all(np.abs(sim.step_cycles - steady) < 0.05 * steady)
    assert sim.command_cycles[15] > 20 * np.median(sim.command_cycles[1:15])
    total_sram = sim.policy_sizes["data"] + sim.policy_sizes["bss"] + sim.stack_bytes
    assert 0 < sim.stack_bytes and total_sram < 8192
    profile = avr.profile_avr(d, obs, cmd, reset)
    expected = {name for name in avr.PROFILE_STAGES if name} | set(avr.ENCODE_STAGES)
    assert set(profile) == expected and min(profile.values()) > 0


PERIOD_CYCLES = avr.AVR_F_CPU // 50  # the 20 ms control period at 16 MHz


@pytest.mark.skipif(avr.avr_toolchain_missing() is not None, reason=str(avr.avr_toolchain_missing()))
def test_default_core_first_step_and_a_command_change_fit_one_period_in_simavr(tmp_path):
    # The default architecture with the deploy signature's command and ranges: the first step after a (re)start
    # and every step that brings a new command (set_command + step) within one 20 ms period on the ATmega2560.
    from meped_rl.export.pipeline import COMMAND_LAYOUT
    from meped_rl.modules import MOTION_STATE_DIM

    torch.manual_seed(0)
    r = actuator_ranges("simplified")
    core = DNNCPG(motion_dim=MOTION_STATE_DIM, action_low=r[:, 0].tolist(), action_high=r[:, 1].tolist()).eval()
    with torch.no_grad():
        core.robot_encoder.net[-1].weight.normal_(0.0, 0.3)
    obs, _ = _inputs(12, motion_dim=2)
    cmd = np.tile(np.float32([0.1, 0.0]), (12, 1))
    cmd[4:, 1], cmd[6:, 0], cmd[9:] = 0.3, 0.2, (0.05, -0.2)  # changes at 4, 6 and with the restart at 9
    reset = np.zeros(12, bool)
    reset[[0, 9]] = True
    d = _export(core, tmp_path, obs, cmd, cmd_layout=COMMAND_LAYOUT, command_limits=LIMITS)
    sim = avr.simulate_avr(d, obs, cmd, reset)
    period = sim.command_cycles + sim.step_cycles
    assert np.flatnonzero(sim.encoded).tolist() == [0, 4, 6, 9]
    assert period.max() < PERIOD_CYCLES, period.tolist()
    assert period[0] == pytest.approx(period[9], rel=0.05)  # a restart costs what the first step does


@pytest.mark.parametrize("steps", [200, pytest.param(1000, marks=pytest.mark.slow)])
def test_closed_loop_in_mujoco_against_the_torch_core(tmp_path, steps):
    """The C policy drives the robot for ``steps`` steps (1000 in the slow suite: about
    25 s here) with the torch core alongside on the same
    observations: every joint target within the bound, no fall either way. (The walking metrics of
    a trained policy, C against torch, are benchmarks/c_policy_closed_loop.py's: a random core does
    not walk, its speed is noise.)"""
    _need_cc()
    pytest.importorskip("meped_rl.envs")
    from meped_rl.export.c import closed_loop
    from meped_rl.modules import MOTION_STATE_DIM

    core = _core(seed=3, motion_dim=MOTION_STATE_DIM)  # the env's command width
    rec = closed_loop.record_inputs(core, speed=0.06, steps=100)
    cmd_layout = [{"name": "command", "size": MOTION_STATE_DIM, "unit": "-"}]
    policy = host.load_host_policy(_export(core, tmp_path, rec[0], rec[1], cmd_layout=cmd_layout))
    res = closed_loop.compare_closed_loop(core, policy, speed=0.06, steps=steps)
    c, t = res["c"], res["torch"]
    assert c["steps"] == t["steps"] == steps and c["falls"] == t["falls"] == 0
    assert 0 < res["max_joint_target_diff_rad"] < 2 * TOL_RAD  # against the tabulated core
    assert res["max_joint_target_diff_torch_rad"] > 0
    assert all(np.isfinite([c["forward_speed"], c["yaw_rate"], c["cot"], t["cot"]]))


# -- inputs checked before the compiled code, sources verified before the compiler ----------------------------
LIMITS = np.array([[0.0, 0.235], [-0.5, 0.5]])  # the export's command ranges: v_forward (m/s), yaw_rate (rad/s)


def _limited_export(tmp_path):
    """A two-number command ([v_forward, yaw_rate], the deploy signature's) exported with its ranges."""
    from meped_rl.export.pipeline import COMMAND_LAYOUT

    core = _core(motion_dim=2)
    obs, cmd = _inputs(20, motion_dim=2)
    return _export(core, tmp_path, obs, cmd, cmd_layout=COMMAND_LAYOUT, command_limits=LIMITS), obs


@pytest.mark.parametrize(("cmd", "obs_at", "obs_value", "match"), [
    ([float("nan"), 0.0], None, 0.0, r"command v_forward = nan is not finite"),
    ([0.1, float("inf")], None, 0.0, r"command yaw_rate = inf is not finite"),
    ([1e30, 0.0], None, 0.0, r"command v_forward = 1e\+30 is beyond \+-10000\.0"),
    ([5.0, 0.0], None, 0.0, r"command v_forward = 5\.0 is outside its range \[0\.0, 0\.235\]"),
    ([0.1, -0.5000001], None, 0.0, r"command yaw_rate = -0\.5000001 is outside its range \[-0\.5, 0\.5\]"),
    ([0.1, 0.0], 21, float("nan"), r"observation angular_velocity\[1\] = nan is not finite"),
    ([0.1, 0.0], 25, 1e30, r"observation linear_acceleration\[2\] = 1e\+30 is beyond"),
    ([0.1, 0.0], 0, -float("inf"), r"observation joint_pos\[0\] = -inf is not finite"),
])
def test_the_host_policy_refuses_bad_inputs_before_the_compiled_code_sees_them(tmp_path, cmd, obs_at, obs_value,
                                                                               match):
    # NaN, inf, 1e30 and a 5 m/s command used to go straight into dnn_cpg_set_command / dnn_cpg_step
    _need_cc()
    d, obs = _limited_export(tmp_path)
    header = (d / render.MODEL_HEADER).read_text()
    assert "#define DNN_CPG_CMD_LOW_INIT {0.0f, -0.5f}" in header
    assert "#define DNN_CPG_CMD_HIGH_INIT {0.235f, 0.5f}" in header
    policy = host.load_host_policy(d)
    good = policy.step(obs[0], [0.1, 0.0])
    policy.reset()
    bad_obs = obs[0].astype(np.float64)  # float64 input: 1e30 as given, not its float32
    if obs_at is not None:
        bad_obs[obs_at] = obs_value
    with pytest.raises(ValueError, match="C policy " + match):
        policy.step(bad_obs, np.array(cmd))
    # the compiled policy's state is untouched: the next step is a fresh episode's first
    np.testing.assert_array_equal(policy.step(obs[0], [0.1, 0.0]), good)
    policy.step(obs[1], LIMITS[:, 1].astype(np.float32))  # a limit itself is met exactly
    with pytest.raises(ValueError, match=r"C policy command must be real numbers .* got dtype bool"):
        policy.step(obs[1], np.array([True, False]))
    with pytest.raises(ValueError, match=r"expected observation \(26,\) and command \(2,\)"):
        policy.step(obs[1], [0.1, 0.0, 0.0])


def test_the_host_build_compiles_only_the_sources_the_export_wrote(tmp_path, monkeypatch):
    import hashlib
    import json
    import subprocess

    _need_cc()
    d, _ = _limited_export(tmp_path)
    hashes = render.parse_manifest((d / render.SOURCES_MANIFEST).read_text(), "manifest")
    assert sorted(hashes) == sorted([*render.RUNTIME_FILES, render.MODEL_HEADER])
    assert all(hashlib.sha256((d / n).read_bytes()).hexdigest() == h for n, h in hashes.items())
    compiled = []
    real_run = subprocess.run
    monkeypatch.setattr(subprocess, "run", lambda cmd, *a, **kw: compiled.append(cmd) or real_run(cmd, *a, **kw))

    def refused(match: str) -> None:
        with pytest.raises(ValueError, match=match):
            host.load_host_policy(d)
        assert compiled == [] and not (d / "libdnn_cpg.so").exists()  # nothing compiled

    original = (d / "dnn_cpg.c").read_bytes()
    (d / "dnn_cpg.c").write_bytes(original + b"\n/* edited */\n")
    refused(rf"{d / 'dnn_cpg.c'}: its SHA-256 is [0-9a-f]{{64}}, the export's manifest says {hashes['dnn_cpg.c']}")
    (d / "dnn_cpg.c").write_bytes(original)
    (d / "extra.h").write_text("#define DNN_CPG_OBS_DIM 3\n")
    refused(r"extra.h: a C source the export did not write")
    (d / "extra.h").unlink()
    pgm = (d / "dnn_cpg_pgm.h").read_bytes()
    (d / "dnn_cpg_pgm.h").unlink()
    refused(r"dnn_cpg_pgm.h: listed in the export's manifest but missing")
    (d / "dnn_cpg_pgm.h").write_bytes(pgm)
    manifest = (d / render.SOURCES_MANIFEST).read_text()
    (d / render.SOURCES_MANIFEST).write_text(manifest.replace("  dnn_cpg.c", "  ../dnn_cpg.c"))
    refused(r"SHA256SUMS: line \d .* is not a sha256sum line")
    (d / render.SOURCES_MANIFEST).unlink()
    refused(r"no SHA256SUMS .* export it again")
    # the published metadata is the authority where it lies beside the folder: a manifest rewritten to match an
    # edited source disagrees with it
    (d / render.SOURCES_MANIFEST).write_text(manifest)
    (Path(f"{d}.json")).write_text(json.dumps({"c": {"sources_sha256": hashes}}))
    header = (d / render.MODEL_HEADER).read_text()
    (d / render.MODEL_HEADER).write_text(header.replace("{0.235f, 0.5f}", "{5.0f, 0.5f}"))
    refused(r"dnn_cpg_model.h: its SHA-256 is")
    (d / render.SOURCES_MANIFEST).write_text(render.render_manifest(render.source_hashes(d)))
    refused(r"SHA256SUMS and .*json's c.sources_sha256 disagree")
    if avr.avr_toolchain_missing() is None:
        with pytest.raises(ValueError, match="disagree"):
            avr.simulate_avr(d, np.zeros((1, 26)), np.zeros((1, 2)), np.ones(1, bool))
    (d / render.MODEL_HEADER).write_text(header)
    (d / render.SOURCES_MANIFEST).write_text(manifest)
    assert host.load_host_policy(d).command_limits.tolist() == LIMITS.tolist()
    assert len(compiled) == 1 and str(d / "dnn_cpg.c") not in compiled[0]  # the verified copy was compiled
