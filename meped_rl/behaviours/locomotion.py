"""The frozen locomotion DNN-CPG under a behaviour: loaded from its checkpoint, sized for the arena env."""

from __future__ import annotations

from pathlib import Path

from torchrl.envs import EnvBase

from meped_rl.modules.actor import DNNCPGActor, make_dnn_cpg_actor


def load_locomotion(env: EnvBase, checkpoint: str | Path) -> DNNCPGActor:
    """The frozen locomotion DNN-CPG of ``checkpoint`` (a pre-training or ``export_actor`` file) sized for
    ``env``, in eval mode with ``requires_grad=False``; the checkpoint is read and checked by
    :func:`meped_rl.training.pretrain.load_pretrained_core` (``FileNotFoundError``, ``ValueError`` naming the
    file)."""
    from meped_rl.training.pretrain import load_pretrained_core

    actor = make_dnn_cpg_actor(env, core=load_pretrained_core(checkpoint))
    actor.eval()
    actor.requires_grad_(False)
    return actor
