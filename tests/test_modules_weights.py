"""meped_rl.modules.weights: the one weights format of every network, its checks, and the older formats it
still reads (files written by the code before it, tests/data/weights_v0)."""

import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch import nn

from meped_rl.modules.weights import FORMAT, load, load_weights_file, save_weights

V0 = Path(__file__).parent / "data" / "weights_v0"


def _same_tensors(network: nn.Module, stored: dict) -> bool:
    own = network.state_dict()
    return own.keys() == stored.keys() and all(torch.equal(own[k], stored[k]) for k in own)


def test_the_format_round_trips_a_network_with_weights_only(tmp_path):
    net = nn.Linear(3, 2)
    path = save_weights(tmp_path / "w.pt", net, "Linear", {"in_features": 3, "out_features": 2},
                        metrics={"loss": 0.5}, extra={"note": "x"})
    payload = torch.load(path, weights_only=True)
    assert payload["format"] == FORMAT and payload["kind"] == "Linear" and payload["note"] == "x"
    assert payload["metrics"] == {"loss": 0.5} and payload["config"] == {"in_features": 3, "out_features": 2}
    loaded, again = load(path, lambda c: nn.Linear(**c), "Linear", "linear layer", spec={"in_features": "size"})
    assert _same_tensors(loaded, net.state_dict()) and again["note"] == "x"
    with pytest.raises(ValueError, match="holds a 'Linear' network, not a 'Conv1d' .conv."):
        load_weights_file(path, "Conv1d", "conv")
    with pytest.raises(ValueError, match=r"extra entries \['kind'\] would replace"):
        save_weights(tmp_path / "x.pt", net, "Linear", {}, extra={"kind": "other"})


def test_errors_take_the_callers_subclass_and_name_the_file_and_the_entry(tmp_path):
    class MyError(ValueError):
        pass

    net = nn.Linear(3, 2)
    path = save_weights(tmp_path / "w.pt", net, "Linear", {"in_features": 3, "out_features": 2})
    payload = torch.load(path, weights_only=True)
    payload["config"]["in_features"] = 10**9
    torch.save(payload, tmp_path / "huge.pt")
    with pytest.raises(MyError, match=r"huge.pt': config entry 'in_features' exceeds the size limit 4096"):
        load(tmp_path / "huge.pt", lambda c: nn.Linear(**c), "Linear", "linear layer", error=MyError)
    payload["config"]["in_features"] = 4
    torch.save(payload, tmp_path / "misfit.pt")
    with pytest.raises(MyError, match=r"misfit.pt': state_dict does not fit the model: .*size mismatch"):
        load(tmp_path / "misfit.pt", lambda c: nn.Linear(**c), "Linear", "linear layer", error=MyError)
    payload["config"]["bogus"] = 1
    torch.save(payload, tmp_path / "bogus.pt")
    with pytest.raises(MyError, match=r"bogus.pt': stored Linear config is invalid: .*bogus"):
        load(tmp_path / "bogus.pt", lambda c: nn.Linear(**c), "Linear", "linear layer", error=MyError)
    with pytest.raises(FileNotFoundError, match="no linear layer checkpoint at '.*none.pt'"):
        load(tmp_path / "none.pt", lambda c: nn.Linear(**c), "Linear", "linear layer", error=MyError)


def test_the_module_imports_with_torch_alone():
    code = ("import sys, meped_rl.modules.weights; print(sorted(m for m in ('torchrl', 'tensordict', 'mujoco', "
            "'dm_control', 'meped_rl.assets', 'meped_rl.training') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=False)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "[]"


def test_a_pretraining_and_a_ddpg_exported_core_of_the_older_format_load(tmp_path):
    from meped_rl.training.calibration import CalibrationConfig, save_calibrated
    from meped_rl.training.pretrain import LEGACY_FORMAT, read_pretrained

    for name, experiment, metrics in (("pretrain.pt", "exp9", {"final": {"trajectory_nmse": 0.5}}),
                                      ("ddpg_actor.pt", "ddpg", {"speed": 0.1})):
        stored = torch.load(V0 / name, weights_only=True)
        assert stored["format"] == LEGACY_FORMAT
        core, payload = read_pretrained(V0 / name)
        assert _same_tensors(core, stored["state_dict"]) and dict(core.config) == stored["config"]
        assert payload["experiment"] == experiment and payload["metrics"] == metrics
    # a calibration of an older file writes the current format
    core, _ = read_pretrained(V0 / "pretrain.pt")
    out = save_calibrated(V0 / "pretrain.pt", core, [{"x": 1}], CalibrationConfig(), tmp_path / "cal.pt")
    payload = torch.load(out, weights_only=True)
    assert payload["format"] == FORMAT and payload["experiment"] == "exp9+calibration"
    assert payload["metrics"]["calibration"]["rounds"] == [{"x": 1}] and "final" in payload["metrics"]


def test_the_ddpg_actor_is_exported_as_a_dnn_cpg_core(tmp_path):
    from meped_rl.modules.actor import DNNCPGActor
    from meped_rl.training.ddpg import export_actor
    from meped_rl.training.pretrain import read_pretrained

    core, _ = read_pretrained(V0 / "ddpg_actor.pt")
    path = export_actor(tmp_path / "actor.pt", DNNCPGActor(core), {"speed": 0.2})
    payload = torch.load(path, weights_only=True)
    assert (payload["format"], payload["kind"], payload["experiment"]) == (FORMAT, "DNNCPG", "ddpg")
    again, _ = read_pretrained(path)
    assert _same_tensors(again, core.state_dict())


def test_a_behaviour_of_the_older_format_loads():
    from meped_rl.behaviours.policy import LEGACY_FORMAT, load_behaviour

    stored = torch.load(V0 / "behaviour.pt", weights_only=True)
    assert stored["format"] == LEGACY_FORMAT
    actor, meta = load_behaviour(V0 / "behaviour.pt")
    assert _same_tensors(actor.core, stored["state_dict"]) and actor.in_keys == stored["keys"]
    assert (actor.core.obs_dim, actor.core.hidden, actor.core.beacon_at) == (12, [4], 5)
    assert meta == {"hold_steps": 10, "command_low": [0.0, -0.5], "command_high": [0.1, 0.5],
                    "locomotion": "loco.pt", "metrics": {"success": 0.25}}


def test_a_search_behaviour_and_a_detector_of_the_older_formats_load():
    from meped_rl.behaviours.search import DETECTOR_FORMAT, SEARCH_FORMAT, load_detector, load_search

    stored = torch.load(V0 / "search.pt", weights_only=True)
    assert stored["format"] == SEARCH_FORMAT
    actor, meta = load_search(V0 / "search.pt")
    assert _same_tensors(actor.core, stored["state_dict"]) and (actor.core.hidden, actor.core.prior) == ([4], True)
    assert meta["detector"] == "detector.pt" and meta["hold_steps"] == 10 and meta["metrics"] == {"found": 0.5}
    stored = torch.load(V0 / "detector.pt", weights_only=True)
    assert stored["format"] == DETECTOR_FORMAT
    detector = load_detector(V0 / "detector.pt")
    assert _same_tensors(detector, stored["state_dict"]) and detector.embedding == 2
