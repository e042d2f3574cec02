"""workers=2 (a second process steps half of the envs and trains the critic) against workers=1, on real envs.

The claim in ppo_core/training/parallel.py is strong: same seed, same numbers, bit for bit. These tests hold it to
that on every path where the two processes have to meet (clipped gradient norms, target-KL early stops,
truncation bootstraps, categorical sampling, a resume), and check that a stop, a dead second process
and a run started from the run layer behave.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import threading
import types
from pathlib import Path
from typing import Any

import pytest
import torch

from ppo_core.common.records import BaseSink, UpdateRecord
from ppo_core.config.ppo_config import PPOConfig
from ppo_core.config.values import ConfigError
from ppo_core.runs.manager import RunManager
from ppo_core.store.checkpoint import load_checkpoint
from ppo_core.training.parallel import START_METHOD_ENV, SecondWorkerError, start_method
from tests.test_trainer import Recorder, StopAfterPolls, learning_metrics
from tests.waiting import HANG_GUARD_S, wait_until

pytestmark = pytest.mark.slow  # two training processes per test

SMALL = PPOConfig(env_id="LunarLanderContinuous-v3", num_envs=4, num_steps=64, num_minibatches=4,
                  update_epochs=3, hidden_size=32, total_timesteps=4 * 64 * 3)


@pytest.fixture(params=["fork", "spawn"])
def started_by(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Both ways the second process can start (parallel.start_method): the same numbers either way."""
    monkeypatch.setenv(START_METHOD_ENV, request.param)
    return str(request.param)


def episodes_of(rec: Recorder) -> list[tuple]:
    return [(e.episode, e.global_step, e.ret, e.length) for e in rec.episodes]


def weights_of(run_dir: Path) -> dict[str, torch.Tensor]:
    saved = load_checkpoint(run_dir / "final.pt")
    return {**{f"actor.{k}": v for k, v in saved["actor"].items()},
            **{f"critic.{k}": v for k, v in saved["critic"].items()},
            "exp_avg": saved["optimizer"]["exp_avg"], "exp_avg_sq": saved["optimizer"]["exp_avg_sq"]}


def train_both(tmp_path: Path, config: PPOConfig, **kwargs: Any) -> tuple[Recorder, Recorder]:
    """Train ``config`` with workers=1 and workers=2; assert the same records and the same final weights."""
    from ppo_core.training.trainer import train

    recs = []
    for workers in (1, 2):
        rec = Recorder()
        result = train(config.replace(workers=workers), tmp_path / f"w{workers}", sinks=[rec], **kwargs)
        assert result.status == "completed", result.message
        recs.append(rec)
    one, two = recs
    assert learning_metrics(two) == learning_metrics(one)
    assert episodes_of(two) == episodes_of(one)
    w1, w2 = weights_of(tmp_path / "w1"), weights_of(tmp_path / "w2")
    assert all(torch.equal(w1[k], w2[k]) for k in w1), [k for k in w1 if not torch.equal(w1[k], w2[k])]
    return one, two


def test_two_workers_train_exactly_like_one(tmp_path: Path, started_by: str) -> None:
    # The seed preset's kind of run: standardized rewards, no clipping, no target-KL. Enough steps for
    # LunarLander episodes to end in the middle of rollouts (so env bookkeeping across shards is exercised).
    one, _ = train_both(tmp_path, SMALL.replace(total_timesteps=4 * 64 * 6))
    assert len(one.episodes) >= 4 and len(one.updates) == 6


class EvaluationRecorder(Recorder):
    def __init__(self) -> None:
        super().__init__()
        self.evaluations: list[Any] = []

    def on_evaluation(self, record: Any) -> None:
        self.evaluations.append(record)


def test_periodic_evaluations_split_over_both_processes_give_every_episode_exactly(tmp_path: Path,
                                                                                  started_by: str) -> None:
    from ppo_core.training.trainer import train

    # 7 episodes: an odd count, so the two halves differ in size; norm_obs: the policy carries statistics.
    config = SMALL.replace(total_timesteps=4 * 64 * 4, eval_every=4 * 64 * 2, eval_episodes=7, eval_seed=11,
                           norm_obs=True)
    recs = []
    for workers in (1, 2):
        rec = EvaluationRecorder()
        assert train(config.replace(workers=workers), tmp_path / f"w{workers}", sinks=[rec]).status == "completed"
        recs.append(rec)
    one, two = ([(e.global_step, e.seed, e.returns, e.lengths, e.mean, e.std) for e in r.evaluations]
                for r in recs)
    assert len(one) == 2 and two == one  # every episode's return and length, in seed order


def test_clipped_gradient_norm_and_target_kl_meet_exactly(tmp_path: Path) -> None:
    # A tiny max_grad_norm clips every minibatch (the global norm needs both processes' gradients); a
    # tiny target_kl with a large learning rate stops the epochs early (both processes must agree).
    config = SMALL.replace(max_grad_norm=0.05, target_kl=1e-4, learning_rate=3e-3, update_epochs=6)
    one, _ = train_both(tmp_path, config)
    assert any(u.epochs_done < 6 for u in one.updates), [u.epochs_done for u in one.updates]


def test_truncation_bootstrap_and_value_clipping_on_pendulum(tmp_path: Path) -> None:
    # Pendulum always ends by its 200-step time limit: every episode end is a bootstrap from the critic.
    config = PPOConfig(env_id="Pendulum-v1", num_envs=3, num_steps=100, num_minibatches=3, update_epochs=2,
                       hidden_size=16, total_timesteps=3 * 100 * 5, bootstrap_truncation=True, clip_vloss=True,
                       reward_mode="none")
    one, _ = train_both(tmp_path, config)
    assert len(one.episodes) >= 6


def test_categorical_policy_samples_the_same_actions(tmp_path: Path) -> None:
    config = SMALL.replace(env_id="CartPole-v1", reward_mode="none", total_timesteps=4 * 64 * 4)
    one, _ = train_both(tmp_path, config)
    assert len(one.episodes) >= 8


def test_running_statistics_put_the_two_processes_in_lockstep_exactly(tmp_path: Path, started_by: str) -> None:
    # The fast preset's kind of run: observation normalisation and return scaling (statistics that move
    # every step with every env's data), truncation bootstraps, clipped gradients, an annealed rate.
    from ppo_core.config.presets import get_preset

    config = get_preset("fast").replace(num_envs=4, num_steps=64, num_minibatches=4, update_epochs=2,
                                        total_timesteps=4 * 64 * 5)
    one, _ = train_both(tmp_path, config)
    assert len(one.episodes) >= 2
    obs_rms = [load_checkpoint(tmp_path / f"w{w}" / "final.pt")["obs_rms"] for w in (1, 2)]
    assert all(torch.equal(obs_rms[0][k], obs_rms[1][k]) for k in ("mean", "var"))


def test_a_stop_in_lockstep_ends_both_processes_at_the_same_step(tmp_path: Path, started_by: str) -> None:
    from ppo_core.training.trainer import train

    control = StopAfterPolls(64 + 10)
    result = train(SMALL.replace(workers=2, norm_obs=True, total_timesteps=10_000), tmp_path, control=control)
    assert result.status == "stopped" and result.global_step == 4 * 64
    assert not [p for p in multiprocessing.active_children() if p.name == "ppo-lab-second-worker"]


def test_a_resume_continues_the_same_way_with_either_worker_count(tmp_path: Path, started_by: str) -> None:
    from ppo_core.training.trainer import train

    first = SMALL.replace(total_timesteps=4 * 64 * 2, norm_obs=True)  # the second process must load obs_rms
    train(first, tmp_path / "start")
    resumed = []
    for workers in (1, 2):
        rec = Recorder()
        train(first.replace(total_timesteps=4 * 64 * 4, workers=workers), tmp_path / f"r{workers}", sinks=[rec],
              resume_from=tmp_path / "start" / "final.pt")
        resumed.append(rec)
    assert [u.update for u in resumed[0].updates] == [3, 4]
    assert learning_metrics(resumed[1]) == learning_metrics(resumed[0])


def test_stop_mid_rollout_keeps_the_last_update_and_ends_the_second_process(tmp_path: Path) -> None:
    from ppo_core.training.trainer import train

    control = StopAfterPolls(64 + 10)  # one full rollout of 64 steps, then 9 steps of the next
    result = train(SMALL.replace(workers=2, total_timesteps=10_000), tmp_path, control=control)
    assert result.status == "stopped" and result.global_step == 4 * 64
    assert load_checkpoint(tmp_path / "final.pt")["update"] == 1
    assert not [p for p in multiprocessing.active_children() if p.name == "ppo-lab-second-worker"]


class KillSecondWorkerAfterFirstUpdate(BaseSink):
    def on_update(self, record: UpdateRecord) -> None:
        for process in multiprocessing.active_children():
            if process.name == "ppo-lab-second-worker":
                os.kill(process.pid, signal.SIGKILL)
                process.join(10)


def test_a_dead_second_process_fails_the_run_with_a_message_instead_of_hanging(tmp_path: Path, started_by: str) -> None:
    from ppo_core.training.trainer import train

    with pytest.raises(SecondWorkerError, match=r"second worker process \(workers=2\) died \(exit code -9\)"):
        train(SMALL.replace(workers=2, total_timesteps=10_000, checkpoint_every=1), tmp_path,
              sinks=[KillSecondWorkerAfterFirstUpdate()])
    assert load_checkpoint(tmp_path / "latest.pt")["update"] == 1  # what was saved before stays good


@pytest.mark.parametrize(("change", "says"), [
    ({"num_envs": 1}, "num_envs >= 2"),
    ({"vector_mode": "async"}, "vector_mode='sync'"),
    ({"workers": 3}, "an integer in [1, 2]"),
    ({"engine": "autograd"}, "needs the fused engine"),
    ({"layer_norm": True}, "needs the fused engine (engine='auto' runs autograd here"),
])
def test_combinations_two_workers_cannot_run_exactly_are_refused_up_front(change: dict, says: str) -> None:
    config = SMALL.replace(workers=2, num_minibatches=1).replace(**change)
    with pytest.raises(ConfigError, match="^workers=") as err:
        config.validate()
    assert says in str(err.value)


def test_a_run_layer_run_with_two_workers_trains_and_stops(tmp_path: Path) -> None:
    manager = RunManager(tmp_path)
    try:
        [run_id] = manager.launch(SMALL.replace(workers=2, total_timesteps=10_000_000), name="two-cores")
        store = manager.store
        wait_until(lambda: len(store.metrics(run_id)) >= 2, "two updates of the workers=2 run")
        manager.stop(run_id)
        stopped = manager.wait(run_id, timeout=HANG_GUARD_S)
        assert stopped["status"] == "stopped"
        assert {c["kind"]: c for c in store.checkpoints(run_id)}["latest"]["global_step"] == stopped["global_step"]
    finally:
        manager.shutdown(timeout=15)


def test_the_second_process_is_forked_unless_other_threads_or_ray_are_running(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(START_METHOD_ENV, raising=False)
    monkeypatch.delitem(sys.modules, "ray", raising=False)
    monkeypatch.setattr(threading, "enumerate", lambda: [threading.current_thread()])
    assert start_method() == "fork"  # Linux, no other thread: starts at once, no second import of torch
    ours = threading.Thread(name="ppo-run-1-watcher")
    monkeypatch.setattr(threading, "enumerate", lambda: [threading.current_thread(), ours])
    assert start_method() == "fork"  # PPO Lab's own threads are never needed in the child
    server = threading.Thread(name="ScriptRunner.scriptThread")
    monkeypatch.setattr(threading, "enumerate", lambda: [threading.current_thread(), ours, server])
    assert start_method() == "spawn"  # e.g. a Streamlit server executing runs in threads
    monkeypatch.setattr(threading, "enumerate", lambda: [threading.current_thread()])
    monkeypatch.setitem(sys.modules, "ray", types.ModuleType("ray"))
    assert start_method() == "spawn"  # Ray's gRPC threads are native: not in threading.enumerate()
    monkeypatch.setenv(START_METHOD_ENV, "fork")
    assert start_method() == "fork"  # the override wins


def test_ctrl_c_in_a_terminal_stops_a_two_worker_cli_run_cleanly(tmp_path: Path, started_by: str) -> None:
    """A terminal's Ctrl-C reaches the whole process group, the second process too: the run must still stop
    with its checkpoint (it once died there and left the trainer waiting at a meeting point; and a spawned
    second process re-ran the command line, `python -m ppo_core` having no main guard)."""
    import subprocess

    from ppo_core.store.run_store import RunStore

    repo = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PPO_LAB_HOME": str(tmp_path), START_METHOD_ENV: started_by, "SDL_VIDEODRIVER": "dummy",
           "PYTHONPATH": str(repo) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.Popen(
        [sys.executable, "-m", "ppo_core", "train", "--env", "LunarLanderContinuous-v3", "--set", "workers=2",
         "--set", "norm_obs=true", "--num-envs", "4", "--num-steps", "64", "--num-minibatches", "4",
         "--update-epochs", "2", "--hidden-size", "16", "--total-timesteps", "10000000", "--name", "two-cores",
         "--no-progress"],
        cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        store = RunStore(tmp_path)
        wait_until(lambda: proc.poll() is not None or (store.find_run("two-cores") or {}).get("global_step"),
                   "the CLI run's first update")
        assert proc.poll() is None, proc.communicate()[1]
        os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in its terminal does
        stdout, stderr = proc.communicate(timeout=HANG_GUARD_S)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 0 and "Traceback" not in stderr, stderr
    runs = store.list_runs()
    assert [(r["name"], r["status"]) for r in runs] == [("two-cores", "stopped")]  # one run, not a second one
    assert load_checkpoint(Path(stdout.strip().splitlines()[-1]))["global_step"] == runs[0]["global_step"]


def test_the_second_process_ends_when_the_trainers_process_is_killed(tmp_path: Path, started_by: str) -> None:
    """A forked second process holds a copy of the trainer's end of their pipe, so it never sees EOF: it must
    notice by itself that the trainer's process is gone (it once kept waiting for a command forever)."""
    import subprocess

    repo = Path(__file__).resolve().parents[1]
    script = ("import sys; from ppo_core.config.ppo_config import PPOConfig\n"
              "from ppo_core.training.trainer import train\n"
              "if __name__ == '__main__':\n"
              "    cfg = PPOConfig(env_id='LunarLanderContinuous-v3', num_envs=4, num_steps=64, num_minibatches=4,\n"
              "                    update_epochs=2, hidden_size=16, workers=2, total_timesteps=10_000_000)\n"
              "    train(cfg, sys.argv[1])\n")
    (tmp_path / "train_forever.py").write_text(script)
    env = {**os.environ, START_METHOD_ENV: started_by, "SDL_VIDEODRIVER": "dummy",
           "PYTHONPATH": str(repo) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.Popen([sys.executable, str(tmp_path / "train_forever.py"), str(tmp_path / "run")], env=env,
                            stderr=subprocess.DEVNULL)
    try:
        wait_until(lambda: (tmp_path / "run" / "latest.pt").is_file() or proc.poll() is not None,
                   "the first checkpoint")
        [second] = [int(pid) for pid in subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True,
                                                       text=True).stdout.split()
                    if "resource_tracker" not in Path(f"/proc/{pid}/cmdline").read_text(errors="replace")]
        proc.send_signal(signal.SIGKILL)  # the trainer's process dies at once, no clean-up of any kind
        proc.wait(timeout=30)
        wait_until(lambda: not Path(f"/proc/{second}").exists() or
                   Path(f"/proc/{second}/stat").read_text().split(")")[-1].split()[0] == "Z",
                   "the orphaned second process to end")
    finally:
        if proc.poll() is None:
            proc.kill()
