"""The trainer's side of the checkpoint history (checkpoint_history_every / checkpoint_history_max): which steps
are kept, that the files are full checkpoints, that they stay out of the store's checkpoint rows, and resume."""

from __future__ import annotations

from pathlib import Path

import torch

from ppo_core.config.ppo_config import PPOConfig
from ppo_core.config.presets import get_preset
from ppo_core.sharing.policy import load_policy
from ppo_core.store.checkpoint import load_checkpoint
from ppo_core.store.history import history_dir, list_history
from ppo_core.training.trainer import train
from tests.test_trainer import Recorder

# 64 steps per update, 10 updates; a history file after the updates crossing 128, 256, ... 640.
HISTORY = PPOConfig(env_id="CartPole-v1", num_envs=2, num_steps=32, num_minibatches=2, update_epochs=1,
                    hidden_size=16, reward_mode="none", total_timesteps=64 * 10, checkpoint_history_every=128,
                    checkpoint_history_max=3)


def test_history_keeps_a_bounded_spread_of_full_checkpoints(tmp_path: Path) -> None:
    rec = Recorder()
    train(HISTORY, tmp_path, sinks=[rec])
    # Written at 128, 256, 384, 512, 640; thinned to 3 where kept steps lay closest (first and newest stay).
    kept = list_history(tmp_path)
    assert [e.global_step for e in kept] == [128, 384, 640]
    for entry in kept:
        payload = load_checkpoint(entry.path)
        assert payload["global_step"] == entry.global_step and payload["update"] == entry.global_step // 64
        assert load_policy(entry.path).global_step == entry.global_step
    newest, final = load_checkpoint(kept[-1].path), load_checkpoint(tmp_path / "final.pt")
    assert all(torch.equal(newest["actor"][k], final["actor"][k]) for k in final["actor"])
    # Not reported as checkpoints: the store keeps one row per run and kind.
    assert {c.kind for c in rec.checkpoints} <= {"latest", "best", "final"}
    assert not any(history_dir(tmp_path) in Path(c.path).parents for c in rec.checkpoints)


def test_no_history_when_switched_off(tmp_path: Path) -> None:
    for name, every in (("none", None), ("zero", 0)):
        train(HISTORY.replace(checkpoint_history_every=every), tmp_path / name)
        assert not history_dir(tmp_path / name).exists() and (tmp_path / name / "final.pt").is_file()


def test_a_resumed_run_continues_its_history(tmp_path: Path) -> None:
    train(HISTORY.replace(total_timesteps=64 * 4, checkpoint_history_max=10), tmp_path)
    assert [e.global_step for e in list_history(tmp_path)] == [128, 256]
    train(HISTORY.replace(checkpoint_history_max=10), tmp_path, resume_from=tmp_path / "final.pt")
    assert [e.global_step for e in list_history(tmp_path)] == [128, 256, 384, 512, 640]


def test_the_default_suits_the_fast_preset() -> None:
    fast = get_preset("fast")
    assert fast.checkpoint_history_every is not None and fast.checkpoint_history_max >= 5
    # Enough snapshots over a fast run to watch it learn, never more files than the bound.
    assert fast.total_timesteps // fast.checkpoint_history_every >= fast.checkpoint_history_max
    for name in ("pendulum", "cartpole"):  # short demo runs still keep enough to make a learning video
        cfg = get_preset(name)
        assert cfg.total_timesteps // cfg.checkpoint_history_every >= 5
