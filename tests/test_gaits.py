"""Ideal drive function (SPEC §3, eq. 3.6-3.12), FFT frequency and the supervised data sets."""

import math

import pytest
import torch

from meped_rl.assets import load_model, thigh_length
from meped_rl.gaits import (
    GaitParams,
    ankle_angles,
    build_gait_dataset,
    drive_function,
    fundamental_frequency,
    gait_grid,
    gait_schedule,
    gait_speed,
    library_dataset,
    schedule_positions,
    select_library_gaits,
)

TS, TW, TH, TK = 0.6, 0.2, 0.4, 0.5
T = TS + TW
BETA = TS / T


def dense(ts=TS, tw=TW, th=TH, tk=TK, cycles=2, n=20001):
    t = torch.linspace(0.0, cycles * (ts + tw), n, dtype=torch.float64)
    return t, drive_function(t, ts, tw, th, tk)


def test_shape_and_actuator_order():
    t, q = dense()
    assert q.shape == (t.numel(), 8)
    batched = drive_function(torch.arange(10) * 0.01, torch.tensor([0.6, 0.3]), 0.2, torch.tensor([0.4, 0.2]), 0.5)
    assert batched.shape == (2, 10, 8)


def test_continuity():
    t, q = dense()
    dt = float(t[1] - t[0])
    # max slope of the fastest branch (swing) times dt bounds every jump of a continuous function
    max_step = (TH * math.pi / ((1 - BETA) * T) + TK * math.pi / ((1 - BETA) * T)) * dt
    assert float((q[1:] - q[:-1]).abs().max()) <= 1.01 * max_step


def test_hip_extremes_at_spec_phases():
    taus = torch.tensor([0.0, BETA * T / 2, T * (2 - BETA) / 2], dtype=torch.float64)
    q = drive_function(taus, TS, TW, TH, TK)  # leg 0 (FR): tau = t
    assert torch.allclose(q[:, 0], torch.tensor([0.0, -TH, TH], dtype=torch.float64), atol=1e-12)
    _, dense_q = dense()
    assert float(dense_q[:, 0].max()) == pytest.approx(TH, abs=1e-6)
    assert float(dense_q[:, 0].min()) == pytest.approx(-TH, abs=1e-6)


def test_knee_zero_in_stance_half_sine_in_swing():
    t, q = dense(cycles=1)
    tau = torch.remainder(t, T)
    swing = (tau >= BETA * T / 2) & (tau < T * (2 - BETA) / 2)
    knee = q[:, 1]
    assert float(knee[~swing].abs().max()) == 0.0
    s = (tau[swing] - BETA * T / 2) / ((1 - BETA) * T)  # 0..1 across the swing
    assert torch.allclose(knee[swing], TK * torch.sin(math.pi * s), atol=1e-9)
    # right hip rises during the swing (eq. 3.10's condition)
    assert bool((q[1:, 0][swing[1:] & swing[:-1]] >= q[:-1, 0][swing[1:] & swing[:-1]] - 1e-12).all())


def test_quarter_period_shift_and_mirrored_left_hips():
    t, q = dense(cycles=3, n=24001)
    dt = float(t[1] - t[0])
    shift = round(T / 4 / dt)
    for leg in range(1, 4):
        sign = -1.0 if leg >= 2 else 1.0
        lagged = q[leg * shift :, 2 * leg]
        lead = q[: q.shape[0] - leg * shift, 0]
        assert torch.allclose(lagged, sign * lead, atol=1e-6), leg
        assert torch.allclose(q[leg * shift :, 2 * leg + 1], q[: q.shape[0] - leg * shift, 1], atol=1e-6)


def test_ankle_is_minus_one_percent_of_knee():
    _, q = dense()
    assert torch.allclose(ankle_angles(q), -0.01 * q[:, 1::2])
    with pytest.raises(ValueError, match=r"\[\.\.\., 8\]"):
        ankle_angles(torch.zeros(3, 7))


def test_ankle_angles_satisfy_mujocos_equality_constraints():
    """MuJoCo's own residual of the <leg>_ankle_coupling equalities is zero at our ankle angles."""
    import mujoco

    from meped_rl.assets import ACTUATOR_NAMES

    model = load_model("simplified", scene=False)
    data = mujoco.MjData(model)
    _, q = dense()
    q = q[::37].double()
    eq_rows = None
    for row in q:
        data.qpos[:] = model.qpos0
        for name, angle in zip(ACTUATOR_NAMES, row.tolist(), strict=True):
            data.qpos[model.jnt_qposadr[model.actuator(name).trnid[0]]] = angle
        for leg, angle in zip(("FR", "BR", "FL", "BL"), ankle_angles(row).tolist(), strict=True):
            data.qpos[model.jnt_qposadr[model.joint(f"{leg}_ankle").id]] = angle
        mujoco.mj_forward(model, data)
        eq_rows = data.efc_type[: data.nefc] == mujoco.mjtConstraint.mjCNSTR_EQUALITY
        assert int(eq_rows.sum()) == 4
        assert abs(data.efc_pos[: data.nefc][eq_rows]).max() < 1e-12
    from meped_rl.assets import ankle_ratio, model_path

    assert ankle_ratio() == pytest.approx(-0.01) and ankle_ratio(model) == ankle_ratio()
    edited = mujoco.MjModel.from_xml_path(str(model_path("simplified", scene=False)))  # not the cached model
    edited.eq_data[edited.equality("BL_ankle_coupling").id, 2] = 0.1  # a quadratic term: no longer a ratio
    with pytest.raises(ValueError, match="BL_ankle_coupling polycoef .* not linear through zero"):
        ankle_ratio(edited)
    with pytest.raises(ValueError, match="no equality FR_ankle_coupling"):
        ankle_ratio(load_model("meped", scene=False))


def test_speed_eq_3_12_with_model_thigh_length():
    model = load_model("simplified")
    length = float(torch.tensor(model.body("FR_shin").pos).norm())  # hip axis -> knee axis in the MJCF
    assert thigh_length() == pytest.approx(length)
    v = gait_speed(TS, TW, TH)
    assert float(v) == pytest.approx(2 * length * TH / T)
    # v ∝ theta_h, v ∝ 1/T
    assert float(gait_speed(TS, TW, 2 * TH)) == pytest.approx(2 * float(v))
    assert float(gait_speed(2 * TS, 2 * TW, TH)) == pytest.approx(float(v) / 2)


@pytest.mark.parametrize("ts,tw", [(0.06, 0.02), (0.1, 0.033), (0.14, 0.046), (0.9, 0.3)])
def test_fft_fundamental_frequency(ts, tw):
    dt = 0.001
    steps = round(5 * (ts + tw) / dt)
    q = drive_function(torch.arange(steps) * dt, ts, tw, 0.5, 0.5)
    assert float(fundamental_frequency(q[:, 0], dt)) == pytest.approx(2 * math.pi / (ts + tw), rel=1e-3)


@pytest.mark.parametrize(
    "kwargs,name",
    [({"t_stance": 0.0}, "t_stance"), ({"t_swing": -0.1}, "t_swing"), ({"t_stance": float("nan")}, "t_stance"),
     ({"theta_hip": float("inf")}, "theta_hip")],
)
def test_bad_gait_parameters_name_the_argument(kwargs, name):
    args = {"t_stance": TS, "t_swing": TW, "theta_hip": TH, "theta_knee": TK} | kwargs
    with pytest.raises(ValueError, match=name):
        drive_function(torch.arange(5) * 0.01, **args)


def test_fft_rejects_bad_dt():
    with pytest.raises(ValueError, match="dt"):
        fundamental_frequency(torch.zeros(10), 0.0)


def test_dataset_targets_and_commands():
    params = gait_schedule(schedule_positions(5))
    ds = build_gait_dataset(params, 0.02, 96)
    assert ds.trajectories.shape == (5, 96, 8) and bool(ds.mask.all())
    assert torch.allclose(ds.omega0, 2 * math.pi / params.period)
    assert ds.command.shape == (5, 2) and bool((ds.command[:, 1] == 0).all())  # [v_forward, yaw_rate]: straight
    speed = ds.command[:, 0]
    assert bool((speed[1:] > speed[:-1]).all())  # the schedule's speed is monotonic: command -> gait
    assert torch.allclose(speed, 2 * thigh_length() * params.theta_hip / params.period)
    assert torch.allclose(ds.mu, (params.theta_hip / 0.25) ** 2)
    ahead = drive_function(torch.arange(1, 97) * 0.02, params.t_stance, params.t_swing, params.theta_hip,
                           params.theta_knee)
    assert torch.allclose(ds.targets, ahead, atol=1e-5)  # one step ahead of the trajectories
    held = schedule_positions(5, held_out=True)
    assert torch.allclose(held, torch.tensor([0.125, 0.375, 0.625, 0.875], dtype=held.dtype))


def test_schedule_duty_factor_pair_is_interpolated():
    s = torch.tensor([0.0, 0.5, 1.0])
    params = gait_schedule(s, period=(1.6, 0.6), duty_factor=(0.75, 0.7))
    assert torch.allclose(params.duty_factor, torch.tensor([0.75, 0.725, 0.7], dtype=params.duty_factor.dtype))
    assert torch.allclose(params.period, torch.tensor([1.6, 1.1, 0.6], dtype=params.period.dtype))
    same = gait_schedule(s, duty_factor=0.75)
    assert torch.equal(same.t_stance, gait_schedule(s, duty_factor=(0.75, 0.75)).t_stance)
    for bad in (1.2, (0.75, 1.0), (0.7,)):
        with pytest.raises(ValueError, match="duty_factor"):
            gait_schedule(s, duty_factor=bad)


def test_dataset_refuses_ambiguous_commands_and_masks_lengths():
    grid = gait_grid([0.3, 0.6], [0.1, 0.2], [0.2, 0.4], [0.5])  # (0.3,0.1,0.2) and (0.6,0.2,0.4) same speed
    with pytest.raises(ValueError, match="same command"):
        build_gait_dataset(grid, 0.02, 10)
    params = GaitParams([0.06, 0.1], [0.02, 0.033], [0.5, 0.5], [0.5, 0.5])
    ds = build_gait_dataset(params, 0.001, [400, 665], omega_source="fft", require_unique_commands=False)
    assert ds.mask.sum(-1).tolist() == [400, 665]
    assert float(ds.trajectories[0, 400:].abs().max()) == 0.0
    assert torch.allclose(ds.omega0, 2 * math.pi / params.period, rtol=1e-3)


def test_library_dataset_pairs_each_gait_with_its_measured_command():
    from meped_rl.gaits.library import Gait, GaitMeasurement, load_gait_library

    rows, _ = load_gait_library("simplified")
    chosen = select_library_gaits(rows, ("trot", "stand"), exclude_positions=(0.5,))
    assert {m.gait.pattern for m in chosen} == {"trot", "stand"}
    assert all(m.forward_speed >= -0.01 and m.gait.position != 0.5 for m in chosen)
    ds = library_dataset(chosen, 0.02, 64)
    i = ds.names.index("trot_s0.75_steer+0.50")
    m = next(r for r in chosen if r.gait.name == "trot_s0.75_steer+0.50")
    assert ds.command[i].tolist() == pytest.approx([m.forward_speed, m.yaw_rate])  # measured, not eq. 3.12
    t = torch.arange(65, dtype=torch.float64) * 0.02
    assert torch.allclose(ds.trajectories[i], m.gait.joint_targets(t[:-1]).float())
    assert torch.allclose(ds.targets[i], m.gait.joint_targets(t[1:]).float())
    assert ds.omega0[i] == pytest.approx(2 * math.pi / sum(m.gait.parameters()[k] for k in ("t_stance", "t_swing")))
    stand = ds.names.index("stand")
    assert float(ds.mu[stand]) == pytest.approx(0.2) and float(ds.targets[stand].abs().max()) == 0.0
    assert float(ds.omega0[stand]) == pytest.approx(float(ds.omega0.min()))  # the slowest trot's, not its own
    # the fastest trot steered turns less than the one before it: left out, the straight one kept
    names = {m.gait.name for m in chosen}
    assert "trot_s1.00_steer+0.00" in names and "trot_s1.00_steer+0.50" not in names
    assert "trot_s0.88_steer+0.50" in names and "trot_s1.00_steer-0.25" not in names
    twin = GaitMeasurement(Gait("trot", 0.0, 0.1), m.forward_speed + 1e-4, 0.0, 0.0, m.yaw_rate, 0.0, 20.0, 0, 3)
    with pytest.raises(ValueError, match="nearly the same measured command"):
        library_dataset([m, twin], 0.02, 64)
