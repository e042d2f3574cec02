"""Checkpoint files: round trip, exact resume, clear errors for bad files, and policies loaded from them."""

from __future__ import annotations

import os
import pickle
import shutil
from collections import OrderedDict
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

import ppo_core
from ppo_core.common.records import BaseSink, EpisodeRecord, UpdateRecord
from ppo_core.config.ppo_config import PPOConfig
from ppo_core.sharing.policy import load_policy
from ppo_core.store.checkpoint import REQUIRED_KEYS, CheckpointError, load_checkpoint, save_checkpoint
from ppo_core.training.trainer import Trainer, train

CFG = PPOConfig(env_id="LunarLanderContinuous-v3", num_envs=2, num_steps=64, num_minibatches=2, update_epochs=3,
                hidden_size=32, total_timesteps=128 * 20, norm_obs=True, reward_mode="scale_returns",
                checkpoint_every=1, seed=3)


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """final.pt of a short real run."""
    run_dir = tmp_path_factory.mktemp("run")
    train(CFG.replace(total_timesteps=128 * 3), run_dir)
    return run_dir / "final.pt"


def test_round_trip_keeps_everything(trained: Path) -> None:
    data = load_checkpoint(trained)
    assert set(REQUIRED_KEYS) <= set(data)
    assert data["library_version"] == ppo_core.__version__ and data["config"] == CFG.replace(
        total_timesteps=384).to_dict()
    assert data["global_step"] == 384 and data["update"] == 3
    assert data["obs_rms"]["mean"].shape == (8,) and data["return_rms"] is not None
    again = trained.parent / "copy.pt"
    save_checkpoint(again, data)
    reloaded = load_checkpoint(again)
    assert all(torch.equal(reloaded["actor"][k], data["actor"][k]) for k in data["actor"])
    assert reloaded["recent_returns"] == data["recent_returns"] and reloaded["rng"]["numpy"] == data["rng"]["numpy"]
    assert not [p for p in trained.parent.iterdir() if p.name.endswith(".tmp")]  # atomic write left no temp file
    assert (trained.parent / "config.json").exists()


def params_of(trainer: Trainer) -> list[torch.Tensor]:
    return [p.detach().clone() for p in [*trainer.actor.parameters(), *trainer.critic.parameters()]]


def test_resume_applies_the_same_next_update_as_the_uninterrupted_run(tmp_path: Path) -> None:
    a = Trainer(CFG, tmp_path / "a")
    a.open_envs()
    for _ in range(2):  # k = 2 updates
        a.apply_update(a.collect_rollout())
    saved = a.save("latest")
    batch = a.collect_rollout()  # batch B: what update k+1 trains on
    stats_a = a.apply_update(batch.clone())
    a.close_envs()

    b = Trainer(CFG, tmp_path / "b", resume_from=saved)
    assert b.update == 2 and b.global_step == 256
    stats_b = b.apply_update(batch.clone())
    assert stats_a == stats_b and b.update == a.update == 3
    assert all(torch.equal(x, y) for x, y in zip(params_of(a), params_of(b), strict=True))
    opt_a, opt_b = a.optimizer.state_dict(), b.optimizer.state_dict()
    assert opt_a["steps"] == opt_b["steps"] == 3 * CFG.update_epochs * CFG.num_minibatches
    assert torch.equal(opt_a["exp_avg"], opt_b["exp_avg"]) and torch.equal(opt_a["exp_avg_sq"], opt_b["exp_avg_sq"])
    assert torch.equal(a.shuffle_generator.get_state(), b.shuffle_generator.get_state())


class Recorder(BaseSink):
    def __init__(self) -> None:
        self.episodes: list[EpisodeRecord] = []
        self.updates: list[UpdateRecord] = []
        self.started_at: list[int] = []

    def on_start(self, config, run_dir, resumed_from_step) -> None:
        self.started_at.append(resumed_from_step)

    def on_episodes(self, episodes: list[EpisodeRecord]) -> None:
        self.episodes.extend(episodes)

    def on_update(self, record: UpdateRecord) -> None:
        self.updates.append(record)


@pytest.mark.slow
def test_resumed_run_continues_step_update_episode_index_and_wall_time(tmp_path: Path) -> None:
    first = Recorder()
    cfg = CFG.replace(num_steps=256, num_minibatches=4, total_timesteps=512 * 2)  # long enough for episodes
    train(cfg.replace(total_timesteps=512), tmp_path, sinks=[first])
    saved = load_checkpoint(tmp_path / "final.pt")
    assert saved["episodes"] == len(first.episodes) > 0
    second = Recorder()
    result = train(cfg, tmp_path, sinks=[second], resume_from=tmp_path / "final.pt")
    assert second.started_at == [512] and result.global_step == 1024
    assert [u.update for u in second.updates] == [2] and second.updates[0].global_step == 1024
    assert second.episodes and second.episodes[0].episode == saved["episodes"]  # random landers crash in ~100 steps
    assert second.episodes[0].global_step > 512 and second.episodes[0].wall_time > saved["wall_time"]
    assert second.updates[0].wall_time > saved["wall_time"]
    assert load_checkpoint(tmp_path / "final.pt")["episodes"] == saved["episodes"] + len(second.episodes)


@pytest.mark.parametrize("kind", ["missing", "empty", "truncated", "random", "state_dict", "pickle", "old_format"])
def test_bad_files_raise_checkpoint_error_with_a_clear_message(kind: str, trained: Path, tmp_path: Path) -> None:
    path = tmp_path / "bad.pt"
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "truncated":
        data = trained.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    elif kind == "random":
        path.write_bytes(np.random.default_rng(0).bytes(5000))
    elif kind == "state_dict":  # what the notebook saved: the actor's bare state_dict
        torch.save(OrderedDict(fc1_weight=torch.zeros(2, 2), log_std=torch.zeros(2)), path)
    elif kind == "pickle":  # arbitrary objects: weights_only refuses to unpickle them
        torch.save({"format": "ppo-lab-checkpoint", "payload": gym.spaces.Box(-1, 1)}, path)
    elif kind == "old_format":
        torch.save({"format": "ppo-lab-checkpoint", "format_version": 1}, path)
    expected = {"missing": "no checkpoint at", "empty": "is empty", "truncated": "truncated or corrupt",
                "random": "truncated or corrupt", "state_dict": "plain state_dict",
                "pickle": r"is not a PPO Lab checkpoint: it contains code \(gymnasium\.spaces\.box\.Box",
                "old_format": "incomplete PPO Lab checkpoint"}[kind]
    with pytest.raises(CheckpointError, match=expected) as info:
        load_checkpoint(path)
    assert "\n" not in str(info.value) and str(path) in str(info.value)
    with pytest.raises(CheckpointError):
        load_policy(path)


class RunsAShellCommand:
    """What a hostile upload pickles: unpickling it would call os.system."""

    def __reduce__(self) -> tuple[Any, ...]:
        return (os.system, ("echo this must never run > pwned.txt",))


@pytest.mark.parametrize("shape", ["bare", "inside_a_checkpoint"])
def test_a_pickle_that_would_run_code_is_refused_naming_the_code(shape: str, trained: Path, tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "evil.pt"
    if shape == "bare":
        torch.save(RunsAShellCommand(), path)
    else:  # hidden inside an otherwise genuine checkpoint dict
        payload = torch.load(trained, weights_only=True)
        payload["actor"]["extra"] = RunsAShellCommand()
        torch.save(payload, path)
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path)
    message = str(info.value)
    assert message == f"{path} is not a PPO Lab checkpoint: it contains code ({os.system.__module__}.system), " \
                      "which is never run"
    assert "weights_only" not in message and not (tmp_path / "pwned.txt").exists()


def test_policy_loads_without_the_run_folder_and_acts_like_the_trainer(trained: Path, tmp_path: Path) -> None:
    alone = tmp_path / "elsewhere.pt"  # no config.json or anything else of the run next to it
    shutil.copy(trained, alone)
    trainer = Trainer(CFG, tmp_path / "resumed", resume_from=trained)
    live = trainer.policy()
    policy = load_policy(alone)
    assert policy.env_id == "LunarLanderContinuous-v3" and policy.global_step == 384
    obs = gym.make("LunarLanderContinuous-v3").reset(seed=0)[0]
    batch = np.stack([obs, obs * 2, obs * 0.5])
    assert np.array_equal(policy(obs), live(obs)) and policy(obs).shape == (2,)
    assert policy(batch).shape == (3, 2) and np.allclose(policy(batch)[0], policy(obs), atol=1e-6)
    assert np.abs(policy(batch * 100, deterministic=False)).max() <= 1.0  # valid (clipped) actions
    assert isinstance(policy.value(obs), float) and policy.value(batch).shape == (3,)
    # The saved normalisation is applied: feeding pre-normalised obs to the bare actor gives the same mean.
    norm = policy.obs_normalizer.normalize(batch)
    with torch.no_grad():
        expected = policy.actor(torch.from_numpy(norm)).numpy()
    assert np.allclose(policy(batch), np.clip(expected, -1, 1))
    with pytest.raises(ValueError, match=r"expects \(8,\)"):
        policy(np.zeros(3))


def test_policy_is_frozen_while_training_continues(trained: Path, tmp_path: Path) -> None:
    trainer = Trainer(CFG.replace(total_timesteps=128 * 5), tmp_path, resume_from=trained)
    snapshot = trainer.policy()
    obs = np.ones(8, dtype=np.float32)
    before = snapshot(obs)
    trainer.run()
    assert np.array_equal(snapshot(obs), before) and not np.array_equal(trainer.policy()(obs), before)


def test_atomic_write_keeps_the_old_file_when_saving_fails(tmp_path: Path) -> None:
    path = tmp_path / "latest.pt"
    save_checkpoint(path, {"format": "x", "n": 1})
    with pytest.raises((pickle.PicklingError, AttributeError)):  # a lambda cannot be pickled
        save_checkpoint(path, {"format": "x", "n": lambda: 2})
    assert torch.load(path, weights_only=True)["n"] == 1
    assert sorted(os.listdir(tmp_path)) == ["latest.pt"]


def test_a_checkpoint_from_before_the_engines_loads_and_resumes(trained: Path, tmp_path: Path) -> None:
    """Checkpoints written before actor_layers / critic_layers / layer_norm / engine existed describe their
    networks by hidden_size x num_layers and have no ``engine`` key; they load, act and resume the same."""
    payload = load_checkpoint(trained)
    assert payload["engine"] == "fused"
    old = dict(payload, config={k: v for k, v in payload["config"].items()
                                if k not in ("actor_layers", "critic_layers", "layer_norm", "engine")})
    del old["engine"]
    path = save_checkpoint(tmp_path / "old.pt", old)
    obs = np.linspace(-1, 1, 8, dtype=np.float32)
    assert np.array_equal(load_policy(path)(obs), load_policy(trained)(obs))
    a = Trainer(CFG, tmp_path / "a", resume_from=trained)
    b = Trainer(CFG, tmp_path / "b", resume_from=path)
    assert all(torch.equal(x, y) for x, y in zip(params_of(a), params_of(b), strict=True))
    assert b.update == 3 and b.engine_choice.name == "fused"
