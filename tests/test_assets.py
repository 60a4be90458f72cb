"""The MJCF models: they compile, step cleanly, weigh what Table 2.1 says, and close their loops."""

import importlib.util
from pathlib import Path

import mujoco
import numpy as np
import pytest

from meped_rl import assets
from meped_rl.envs.assembly import LoopCloser

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("variant", assets.VARIANTS)
def test_model_steps_one_second_of_random_controls_without_warnings(variant):
    model = assets.load_model(variant)
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    lo, hi = model.actuator_ctrlrange.T
    for step in range(500):  # 1 s at 2 ms
        if step % 25 == 0:
            data.ctrl[:] = rng.uniform(lo, hi)
        mujoco.mj_step(model, data)
    assert model.opt.timestep == pytest.approx(0.002)
    assert all(w.number == 0 for w in data.warning)
    assert np.all(np.isfinite(data.qpos))


@pytest.mark.parametrize("variant", assets.VARIANTS)
def test_total_mass_matches_the_report(variant):
    assert assets.total_mass(variant) == pytest.approx(0.34532, rel=0.01)


@pytest.mark.parametrize("variant", assets.VARIANTS)
def test_actuator_order_and_names(variant):
    model = assets.load_model(variant)
    names = tuple(model.actuator(i).name for i in range(model.nu))
    assert names == ("FR_hip", "FR_knee", "BR_hip", "BR_knee", "FL_hip", "FL_knee", "BL_hip", "BL_knee")
    # joint name = actuator name; SG90 torque limit
    for i, name in enumerate(names):
        assert model.joint(model.actuator_trnid[i, 0]).name == name
    np.testing.assert_allclose(model.actuator_forcerange, np.tile([-0.147, 0.147], (8, 1)))


def test_simplified_has_twelve_hinges_and_meped_has_passive_fourbar_joints():
    simple, full = assets.load_model("simplified"), assets.load_model("meped")
    assert simple.njnt - 1 == 12 and simple.neq == 4
    assert full.nu == 8 and {full.joint(f"FR_{j}").name for j in ("coupler", "shin")} == {"FR_coupler", "FR_shin"}


def test_committed_xml_is_the_generators_output(tmp_path, monkeypatch):
    spec = importlib.util.spec_from_file_location("make_models", ROOT / "tools" / "make_meped_models.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    monkeypatch.setattr(gen, "OUT", tmp_path)
    gen.main()
    for f in tmp_path.iterdir():
        assert f.read_text() == (assets.ASSET_DIR / f.name).read_text(), f"{f.name} differs from the generator"


def _rollout_loop_errors(variant: str) -> np.ndarray:
    model = assets.load_model(variant)
    data = mujoco.MjData(model)
    closer = LoopCloser(model)
    rng = np.random.default_rng(1)
    lo, hi = model.actuator_ctrlrange.T
    errors = []
    for step in range(1500):
        if step % 150 == 0:
            data.ctrl[:] = rng.uniform(lo, hi)
        mujoco.mj_step(model, data)
        errors.append(closer.residual(data))
    return np.array(errors)


def test_ankle_coupling_holds_through_a_rollout():
    assert _rollout_loop_errors("simplified").max() < 1e-3  # rad


def test_fourbar_stays_closed_through_a_rollout():
    assert _rollout_loop_errors("meped").max() < 1e-4  # m


def test_loop_closer_solves_the_passive_joints_exactly():
    model = assets.load_model("meped")
    data = mujoco.MjData(model)
    knee = [model.joint(f"{leg}_knee").qposadr[0] for leg in assets.LEGS]
    data.qpos[knee] = [0.9, -0.4, 0.3, 0.6]
    closer = LoopCloser(model)
    assert closer.residual(data).max() > 1e-3  # passive joints still at zero: loop open
    closer.close(data)
    assert closer.residual(data).max() < 1e-9
    # near-parallelogram linkage: the shin turns almost with the servo
    shin = [model.joint(f"{leg}_shin").qposadr[0] for leg in assets.LEGS]
    np.testing.assert_allclose(data.qpos[shin], data.qpos[knee], atol=0.05)


def test_unknown_variant_lists_the_valid_names():
    with pytest.raises(ValueError, match="simplified, meped"):
        assets.model_path("spot")
