"""Watch it learn: one MP4 of the same env seed played by each kept checkpoint of a run, oldest first.

Each segment is one episode on the same env seed (so every segment starts from the same state and only the
policy differs), preceded by a short title card (the segment's first frame, dimmed, with its step and return
in large type) and captioned in every frame with a banner at the top: ``step 250,000 · return 212.4``.

The return is only known when an episode ends, but the caption is drawn into its first frame. Each episode
is therefore played twice: first scored by ``evaluate(policy, episodes=1, seed=seed)`` (policy + physics
in an env that does not render: a few percent of the cost of rendering and encoding it, see
bench/learning_video.py; LunarLander in rgb_array mode also simulates its exhaust particles, which makes
each physics step ~20x slower), then rendered by :mod:`ppo_core.sharing.replay`'s episode loop with the caption
known. Replay acts through the same policy batch row as evaluation, so both passes are the same episode
(checked: a mismatch raises rather than show a wrong caption). Frames are streamed to the encoder as they
are rendered: nothing but the current frame and one title card is held in memory (a 1000-step episode is
720 MB of frames); the alternative, keeping an episode's frames until its return is known, is unbounded.

Captions are drawn with Pillow (installed with Streamlit) in DejaVu Sans when the system has it, else
Pillow's bundled font.
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from ppo_core.config.values import ConfigError
from ppo_core.sharing.evaluation import evaluate
from ppo_core.sharing.policy import Policy
from ppo_core.sharing.replay import ProgressFn, play_episodes, play_stream
from ppo_core.sharing.video import encode_mp4
from ppo_core.store.checkpoint import CheckpointError, load_checkpoint
from ppo_core.store.history import HistoryEntry, list_history

#: Seconds of title card (the next segment's first frame, dimmed, with its step and return) per segment.
DEFAULT_TITLE_SECONDS = 0.8
#: Height of the caption banner drawn across the top of every frame, in pixels (for 400-pixel-high frames;
#: scaled with the frame height).
BANNER_HEIGHT = 34
#: Share of the progress bar for the unrendered first pass (it costs a few percent of the rendered one).
FIRST_PASS_SHARE = 0.05
#: Frames between progress reports while rendering (each report may repaint a Streamlit widget).
PROGRESS_EVERY = 25
MAX_SEED = 2**31 - 1
_FONT_FILES = ("DejaVuSans-Bold.ttf", "DejaVuSans.ttf", "LiberationSans-Bold.ttf")


@dataclass(frozen=True)
class LearningCheckpoint:
    """One checkpoint file to play: a kept history file, or the run's final.pt."""

    path: Path
    global_step: int
    kind: str = "history"  # "history" or "final"


@dataclass(frozen=True)
class Segment:
    """One checkpoint's episode inside the learning video."""

    global_step: int
    kind: str
    path: Path
    total_return: float
    length: int  # env steps = video frames of the episode (title card not counted)
    terminated: bool  # landed / crashed, rather than stopped by the time limit or max_steps
    first_frame: int  # index in the video of the episode's first frame (just after its title card)
    caption: str  # the banner text drawn into each of its frames


@dataclass(frozen=True)
class LearningVideo:
    """The encoded MP4 and what it shows, segment by segment."""

    data: bytes
    path: Path | None
    env_id: str
    seed: int
    fps: int
    num_frames: int
    title_frames: int  # frames of the title card before each segment
    segments: tuple[Segment, ...]


def learning_checkpoints(run_dir: Path | str, *, include_final: bool = True) -> list[LearningCheckpoint]:
    """A run's kept history checkpoints, oldest first, plus its final.pt when that is newer than the last one.

    final.pt's step is read from the file (it is only added when its step is above the newest history
    step, so a run that wrote history at its last update does not play that policy twice).
    """
    points = [LearningCheckpoint(e.path, e.global_step) for e in list_history(run_dir)]
    final = Path(run_dir) / "final.pt"
    if include_final and final.is_file():
        step = _checkpoint_step(str(final.resolve()), final.stat().st_mtime_ns)
        if step is not None and (not points or step > points[-1].global_step):
            points.append(LearningCheckpoint(final, step, "final"))
    return points


@functools.lru_cache(maxsize=64)
def _checkpoint_step(path: str, mtime_ns: int) -> int | None:
    """The global step saved in a checkpoint file (None if unreadable); cached per file version."""

    try:
        return int(load_checkpoint(path)["global_step"])
    except CheckpointError:
        return None


def caption_text(global_step: int, total_return: float, kind: str = "history") -> str:
    """The banner text of a segment, e.g. ``step 250,000 · return 212.4``."""
    final = " (final)" if kind == "final" else ""
    return f"step {int(global_step):,}{final} · return {float(total_return):.1f}"


def render_learning_video(
    checkpoints: Sequence[LearningCheckpoint | HistoryEntry | Path | str],
    seed: int = 0,
    path: str | Path | None = None,
    *,
    deterministic: bool = True,
    max_steps: int | None = None,
    title_seconds: float = DEFAULT_TITLE_SECONDS,
    policy_seed: int = 0,
    progress: ProgressFn | None = None,
) -> LearningVideo:
    """Play env seed ``seed`` with each checkpoint in the given order and encode it all as one captioned MP4.

    Episode seeding is :func:`ppo_core.sharing.replay.play_episodes`'s, so segment k's return is the return of
    ``evaluate(load_policy(checkpoints[k]), episodes=1, seed=seed)`` (deterministic actions). With
    ``deterministic=False`` each pass gets a fresh policy seeded with ``policy_seed``, so both passes sample
    the same actions. All files are read before anything is played: a history file thinned away by the
    still-training run half way through does not break the render. Raises CheckpointError for a bad
    file, ConfigError for a bad seed / max_steps / title_seconds, ValueError for checkpoints of different envs.
    """

    points = [_as_point(c) for c in checkpoints]
    if not points:
        raise ValueError("checkpoints is not allowed to be empty: give at least one checkpoint file")
    _check_int("seed", seed, 0, MAX_SEED)
    if isinstance(title_seconds, bool) or not isinstance(title_seconds, (int, float)) or not 0 <= title_seconds <= 10:
        raise ConfigError("title_seconds", title_seconds, "a number of seconds in [0, 10]")
    payloads = [load_checkpoint(p.path) for p in points]
    policies = [Policy.from_checkpoint(payload, seed=policy_seed) for payload in payloads]
    env_ids = {policy.env_id for policy in policies}
    if len(env_ids) != 1:
        raise ValueError(f"the checkpoints are of different environments {sorted(env_ids)}: one video shows one env")

    # Pass 1: every episode without rendering, for the returns the captions show and the exact frame count.
    firsts = []
    for k, policy in enumerate(policies):
        firsts.append(_score(policy, seed, deterministic, max_steps))
        if progress is not None:
            progress(FIRST_PASS_SHARE * (k + 1) / len(points),
                     f"Scored checkpoint {k + 1}/{len(points)} (step {points[k].global_step:,})")

    fps_box: list[int] = []
    plan = _Plan(points, firsts, title_seconds)

    def frames() -> Iterator[np.ndarray]:
        done = 0
        for k in range(len(points)):
            policy = policies[k] if deterministic else Policy.from_checkpoint(payloads[k], seed=policy_seed)
            traces: list[Any] = []
            stream = play_stream(policy, [seed], deterministic, True, max_steps, None, traces, fps_box)
            try:
                for t, (_, frame) in enumerate(stream):
                    if t == 0:
                        banner = plan.banner(k, frame.shape)
                        card = plan.title_card(k, frame)
                        for _ in range(plan.title_frames(fps_box[0])):
                            yield card
                            done = _report(progress, done + 1, plan.total(fps_box[0]), k, len(points))
                    yield banner.apply(frame)
                    done = _report(progress, done + 1, plan.total(fps_box[0]), k, len(points))
            finally:
                stream.close()
            plan.check_same_episode(k, traces[0])

    stream = frames()
    try:
        first = next(stream)  # opens the first env, which tells the fps
        data = encode_mp4(itertools.chain([first], stream), path, fps_box[0])
    finally:
        stream.close()
    fps = fps_box[0]
    if progress is not None:
        progress(1.0, f"Rendered {len(points)} checkpoint{'s' if len(points) != 1 else ''} on env seed {seed}")
    return LearningVideo(data=data, path=Path(path) if path is not None else None, env_id=env_ids.pop(), seed=seed,
                         fps=fps, num_frames=plan.total(fps), title_frames=plan.title_frames(fps),
                         segments=plan.segments(fps))


def render_run_learning_video(run_dir: Path | str, seed: int = 0, path: str | Path | None = None, *,
                              include_final: bool = True, **options: Any) -> LearningVideo:
    """:func:`render_learning_video` of a run's :func:`learning_checkpoints`; ValueError if it kept none."""
    points = learning_checkpoints(run_dir, include_final=include_final)
    if not points:
        raise ValueError(f"{run_dir} has no checkpoint history: train it with checkpoint_history_every set")
    return render_learning_video(points, seed, path, **options)


@dataclass(frozen=True)
class _Score:
    """An episode's outcome as the first pass saw it."""

    total_return: float
    length: int


def _score(policy: Any, seed: int, deterministic: bool, max_steps: int | None) -> _Score:
    """One episode's return and length without rendering (``evaluate``'s, the number the caption shows).

    With ``max_steps`` below the env's time limit the episode is capped, so it is played by replay's loop
    without frames (in the slower render env) to stop where the rendered pass will.
    """
    if max_steps is None:
        result = evaluate(policy, episodes=1, seed=seed, deterministic=deterministic, num_envs=1)
        return _Score(result.returns[0], result.lengths[0])

    trace = play_episodes(policy, [seed], deterministic=deterministic, render=False, max_steps=max_steps)[0]
    return _Score(trace.total_return, trace.length)


class _Plan:
    """What the two passes agree on: each segment's caption, length and place in the video."""

    def __init__(self, points: list[LearningCheckpoint], firsts: list[_Score], title_seconds: float) -> None:
        self.points, self.firsts, self.title_seconds = points, firsts, title_seconds
        self.rendered: list[Any] = []  # the rendered pass's traces (without frames), in order

    def title_frames(self, fps: int) -> int:
        return round(self.title_seconds * fps)

    def total(self, fps: int) -> int:
        return sum(t.length for t in self.firsts) + self.title_frames(fps) * len(self.points)

    def caption(self, k: int) -> str:
        return caption_text(self.points[k].global_step, self.firsts[k].total_return, self.points[k].kind)

    def banner(self, k: int, shape: tuple[int, ...]) -> Banner:
        return Banner(self.caption(k), f"{k + 1}/{len(self.points)}", width=shape[1], frame_height=shape[0])

    def title_card(self, k: int, frame: np.ndarray) -> np.ndarray:
        point = self.points[k]
        heading = f"step {point.global_step:,}" + (" (final)" if point.kind == "final" else "")
        return title_card(frame, heading, f"return {self.firsts[k].total_return:.1f}",
                          f"checkpoint {k + 1} of {len(self.points)}")

    def check_same_episode(self, k: int, rendered: Any) -> None:
        """The rendered episode must be the scored one, or its caption (already encoded) would be wrong."""
        first = self.firsts[k]
        if rendered.length != first.length or rendered.total_return != first.total_return:
            raise RuntimeError(f"checkpoint {self.points[k].path} played a different episode when rendered "
                               f"({rendered.length} steps, return {rendered.total_return}) than when scored "
                               f"({first.length} steps, return {first.total_return}): the policy is not reproducible")
        self.rendered.append(rendered)

    def segments(self, fps: int) -> tuple[Segment, ...]:
        out, start = [], 0
        for k, (point, trace) in enumerate(zip(self.points, self.rendered, strict=True)):
            start += self.title_frames(fps)
            out.append(Segment(point.global_step, point.kind, point.path, trace.total_return, trace.length,
                               bool(trace.terminated), start, self.caption(k)))
            start += trace.length
        return tuple(out)


def _report(progress: ProgressFn | None, done: int, total: int, k: int, count: int) -> int:
    if progress is not None and done % PROGRESS_EVERY == 0:
        fraction = FIRST_PASS_SHARE + (1 - FIRST_PASS_SHARE) * min(done / total, 1.0)
        progress(min(fraction, 0.99), f"Rendering checkpoint {k + 1}/{count}: frame {done}/{total}")
    return done


class Banner:
    """A caption drawn across the top of frames: a translucent dark band with white text.

    Drawn once with Pillow into two arrays (how much of the frame shows through, and what is added), so
    captioning a frame is one multiply-add over the band, not a text render per frame.
    """

    def __init__(self, text: str, right_text: str = "", *, width: int, frame_height: int = 400,
                 shade: float = 0.6) -> None:

        self.text, self.height = text, max(16, round(BANNER_HEIGHT * frame_height / 400))
        mask = Image.new("L", (width, self.height), 0)
        draw = ImageDraw.Draw(mask)
        size = round(self.height * 0.6)
        draw.text((12, self.height // 2), text, fill=255, font=_font(size), anchor="lm")
        if right_text:
            draw.text((width - 12, self.height // 2), right_text, fill=170, font=_font(round(size * 0.8)), anchor="rm")
        ink = np.asarray(mask, dtype=np.uint16)[:, :, None]  # 0..255 text coverage
        # out = frame * (1 - shade) * (1 - ink) + 255 * ink, in 1/256ths so it stays integer arithmetic
        self._keep = np.round((1 - shade) * (255 - ink) * 256 / 255).astype(np.uint16)
        self._add = ink.astype(np.uint16).repeat(3, axis=2)

    def apply(self, frame: np.ndarray) -> np.ndarray:
        """A captioned copy of ``frame`` (uint8 HxWx3, the width the banner was made for)."""
        out = np.array(frame, dtype=np.uint8, order="C")  # render() frames are transposed views: copy once
        band = out[:self.height]
        band[...] = (band.astype(np.uint16) * self._keep >> 8) + self._add
        return out


def title_card(frame: np.ndarray, heading: str, line: str, small: str = "") -> np.ndarray:
    """``frame`` dimmed to a third, with ``heading`` large and ``line`` below it, centred (a segment's intro)."""

    height, width = frame.shape[:2]
    image = Image.fromarray(np.ascontiguousarray(frame // 3))
    draw = ImageDraw.Draw(image)
    unit = height / 400
    draw.text((width // 2, round(height * 0.42)), heading, fill=(255, 255, 255), font=_font(round(44 * unit)),
              anchor="mm")
    draw.text((width // 2, round(height * 0.56)), line, fill=(235, 235, 235), font=_font(round(30 * unit)),
              anchor="mm")
    if small:
        draw.text((width // 2, round(height * 0.68)), small, fill=(170, 170, 170), font=_font(round(18 * unit)),
                  anchor="mm")
    return np.asarray(image, dtype=np.uint8)


@functools.lru_cache(maxsize=16)
def _font(size: int) -> Any:
    """A bold sans font at ``size`` pixels: DejaVu Sans if installed, else Pillow's bundled default."""

    for name in _FONT_FILES:
        try:
            return ImageFont.truetype(name, size)
        except OSError:
            continue
    return ImageFont.load_default(size)


def _as_point(item: LearningCheckpoint | HistoryEntry | Path | str) -> LearningCheckpoint:
    if isinstance(item, LearningCheckpoint):
        return item
    if isinstance(item, HistoryEntry):
        return LearningCheckpoint(item.path, item.global_step)
    path = Path(item)
    step = _checkpoint_step(str(path.resolve()), path.stat().st_mtime_ns) if path.is_file() else None
    return LearningCheckpoint(path, step or 0, "final" if path.name == "final.pt" else "history")


def _check_int(name: str, value: Any, low: int, high: int) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not low <= value <= high:
        raise ConfigError(name, value, f"an integer in [{low}, {high}]")


__all__ = ["Banner", "LearningCheckpoint", "LearningVideo", "Segment", "caption_text", "learning_checkpoints",
           "render_learning_video", "render_run_learning_video", "title_card"]
