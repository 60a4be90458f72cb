"""The C export compiled for the host and stepped through ctypes (the equivalence tests' build)."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np

from meped_rl.export.c.quantize import ANGLE_SCALE
from meped_rl.export.c.render import MODEL_HEADER


class HostPolicy:
    """The generated C compiled for the host, through ctypes: ``reset()``, ``step(obs, cmd) -> rad``.

    A step runs as the firmware's loop does: ``dnn_cpg_set_command``, ``dnn_cpg_step``, then
    ``dnn_cpg_background`` (a slice of the motion encoder, the next Hopf step): a new command takes
    effect ``DNN_CPG_ENCODER_SLICES`` steps later (``command_in_effect``)."""

    def __init__(self, library: Path, obs_dim: int, cmd_dim: int, action_dim: int, encoder_slices: int) -> None:
        import ctypes

        self._ct = ctypes
        self.lib = ctypes.CDLL(str(library))
        self.lib.dnn_cpg_sizeof.restype = ctypes.c_uint16
        self.obs_dim, self.cmd_dim, self.action_dim = obs_dim, cmd_dim, action_dim
        self.encoder_slices = encoder_slices  # steps a new command takes to come into effect
        self._state = ctypes.create_string_buffer(int(self.lib.dnn_cpg_sizeof()))
        self._obs = (ctypes.c_float * obs_dim)()
        self._cmd = (ctypes.c_float * cmd_dim)()
        self._out = (ctypes.c_int16 * action_dim)()
        self._effect = (ctypes.c_float * cmd_dim)()
        self.lib.dnn_cpg_background.restype = ctypes.c_uint8
        self.reset()

    def reset(self) -> None:
        self._ct.memset(self._state, 0, len(self._state))
        self.lib.dnn_cpg_reset(self._state)

    def step_q(self, obs: np.ndarray, cmd: np.ndarray) -> np.ndarray:
        """Joint targets in 1e-4 rad counts (int16), as the firmware produces them."""
        obs, cmd = np.asarray(obs, np.float32).reshape(-1), np.asarray(cmd, np.float32).reshape(-1)
        if obs.shape != (self.obs_dim,) or cmd.shape != (self.cmd_dim,):
            raise ValueError(f"expected observation ({self.obs_dim},) and command ({self.cmd_dim},), "
                             f"got {obs.shape}, {cmd.shape}")  # fmt: skip
        self._obs[:] = obs.tolist()
        self._cmd[:] = cmd.tolist()
        self.lib.dnn_cpg_set_command(self._state, self._cmd)
        self.lib.dnn_cpg_step(self._state, self._obs, self._out)
        out = np.frombuffer(self._out, dtype=np.int16).copy()
        self.lib.dnn_cpg_background(self._state)
        return out

    def command_in_effect(self) -> np.ndarray:
        """The command the next step runs on (float32)."""
        self.lib.dnn_cpg_command_in_effect(self._state, self._effect)
        return np.frombuffer(self._effect, dtype=np.float32).copy()

    def step(self, obs: np.ndarray, cmd: np.ndarray) -> np.ndarray:
        """Joint targets (rad, float64)."""
        return self.step_q(obs, cmd).astype(np.float64) / ANGLE_SCALE


def build_host(export_dir: str | Path, out: str | Path | None = None, cc: str | None = None) -> Path:
    """Compile the export folder into a shared library for ``HostPolicy`` (needs a C compiler)."""
    src = Path(export_dir)
    cc = cc or shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        raise FileNotFoundError("no host C compiler (cc/gcc) to build the C export")
    lib = Path(out) if out else src / "libdnn_cpg.so"
    cmd = [cc, "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-shared", "-fPIC", "-ffp-contract=off",
           str(src / "dnn_cpg.c"), "-o", str(lib), "-lm"]  # fmt: skip
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    return lib


def load_host_policy(export_dir: str | Path) -> HostPolicy:
    """Build (into the folder) and load the host library of a C export."""
    header = (Path(export_dir) / MODEL_HEADER).read_text()

    def define(name: str) -> int:
        for line in header.splitlines():
            if line.startswith(f"#define {name} "):
                return int(line.split()[2])
        raise ValueError(f"{export_dir}/{MODEL_HEADER} lacks {name}")

    lib = build_host(export_dir)
    return HostPolicy(lib, define("DNN_CPG_OBS_DIM"), define("DNN_CPG_MOTION_DIM"), define("DNN_CPG_ACTION_DIM"),
                      define("DNN_CPG_ENCODER_SLICES"))  # fmt: skip
