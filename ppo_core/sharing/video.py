"""H.264 MP4 encoding of rgb frames, streamed to the ffmpeg that ships inside the imageio-ffmpeg wheel.

Kept apart from :mod:`ppo_core.sharing.replay` so that playing episodes and encoding them can be tested and reused
separately (the dashboard encodes single episodes, concatenations and side-by-side comparisons).

Browser-playable output needs three things: H.264 (libx264), the yuv420p pixel format (the only one every
browser decodes) and ``-movflags +faststart`` (the index at the front, so playback starts before the whole
file has arrived). Frames keep their own size: imageio-ffmpeg's default ``macro_block_size=16`` would
silently rescale LunarLander's 600x400 to 608x400, so we pick the largest block size dividing both sides.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import imageio_ffmpeg
import numpy as np

from ppo_core.common.atomic import NoSpaceError, is_no_space
from ppo_core.config.values import ConfigError

#: LunarLander's ``metadata["render_fps"]``: one video frame per env step plays the episode in real time.
DEFAULT_FPS = 50
MIN_FPS, MAX_FPS = 1, 240
#: x264's speed/size trade-off: LunarLander's flat-coloured frames compress well even at this preset.
X264_PRESET = "veryfast"
#: Constant quality (0 lossless .. 51 worst); 23 is x264's own default and looks clean on these frames.
X264_CRF = 23
#: Report encoding progress every this many frames (each report may repaint a Streamlit widget).
PROGRESS_EVERY = 25

ProgressFn = Callable[[float, str], None]


def encode_mp4(
    frames: Iterable[np.ndarray],
    path: str | Path | None = None,
    fps: float = DEFAULT_FPS,
    *,
    total_frames: int | None = None,
    progress: ProgressFn | None = None,
) -> bytes:
    """Encode ``frames`` (uint8 HxWx3, all the same size) as a browser-playable MP4 and return its bytes.

    ``frames`` is consumed one frame at a time and piped straight to ffmpeg, so a generator (for example
    :func:`side_by_side_frames`) never needs all frames in memory at once. With a ``path`` the file is
    also written there (atomically: a temporary file in the same folder, then a rename, so a page never
    serves a half-written video). ``total_frames`` only makes ``progress(fraction, message)`` meaningful
    for iterators without a length.
    """
    fps = _check_fps(fps)
    if total_frames is None and hasattr(frames, "__len__"):
        total_frames = len(frames)  # type: ignore[arg-type]
    final_path = Path(path) if path is not None else None
    if final_path is not None:
        if final_path.suffix.lower() != ".mp4":
            raise ValueError(f"path={str(final_path)!r} is not allowed: a file name ending in .mp4")
        final_path.parent.mkdir(parents=True, exist_ok=True)
    # A unique temporary name (two page sessions may encode at once); it must end in .mp4 because ffmpeg
    # picks the container from the extension. Beside the target, so the final rename stays atomic.
    handle, temp_name = tempfile.mkstemp(
        prefix=f".{final_path.stem}." if final_path else "ppo-lab-", suffix=".tmp.mp4",
        dir=final_path.parent if final_path else None)
    os.close(handle)
    temp_path = Path(temp_name)
    try:
        try:
            count = _write_stream(iter(frames), temp_path, fps, total_frames, progress)
        except OSError as exc:
            # ffmpeg's own "No space left on device" goes to its stderr; Python only sees a broken pipe.
            if is_no_space(exc) or _nearly_full(temp_path.parent):
                raise NoSpaceError(final_path or temp_path, then="try again") from None
            raise
        data = temp_path.read_bytes() if temp_path.exists() else b""
        if not data:
            # write_frames does not check ffmpeg's exit status; an empty file is how a failure shows.
            raise RuntimeError(f"ffmpeg wrote no video for {count} frames (see ffmpeg's messages on stderr)")
        if final_path is not None:
            os.replace(temp_path, final_path)
        if progress is not None:
            progress(1.0, f"Encoded {count} frames")
        return data
    finally:
        temp_path.unlink(missing_ok=True)


def _nearly_full(folder: Path, margin: int = 1 << 20) -> bool:
    """Whether ``folder``'s filesystem has less than ``margin`` bytes free (what a failed encode points to)."""
    try:
        return shutil.disk_usage(folder).free < margin
    except OSError:
        return False


def _write_stream(
    frames: Iterator[np.ndarray], path: Path, fps: float, total: int | None, progress: ProgressFn | None
) -> int:
    """Pipe every frame to one ffmpeg process; return how many were written."""
    first = next(frames, None)
    if first is None:
        raise ValueError("frames is not allowed to be empty: at least one HxWx3 uint8 frame is required")
    first = _check_frame(first, 0, None)
    height, width = first.shape[:2]
    pad_h, pad_w = height % 2, width % 2  # yuv420p halves the chroma planes: both sides must be even
    out_w, out_h = width + pad_w, height + pad_h
    writer = imageio_ffmpeg.write_frames(
        str(path),
        (out_w, out_h),
        fps=fps,
        codec="libx264",
        pix_fmt_in="rgb24",
        pix_fmt_out="yuv420p",
        quality=None,  # rate control comes from -crf below instead of imageio's 0-10 scale
        macro_block_size=macro_block_size(out_w, out_h),
        output_params=["-preset", X264_PRESET, "-crf", str(X264_CRF), "-movflags", "+faststart"],
        ffmpeg_log_level="error",
    )
    writer.send(None)  # start ffmpeg
    count = 0
    try:
        frame: np.ndarray | None = first
        while frame is not None:
            frame = _check_frame(frame, count, (height, width))
            if pad_h or pad_w:
                frame = np.pad(frame, ((0, pad_h), (0, pad_w), (0, 0)), mode="edge")
            writer.send(np.ascontiguousarray(frame))
            count += 1
            if progress is not None and count % PROGRESS_EVERY == 0:
                fraction = min(count / total, 0.99) if total else 0.0
                progress(fraction, f"Encoding frame {count}" + (f"/{total}" if total else ""))
            frame = next(frames, None)
    finally:
        writer.close()  # waits for ffmpeg to finish the file (or to stop after an error)
    return count


def macro_block_size(width: int, height: int) -> int:
    """The largest of 16, 8, 4, 2 dividing both sides, so imageio-ffmpeg never rescales (600x400 -> 8)."""
    for size in (16, 8, 4, 2):
        if width % size == 0 and height % size == 0:
            return size
    return 1


def side_by_side_frames(frame_lists: list[list[np.ndarray]], gap_px: int = 4) -> Iterator[np.ndarray]:
    """Yield frames of several episodes placed left to right, for comparing checkpoints on one seed.

    Made lazily, one combined frame at a time, so that encoding a comparison costs no second copy of the
    frames. A shorter episode holds its last frame until the longest one ends. All heights must match.
    """
    lists = [frames for frames in frame_lists if frames]
    if not lists:
        raise ValueError("frame_lists is not allowed to be empty: give at least one non-empty list of frames")
    heights = {frames[0].shape[0] for frames in lists}
    if len(heights) != 1:
        raise ValueError(f"frame_lists must all have the same frame height to sit side by side, got {heights}")
    separator = np.full((heights.pop(), gap_px, 3), 255, dtype=np.uint8)
    for index in range(max(len(frames) for frames in lists)):
        parts: list[np.ndarray] = []
        for frames in lists:
            if parts and gap_px:
                parts.append(separator)
            parts.append(frames[min(index, len(frames) - 1)])
        yield np.concatenate(parts, axis=1)


def _check_frame(frame: np.ndarray, index: int, size: tuple[int, int] | None) -> np.ndarray:
    frame = np.asarray(frame)
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"frames[{index}] has shape {frame.shape} and dtype {frame.dtype}; "
                         "every frame must be an HxWx3 uint8 rgb image")
    if size is not None and frame.shape[:2] != size:
        raise ValueError(f"frames[{index}] is {frame.shape[1]}x{frame.shape[0]} but frames[0] is "
                         f"{size[1]}x{size[0]}; every frame of one video must have the same size")
    return frame


def _check_fps(fps: float) -> float:
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not MIN_FPS <= fps <= MAX_FPS:
        raise ConfigError("fps", fps, f"a number in [{MIN_FPS}, {MAX_FPS}]")
    return fps
