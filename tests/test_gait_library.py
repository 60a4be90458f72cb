"""The gait library: trot and steering drive functions, and labels measured in MuJoCo."""

import math

import pytest
import torch

from meped_rl.assets import VARIANTS
from meped_rl.gaits import drive_function
from meped_rl.gaits.drive import TROT_OFFSETS, steering_hip_scale
from meped_rl.gaits.library import (
    Gait,
    GaitMeasurement,
    default_gait_library,
    envelope_gaits,
    envelope_path,
    fastest_forward_speed,
    load_gait_library,
    measure_gait,
)

TS, TW, TH, TK = 0.4, 0.4, 0.4, 0.5  # a trot: beta = 0.5
T = TS + TW


def dense(**kwargs):
    t = torch.linspace(0.0, 3 * T, 24001, dtype=torch.float64)
    return t, drive_function(t, TS, TW, TH, TK, **kwargs)


def test_trot_moves_diagonal_pairs_together_half_a_period_apart():
    t, q = dense(phase_offsets=TROT_OFFSETS)
    half = round(T / 2 / float(t[1] - t[0]))
    fr_hip, br_hip, fl_hip, bl_hip = q[:, 0], q[:, 2], q[:, 4], q[:, 6]
    assert torch.allclose(bl_hip, -fr_hip)  # same phase, mirrored left joint (eq. 3.9)
    assert torch.allclose(q[:, 7], q[:, 1])  # FR and BL knees lift together
    assert torch.allclose(fl_hip, -br_hip) and torch.allclose(q[:, 5], q[:, 3])
    assert torch.allclose(br_hip[half:], fr_hip[:-half], atol=1e-6)  # the other pair, T/2 later
    # beta = 0.5: at every instant exactly one diagonal pair is in swing (knee lifted)
    lifted = (q[:, 1::2] > 1e-9).float()
    assert float((lifted[:, 0] * lifted[:, 1]).max()) == 0.0


def test_steering_scales_each_sides_stride():
    _, straight = dense()
    _, left = dense(hip_scale=steering_hip_scale(0.25))
    _, in_place = dense(hip_scale=steering_hip_scale(-1.0))
    right_hips, left_hips = slice(0, 4, 2), slice(4, 8, 2)
    assert torch.equal(left[:, right_hips], straight[:, right_hips])
    assert torch.allclose(left[:, left_hips], 0.5 * straight[:, left_hips])  # 1 - 2 * 0.25
    assert torch.allclose(in_place[:, right_hips], -straight[:, right_hips])  # right side strokes backwards
    assert torch.equal(in_place[:, 1::2], straight[:, 1::2])  # knees lift as before
    with pytest.raises(ValueError, match="steer"):
        steering_hip_scale(1.5)
    with pytest.raises(ValueError, match="hip_scale"):
        drive_function(torch.arange(3) * 0.02, TS, TW, TH, TK, hip_scale=torch.ones(3))


def test_library_gaits_respect_the_servo_speed_limit():
    from meped_rl.assets import load_model

    max_speed = (math.pi / 3) / 0.1  # SG90: 0.1 s per 60 degrees = 10.47 rad/s (the model's README)
    ranges = torch.as_tensor(load_model("simplified").actuator_ctrlrange)
    dt = 0.002
    for gait in default_gait_library():
        p = gait.parameters()
        t = torch.arange(0.0, 2 * (p["t_stance"] + p["t_swing"]), dt, dtype=torch.float64)
        q = gait.joint_targets(t)
        speed = (q[1:] - q[:-1]).abs().max() / dt
        assert float(speed) <= max_speed * 1.01, gait.name
        assert bool((q >= ranges[:, 0] - 1e-9).all() and (q <= ranges[:, 1] + 1e-9).all()), gait.name


def _assert_same_measurement(again: GaitMeasurement, committed: GaitMeasurement) -> None:
    """The same gait, falls and episodes, and the same numbers to 1e-6 relative: the committed files were measured
    on another machine, whose floating-point sums differ from this one's in the last digits (seen: 1e-14 m/s on the
    simplified model, 1e-11 m/s on the four-bar one, whose closed loops amplify them)."""
    assert (again.gait, again.falls, again.episodes) == (committed.gait, committed.falls, committed.episodes)
    for name in ("forward_speed", "forward_speed_std", "lateral_speed", "yaw_rate", "yaw_rate_std", "cot"):
        assert getattr(again, name) == pytest.approx(getattr(committed, name), rel=1e-6, abs=1e-9), name


@pytest.mark.parametrize("variant", VARIANTS)
def test_committed_library_is_what_the_simulator_measures(variant):
    rows, settings = load_gait_library(variant)
    assert [m.gait for m in rows] == default_gait_library()
    by_gait = {m.gait: m for m in rows}
    for gait in (Gait("walk", 0.5, 0.0), Gait("trot", 1.0, -0.5)):
        again = measure_gait(gait, variant=variant, **settings)
        _assert_same_measurement(again, by_gait[gait])


@pytest.mark.parametrize("variant", VARIANTS)
def test_measured_labels_make_sense(variant):
    rows, _ = load_gait_library(variant)
    by_gait = {m.gait: m for m in rows}
    assert sum(m.falls for m in rows) == 0
    stand = by_gait[Gait("stand")]
    assert abs(stand.forward_speed) < 1e-3 and abs(stand.yaw_rate) < 1e-3
    for pattern in ("walk", "trot"):
        straight = sorted((m for m in rows if m.gait.pattern == pattern and m.gait.steer == 0.0),
                          key=lambda m: m.gait.position)
        speeds = [m.forward_speed for m in straight]
        assert speeds[-1] > 10 * speeds[0], (pattern, speeds)
        if pattern == "trot":  # the trot's speed rises along its whole schedule: its command picks one gait
            assert speeds == sorted(speeds), speeds
        for m in straight:  # open-loop drift is smaller than what half a steering turns
            steered = min(abs(by_gait[Gait(pattern, m.gait.position, s)].yaw_rate) for s in (-0.5, 0.5))
            assert abs(m.yaw_rate) < 0.5 * steered, m.gait.name
        for position in {m.gait.position for m in straight}:
            turns = [m.yaw_rate for m in sorted((m for m in rows if m.gait.pattern == pattern
                                                  and m.gait.position == position), key=lambda m: m.gait.steer)]
            if pattern == "trot":  # the controller's gait: more steer, faster left turn, everywhere
                assert turns == sorted(turns), (position, turns)
            assert turns[0] < 0.0 < turns[-1] and turns[1] < 0.0 < turns[-2], (pattern, position, turns)
    fastest_trot = max(m.forward_speed for m in rows if m.gait.pattern == "trot")
    fastest_walk = max(m.forward_speed for m in rows if m.gait.pattern == "walk")
    assert fastest_trot > 0.15 and fastest_trot > fastest_walk


def test_bad_gait_and_library_file(tmp_path):
    with pytest.raises(ValueError, match="pattern"):
        Gait("gallop")
    with pytest.raises(ValueError, match="position"):
        Gait("walk", 1.5)
    bad = tmp_path / "lib.json"
    bad.write_bytes(b"\x00\xff")
    with pytest.raises(ValueError, match="gait library"):
        load_gait_library(path=bad)
    bad.write_text('{"format": "other"}')
    with pytest.raises(ValueError, match="not a gait library"):
        load_gait_library(path=bad)


@pytest.mark.parametrize("variant", VARIANTS)
def test_committed_envelope_grid_is_what_the_simulator_measures(variant):
    rows, settings = load_gait_library(variant, envelope_path(variant))
    assert [m.gait for m in rows] == envelope_gaits()
    assert not set(envelope_gaits()) & set(default_gait_library())  # only gaits the library lacks
    by_gait = {m.gait: m for m in rows}
    again = measure_gait(Gait("trot", 0.9375, 0.25), variant=variant, **settings)  # the fastest 0.4 rad/s turn
    _assert_same_measurement(again, by_gait[again.gait])
    assert again.yaw_rate > 0.4 and again.forward_speed > 0.19


def _row(position: float, steer: float, v: float, w: float, falls: int = 0) -> GaitMeasurement:
    return GaitMeasurement(Gait("trot", position, steer), v, 0.0, 0.0, w, 0.0, 10.0, falls, 3)


def test_fastest_forward_speed_interpolates_along_each_steering_curve():
    rows = [_row(1.0, 0.0, 0.24, -0.02), _row(1.0, 0.25, 0.16, 0.42), _row(1.0, 0.5, 0.10, 0.66),
            _row(0.5, 0.0, 0.05, 0.0), _row(0.5, 0.5, 0.03, 0.40),
            _row(0.9, 0.25, 0.30, 0.30, falls=1)]  # a gait that fell never counts
    speed, (a, b) = fastest_forward_speed(rows, 0.2)
    # between (-0.02, 0.24) and (0.42, 0.16): 0.24 + (0.22 / 0.44) * (0.16 - 0.24) = 0.20
    assert speed == pytest.approx(0.20, abs=1e-12) and (a.steer, b.steer) == (0.0, 0.25)
    assert fastest_forward_speed(rows, 0.5)[0] == pytest.approx(0.16 + (0.08 / 0.24) * (0.10 - 0.16), abs=1e-12)
    # straight ahead: the gait drifting 0.02 rad/s at 0.24 m/s (4.8 deg/m) is within the 5 deg/m target
    assert fastest_forward_speed(rows, 0.0)[0] == 0.24
    assert fastest_forward_speed(rows, 0.0, drift=0.0)[0] == pytest.approx(0.24 - (0.02 / 0.44) * 0.08, abs=1e-12)
    with pytest.raises(ValueError, match="no measured gait turns at 0.7"):
        fastest_forward_speed(rows, 0.7)
