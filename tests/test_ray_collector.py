"""collector.backend=ray: TorchRL's RayCollector on a local Ray cluster of 2 workers.

Skipped when Ray is not installed (``pip install -e '.[distributed]'``; ``make setup`` installs it).
"""

from pathlib import Path

import pytest
import torch

ray = pytest.importorskip("ray", reason="Ray is not installed: pip install -e '.[distributed]'")

from meped_rl.modules.actor import STATE_KEY  # noqa: E402
from meped_rl.training.config import load_config  # noqa: E402
from meped_rl.training.ddpg import (  # noqa: E402
    SCHEMA,
    add_policy_transforms,
    frames_per_batch,
    make_actor,
    make_base_env,
    make_collector,
    make_exploration,
    make_train_env,
)

CONFIG = Path(__file__).resolve().parents[1] / "recipes" / "configs" / "train_ddpg.yaml"
TINY = ["actor.init=scratch", "env.num_envs=2", "env.episode_steps=6", "critic.history=2",
        "collector.backend=ray", "collector.num_workers=2", "collector.warmup_frames=0",
        "exploration.sigma_init=0.0", "exploration.sigma_end=0.0"]  # noiseless: actions are the actor's


@pytest.fixture(scope="module")
def local_cluster():
    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=200 * 1024**2, log_to_driver=False)
    yield
    ray.shutdown()


def _actions_of(actor, batch):
    """The actor's own actions on the collected observations (and stored oscillator states)."""
    with torch.no_grad():
        return actor(batch.reshape(-1).select(*actor.in_keys, strict=False).clone())["action"]


def test_ray_collector_gathers_from_two_workers_and_takes_new_weights(local_cluster):
    torch.manual_seed(0)
    cfg = load_config(CONFIG, SCHEMA, TINY)
    env = make_base_env(cfg.env, cfg.seed)
    actor = make_actor(cfg.actor, env)
    add_policy_transforms(env, actor, cfg.critic.history)
    policy = make_exploration(cfg.exploration, actor, env.action_spec)
    env_factory = lambda w: make_train_env(cfg.env, cfg.seed, cfg.critic.history, actor, w)  # noqa: E731 (pickled by Ray's cloudpickle)
    collector = make_collector(cfg.collector, frames_per_batch(cfg), env_factory, policy)
    try:
        assert type(collector).__name__ == "RayCollector"
        batches = iter(collector)
        batch = next(batches)
        assert batch.numel() == frames_per_batch(cfg) == 2 * 2 * 6
        assert STATE_KEY in batch.keys(True) and ("next", "reward") in batch.keys(True)
        # the two workers run their own seeds: their robots start differently
        halves = batch.reshape(2, -1)["joint_pos"]
        assert not torch.allclose(halves[0], halves[1])
        torch.testing.assert_close(batch.reshape(-1)["action"], _actions_of(actor, batch))

        # the learner moves the weights: the workers act with the old ones until update_policy_weights_()
        with torch.no_grad():
            for p in actor.core.mlp.parameters():
                p.add_(0.2 * torch.randn_like(p))
        stale = next(batches)
        assert not torch.allclose(stale.reshape(-1)["action"], _actions_of(actor, stale))
        collector.update_policy_weights_()
        fresh = next(batches)
        torch.testing.assert_close(fresh.reshape(-1)["action"], _actions_of(actor, fresh))
    finally:
        collector.shutdown()


def test_ray_backend_without_ray_names_the_extra(monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "ray" else real(name, *a))
    cfg = load_config(CONFIG, SCHEMA, TINY)
    with pytest.raises(ImportError, match="distributed"):
        make_collector(cfg.collector, frames_per_batch(cfg), lambda w: None, None)
