"""meped_rl.modules' public API: the cores import with torch alone, the TorchRL actor,
the critics and their factories are exported lazily."""

import subprocess
import sys

import pytest

HEAVY = ("torchrl", "tensordict", "mujoco", "dm_control")


def _run(code: str) -> str:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=False)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout.strip()


def test_import_loads_torch_and_numpy_only_and_lazy_names_load_on_access():
    code = f"""
import sys
import meped_rl.modules as m
print(sorted(k for k in {HEAVY!r} if k in sys.modules))
core = m.DNNCPG()
print(sorted(k for k in {HEAVY!r} if k in sys.modules))
from meped_rl.modules import DNNCPGActor, make_dnn_cpg_actor, make_critic, RecurrentCritic
import meped_rl.modules.actor as actor, meped_rl.modules.critic as critic
print(DNNCPGActor is actor.DNNCPGActor, make_dnn_cpg_actor is actor.make_dnn_cpg_actor,
      make_critic is critic.make_critic, RecurrentCritic is critic.RecurrentCritic, "torchrl" in sys.modules)
"""
    before, after_core, lazy = _run(code).splitlines()
    assert before == "[]" and after_core == "[]"
    assert lazy == "True True True True True"


def test_every_exported_name_resolves_and_unknown_names_raise():
    import meped_rl.modules as m

    for name in m.__all__:
        assert getattr(m, name) is not None, name
    assert {"DNNCPGActor", "make_dnn_cpg_actor", "make_critic", "MLPCritic", "CriticModule"} <= set(dir(m))
    with pytest.raises(AttributeError, match="no attribute 'DNNCPGActr'"):
        m.DNNCPGActr  # noqa: B018
