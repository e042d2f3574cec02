"""Recurrent PPO: a task only memory solves, the state carried and reset, whole-sequence minibatches,
the state through evaluation / replay / ONNX, resume, fork and weight loads, and what cannot combine.

The learning test trains on tests/memory_env.py (a cue at step 0, recalled at step 2): an LSTM learns it, an
MLP stays at chance. Runs are tiny (6,144 steps, 16-unit layers) and shared by the module.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import onnxruntime as ort
import pytest
import torch

from dashboard import compare
from ppo_core.algorithm.engines import choose_engine
from ppo_core.algorithm.loss import Minibatch
from ppo_core.algorithm.recurrent import RecurrentCore, build_recurrent_networks
from ppo_core.algorithm.sequences import SequenceBatch, split_minibatches
from ppo_core.common.records import WeightLoad
from ppo_core.config.ppo_config import PPOConfig
from ppo_core.config.presets import get_preset
from ppo_core.config.values import ConfigError
from ppo_core.envs.factory import check_env_supported, make_vec_env
from ppo_core.envs.partial_obs import MaskVelocity
from ppo_core.runs.manager import RunManager
from ppo_core.sharing.bundle import read_bundle
from ppo_core.sharing.bundle_writer import make_bundle
from ppo_core.sharing.evaluation import evaluate
from ppo_core.sharing.onnx_export import export_onnx
from ppo_core.sharing.policy import load_policy
from ppo_core.sharing.replay import play_episodes
from ppo_core.store.run_store import RunStore
from ppo_core.training.trainer import Trainer, train
from tests.memory_env import register

CUE_STEPS = 6144


def cue_config(recurrent: str, **changes: object) -> PPOConfig:
    base = PPOConfig(env_id=register(), num_envs=8, num_steps=24, num_minibatches=2, total_timesteps=CUE_STEPS,
                     recurrent=recurrent, rnn_hidden_size=16, hidden_size=16, update_epochs=4, learning_rate=3e-3,
                     ent_coef=0.0, reward_mode="none", ortho_init=True, activation="tanh", seed=1,
                     checkpoint_history_every=None, tensorboard=False)
    return base.replace(**changes)


@pytest.fixture(scope="module")
def cue_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """recurrent kind -> the final checkpoint of a run on the cue task."""
    torch.set_num_threads(1)
    out = {}
    for kind in ("lstm", "none"):
        result = train(cue_config(kind), tmp_path_factory.mktemp(kind) / "run")
        assert result.status == "completed", result.message
        out[kind] = result.final_checkpoint
    return out


@pytest.mark.slow
def test_lstm_learns_what_only_memory_solves_and_the_mlp_cannot(cue_runs: dict[str, Path]) -> None:
    lstm = evaluate(load_policy(cue_runs["lstm"]), episodes=40, seed=5)
    mlp = evaluate(load_policy(cue_runs["none"]), episodes=40, seed=5)
    assert lstm.mean > 0.8, lstm.summary()  # recalls the cue (1.0 = always right)
    assert mlp.mean < 0.5, mlp.summary()  # the question looks the same whatever the cue: chance is 0


@pytest.mark.slow
def test_replay_and_onnx_carry_the_state_over_whole_episodes(cue_runs: dict[str, Path], tmp_path: Path) -> None:
    policy = load_policy(cue_runs["lstm"])
    seeds = list(range(5, 13))
    traces = play_episodes(policy, seeds, render=False)
    evaluation = evaluate(policy, episodes=len(seeds), seed=5)
    assert [t.total_return for t in traces] == evaluation.returns  # replay = evaluation, episode by episode
    assert traces[0].hidden_norms is not None and traces[0].hidden_norms[0] == 0.0  # fresh at the start
    assert all(t.hidden_norms[1] > 0.0 for t in traces)  # then it holds something
    info = export_onnx(cue_runs["lstm"], tmp_path / "p.onnx")
    assert "state_out" in info.output_names
    session = ort.InferenceSession(str(tmp_path / "p.onnx"), providers=["CPUExecutionProvider"])
    env = gym.make(policy.env_id)
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        ours, theirs = policy.initial_state(1), policy.initial_state(1)
        done = False
        while not done:
            batch = np.asarray([obs], np.float32)
            action, value, ours = policy.step(batch, ours)
            onnx_action, onnx_value, theirs = session.run(None, {"obs": batch, "state": theirs})
            assert int(onnx_action[0]) == int(action[0])
            np.testing.assert_allclose(onnx_value, value, atol=1e-5)
            np.testing.assert_allclose(theirs, ours, atol=1e-5)
            obs, _, terminated, truncated, _ = env.step(int(action[0]))
            done = terminated or truncated


def test_the_state_is_carried_between_steps_and_reset_where_an_episode_starts(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    trainer = Trainer(cue_config("lstm", num_envs=2, num_steps=7, num_minibatches=1), tmp_path / "run")
    trainer.open_envs()
    try:
        memory = trainer.rollouts.memory
        batch = trainer.collect_rollout()
        first_states = memory.states.clone()
        assert batch is not None
        # every 3 steps an episode starts (the cue task's length): flags at t = 0, 3, 6, and the next rollout's
        # first step follows a finished episode only if t = 6 ended one (it did not)
        assert memory.start_flags[:, 0].tolist() == [1, 0, 0, 1, 0, 0, 1]
        # carried: the state before step t + 1 is the state step t produced, from the state before it
        core = trainer.actor.core
        obs, starts = trainer.buffer.obs, memory.start_flags
        split = core.state_size
        for t in range(6):
            _, after = core.step(obs[t], memory.states[t, :, :split], starts[t])
            torch.testing.assert_close(memory.states[t + 1, :, :split], after)
        # reset: at an episode start the stored state is nonzero but the step ignores it
        assert float(memory.states[3].abs().sum()) > 0
        fresh, _ = core.step(obs[3], torch.zeros_like(memory.states[3, :, :split]), torch.zeros(2))
        masked, _ = core.step(obs[3], memory.states[3, :, :split], torch.ones(2))
        torch.testing.assert_close(masked, fresh)
        # the batched sequence pass (log-probs) gives what acting step by step gave
        features = torch.stack([core.step(obs[t], memory.states[t, :, :split], starts[t])[0] for t in range(7)])
        log_probs = trainer.actor.head.log_prob_entropy(features.reshape(14, -1),
                                                        trainer.buffer.actions.reshape(-1))[0]
        torch.testing.assert_close(log_probs.reshape(7, 2), trainer.buffer.log_probs, atol=1e-5, rtol=1e-5)
        # the next rollout starts from the state the last one ended with
        trainer.collect_rollout()
        assert not torch.equal(memory.states[0], first_states[0])
        assert memory.start_flags[0].tolist() == [0, 0]
    finally:
        trainer.close_envs()


@pytest.mark.parametrize("num_minibatches", [2, 4, 8])
def test_minibatches_are_whole_sequences_never_cut(num_minibatches: int) -> None:
    steps, envs, size = 8, 4, 3
    rows = steps * envs
    index = torch.arange(rows, dtype=torch.float32)  # row r = t * envs + n holds r everywhere
    states = index.unsqueeze(1).repeat(1, size)
    batch = SequenceBatch(index.unsqueeze(1), index, index, index, index, index, starts=torch.zeros(rows),
                          states=states, num_envs=envs)
    columns = Minibatch(index.unsqueeze(1), index, index, index, index, index)
    units = max(envs, num_minibatches)
    order = torch.randperm(units, generator=torch.Generator().manual_seed(0))
    seen = []
    minibatches = split_minibatches(batch, columns, order, num_minibatches)
    assert len(minibatches) == num_minibatches
    for mb in minibatches:
        length, count = mb.starts.shape
        grid = mb.obs.reshape(length, count).long()  # [step, sequence]
        for j in range(count):
            env = int(grid[0, j]) % envs
            t0 = int(grid[0, j]) // envs
            assert grid[:, j].tolist() == [(t0 + k) * envs + env for k in range(length)]  # consecutive, one env
            assert mb.state0[j].tolist() == states[int(grid[0, j])].tolist()  # the state where it starts
        seen += grid.reshape(-1).tolist()
    assert sorted(seen) == list(range(rows))  # every step exactly once


def test_sequence_pass_equals_stepping_with_resets() -> None:
    torch.manual_seed(0)
    for kind in ("lstm", "gru"):
        core = RecurrentCore(kind, 3, 5, 2)
        x, starts = torch.randn(9, 4, 3), (torch.rand(9, 4) < 0.3).float()
        state = torch.randn(4, core.state_size)
        out, stepped = core.sequence(x, starts, state), []
        for t in range(9):
            features, state = core.step(x[t], state, starts[t])
            stepped.append(features)
        torch.testing.assert_close(out, torch.stack(stepped))


def test_resume_fork_and_weight_load_of_an_lstm_run(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    cfg = cue_config("lstm", total_timesteps=384, checkpoint_every=1)
    first = train(cfg, tmp_path / "a")
    assert first.status == "completed"
    resumed = Trainer(cfg.replace(total_timesteps=768), tmp_path / "a", resume_from=tmp_path / "a" / "latest.pt")
    assert resumed.global_step == 384
    assert resumed.run().global_step == 768
    fork = train(cfg.replace(total_timesteps=768, learning_rate=1e-3), tmp_path / "b",
                 resume_from=tmp_path / "a" / "latest.pt")
    assert fork.status == "completed" and fork.global_step == 768
    with pytest.raises(ConfigError, match="rnn_hidden_size"):
        Trainer(cfg.replace(rnn_hidden_size=8), tmp_path / "c", resume_from=tmp_path / "a" / "latest.pt")
    with pytest.raises(ConfigError, match="recurrent"):
        Trainer(cfg.replace(recurrent="none"), tmp_path / "d", resume_from=tmp_path / "a" / "latest.pt")
    other = Trainer(cfg.replace(seed=9), tmp_path / "e")
    assert other.load_weights(WeightLoad(tmp_path / "b" / "final.pt"))
    loaded = load_policy(tmp_path / "b" / "final.pt").actor.core.rnn.weight_hh_l0
    assert torch.equal(other.actor.core.rnn.weight_hh_l0, loaded)


def test_a_fork_keeps_the_recurrent_layer_the_checkpoint_was_built_with(tmp_path: Path) -> None:
    """The Fork form locks FORK_FIXED_FIELDS; the manager refuses a change to one before a worker starts."""
    manager = RunManager(tmp_path, executor="thread")
    try:
        [parent] = manager.launch(cue_config("lstm", total_timesteps=384), name="parent")
        assert manager.wait(parent, timeout=120)["status"] == "completed"
        for change in ({"rnn_hidden_size": 8}, {"recurrent": "gru"}, {"critic_rnn": False}):
            with pytest.raises(ConfigError, match=f"{next(iter(change))}=.* must stay .* in a fork"):
                manager.fork(parent, "final", change)
        child = manager.fork(parent, "final", {"total_timesteps": 768})
        assert manager.wait(child, timeout=120)["global_step"] == 768
    finally:
        manager.shutdown(timeout=15)


def test_what_cannot_combine_is_refused_naming_the_field() -> None:
    lstm = cue_config("lstm")
    with pytest.raises(ConfigError, match=r"^workers=2 .*recurrent"):
        lstm.replace(workers=2).validate()
    with pytest.raises(ConfigError, match=r"^engine='fused' .*recurrent"):
        lstm.replace(engine="fused").validate()
    with pytest.raises(ConfigError, match=r"^num_minibatches=3 .*whole env sequences"):
        lstm.replace(num_minibatches=3).validate()
    with pytest.raises(ConfigError, match=r"^mask_velocity=True .*BipedalWalker"):
        PPOConfig(env_id="BipedalWalker-v3", mask_velocity=True).validate()
    lstm.replace(num_minibatches=16).validate()  # 8 envs x 2 pieces of 12 steps
    spec = make_spec()
    actor, critic = build_recurrent_networks(spec, lstm)
    choice = choose_engine("auto", actor, critic)
    assert choice.name == "autograd" and "recurrent" in (choice.reason or "")


def make_spec():  # noqa: ANN201 - a SpaceSpec
    return check_env_supported(register())


@pytest.mark.parametrize(("env_id", "hidden"), [("CartPole-v1", [1, 3]), ("Pendulum-v1", [2]),
                                                ("LunarLanderContinuous-v3", [2, 3, 5])])
def test_mask_velocity_hides_the_velocities_in_training_and_evaluation(env_id: str, hidden: list[int]) -> None:
    cfg = PPOConfig(env_id=env_id, num_envs=2, mask_velocity=True)
    envs = make_vec_env(cfg, seed=0)
    try:
        obs, _ = envs.reset(seed=0)
        for _ in range(3):
            obs, *_ = envs.step(np.stack([envs.single_action_space.sample() for _ in range(2)]))
            assert np.all(obs[:, hidden] == 0.0)
            assert np.any(obs != 0.0)
    finally:
        envs.close()
    assert isinstance(gym.make(env_id), gym.Env) and issubclass(MaskVelocity, gym.ObservationWrapper)


def test_novel_presets_are_recurrent_and_masked() -> None:
    for name in ("cartpole_novel", "pendulum_novel", "lander_novel"):
        cfg = get_preset(name).validate()
        assert cfg.recurrent == "lstm" and cfg.mask_velocity and cfg.critic_rnn


@pytest.mark.slow
def test_compare_gives_the_lstm_group_its_verdict_over_the_mlp_group(cue_runs: dict[str, Path],
                                                                     tmp_path: Path) -> None:
    """Compare's own helpers on real store rows: two seed groups, each run scored by a real evaluation of a
    trained policy (the module's LSTM or MLP, on other env seeds per run), the config diff and the verdict."""

    store = RunStore(tmp_path)
    members, scores = {}, {}
    for kind in ("lstm", "none"):
        group = store.next_group_id()
        policy = load_policy(cue_runs[kind])
        ids = []
        for seed in range(3):
            run_id = store.create_run(cue_config(kind, seed=seed), f"{kind}-seed{seed}", group_id=group)
            result = evaluate(policy, episodes=20, seed=100 * seed)
            scores[run_id] = compare.RunScore(run_id, evaluation=result.mean, returns=tuple(result.returns))
            ids.append(run_id)
        members[kind] = group
    picks = compare.available_picks([store.get_run(r["id"]) for r in store.list_runs()])
    groups = [picks[f"group:{members['lstm']}"], picks[f"group:{members['none']}"]]
    diff = compare.config_diff(groups)
    assert "recurrent" in diff.to_string()
    [sentence] = compare.verdicts(compare.pick_stats(groups, scores, compare.SCORE_EVALUATION, n_resamples=500))
    assert sentence.startswith(f"A (group {members['lstm']}) beats B (group {members['none']})"), sentence


@pytest.mark.slow
def test_an_lstm_agent_bundles_and_its_card_says_how_to_carry_the_state(cue_runs: dict[str, Path],
                                                                          tmp_path: Path) -> None:

    out = make_bundle(RunStore(tmp_path / "home"), cue_runs["lstm"], tmp_path / "agent.zip", episodes_for_eval=10,
                      video_seeds=(1,))
    info = read_bundle(out, tmp_path / "unpacked")
    card = info.readme.read_text()
    assert "A recurrent policy" in card and "state_out" in card
    assert info.onnx is not None and evaluate(load_policy(info.checkpoint), episodes=10).mean > 0.8
