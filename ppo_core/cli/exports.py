"""``python -m ppo_core export|bundle``: a trained policy out of the lab, as ONNX or as an agent bundle.

Kept beside :mod:`ppo_core.cli.main` (which routes to it) so the training CLI stays about training. Both take a
checkpoint the way ``eval`` does (a .pt file, a run folder or a run name under the lab home) and print the
written file's absolute path as their last stdout line.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from ppo_core.common.paths import lab_home
from ppo_core.sharing.bundle import make_bundle
from ppo_core.sharing.onnx_export import DEFAULT_OPSET, export_onnx
from ppo_core.store.run_store import RunStore

EXPORT_FORMATS = ("onnx",)


def add_parsers(commands: Any) -> None:
    """The ``export`` and ``bundle`` subcommands on the main parser's subparsers."""
    export = commands.add_parser(
        "export", help="write a checkpoint's deterministic policy as ONNX (normalisation and action scaling in it)",
        description="Export the deterministic policy: input 'obs' float32 [batch, obs_dim]; outputs 'action' "
                    "(float32 [batch, action_dim] for Box, int64 [batch] for Discrete) and 'value'.")
    export.add_argument("checkpoint", metavar="CHECKPOINT", help="a .pt file, a run folder, or a run name")
    export.add_argument("--format", default="onnx", choices=EXPORT_FORMATS, help="only onnx (default)")
    export.add_argument("--out", required=True, metavar="FILE", help="the .onnx file to write")
    export.add_argument("--no-value", action="store_true", help="leave the critic's 'value' output out")
    export.add_argument("--opset", type=int, default=None, help="ONNX opset (default 18)")

    bundle = commands.add_parser(
        "bundle", help="one zip to hand a trained agent to someone: checkpoint, config, evaluation, video, ONNX",
        description="Bundle a checkpoint with its config, its kept evaluation (made and kept first if missing), "
                    "a short replay video, the ONNX policy and a model card (README.md).")
    bundle.add_argument("checkpoint", metavar="CHECKPOINT", help="a .pt file, a run folder, or a run name")
    bundle.add_argument("--out", required=True, metavar="FILE", help="the .zip file to write")
    bundle.add_argument("--episodes", type=int, default=100,
                        help="evaluation episodes, env seeds 1000000..+N-1 (default 100: the standard evaluation)")
    bundle.add_argument("--video-seeds", default="0", help="comma-separated env seeds of the replay (default 0)")
    bundle.add_argument("--video-max-steps", type=int, default=None, help="cut each replayed episode at N steps")
    bundle.add_argument("--no-progress", action="store_true", help="no progress bar")


def cmd_export(args: argparse.Namespace, checkpoint: Path) -> int:
    import torch


    torch.set_num_threads(1)
    info = export_onnx(checkpoint, Path(args.out).expanduser(), include_value=not args.no_value,
                       opset=DEFAULT_OPSET if args.opset is None else args.opset)
    print(info.summary())
    print(Path(info.path).resolve())
    return 0


def cmd_bundle(args: argparse.Namespace, checkpoint: Path) -> int:
    import torch


    torch.set_num_threads(1)
    try:
        seeds = [int(s) for s in str(args.video_seeds).split(",") if s.strip()]
    except ValueError:
        raise ValueError(f"--video-seeds={args.video_seeds!r} is not allowed: comma-separated integers, e.g. 0,1"
                         ) from None
    bar = None
    if not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=100, unit="%", file=sys.stderr, mininterval=0.5, desc="bundle", bar_format="{l_bar}{bar}")
    store = RunStore(lab_home())
    try:
        out = make_bundle(store, checkpoint, Path(args.out).expanduser(), episodes_for_eval=args.episodes,
                          video_seeds=seeds, video_max_steps=args.video_max_steps, source="cli",
                          progress=(lambda fraction, message: bar.update(round(100 * fraction) - bar.n))
                          if bar else None)
    finally:
        if bar is not None:
            bar.close()
        store.close()
    print(Path(out).resolve())
    return 0
