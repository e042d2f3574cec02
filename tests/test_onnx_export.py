"""ONNX export against the real thing: tiny real training runs, real episodes, real onnxruntime.

For LunarLanderContinuous (the `fast` preset: observation normalisation), Pendulum (normalisation and a
[-2, 2] action rescale) and CartPole (Discrete), the exported graph must give what ``load_policy`` gives on
>= 1,000 observations from real episodes (sampled actions, so the states vary) plus a few far outside the
training range (they exercise the normalisation's clip): Box within 1e-5, Discrete identical.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

import ppo_core
from ppo_core.config.presets import get_preset
from ppo_core.sharing.onnx_export import DEFAULT_OPSET, ExportError, export_onnx, read_metadata
from ppo_core.sharing.policy import Policy, load_policy
from ppo_core.store.checkpoint import CheckpointError
from ppo_core.training.trainer import train

pytestmark = pytest.mark.slow  # three real training runs and their exports (module fixture)

#: (preset, env id, tiny budget): two rollouts of the `fast` and `pendulum` presets, 32 of `cartpole`'s.
CASES = {
    "lunar": ("fast", "LunarLanderContinuous-v3", 4096),
    "pendulum": ("pendulum", "Pendulum-v1", 4096),
    "cartpole": ("cartpole", "CartPole-v1", 8192),
}
MIN_OBSERVATIONS = 1000


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, Path, object]]:
    """name -> (checkpoint, onnx file, ExportInfo), each from a tiny real training run."""
    torch.set_num_threads(1)
    out = {}
    for name, (preset, env_id, steps) in CASES.items():
        folder = tmp_path_factory.mktemp(name)
        cfg = get_preset(preset).replace(env_id=env_id, total_timesteps=steps, seed=3)
        result = train(cfg, folder / "run")
        assert result.status == "completed" and result.final_checkpoint is not None
        info = export_onnx(result.final_checkpoint, folder / "policy.onnx")
        out[name] = (result.final_checkpoint, folder / "policy.onnx", info)
    return out


def real_observations(policy: Policy, count: int = MIN_OBSERVATIONS) -> np.ndarray:
    """At least ``count`` observations from whole real episodes, the policy acting with sampled actions."""
    env = gym.make(policy.env_id)
    rows, seed = [], 0
    try:
        while len(rows) < count:
            obs, _ = env.reset(seed=seed)
            done = False
            while not done:
                rows.append(obs)
                obs, _, terminated, truncated, _ = env.step(policy(obs, deterministic=False))
                done = terminated or truncated
            seed += 1
    finally:
        env.close()
    batch = np.asarray(rows, dtype=np.float32)
    # a few states far outside anything seen in training: the normalisation clips them at +-clip
    far = batch[:16] * np.float32(50.0) + np.float32(7.0)
    return np.concatenate([batch, far])


def session(path: Path) -> ort.InferenceSession:
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


@pytest.mark.parametrize("name", ["lunar", "pendulum"])
def test_box_actions_match_load_policy_within_1e5_on_real_observations(exported, name: str) -> None:
    checkpoint, path, _ = exported[name]
    policy = load_policy(checkpoint)
    obs = real_observations(policy)
    assert len(obs) >= MIN_OBSERVATIONS
    action, value = session(path).run(None, {"obs": obs})
    expected = policy(obs)
    assert action.dtype == np.float32 and action.shape == expected.shape == (len(obs), policy.spec.action_dim)
    assert np.abs(action - expected).max() <= 1e-5
    assert np.abs(value - policy.value(obs)).max() <= 1e-4 * max(1.0, float(np.abs(policy.value(obs)).max()))
    # every action lies inside the env's bounds, as to_env_actions guarantees
    assert (action >= np.asarray(policy.spec.low, np.float32)).all()
    assert (action <= np.asarray(policy.spec.high, np.float32)).all()


def test_pendulum_actions_are_rescaled_onto_its_bounds(exported) -> None:
    checkpoint, path, _ = exported["pendulum"]
    policy = load_policy(checkpoint)
    assert policy.spec.rescales and policy.spec.low == (-2.0,) and policy.spec.high == (2.0,)
    obs = real_observations(policy)
    action = session(path).run(["action"], {"obs": obs})[0]
    raw = policy.actor.deterministic(torch.from_numpy(policy.obs_normalizer.normalize(obs.astype(np.float64))))
    raw = raw.detach().numpy()
    np.testing.assert_allclose(action, np.clip(raw * 2.0, -2.0, 2.0), atol=1e-5)
    assert np.abs(action - raw).max() > 1e-2  # the graph did rescale: it is not tanh's raw output


def test_discrete_actions_are_identical_and_int64(exported) -> None:
    checkpoint, path, _ = exported["cartpole"]
    policy = load_policy(checkpoint)
    obs = real_observations(policy)
    action, value = session(path).run(None, {"obs": obs})
    expected = policy(obs)
    assert action.dtype == np.int64 and action.shape == (len(obs),)
    np.testing.assert_array_equal(action, expected)
    assert set(np.unique(action)) == {0, 1}  # both choices occur: the comparison is not trivially constant
    assert value.dtype == np.float32 and value.shape == (len(obs),)
    np.testing.assert_allclose(value, policy.value(obs), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("name", list(CASES))
def test_batch_dimension_is_dynamic(exported, name: str) -> None:
    checkpoint, path, _ = exported[name]
    policy = load_policy(checkpoint)
    obs = real_observations(policy)[:MIN_OBSERVATIONS]
    sess = session(path)
    big_action, big_value = sess.run(None, {"obs": obs})
    assert big_action.shape[0] == big_value.shape[0] == 1000
    for i in range(0, 1000, 97):  # batch 1, row by row, agrees with the big batch and with the policy
        action, value = sess.run(None, {"obs": obs[i:i + 1]})
        assert action.shape[0] == value.shape[0] == 1
        single = policy(obs[i])
        if policy.spec.discrete:
            assert int(action[0]) == single == int(big_action[i])
        else:
            assert np.abs(action[0] - single).max() <= 1e-5
            assert np.abs(action[0] - big_action[i]).max() <= 1e-5


@pytest.mark.parametrize("name", list(CASES))
def test_graph_inputs_outputs_and_metadata_are_as_documented(exported, name: str) -> None:
    checkpoint, path, info = exported[name]
    policy = load_policy(checkpoint)
    spec = policy.spec
    sess = session(path)
    (inp,) = sess.get_inputs()
    assert inp.name == "obs" and inp.type == "tensor(float)"
    assert isinstance(inp.shape[0], str) and inp.shape[1] == spec.obs_dim  # symbolic batch, fixed width
    outs = {o.name: o for o in sess.get_outputs()}
    assert list(outs) == ["action", "value"]
    if spec.discrete:
        assert outs["action"].type == "tensor(int64)" and len(outs["action"].shape) == 1
    else:
        assert outs["action"].type == "tensor(float)" and outs["action"].shape[1] == spec.action_dim
    assert outs["value"].type == "tensor(float)" and len(outs["value"].shape) == 1

    model = onnx.load(str(path))
    onnx.checker.check_model(model, full_check=True)
    assert {o.domain: o.version for o in model.opset_import}[""] == DEFAULT_OPSET
    meta = read_metadata(path)
    assert meta["format"] == "ppo-lab-onnx-policy" and meta["format_version"] == "1"
    assert meta["env_id"] == policy.env_id and meta["global_step"] == str(policy.global_step)
    assert meta["library_version"] == ppo_core.__version__
    assert meta["input_names"] == "obs" and meta["output_names"] == "action,value"
    assert meta["obs_normalization"] == ("included" if policy.config.norm_obs else "none")
    assert meta["action_space"]
    assert info.path == path and info.size_bytes == path.stat().st_size and info.opset == DEFAULT_OPSET
    assert info.env_id == policy.env_id and info.output_names == ("action", "value")
    assert str(path) in info.summary()


def test_without_value_the_graph_has_only_the_action(exported, tmp_path: Path) -> None:
    checkpoint, _, _ = exported["cartpole"]
    info = export_onnx(checkpoint, tmp_path / "sub" / "actions_only.onnx", include_value=False)
    sess = session(info.path)
    assert [o.name for o in sess.get_outputs()] == ["action"] and info.output_names == ("action",)
    assert read_metadata(info.path)["output_names"] == "action"


def test_a_bad_checkpoint_is_one_clear_checkpoint_error(tmp_path: Path) -> None:
    bad = tmp_path / "broken.pt"
    bad.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="broken.pt is truncated or corrupt"):
        export_onnx(bad, tmp_path / "out.onnx")
    with pytest.raises(CheckpointError, match="no checkpoint at"):
        export_onnx(tmp_path / "missing.pt", tmp_path / "out.onnx")
    assert not (tmp_path / "out.onnx").exists()


def test_an_unwritable_out_path_is_one_sentence_naming_it(exported, tmp_path: Path) -> None:
    checkpoint, _, _ = exported["cartpole"]
    blocker = tmp_path / "a_file"
    blocker.write_text("I am a file, not a folder")
    target = blocker / "policy.onnx"
    with pytest.raises(ExportError, match="cannot write the ONNX file") as caught:
        export_onnx(checkpoint, target)
    assert str(target) in str(caught.value) and "\n" not in str(caught.value)
    with pytest.raises(ExportError, match="is a folder"):
        export_onnx(checkpoint, tmp_path)
    with pytest.raises(ExportError, match="opset=9 is not allowed"):
        export_onnx(checkpoint, tmp_path / "x.onnx", opset=9)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]  # no temp file left behind
