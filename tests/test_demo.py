"""`make demo` end to end at tiny sizes: pre-training, calibration, the speed estimator, DDPG, evaluation of four
policies and of the speed loop under randomisation, the report."""

import json
from pathlib import Path

import pytest
from recipe_helpers import load_recipe

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.smoke
def test_quick_demo_writes_the_report(tmp_path):
    demo = load_recipe("demo")
    assert demo.main(["--run", "tiny", "--out", str(tmp_path), "--quick"]) == 0
    root = tmp_path / "tiny"
    report = (root / "report.md").read_text()
    for policy in ("scripted", "pretrained", "calibrated", "ddpg"):
        for task in ("walk", "rough"):
            assert f"| {policy} | off | off | {task} |" in report  # open loop
            assert (f"| {policy} | on | off | {task} |" in report) == (policy != "scripted")  # the DNN-CPGs held too
    assert "video.mp4" in report and (root / "eval" / "video.mp4").stat().st_size > 0
    assert "training_curves.png" in report and (root / "ddpg" / "training_curves.png").is_file()
    for line in report.splitlines():  # every linked figure exists
        if line.startswith("!["):
            assert (root / line.split("](")[1].rstrip(")")).is_file(), line
    results = json.loads((root / "eval" / "results.json").read_text())
    assert len(results) == 14 and all(r["episodes"] == 2 for r in results)  # 4 open-loop policies + 3 held, 2 tasks
    for task in ("walk", "rough"):  # the calibrated network under randomisation behind the hold, without and with
        for loop in ("off", "on"):  # the speed loop
            assert f"| calibrated | on | {loop} | {task} | yes |" in report
    assert (root / "speed_estimator" / "estimator.pt").is_file() and "Speed loop" in report
    calibration = json.loads((root / "calibrate" / "metrics.json").read_text())
    assert len(calibration["rounds"]) == 2 and "Command calibration" in report
