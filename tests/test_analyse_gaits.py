"""recipes/analyse_gaits.py: a tiny speed sweep of the gait controller writes strict JSON and the plots."""

import json
from pathlib import Path

from recipe_helpers import load_recipe

ROOT = Path(__file__).resolve().parents[1]
analyse = load_recipe("analyse_gaits")


def test_tiny_sweep_of_the_gait_controller(tmp_path):
    code = analyse.main(["--policies", "scripted", "--episodes", "1", "--seconds", "3", "--warmup", "1", "--sweep",
                         "2", "--no-ramp", "--out", str(tmp_path)])
    assert code == 0
    out = tmp_path / "default" / "gait_analysis"
    report = json.loads((out / "analysis.json").read_text())
    sweep = report["policies"]["scripted"]["sweep"]
    assert [r["command"][0] for r in sweep][0] == 0.02 and len(sweep) == 2
    assert all(r["gait"] == "trot" and 0.3 < r["duty_factor"] < 0.9 for r in sweep)  # the controller trots
    assert set(report["library_cot"]) == {"walk", "trot"}
    for name in ("cot_vs_speed.png", "scripted_gait_vs_speed.png"):
        assert (out / name).stat().st_size > 0


def test_bad_arguments_exit_2(capsys):
    assert analyse.main(["--sweep", "1"]) == 2
    assert "--sweep" in capsys.readouterr().err
