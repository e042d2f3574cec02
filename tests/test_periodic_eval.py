"""Periodic evaluation during training (eval_every): when it runs, what it reports, that it changes no training
number, that its time is kept out of the run's training time, and that a resume carries the total on."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import torch

from ppo_core.common.records import EvaluationRecord, UpdateRecord
from ppo_core.config.ppo_config import PPOConfig
from ppo_core.sharing.evaluation import evaluate
from ppo_core.sharing.policy import load_policy
from ppo_core.store.checkpoint import load_checkpoint, save_checkpoint
from ppo_core.training.trainer import train
from tests.test_trainer import Recorder, learning_metrics

pytestmark = pytest.mark.slow  # real runs with periodic evaluations

# Pendulum: every episode is 200 steps, so an evaluation's cost is fixed. 128 steps per update.
EVAL = PPOConfig(env_id="Pendulum-v1", num_envs=2, num_steps=64, num_minibatches=2, update_epochs=2, hidden_size=16,
                 reward_mode="none", total_timesteps=128 * 5, eval_every=256, eval_episodes=3, eval_seed=1_000_000,
                 checkpoint_history_every=None)


class EvalRecorder(Recorder):
    """Also keeps the evaluations, and the order of updates and evaluations."""

    def __init__(self) -> None:
        super().__init__()
        self.evaluations: list[EvaluationRecord] = []
        self.order: list[tuple[str, int]] = []

    def on_update(self, record: UpdateRecord) -> None:
        super().on_update(record)
        self.order.append(("update", record.global_step))

    def on_evaluation(self, record: EvaluationRecord) -> None:
        self.evaluations.append(record)
        self.order.append(("evaluation", record.global_step))


def test_evaluates_after_each_crossed_multiple_and_at_the_end(tmp_path: Path) -> None:
    rec = EvalRecorder()
    result = train(EVAL, tmp_path, sinks=[rec])
    assert result.status == "completed"
    # Steps 256 and 512 are crossed by updates 2 and 4; the end (640) is not a multiple but is evaluated too.
    assert [e.global_step for e in rec.evaluations] == [256, 512, 640]
    assert rec.order == [("update", 128), ("update", 256), ("evaluation", 256), ("update", 384), ("update", 512),
                         ("evaluation", 512), ("update", 640), ("evaluation", 640)]
    for record in rec.evaluations:
        assert (record.source, record.checkpoint, record.checkpoint_kind) == ("training", None, None)
        assert (record.env_id, record.seed, record.deterministic, record.episodes) == ("Pendulum-v1", 1_000_000,
                                                                                       True, 3)
        assert record.lengths == [200, 200, 200] and record.seconds > 0 and record.code_version
    # The last one evaluated exactly the weights final.pt holds, on the same fixed seeds.
    torch.set_num_threads(1)
    expected = evaluate(load_policy(tmp_path / "final.pt"), episodes=3, seed=1_000_000)
    assert rec.evaluations[-1].returns == expected.returns and rec.evaluations[-1].mean == expected.mean


def test_evaluation_changes_no_training_number(tmp_path: Path) -> None:
    runs = []
    for name, every in (("off", None), ("zero", 0), ("on", 128)):
        rec = EvalRecorder()
        train(EVAL.replace(eval_every=every), tmp_path / name, sinks=[rec])
        runs.append(rec)
    off, zero, on = runs
    assert not off.evaluations and not zero.evaluations and len(on.evaluations) == 5
    assert learning_metrics(on) == learning_metrics(off) == learning_metrics(zero)
    assert [(e.ret, e.global_step) for e in on.episodes] == [(e.ret, e.global_step) for e in off.episodes]


def test_evaluation_time_is_kept_out_of_the_training_wall_time(tmp_path: Path) -> None:
    rec = EvalRecorder()
    cfg = EVAL.replace(eval_every=128, eval_episodes=24)  # 5 evaluations of 24 x 200 steps: most of the run
    began = time.perf_counter()
    train(cfg, tmp_path, sinks=[rec])
    elapsed = time.perf_counter() - began
    spent = 0.0
    for update in rec.updates:  # the running total each update reports: the evaluations before it
        assert update.extra["eval_seconds"] == spent
        spent += next(e.seconds for e in rec.evaluations if e.global_step == update.global_step)
    final = load_checkpoint(tmp_path / "final.pt")
    assert final["eval_seconds"] == sum(e.seconds for e in rec.evaluations) == spent
    # Training time and evaluation time are disjoint parts of the call (counted twice, they would not fit).
    assert final["wall_time"] + final["eval_seconds"] <= elapsed
    assert max(e.wall_time for e in rec.episodes) <= final["wall_time"]
    walls = [u.wall_time for u in rec.updates]
    assert walls == sorted(walls)


def test_a_resume_continues_the_evaluation_total_and_old_checkpoints_still_resume(tmp_path: Path) -> None:
    first = EvalRecorder()
    train(EVAL.replace(total_timesteps=256), tmp_path / "first", sinks=[first])
    saved = load_checkpoint(tmp_path / "first" / "final.pt")
    assert saved["eval_seconds"] > 0 and [e.global_step for e in first.evaluations] == [256]
    resumed = EvalRecorder()
    result = train(EVAL, tmp_path / "resumed", sinks=[resumed], resume_from=tmp_path / "first" / "final.pt")
    assert result.status == "completed" and [e.global_step for e in resumed.evaluations] == [512, 640]
    assert resumed.updates[0].extra["eval_seconds"] == saved["eval_seconds"]
    total = load_checkpoint(tmp_path / "resumed" / "final.pt")["eval_seconds"]
    assert total == saved["eval_seconds"] + sum(e.seconds for e in resumed.evaluations)
    # A checkpoint written before periodic evaluation and the health watchdog existed has neither key.
    old = {k: v for k, v in saved.items() if k not in ("eval_seconds", "health")}
    save_checkpoint(tmp_path / "old.pt", old)
    from_old = EvalRecorder()
    result = train(EVAL, tmp_path / "from_old", sinks=[from_old], resume_from=tmp_path / "old.pt")
    assert result.status == "completed" and from_old.updates[0].extra["eval_seconds"] == 0.0
    assert learning_metrics(from_old) == learning_metrics(resumed)
