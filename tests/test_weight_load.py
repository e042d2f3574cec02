"""In-process weight loads (PBT's exploit without a new process): the trainer, a worker process, workers=2.

What proves "the next update starts from the donor's checkpoint": the weights the trainer holds when its next
rollout starts and when its next update starts are compared, bit for bit, with the tensors in the donor's
checkpoint file (and the optimiser's moments and step count, and the observation statistics); the run's own
step count, update number and RNG carry on, and the perturbed value is the rate that update used. Through a
worker process (where the test cannot reach the trainer's memory) the trainer reports the SHA-256 of the
weights in its memory right after the load, compared with the same hash the test computes from the file.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from ppo_core.common.records import BaseSink, EpisodeRecord, UpdateRecord, WeightLoad
from ppo_core.config.ppo_config import PPOConfig
from ppo_core.config.presets import get_preset
from ppo_core.runs.manager import RunManager
from ppo_core.sharing.policy import Policy
from ppo_core.store.checkpoint import load_checkpoint
from ppo_core.store.run_store import RunStore
from ppo_core.training.trainer import Trainer
from ppo_core.training.weights import parameters_sha256

pytestmark = pytest.mark.slow  # runs in worker processes load weights

BATCH = 256  # the CartPole preset's steps per update


def cartpole(**changes: Any) -> PPOConfig:
    base = {"anneal_lr": False, "checkpoint_every": 1, "checkpoint_history_every": None, "update_epochs": 2,
            "target_return": None, "tensorboard": False}
    return get_preset("cartpole").replace(**{**base, **changes})


def donor_checkpoint(folder: Path, **changes: Any) -> Path:
    """A short real CartPole run's latest.pt (seed 7, so its weights differ from any seed-0 member's)."""
    Trainer(cartpole(total_timesteps=3 * BATCH, seed=7, **changes), folder).run()
    return folder / "latest.pt"


class Recorder(BaseSink):
    def __init__(self) -> None:
        self.updates: list[UpdateRecord] = []
        self.events: list[tuple[str, str, int, dict[str, Any]]] = []
        self.episodes: list[EpisodeRecord] = []

    def on_episodes(self, episodes: list[EpisodeRecord]) -> None:
        self.episodes.extend(episodes)

    def on_update(self, record: UpdateRecord) -> None:
        self.updates.append(record)

    def on_event(self, kind: str, message: str, global_step: int, data: dict[str, Any]) -> None:
        self.events.append((kind, message, global_step, data))

    def kinds(self, kind: str) -> list[tuple[str, str, int, dict[str, Any]]]:
        return [e for e in self.events if e[0] == kind]


class LoadAfter:
    """A Control that hands the trainer one load request per entry of ``loads`` once it has done ``after``
    updates (one request per update boundary)."""

    def __init__(self, trainer_box: list[Trainer], after: int, loads: list[WeightLoad]) -> None:
        self.box, self.after, self.loads = trainer_box, after, list(loads)

    def stop_requested(self) -> bool:
        return False

    def take_changes(self) -> dict[str, float | None]:
        return {}

    def take_load(self) -> WeightLoad | None:
        if self.loads and self.box[0].update >= self.after:
            return self.loads.pop(0)
        return None


class Snapshots:
    """Wraps a trainer's collect_rollout and apply_update to keep the state each one started from."""

    def __init__(self, trainer: Trainer) -> None:
        self.rollouts: list[dict[str, Any]] = []
        self.updates: list[dict[str, Any]] = []
        collect, apply = trainer.collect_rollout, trainer.apply_update

        def state() -> dict[str, Any]:
            return {"actor": {k: v.clone() for k, v in trainer.actor.state_dict().items()},
                    "critic": {k: v.clone() for k, v in trainer.critic.state_dict().items()},
                    "optimizer": trainer.optimizer.state_dict(), "update": trainer.update,
                    "global_step": trainer.global_step,
                    "obs_rms": trainer.obs_normalizer.state_dict() if trainer.obs_normalizer else None,
                    "shuffle_rng": trainer.shuffle_generator.get_state().clone()}

        def collect_rollout() -> Any:
            self.rollouts.append(state())
            return collect()

        def apply_update(batch: Any) -> Any:
            self.updates.append(state())
            return apply(batch)

        trainer.collect_rollout = collect_rollout  # type: ignore[method-assign]
        trainer.apply_update = apply_update  # type: ignore[method-assign]


def assert_same_tensors(ours: dict[str, torch.Tensor], theirs: dict[str, torch.Tensor]) -> None:
    assert ours.keys() == theirs.keys()
    for key in ours:
        assert torch.equal(ours[key], theirs[key]), key


def test_the_next_update_starts_from_the_loaded_checkpoint_and_a_mismatched_one_is_refused(tmp_path: Path) -> None:
    donor_path = donor_checkpoint(tmp_path / "donor", norm_obs=True)
    donor = load_checkpoint(donor_path)
    other = donor_checkpoint(tmp_path / "other", norm_obs=True, hidden_size=32)  # another network shape
    box: list[Trainer] = []
    loads = [WeightLoad(other, {"learning_rate": 5e-4}, 1, {"why": "a test"}),
             WeightLoad(donor_path, {"learning_rate": 7e-4}, 2, {"why": "a test"})]
    rec = Recorder()
    trainer = Trainer(cartpole(total_timesteps=6 * BATCH, seed=0, norm_obs=True), tmp_path / "member", sinks=[rec],
                      control=LoadAfter(box, 2, loads))
    box.append(trainer)
    snaps = Snapshots(trainer)
    result = trainer.run()
    assert result.status == "completed" and result.global_step == 6 * BATCH  # its own budget, not the donor's

    # update boundary 2 (after 2 updates): the mismatched file is refused, training goes on unchanged
    [(_, message, step, data)] = rec.kinds("load_rejected")
    assert step == 2 * BATCH and data["request_id"] == 1 and data["why"] == "a test"
    assert "hidden_size" in data["reason"] and "must match the checkpoint being loaded" in data["reason"]
    assert "training goes on with this run's own weights" in message
    assert rec.updates[2].learning_rate == pytest.approx(cartpole().learning_rate)  # its changes not applied

    # boundary 3: the donor's checkpoint is loaded; rollout 4 and update 4 start from exactly its tensors
    [(_, message, step, data)] = rec.kinds("weights_loaded")
    assert step == 3 * BATCH and data["request_id"] == 2 and data["checkpoint_step"] == donor["global_step"]
    assert data["checkpoint_mean"] == donor["mean_return_100"] and "its step 768" in message
    for at in (snaps.rollouts[3], snaps.updates[3]):
        assert_same_tensors(at["actor"], donor["actor"])
        assert_same_tensors(at["critic"], donor["critic"])
    # the observation statistics the next rollout starts normalising with (it moves them as it goes)
    assert_same_tensors({k: torch.as_tensor(v) for k, v in snaps.rollouts[3]["obs_rms"].items()},
                        {k: torch.as_tensor(v) for k, v in donor["obs_rms"].items()})
    assert not torch.equal(torch.as_tensor(snaps.rollouts[2]["obs_rms"]["mean"]), donor["obs_rms"]["mean"])
    update_start = snaps.updates[3]["optimizer"]
    assert update_start["steps"] == donor["optimizer"]["steps"]
    assert torch.equal(update_start["exp_avg"], donor["optimizer"]["exp_avg"])
    assert torch.equal(update_start["exp_avg_sq"], donor["optimizer"]["exp_avg_sq"])
    # ... while the run's own counters and generators carried on
    assert snaps.rollouts[3]["global_step"] == 3 * BATCH and snaps.rollouts[3]["update"] == 3
    assert not torch.equal(snaps.updates[3]["shuffle_rng"], donor["rng"]["shuffle_generator"])
    assert [u.update for u in rec.updates] == [1, 2, 3, 4, 5, 6]
    assert [u.global_step for u in rec.updates] == [BATCH * k for k in range(1, 7)]
    # the perturbed value is what the next update used, and it was recorded as a live change
    assert rec.updates[3].learning_rate == pytest.approx(7e-4)
    assert [e[3]["changes"] for e in rec.kinds("hparam_change")] == [{"learning_rate": 7e-4}]
    # the in-memory hash the trainer reported is the file's
    spec_policy = Policy.from_checkpoint(donor)
    assert data["weights_sha256"] == parameters_sha256(spec_policy.actor, spec_policy.critic)
    assert trainer.config.learning_rate == pytest.approx(7e-4)
    # the 100-episode mean follows the weights (as a fork's): the donor's recent episodes, then this run's new ones
    played = [e.ret for e in rec.episodes if 3 * BATCH < e.global_step <= 4 * BATCH]
    assert rec.updates[3].mean_return_100 == pytest.approx(float(np.mean((donor["recent_returns"] + played)[-100:])))


def test_workers_2_loads_into_the_shared_weights_and_refuses_with_normalisers(tmp_path: Path) -> None:
    donor_path = donor_checkpoint(tmp_path / "donor")
    donor = load_checkpoint(donor_path)
    box: list[Trainer] = []
    rec = Recorder()
    trainer = Trainer(cartpole(total_timesteps=3 * BATCH, seed=0, workers=2), tmp_path / "member", sinks=[rec],
                      control=LoadAfter(box, 1, [WeightLoad(donor_path, {}, 1)]))
    box.append(trainer)
    snaps = Snapshots(trainer)
    assert trainer.run().status == "completed"
    [(_, _, step, data)] = rec.kinds("weights_loaded")
    assert step == BATCH
    assert trainer.optimizer.flat.is_shared()  # the second process trains this very vector: the loaded critic
    assert_same_tensors(snaps.updates[1]["critic"], donor["critic"])
    assert_same_tensors(snaps.updates[1]["actor"], donor["actor"])
    assert snaps.updates[1]["optimizer"]["steps"] == donor["optimizer"]["steps"]

    normalised = donor_checkpoint(tmp_path / "donor-norm", norm_obs=True)
    box2: list[Trainer] = []
    rec2 = Recorder()
    trainer2 = Trainer(cartpole(total_timesteps=2 * BATCH, seed=0, workers=2, norm_obs=True), tmp_path / "m2",
                       sinks=[rec2], control=LoadAfter(box2, 1, [WeightLoad(normalised, {}, 1)]))
    box2.append(trainer2)
    assert trainer2.run().status == "completed"
    [(_, _, _, data)] = rec2.kinds("load_rejected")
    assert data["reason"].startswith("workers=2 is not allowed: 1 for a live weight load with norm_obs")
    assert not rec2.kinds("weights_loaded")


# ---------------------------------------------------------------------------------------------- a worker process
def wait_for(predicate: Any, timeout: float, what: str) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def load_outcome_event(store: RunStore, run_id: int, request_id: int) -> dict[str, Any] | None:
    return next((e for e in store.events(run_id, kinds=("weights_loaded", "load_rejected"))
                 if e["data"].get("request_id") == request_id), None)


def check_loads_through_a_manager(manager: RunManager, tmp_path: Path) -> None:
    """A rejected load, then a good one, into a member training in its own process / actor."""
    store = manager.store
    donor_path = donor_checkpoint(tmp_path / "donor-files")
    mismatched = donor_checkpoint(tmp_path / "other-files", hidden_size=32)
    [member] = manager.launch(cartpole(total_timesteps=400 * BATCH), name="member")
    wait_for(lambda: len(store.metrics(member)) >= 2, 180, "the member's first updates")

    rejected = manager.load_weights(member, mismatched, {"learning_rate": 5e-4})
    event = wait_for(lambda: load_outcome_event(store, member, rejected["id"]), 120, "the rejected load")
    assert event["kind"] == "load_rejected" and "hidden_size" in event["data"]["reason"]
    step_then = event["global_step"]
    wait_for(lambda: store.get_run(member)["global_step"] >= step_then + 2 * BATCH, 120, "training to go on")
    assert store.get_run(member)["status"] == "running"

    request = manager.load_weights(member, donor_path, {"learning_rate": 7e-4}, {"pbt_member": 1})
    copy = Path(request["checkpoint"])
    assert copy.parent == manager.home / "member" / "loads" and copy.read_bytes() == donor_path.read_bytes()
    event = wait_for(lambda: load_outcome_event(store, member, request["id"]), 120, "the load")
    assert event["kind"] == "weights_loaded", event
    assert manager.load_outcome(request["id"])["kind"] == "weights_loaded"
    donor = load_checkpoint(copy)
    policy = Policy.from_checkpoint(donor)
    assert event["data"]["weights_sha256"] == parameters_sha256(policy.actor, policy.critic)
    assert event["data"]["checkpoint_step"] == donor["global_step"] == 3 * BATCH and event["data"]["pbt_member"] == 1
    at = event["global_step"]
    assert at > donor["global_step"]  # the member kept its own step count
    wait_for(lambda: any(m["global_step"] > at for m in store.metrics(member)), 120, "the next update")
    first_after = next(m for m in store.metrics(member) if m["global_step"] > at)
    assert first_after["global_step"] == at + BATCH and first_after["learning_rate"] == pytest.approx(7e-4)
    assert store.get_run(member)["config"]["learning_rate"] == pytest.approx(7e-4)  # a resume keeps it
    manager.stop(member)
    assert manager.wait(member, 60)["status"] == "stopped"


def test_loads_into_a_run_in_a_worker_process(tmp_path: Path) -> None:
    manager = RunManager(tmp_path / "lab", max_concurrent=1, executor="process")
    try:
        check_loads_through_a_manager(manager, tmp_path)
        with pytest.raises(ValueError, match="cannot load weights while it trains: it is stopped"):
            manager.load_weights(manager.store.find_run("member")["id"], tmp_path / "donor-files" / "latest.pt")
    finally:
        manager.shutdown()


@pytest.mark.slow
def test_loads_into_a_run_on_local_ray(tmp_path: Path) -> None:
    from tests.local_ray import local_ray_manager

    with local_ray_manager(tmp_path / "lab", max_concurrent=1) as manager:
        check_loads_through_a_manager(manager, tmp_path)
        member = manager.store.find_run("member")
        assert member["executor"] == "ray"
