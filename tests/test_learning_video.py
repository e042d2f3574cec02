"""The learning video on a real tiny run with a real checkpoint history, read back through real ffmpeg.

The run is LunarLanderContinuous trained a few updates with the Trainer's own steps, a history file written
after each update the way the trainer's ``checkpoint_history_every`` writes them (``history_path`` +
``save_checkpoint`` of ``checkpoint_payload()``), then final.pt one update later. The video is decoded
frame by frame without keeping the frames (only those the tests look at), as a browser's decoder would.
"""

from __future__ import annotations

from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import torch

from ppo_core.config.ppo_config import PPOConfig
from ppo_core.config.values import ConfigError
from ppo_core.sharing.evaluation import evaluate
from ppo_core.sharing.learning_video import (
    Banner,
    LearningVideo,
    caption_text,
    learning_checkpoints,
    render_learning_video,
    render_run_learning_video,
)
from ppo_core.sharing.policy import load_policy
from ppo_core.sharing.replay import play_episodes
from ppo_core.store.checkpoint import save_checkpoint
from ppo_core.store.history import history_path, list_history
from ppo_core.training.trainer import Trainer

ENV_ID = "LunarLanderContinuous-v3"
HISTORY_UPDATES = 5
SEED = 3
TINY = dict(env_id=ENV_ID, num_envs=2, num_steps=64, num_minibatches=2, update_epochs=1)


def train_with_history(run_dir: Path, config: PPOConfig, history_updates: int, final: bool = True) -> None:
    """Train ``history_updates`` updates keeping a history file after each, then (optionally) one more
    update and final.pt, so the final checkpoint is newer than the newest history file."""
    torch.set_num_threads(1)
    trainer = Trainer(config, run_dir)
    trainer.open_envs()
    try:
        for _ in range(history_updates):
            trainer.apply_update(trainer.collect_rollout())
            save_checkpoint(history_path(run_dir, trainer.global_step), trainer.checkpoint_payload())
        if final:
            trainer.apply_update(trainer.collect_rollout())
            trainer.save("final")
    finally:
        trainer.close_envs()


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("learning") / "run"
    config = PPOConfig(**TINY, total_timesteps=128 * (HISTORY_UPDATES + 1))
    train_with_history(folder, config, HISTORY_UPDATES)
    assert len(list_history(folder)) == HISTORY_UPDATES
    return folder


class Decoded:
    """A video read back: its frame count, size and fps, and the frames at the indices asked for."""

    def __init__(self, source: Path | bytes, keep: set[int]) -> None:
        self.meta = iio.immeta(source, plugin="FFMPEG", extension=".mp4")
        self.frames: dict[int, np.ndarray] = {}
        self.count = 0
        self.shapes: set[tuple[int, ...]] = set()
        for index, frame in enumerate(iio.imiter(source, plugin="FFMPEG", extension=".mp4")):
            self.count += 1
            self.shapes.add(frame.shape)
            if index in keep:
                self.frames[index] = frame


@pytest.fixture(scope="module")
def rendered(run_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[LearningVideo, list[tuple[float, str]]]:
    reports: list[tuple[float, str]] = []
    out = tmp_path_factory.mktemp("video") / "learning.mp4"
    video = render_run_learning_video(run_dir, SEED, out, progress=lambda f, m: reports.append((f, m)))
    return video, reports


@pytest.fixture(scope="module")
def decoded(rendered) -> Decoded:
    video, _ = rendered
    keep = {s.first_frame for s in video.segments} | {s.first_frame - 1 for s in video.segments}
    return Decoded(video.path, keep)


@pytest.fixture(scope="module")
def plain_first_frame(run_dir: Path) -> np.ndarray:
    """The un-captioned render of the state every segment starts in (env seed SEED after reset)."""
    return play_episodes(load_policy(list_history(run_dir)[0].path), [SEED], max_steps=1)[0].frames[0]


BAND = slice(0, 34)  # the caption banner's rows on a 400-pixel-high frame
BELOW = slice(60, 400)


# ---------------------------------------------------------------------- which checkpoints are played
@pytest.mark.slow
def test_history_checkpoints_in_order_then_the_newer_final(run_dir: Path, rendered) -> None:
    video, _ = rendered
    history = list_history(run_dir)
    points = learning_checkpoints(run_dir)
    assert [p.global_step for p in points] == [e.global_step for e in history] + [128 * (HISTORY_UPDATES + 1)]
    assert [p.kind for p in points] == ["history"] * HISTORY_UPDATES + ["final"]
    assert [s.global_step for s in video.segments] == [p.global_step for p in points]
    assert [s.path for s in video.segments] == [p.path for p in points]
    assert [p.kind for p in learning_checkpoints(run_dir, include_final=False)] == ["history"] * HISTORY_UPDATES


def test_final_at_the_newest_history_step_is_not_played_twice(tmp_path: Path) -> None:
    folder = tmp_path / "run"
    train_with_history(folder, PPOConfig(**TINY, total_timesteps=128 * 2), 2, final=False)
    newest = list_history(folder)[-1]
    (folder / "final.pt").write_bytes(newest.path.read_bytes())  # final.pt saved at the same step
    assert [p.kind for p in learning_checkpoints(folder)] == ["history", "history"]


def test_a_run_without_history_says_how_to_get_one(tmp_path: Path) -> None:
    assert learning_checkpoints(tmp_path) == []
    with pytest.raises(ValueError, match="checkpoint_history_every"):
        render_run_learning_video(tmp_path, 0)


# ---------------------------------------------------------------------- the encoded video
def test_video_decodes_to_every_segment_plus_a_title_card_each(rendered, decoded: Decoded) -> None:
    video, _ = rendered
    assert len(video.segments) == HISTORY_UPDATES + 1 >= 5
    assert video.fps == 50 and video.title_frames == 40 and video.env_id == ENV_ID and video.seed == SEED
    expected = sum(s.length for s in video.segments) + video.title_frames * len(video.segments)
    assert decoded.count == expected == video.num_frames
    assert decoded.shapes == {(400, 600, 3)}  # 600x400, not rescaled
    assert decoded.meta["fps"] == 50
    assert video.path is not None and video.path.read_bytes() == video.data
    start = 0
    for segment in video.segments:  # each segment's episode starts right after its title card
        assert segment.first_frame == start + video.title_frames
        start = segment.first_frame + segment.length


def test_segment_returns_equal_evaluation_of_each_checkpoint_on_that_seed(rendered) -> None:
    video, _ = rendered
    for segment in video.segments:
        result = evaluate(load_policy(segment.path), episodes=1, seed=SEED)
        assert segment.total_return == result.returns[0]  # bit for bit: the same episode
        assert segment.length == result.lengths[0]
    # Different weights fly differently: the video is worth watching.
    assert len({s.total_return for s in video.segments}) > 1


def test_caption_is_drawn_into_the_first_frame_of_each_segment(rendered, decoded: Decoded,
                                                               plain_first_frame: np.ndarray) -> None:
    video, _ = rendered
    plain = plain_first_frame.astype(np.int16)
    bands = []
    for segment in video.segments:
        assert segment.caption == caption_text(segment.global_step, segment.total_return, segment.kind)
        assert segment.caption.startswith(f"step {segment.global_step:,}")
        assert f"return {segment.total_return:.1f}" in segment.caption
        frame = decoded.frames[segment.first_frame].astype(np.int16)
        # Below the banner the frame is the plain render of the same state (up to compression noise) ...
        assert np.abs(frame[BELOW] - plain[BELOW]).mean() < 2.0
        # ... and the banner holds text: many pixels far brighter than the black sky under them.
        changed = (np.abs(frame[BAND] - plain[BAND]).max(axis=2) > 80).sum()
        assert changed > 1000, f"no caption in segment at step {segment.global_step}"
        bands.append(frame[BAND])
    assert len({s.caption for s in video.segments}) == len(video.segments)
    for i in range(len(bands)):
        for j in range(i + 1, len(bands)):  # same start state, different text: the banners differ
            assert (np.abs(bands[i] - bands[j]).max(axis=2) > 80).sum() > 150, (i, j)


def test_title_card_is_the_dimmed_first_frame(rendered, decoded: Decoded, plain_first_frame: np.ndarray) -> None:
    video, _ = rendered
    dimmed = (plain_first_frame // 3).astype(np.int16)
    for segment in video.segments:
        card = decoded.frames[segment.first_frame - 1].astype(np.int16)
        bottom = slice(370, 400)  # the moon's surface, below the title text
        assert np.abs(card[bottom] - dimmed[bottom]).mean() < 2.0
        assert card[BAND].max() < 120  # no banner on the card: its top is the dimmed sky and lander
        middle = card[150:230]
        assert (middle.max(axis=2) > 200).sum() > 500  # the big white "step N" text


def test_progress_rises_to_one(rendered) -> None:
    _, reports = rendered
    fractions = [f for f, _ in reports]
    assert len(reports) > HISTORY_UPDATES + 1
    assert fractions == sorted(fractions) and all(0.0 <= f <= 1.0 for f in fractions)
    assert fractions[-1] == 1.0 and fractions[-2] < 1.0
    messages = " ".join(m for _, m in reports)
    assert "Scored checkpoint 6/6" in messages and "Rendering checkpoint 6/6" in messages


# ---------------------------------------------------------------------- the caption banner itself
def test_banner_changes_only_the_top_band_and_writes_readable_text(plain_first_frame: np.ndarray) -> None:
    banner = Banner("step 250,000 · return 212.4", "3/7", width=600, frame_height=400)
    out = banner.apply(plain_first_frame)
    assert out.shape == plain_first_frame.shape and out.dtype == np.uint8 and out.flags["C_CONTIGUOUS"]
    np.testing.assert_array_equal(out[banner.height:], plain_first_frame[banner.height:])
    band = out[:banner.height]
    assert (band.min(axis=2) > 240).sum() > 300  # white text over the black sky
    # The band is a translucent shade: over a light grey frame its background keeps 40% of the grey.
    grey = Banner("step 250,000 · return 212.4", width=600).apply(np.full((400, 600, 3), 200, np.uint8))
    shade = grey[:banner.height]
    assert (np.abs(shade.astype(int) - 80) <= 1).all(axis=2).mean() > 0.8
    assert (shade.min(axis=2) > 240).sum() > 300 and (grey[banner.height:] == 200).all()
    other = Banner("step 260,000 · return 212.4", "3/7", width=600).apply(plain_first_frame)
    assert not np.array_equal(other, out)


# ---------------------------------------------------------------------- options and refusals
@pytest.mark.slow
def test_max_steps_caps_every_segment(run_dir: Path) -> None:
    points = learning_checkpoints(run_dir)[:3]
    video = render_learning_video(points, SEED, max_steps=20, title_seconds=0.2)
    assert [s.length for s in video.segments] == [20, 20, 20]
    assert not any(s.terminated for s in video.segments)
    assert video.title_frames == 10 and video.num_frames == 3 * 30
    assert Decoded(video.data, set()).count == video.num_frames


@pytest.mark.slow
def test_sampled_actions_play_the_same_episode_in_both_passes(run_dir: Path) -> None:
    # Rendering raises if the rendered episode is not the scored one; sampled actions must repeat exactly.
    points = learning_checkpoints(run_dir)[:2]
    video = render_learning_video(points, SEED, deterministic=False, policy_seed=5, title_seconds=0)
    greedy = render_learning_video(points, SEED, title_seconds=0)
    assert video.num_frames == sum(s.length for s in video.segments)
    assert [s.total_return for s in video.segments] != [s.total_return for s in greedy.segments]
    again = render_learning_video(points, SEED, deterministic=False, policy_seed=5, title_seconds=0)
    assert [s.total_return for s in again.segments] == [s.total_return for s in video.segments]


def test_refusals_name_what_is_wrong(run_dir: Path, tmp_path: Path) -> None:
    points = learning_checkpoints(run_dir)
    with pytest.raises(ValueError, match="empty"):
        render_learning_video([], 0)
    with pytest.raises(ConfigError, match="seed"):
        render_learning_video(points, -1)
    with pytest.raises(ConfigError, match="title_seconds"):
        render_learning_video(points, 0, title_seconds=11)
    other = tmp_path / "cartpole"
    train_with_history(other, PPOConfig(env_id="CartPole-v1", num_envs=2, num_steps=16, num_minibatches=2,
                                        update_epochs=1, hidden_size=8, total_timesteps=32), 1, final=False)
    with pytest.raises(ValueError, match="different environments"):
        render_learning_video([points[0], list_history(other)[0]], 0)
