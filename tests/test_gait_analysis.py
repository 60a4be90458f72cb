"""Gait analysis (meped_rl.training.gait_analysis): duty factor, phase pattern, gait class, transition
speed against square-wave contacts of known timing, and the trot of the gait controller in MuJoCo."""

import numpy as np
import pytest
import torch

from meped_rl.envs import CONTROL_TIMESTEP, make_env
from meped_rl.gaits.controller import GaitController
from meped_rl.training.gait_analysis import (
    classify_gait,
    cot_at_speed,
    duty_factors,
    gait_frequency,
    library_cot_curves,
    phase_offsets,
    plot_footfall,
    transition_speed,
)

DT = CONTROL_TIMESTEP


def square_contacts(period: float, beta: float, offsets, seconds: float = 8.0) -> np.ndarray:
    """[T, 4]: leg i down while ((t / period - offset_i) mod 1) < beta (it lags leg 0 by offset_i periods)."""
    t = np.arange(int(round(seconds / DT))) * DT
    phase = np.remainder(t[:, None] / period - np.asarray(offsets)[None], 1.0)
    return (phase < beta).astype(np.float32)


@pytest.mark.parametrize("period, beta, offsets", [(0.5, 0.5, (0.0, 0.5, 0.5, 0.0)),
                                                    (1.0, 0.75, (0.0, 0.25, 0.5, 0.75)),
                                                    (0.8, 0.6, (0.0, 0.3, 0.1, 0.7))])
def test_duty_factor_frequency_and_offsets_of_known_square_waves(period, beta, offsets):
    contact = square_contacts(period, beta, offsets)
    # within one sample per period (the contact's time quantisation)
    assert duty_factors(contact) == pytest.approx([beta] * 4, abs=DT / period + 1e-9)
    assert gait_frequency(contact, DT) == pytest.approx(1.0 / period, abs=1.0 / 8.0)  # one FFT bin
    lag = phase_offsets(contact, DT)
    err = np.abs(np.remainder(lag - np.asarray(offsets) + 0.5, 1.0) - 0.5)
    assert err.max() < 0.03


def test_batched_contacts_give_each_episode_its_own_pattern():
    both = np.stack([square_contacts(0.5, 0.5, (0.0, 0.5, 0.5, 0.0)), square_contacts(1.0, 0.75, (0, .25, .5, .75))])
    assert classify_gait(phase_offsets(both, DT), duty_factors(both)) == ["trot", "walk"]


def test_classes_stand_and_other():
    still = np.ones((200, 4))
    assert classify_gait(phase_offsets(still, DT), duty_factors(still)) == ["stand"]
    pace = square_contacts(0.5, 0.5, (0.0, 0.0, 0.5, 0.5))  # lateral pairs: neither walk nor trot
    assert classify_gait(phase_offsets(pace, DT), duty_factors(pace)) == ["other"]


def test_transition_speed():
    assert transition_speed([0.1, 0.02, 0.05, 0.15], ["trot", "stand", "walk", "trot"]) == pytest.approx(0.075)
    assert transition_speed([0.02, 0.05], ["trot", "trot"]) is None
    assert transition_speed([0.02, 0.05, 0.1], ["trot", "other", "trot"]) is None  # a drift is no transition
    assert transition_speed([0.02, 0.05, 0.1, 0.2], ["trot", "other", "walk", "trot"]) == pytest.approx(0.06)


def test_bad_contacts_are_refused():
    with pytest.raises(ValueError, match="foot contacts"):
        duty_factors(np.ones((10, 3)))


def test_library_curves_and_interpolation():
    curves = library_cot_curves("simplified")
    assert set(curves) == {"walk", "trot"} and all(len(rows) >= 2 for rows in curves.values())
    trot = curves["trot"]
    a, b = sorted(trot, key=lambda r: r["forward_speed"])[:2]
    mid = 0.5 * (a["forward_speed"] + b["forward_speed"])
    assert cot_at_speed(trot, mid) == pytest.approx(0.5 * (a["cot"] + b["cot"]))
    assert np.isnan(cot_at_speed(trot, 10.0))


def test_the_gait_controller_trots_in_mujoco(tmp_path):
    """MuJoCo's touch sensors under the controller's trot (drive function with TROT_OFFSETS) read as a trot."""
    env = make_env("walk", num_envs=2, seed=1_000_000_000, time_limit=6.0, command={"fixed": (0.1, 0.0)})
    policy = GaitController(2)
    with torch.no_grad():
        td = env.rollout(300, policy, break_when_any_done=False)
    contact = td["next", "foot_contact"][:, 100:].numpy()  # after 2 s
    duty = duty_factors(contact)
    assert classify_gait(phase_offsets(contact, DT), duty) == ["trot", "trot"]
    assert np.all((duty > 0.3) & (duty < 0.9))
    path = plot_footfall(contact[0], DT, tmp_path / "f.png", "trot", td["next", "command"][0, 100:].numpy())
    assert path.stat().st_size > 0
