"""The whole DNN-CPG sketch (firmware/meped_dnn_cpg, built as for the board) in simavr behind a virtual UART:
a short MuJoCo walk in the loop, step for step what its Python model and the C export's host build say, and
random, truncated and forged frames refused as the protocol specifies (meped_rl.bridge.sil)."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from meped_rl.bridge import protocol as P
from meped_rl.bridge import sil

pytestmark = pytest.mark.skipif(sil.sil_missing() is not None, reason=str(sil.sil_missing()))
LIMITS = np.array([[0.0, 0.235], [-0.5, 0.5]])


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """The default architecture exported with the deploy signature's command and ranges, and a factory of fresh
    simulations of the sketch built with it (the build is made once)."""
    import torch

    from meped_rl.assets import actuator_ranges
    from meped_rl.export.c import render
    from meped_rl.export.pipeline import COMMAND_LAYOUT, observation_layout
    from meped_rl.modules import DNNCPG, ROBOT_STATE_KEYS

    torch.manual_seed(0)
    r = actuator_ranges("simplified")
    core = DNNCPG(motion_dim=2, action_low=r[:, 0].tolist(), action_high=r[:, 1].tolist()).eval()
    with torch.no_grad():  # a used robot-state encoder, as after RL
        core.robot_encoder.net[-1].weight.normal_(0.0, 0.3)
    layout = observation_layout(ROBOT_STATE_KEYS)
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(60, 26)) * 0.3
    cmd = np.c_[rng.uniform(0.0, 0.235, 60), rng.uniform(-0.5, 0.5, 60)]
    root = tmp_path_factory.mktemp("sil")
    export = render.write_c_export(core, root / "c", (obs, cmd), layout, COMMAND_LAYOUT, command_limits=LIMITS)
    sensors = sum(f["size"] for f in P.sensor_layout(layout))
    return export, layout, (lambda: sil.SketchSim(export, root / "work", 2, sensors))


def _frame(seq: int, values: list[float]) -> bytes:
    body = struct.pack("<BH", P.MOTION_PROTOCOL_VERSION, seq) + struct.pack(f"<{len(values)}f", *values)
    return bytes([P.MOTION_START]) + body + struct.pack("<I", zlib.crc32(body))  # a valid CRC whatever the values


def test_the_sketch_walks_in_the_loop_as_its_model_and_the_host_build_specify(built):
    # One second of MuJoCo walking with a command change, the sketch driving: every frame acked, a step on every
    # frame (the host's, every 20 ms of the AVR's clock), every step's targets those of MotionFirmwareModel (the
    # link's specification) with the host build of the same C export fed the same frames, the servo pulses those
    # targets, and every loop() iteration that ran a step (serial parsing, the step, the PWM write, interrupts)
    # inside one period. Then a stop: the stance gate (the export's, in motion_core.c) blends the targets into the
    # stand pose over its 25 steps, after which every step's targets are the pose exactly and the pulses hold it.
    from meped_rl.assets import actuator_ranges
    from meped_rl.bridge.firmware_model import MotionFirmwareModel
    from meped_rl.export.c.host import load_host_policy
    from meped_rl.training.evaluation import EvalEpisodes, make_eval_env

    export, layout, make = built
    walk = ((0.5, 0.1, 0.0), (0.5, 0.12, 0.3), (1.2, 0.0, 0.0))  # the env ramps the command over 0.5 s
    env = make_eval_env(EvalEpisodes("walk", 0.0, 1, 2.2, 0, sequence=walk))
    with make() as sim:
        td, log = sil.walk(sim, env, 110, layout, LIMITS)
    env.close()
    assert td.shape == (1, 110) and not bool(td["next", "terminated"].any())
    acks = [P.decode_motion_ack(raw) for raw, _ in log.acks]
    assert [a.seq for a in acks] == log.frame_seq[: len(acks)] and len(acks) >= 49
    assert acks[0].status == P.AckStatus.RESYNC and all(a.status == P.AckStatus.ACCEPTED for a in acks[1:])
    it = log.step_iterations()
    gaps_ms = np.diff(it[:, 0]) / 16000
    assert len(it) >= 108 and gaps_ms.min() > 14.0 and np.all(np.abs(gaps_ms[1:] - 20.0) < 1.5)  # paced by the frames
    assert np.all(it[:, 1] - it[:, 0] < sil.PERIOD_CYCLES), (it[:, 1] - it[:, 0]).max()
    # the specification replayed: each step ran on the last frame whose ack had gone out before it
    host = load_host_policy(export)
    assert host.stance is not None and host.stance.steps == 25
    model = MotionFirmwareModel(actuator_ranges("meped"), layout, motion_dim=2, command_limits=LIMITS,
                                stance=host.stance)  # fmt: skip
    ack_end, fed, blend = [end for _, end in log.acks], 0, []
    for n, row in enumerate(it):
        while fed < len(ack_end) and ack_end[fed] - P.MOTION_ACK_LEN * sil.BYTE_CYCLES < row[2]:
            model.measure_echo(None if acks[fed].echo_us == P.ECHO_NONE else acks[fed].echo_us)  # checked below
            assert model.feed(log.frames[fed], int(row[2] // 16000)) == [log.acks[fed][0]]
            fed += 1
        if model.fresh:
            host.reset()
        q = host.step_q(model.observation(), model.command)
        model.apply(q, int(row[2] // 16000))
        np.testing.assert_array_equal(log.step_targets[n], model.targets_q, err_msg=f"step {n}")
        blend.append(model.stance_k)
    pulses = sil.pulses_to_angles(np.stack(log.step_pulses))
    assert np.abs(pulses - np.stack(log.step_targets) / 1e4).max() <= 1.6e-3  # 1 us of pulse
    # the stop: from the first frame whose command stands, blended in over 25 steps, then the pose held
    blend, stood = np.asarray(blend), int(np.flatnonzero([host.stance.standing(c) for c in log.commands])[0])
    assert 60 < stood < 80 and blend[:stood].max() == 0 and blend[stood : stood + 25].tolist() == list(range(1, 26))
    assert np.all(blend[stood + 25 :] == 25) and len(blend) == len(log.commands)
    rest = np.stack(log.step_targets)[blend == 25]
    assert len(rest) >= 8 and np.all(rest == 0) and np.abs(np.stack(log.step_targets)[40:50]).max() > 500
    assert np.abs(pulses[blend == 25]).max() <= 1.6e-3 and np.ptp(np.stack(log.step_pulses)[blend == 25], 0).max() == 0
    timing = sil.walk_timing(log)
    assert timing["command_changes"] > 0 and timing["round_trip_ms_max"] < 20.0
    # The HC-SR04 fed from MuJoCo's range finder: a measurement every 100 ms from the first; each ack's range is
    # that of one of the windows before it (a trigger's window, the echo up to 26 ms later, the ack after that)
    # within the sensor's resolution (0.3 cm; the sketch times the echo to micros()'s 4 us, 0.7 mm)
    measured = [(k, a.range_m) for k, a in enumerate(acks) if a.echo_us != P.ECHO_NONE]
    assert measured and measured[0][0] <= 8 and len(measured) == len(acks) - measured[0][0]
    given = td["range"][0, :, 0].double().numpy()  # MuJoCo's range finder at each window's start (m)
    for k, r in measured:
        assert np.abs(given[max(0, k - 8) : k + 1] - r).min() <= P.ECHO_RESOLUTION_M, (k, r)


def test_the_sketch_refuses_random_truncated_and_forged_frames_and_holds(built):
    # Bytes through the virtual UART, answered as MotionFirmwareModel answers them byte for byte: noise rich in
    # start bytes, truncated and bit-flipped frames and a NaN command under a valid CRC get no ack and leave the
    # servos off; then valid frames (with noise between them) run the policy; only noise for 400 ms holds it (no
    # step, the targets kept); an old frame is stale; a newer one restarts it.
    from meped_rl.assets import actuator_ranges
    from meped_rl.bridge.firmware_model import BridgeState, MotionFirmwareModel

    _, layout, make = built
    sensors = sum(f["size"] for f in P.sensor_layout(layout))
    rng = np.random.default_rng(3)
    model = MotionFirmwareModel(actuator_ranges("meped"), layout, motion_dim=2, command_limits=LIMITS)

    def valid(seq: int) -> bytes:
        return P.encode_motion(seq, [0.1, 0.05], rng.normal(size=sensors) * 0.1, LIMITS)

    def noise(n: int) -> bytes:
        data = rng.integers(0, 256, n, dtype=np.uint8)
        data[rng.random(n) < 0.3] = P.MOTION_START
        return data.tobytes()

    plan: list[tuple[float, bytes]] = [(0.0, noise(300))]  # (ms on the line, bytes)
    plan += [(30.0, valid(5)[:30]), (40.0, bytes(b ^ (1 if i == 17 else 0) for i, b in enumerate(valid(6)))),
             (50.0, _frame(7, [float("nan"), 0.0] + [0.0] * sensors)), (60.0, _frame(8, [5.0, 0.0] + [0.0] * sensors))]
    plan += [(80.0 + 20.0 * i, valid(10 + i) + noise(int(rng.integers(0, 20)))) for i in range(10)]
    plan += [(300.0 + 40.0 * i, noise(30) + valid(40)[: int(rng.integers(1, 60))]) for i in range(10)]  # no frame
    plan += [(720.0, valid(15)), (760.0, valid(30)), (780.0, valid(31))]
    sent, states = [], {}
    with make() as sim:
        for t_ms, data in plan:
            sent += sim.run(int(t_ms * 16000)).sent
            w = sim.run(int(t_ms * 16000) + 1, data)
            sent += w.sent
            states[t_ms] = w.motion
        end = sim.run(int(820 * 16000))
        sent += end.sent
    got = bytes(b for b, _ in sent)
    # the model, fed each chunk at the time its last byte is in (the sketch answers once it has it)
    expected = b""
    for t_ms, data in plan:
        expected += b"".join(model.feed(data, int(t_ms + len(data) * sil.BYTE_CYCLES / 16000)))
    model.tick(820)
    assert got == expected
    acks = [P.decode_motion_ack(got[i : i + P.MOTION_ACK_LEN]) for i in range(0, len(got), P.MOTION_ACK_LEN)]
    statuses = [(a.seq, a.status) for a in acks]
    assert statuses[0] == (10, P.AckStatus.RESYNC) and (15, P.AckStatus.STALE) in statuses
    assert (30, P.AckStatus.RESYNC) in statuses
    m = end.motion
    assert m["rejected"] == model.rejected == 2  # the NaN command and the one outside its range
    assert (m["accepted"], m["stale"], m["restarts"]) == (model.accepted, model.stale, model.restarts) == (12, 1, 2)
    assert states[0.0]["state"] == BridgeState.BOOT and states[60.0]["steps"] == 0  # servos never switched on
    hold = [states[t] for t in sorted(states) if 540 <= t <= 720]
    assert all(s["state"] == BridgeState.HOLD for s in hold)
    assert len({int(s["steps"]) for s in hold}) == 1 and len({tuple(s["target"]) for s in hold}) == 1
    assert m["state"] == BridgeState.RUN and m["steps"] > hold[0]["steps"]
