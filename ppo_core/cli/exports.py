"""``python -m ppo_core export|bundle``: a trained policy out of the lab, as ONNX or as an agent bundle.

Kept beside :mod:`ppo_core.cli.main` (which routes to it) so the training CLI stays about training. Both take a
checkpoint the way ``eval`` does (a .pt file, a run folder or a run name under the lab home) and print the
written file's absolute path as their last stdout line.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from tqdm import tqdm

from ppo_core.common.paths import lab_home
from ppo_core.sharing.bundle_writer import make_bundle
from ppo_core.sharing.onnx_export import DEFAULT_OPSET, export_onnx
from ppo_core.store.run_store import RunStore


def cmd_export(args: argparse.Namespace, checkpoint: Path) -> int:


    torch.set_num_threads(1)
    info = export_onnx(checkpoint, Path(args.out).expanduser(), include_value=not args.no_value,
                       opset=DEFAULT_OPSET if args.opset is None else args.opset)
    print(info.summary())
    print(Path(info.path).resolve())
    return 0


def cmd_bundle(args: argparse.Namespace, checkpoint: Path) -> int:


    torch.set_num_threads(1)
    try:
        seeds = [int(s) for s in str(args.video_seeds).split(",") if s.strip()]
    except ValueError:
        raise ValueError(f"--video-seeds={args.video_seeds!r} is not allowed: comma-separated integers, e.g. 0,1"
                         ) from None
    bar = None
    if not args.no_progress:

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
