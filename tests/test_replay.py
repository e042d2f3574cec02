"""Replay and video on real checkpoints from the real trainer, real rgb_array envs and real ffmpeg output.

Two tiny LunarLanderContinuous runs (different seeds, so different weights) are trained once per session.
Every MP4 is read back through imageio's ffmpeg plugin, so codec, size, fps and frame count are what a
browser would get, not what we asked for.
"""

from __future__ import annotations

import time
from pathlib import Path

import gymnasium as gym
import imageio.v3 as iio
import imageio_ffmpeg
import numpy as np
import pytest
import torch

from ppo_core.config.ppo_config import PPOConfig
from ppo_core.config.values import ConfigError
from ppo_core.sharing.evaluation import evaluate
from ppo_core.sharing.policy import load_policy
from ppo_core.sharing.replay import EpisodeTrace, action_labels, encode_episodes, play_and_encode, play_episodes
from ppo_core.sharing.video import encode_mp4, macro_block_size, side_by_side_frames
from ppo_core.training.trainer import train

ENV_ID = "LunarLanderContinuous-v3"
TINY = dict(env_id=ENV_ID, num_envs=2, num_steps=64, num_minibatches=2, update_epochs=1, total_timesteps=256)


@pytest.fixture(scope="session")
def checkpoints(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """final.pt of two tiny real training runs that differ only in their seed."""
    torch.set_num_threads(1)
    paths = []
    for seed in (0, 1):
        result = train(PPOConfig(**TINY, seed=seed), tmp_path_factory.mktemp(f"run{seed}"))
        assert result.final_checkpoint is not None and result.final_checkpoint.exists()
        paths.append(result.final_checkpoint)
    return paths[0], paths[1]


@pytest.fixture(scope="session")
def policy(checkpoints):
    return load_policy(checkpoints[0])


@pytest.fixture(scope="session")
def traces(policy) -> list[EpisodeTrace]:
    return play_episodes(policy, [0, 1])


def read_mp4(source: Path | bytes) -> tuple[dict, list[np.ndarray]]:
    """Metadata and every decoded frame, as a browser-side decoder would see them."""
    meta = iio.immeta(source, plugin="FFMPEG", extension=".mp4")
    frames = list(iio.imiter(source, plugin="FFMPEG", extension=".mp4"))
    return meta, frames


def top_level_boxes(data: bytes) -> list[str]:
    """The MP4's top-level box types in file order (each box: 4-byte big-endian size, 4-byte type)."""
    types, offset = [], 0
    while offset + 8 <= len(data):
        size = int.from_bytes(data[offset:offset + 4], "big")
        types.append(data[offset + 4:offset + 8].decode("latin-1"))
        if size == 1:  # 64-bit size follows the type
            size = int.from_bytes(data[offset + 8:offset + 16], "big")
        if size < 8:
            break
        offset += size
    return types


def count_frames(path: Path) -> int:
    """Frames in the file, counted by ffmpeg itself (decodes without piping rgb frames into Python)."""
    return imageio_ffmpeg.count_frames_and_secs(str(path))[0]


# ---------------------------------------------------------------------------------------------- play_episodes
@pytest.mark.slow
def test_trace_holds_frames_actions_values_rewards_for_each_seed(traces: list[EpisodeTrace]) -> None:
    space = gym.make(ENV_ID).action_space
    assert [t.seed for t in traces] == [0, 1]
    for trace in traces:
        assert trace.env_id == ENV_ID
        assert trace.length > 0 and trace.terminated != trace.truncated
        assert len(trace.frames) == trace.length == len(trace.values) == len(trace.actions)
        assert all(f.dtype == np.uint8 and f.shape == (400, 600, 3) for f in trace.frames)
        assert trace.frame_size == (600, 400) and trace.fps == 50
        assert trace.actions.shape == (trace.length, 2)
        assert all(space.contains(a) for a in trace.actions)
        assert np.all(np.isfinite(trace.values)) and np.all(np.isfinite(trace.rewards))
        assert trace.total_return == pytest.approx(float(np.sum(trace.rewards)))
        assert trace.cumulative_returns[-1] == trace.total_return
        assert trace.action_labels == ("main engine", "lateral engine")


def test_same_seed_gives_same_initial_state_for_two_checkpoints(checkpoints) -> None:
    first, second = (load_policy(path) for path in checkpoints)
    a = play_episodes(first, [5, 6], max_steps=30)
    b = play_episodes(second, [5, 6], max_steps=30)
    for trace_a, trace_b in zip(a, b, strict=True):
        np.testing.assert_array_equal(trace_a.frames[0], trace_b.frames[0])
    assert not np.array_equal(a[0].frames[0], a[1].frames[0]), "different seeds must start differently"
    # Different weights act differently from the same start, which is what a side-by-side comparison shows.
    assert not np.allclose(a[0].actions, b[0].actions)


def test_replayed_returns_match_evaluation_on_the_same_seeds(policy) -> None:
    # Bit-identical, not approximately equal: both act through the same policy batch row per seed.
    replayed = play_episodes(policy, [5, 6, 7], render=False)
    evaluated = evaluate(policy, episodes=3, seed=5)
    assert [t.total_return for t in replayed] == evaluated.returns
    assert [t.length for t in replayed] == evaluated.lengths
    assert all(t.frames == [] for t in replayed)


def test_stochastic_replay_is_reproducible_and_differs_from_deterministic(checkpoints) -> None:
    torch.manual_seed(123)
    outside_before = torch.rand(1)
    torch.manual_seed(123)
    # ppo_core's Policy samples from its own generator, seeded when it is loaded.
    one, two = (play_episodes(load_policy(checkpoints[0], seed=7), [4], deterministic=False, render=False,
                              max_steps=40)[0] for _ in range(2))
    greedy = play_episodes(load_policy(checkpoints[0], seed=7), [4], render=False, max_steps=40)[0]
    np.testing.assert_array_equal(one.actions, two.actions)
    assert not np.allclose(one.actions[:10], greedy.actions[:10])
    assert not one.deterministic and greedy.deterministic
    assert torch.rand(1) == outside_before, "replay must not consume the caller's torch RNG"


def test_max_steps_caps_and_truncates(policy) -> None:
    trace = play_episodes(policy, [0], max_steps=7)[0]
    assert trace.length == 7 == len(trace.frames)
    assert trace.truncated and not trace.terminated


def test_progress_rises_to_one(policy) -> None:
    reports: list[tuple[float, str]] = []
    play_episodes(policy, [0, 1], render=False, max_steps=60, progress=lambda f, m: reports.append((f, m)))
    fractions = [f for f, _ in reports]
    assert len(reports) >= 3 and fractions == sorted(fractions)
    assert all(0.0 <= f <= 1.0 for f in fractions) and fractions[-1] == 1.0
    assert "seed 1" in " ".join(m for _, m in reports)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [({"seeds": []}, "seeds"), ({"seeds": [-1]}, "seeds"), ({"seeds": ["3"]}, "seeds"),
     ({"seeds": [0], "max_steps": 0}, "max_steps")],
)
def test_bad_replay_input_names_the_field(policy, kwargs, field) -> None:
    seeds = kwargs.pop("seeds")
    with pytest.raises(ConfigError) as info:
        play_episodes(policy, seeds, render=False, **kwargs)
    assert info.value.field_name == field and "[" in str(info.value)


@pytest.mark.slow
@pytest.mark.parametrize(("env_id", "labels", "size"), [("CartPole-v1", ("action",), (600, 400)),
                                                      ("Pendulum-v1", ("torque",), (500, 500))])
def test_other_action_spaces_replay_and_encode(env_id, labels, size, tmp_path: Path) -> None:
    """A Discrete env (int actions) and a Box env with bounds other than [-1, 1] and a 500x500 picture."""
    config = PPOConfig(**{**TINY, "env_id": env_id, "reward_mode": "none"})
    policy = load_policy(train(config, tmp_path / "run").final_checkpoint)
    (trace,) = play_episodes(policy, [3], max_steps=30)
    space = gym.make(env_id).action_space
    assert trace.action_labels == labels and trace.frame_size == size
    assert all(space.contains(int(a) if trace.actions.ndim == 1 else a) for a in trace.actions)
    assert trace.actions.dtype == (np.int64 if labels == ("action",) else np.float32)
    meta, frames = read_mp4(encode_mp4(trace.frames, None, fps=trace.fps))
    assert meta["size"] == size and len(frames) == trace.length


def test_action_labels_known_generic_and_discrete() -> None:
    box3 = gym.spaces.Box(-1, 1, (3,))
    assert action_labels("LunarLanderContinuous-v2", gym.spaces.Box(-1, 1, (2,))) == ("main engine",
                                                                                      "lateral engine")
    assert action_labels("Unknown-v0", box3) == ("a0", "a1", "a2")
    assert action_labels("LunarLander-v3", gym.spaces.Discrete(4)) == ("action",)


# ---------------------------------------------------------------------------------------------- encoding
def test_mp4_is_h264_600x400_50fps_with_one_frame_per_step(traces, tmp_path: Path) -> None:
    trace = traces[0]
    path = tmp_path / "episode.mp4"
    data = encode_mp4(trace.frames, path)
    assert data == path.read_bytes()
    assert not [p for p in tmp_path.iterdir() if p != path], "no temporary file may be left behind"
    meta, frames = read_mp4(data)
    assert meta["codec"] == "h264" and meta["pix_fmt"].startswith("yuv420p")
    assert meta["size"] == (600, 400) and meta["fps"] == 50
    assert len(frames) == trace.length
    # The picture itself survives (lossy, so only close): no rescaling, no colour-channel mix-up.
    assert np.abs(frames[0].astype(int) - trace.frames[0].astype(int)).mean() < 4
    # +faststart moves the index (moov) in front of the media data so browsers can start playing early.
    boxes = top_level_boxes(data)
    assert "moov" in boxes and "mdat" in boxes and boxes.index("moov") < boxes.index("mdat")


@pytest.mark.slow
def test_encode_episodes_concatenated_with_gap_and_one_per_episode(traces, tmp_path: Path) -> None:
    (joined,) = encode_episodes(traces, tmp_path, gap_seconds=0.2)
    gap = 10  # 0.2 s at 50 fps
    assert joined.path == tmp_path / "replay.mp4" and joined.seeds == (0, 1)
    assert joined.num_frames == traces[0].length + gap + traces[1].length
    assert count_frames(joined.path) == joined.num_frames

    separate = encode_episodes(traces, tmp_path, concatenate=False, stem="ep")
    assert [v.path.name for v in separate] == ["ep_seed0.mp4", "ep_seed1.mp4"]
    for video, trace in zip(separate, traces, strict=True):
        assert iio.immeta(video.path, plugin="FFMPEG")["size"] == (600, 400)
        assert video.data == video.path.read_bytes() and count_frames(video.path) == trace.length


@pytest.mark.slow
def test_play_and_encode_streams_the_same_episodes_and_video(policy, traces) -> None:
    reports: list[float] = []
    streamed, video = play_and_encode(policy, [0, 1], gap_seconds=0.2, progress=lambda f, m: reports.append(f))
    for kept, lean in zip(traces, streamed, strict=True):
        assert lean.frames == [] and lean.seed == kept.seed
        np.testing.assert_array_equal(lean.actions, kept.actions)
        assert lean.total_return == kept.total_return and lean.action_labels == kept.action_labels
    assert video.num_frames == traces[0].length + 10 + traces[1].length
    # Same frames, same encoder settings: byte for byte the video encode_episodes makes from kept frames.
    assert video.data == encode_episodes(traces, gap_seconds=0.2)[0].data
    assert reports == sorted(reports) and reports[-1] == 1.0


def test_side_by_side_keeps_both_frames_at_full_size(traces) -> None:
    combined = list(side_by_side_frames([traces[0].frames, traces[1].frames[:5]]))
    assert len(combined) == traces[0].length
    assert combined[0].shape == (400, 1204, 3)  # 600 + 4 px separator + 600
    np.testing.assert_array_equal(combined[-1][:, 604:], traces[1].frames[4])  # the short one holds its end
    meta, frames = read_mp4(encode_mp4(iter(combined[:20]), None))
    assert meta["size"] == (1204, 400) and len(frames) == 20


def test_block_size_never_rescales_and_odd_sizes_are_padded() -> None:
    assert macro_block_size(600, 400) == 8
    assert macro_block_size(1204, 400) == 4
    odd = [np.full((21, 33, 3), value, np.uint8) for value in (0, 128, 255)]
    meta, frames = read_mp4(encode_mp4(odd, None, fps=10))
    assert meta["size"] == (34, 22) and meta["fps"] == 10 and len(frames) == 3


def test_bad_encode_input_is_refused_clearly(tmp_path: Path) -> None:
    frame = np.zeros((400, 600, 3), np.uint8)
    with pytest.raises(ValueError, match="empty"):
        encode_mp4([], None)
    with pytest.raises(ConfigError, match=r"fps=0 is not allowed: a number in \[1, 240\]"):
        encode_mp4([frame], None, fps=0)
    with pytest.raises(ValueError, match=r"frames\[1\] is 300x200 but frames\[0\] is 600x400"):
        encode_mp4([frame, np.zeros((200, 300, 3), np.uint8)], None)
    with pytest.raises(ValueError, match=r"frames\[0\].*HxWx3 uint8"):
        encode_mp4([frame.astype(np.float32)], None)
    with pytest.raises(ValueError, match=r"\.mp4"):
        encode_mp4([frame], tmp_path / "video.avi")
    with pytest.raises(ValueError, match="render=True"):
        encode_episodes([EpisodeTrace(0, ENV_ID, [], np.zeros((1, 2)), np.zeros(1), np.zeros(1), ("a0",),
                                      True, False)])


# ---------------------------------------------------------------------------------------------- a full episode
class HoverPilot:
    """Flies LunarLander level at a fixed height for as long as the episode lasts, so the 1000-step cap is
    reached (a barely trained policy crashes within ~100 steps). Actions are a PD controller on the real
    observation (Gymnasium's landing heuristic with a constant height target); values come from the real
    checkpoint's critic."""

    def __init__(self, policy) -> None:
        self.policy = policy
        self.env_id = policy.env_id

    def __call__(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        s = np.atleast_2d(obs).T  # one column per observation: replay hands over a batch
        angle_target = np.clip(s[0] * 0.5 + s[2], -0.4, 0.4)
        angle_todo = (angle_target - s[4]) * 0.5 - s[5]
        hover_todo = (0.8 - s[1]) * 0.5 - s[3] * 0.5
        actions = np.stack([hover_todo * 20 - 1, -angle_todo * 20], axis=-1)
        return np.clip(actions, -1, 1).astype(np.float32).reshape(*np.shape(obs)[:-1], 2)

    def value(self, obs: np.ndarray) -> np.ndarray | float:
        return self.policy.value(obs)


@pytest.mark.slow
def test_a_1000_step_episode_renders_and_encodes(policy, tmp_path: Path, record_property) -> None:
    start = time.perf_counter()
    trace = play_episodes(HoverPilot(policy), [0], max_steps=1000)[0]
    played = time.perf_counter()
    (video,) = encode_episodes([trace], tmp_path)
    encoded = time.perf_counter()
    record_property("render_seconds", round(played - start, 2))
    record_property("encode_seconds", round(encoded - played, 2))
    print(f"1000-step episode: played+rendered in {played - start:.2f} s "
          f"({(played - start) / trace.length * 1000:.2f} ms/frame), encoded in {encoded - played:.2f} s")
    assert trace.length == 1000 and trace.truncated and len(trace.frames) == 1000
    assert np.all(np.isfinite(trace.values))
    meta = iio.immeta(video.path, plugin="FFMPEG")
    assert meta["codec"] == "h264" and meta["size"] == (600, 400) and meta["fps"] == 50
    assert count_frames(video.path) == 1000


# ---------------------------------------------------------------------- the dashboard's replaying helpers
def test_dashboard_evaluation_is_kept_in_the_store_and_read_back(checkpoints, tmp_path: Path) -> None:
    from dashboard import replaying
    from ppo_core.store.run_store import RunStore

    store = RunStore(tmp_path / "lab")
    assert replaying.kept_evaluation(store, checkpoints[0], episodes=5, seed=2) is None
    row = replaying.evaluate_and_keep(store, checkpoints[0], episodes=5, seed=2, kind="uploaded")
    assert row["source"] == "dashboard" and row["checkpoint_kind"] == "uploaded" and row["run_id"] is None
    assert row["returns"] == evaluate(load_policy(checkpoints[0]), episodes=5, seed=2).returns
    assert replaying.kept_evaluation(store, checkpoints[0], episodes=5, seed=2) == row
    # Matched by content: a copy of the file is the same policy; other seeds or episodes are not this row.
    copy = tmp_path / "copy.pt"
    copy.write_bytes(checkpoints[0].read_bytes())
    assert replaying.kept_evaluation(store, copy, episodes=5, seed=2) == row
    assert replaying.kept_evaluation(store, checkpoints[0], episodes=5, seed=3) is None
    assert replaying.kept_evaluation(store, checkpoints[1], episodes=5, seed=2) is None
    assert len(store.evaluations()) == 1


@pytest.mark.slow
def test_dashboard_learning_video_is_cached_per_files_and_seed(checkpoints, tmp_path: Path) -> None:
    import os

    from dashboard import replaying
    from ppo_core.store.history import history_path

    run = tmp_path / "run"
    for step, source in zip((1000, 2000), checkpoints, strict=True):
        history_path(run, step).parent.mkdir(parents=True, exist_ok=True)
        history_path(run, step).write_bytes(source.read_bytes())
    points = replaying.learning_points(run)
    assert [p.global_step for p in points] == [1000, 2000]
    assert replaying.cached_learning_video(run, points, 0) is None
    video = replaying.render_learning_video(run, points, 0)
    assert [s.global_step for s in video.segments] == [1000, 2000]
    assert replaying.cached_learning_video(run, points, 0) is video
    assert replaying.render_learning_video(run, points, 0) is video  # not rendered again
    assert replaying.cached_learning_video(run, points, 1) is None
    # A history file rewritten (a resumed run keeps the same step names) is a different video.
    stat = points[0].path.stat()
    os.utime(points[0].path, (stat.st_atime, stat.st_mtime + 5))
    assert replaying.cached_learning_video(run, points, 0) is None
