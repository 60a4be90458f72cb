"""Package metadata: one version, declared dependencies."""

import tomllib
from pathlib import Path

import meped_rl

ROOT = Path(__file__).resolve().parents[1]


def test_version_matches_pyproject():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert meped_rl.__version__ == project["version"]
