"""TensorBoard event files of real runs, read back and checked against the store.

Runs train for real (tiny Pendulum configs): through the CLI in a subprocess, through ``execute_run`` in this
process (an interrupted run resumed from an older checkpoint), and on a local Ray instance (the manager-side
bridge writes the files). The event files are read back the way TensorBoard reads them: with tensorboard's own
``EventAccumulator`` when the tensorboard package is installed (it is not a dependency), and always with a
small reader of tensorboardX's protobufs that applies the same rules (files in name order, CRCs checked, a
``SessionLog.START`` drops the points at or after its step, a tag's first summary metadata wins); when both are
there they must agree.
"""

from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from tensorboardX.proto.event_pb2 import Event, SessionLog
from tensorboardX.proto.plugin_hparams_pb2 import HParamsPluginData
from tensorboardX.record_writer import masked_crc32c

from ppo_core.common.records import DIAGNOSTIC_NAMES, BaseSink, UpdateRecord
from ppo_core.config.ppo_config import PPOConfig
from ppo_core.runs.worker import execute_run
from ppo_core.sharing.tensorboard_sink import TB_DIR, UPDATE_FIELDS
from ppo_core.store.checkpoint import load_checkpoint
from ppo_core.store.database import METRIC_FIELDS
from ppo_core.store.history import list_history
from ppo_core.store.run_store import RunStore
from tests.waiting import HANG_GUARD_S

pytestmark = pytest.mark.slow  # CLI runs write event files

REPO = Path(__file__).resolve().parents[1]
TINY = {"env_id": "Pendulum-v1", "num_envs": 2, "num_steps": 64, "num_minibatches": 2, "update_epochs": 2,
        "hidden_size": 16}
STEPS_PER_UPDATE = 128


# ---------------------------------------------------------------------------------------------- reading
@dataclass
class Board:
    """What TensorBoard would show for one run folder."""

    scalars: dict[str, list[tuple[int, float]]]
    hparams_content: dict[str, bytes]  # hparams plugin tag -> content of its first summary metadata
    files: list[Path] = field(default_factory=list)

    def hparams(self) -> dict[str, Any]:
        start = HParamsPluginData.FromString(self.hparams_content["_hparams_/session_start_info"])
        values = start.session_start_info.hparams
        return {name: getattr(value, value.WhichOneof("kind")) for name, value in values.items()}

    def end_status(self) -> int | None:
        content = self.hparams_content.get("_hparams_/session_end_info")
        return None if content is None else HParamsPluginData.FromString(content).session_end_info.status


def records(path: Path) -> Iterator[bytes]:
    """The payloads of a TFRecord file, both CRCs checked."""
    data, pos = path.read_bytes(), 0
    while pos < len(data):
        header = data[pos:pos + 8]
        (length,) = struct.unpack("<Q", header)
        assert struct.unpack("<I", data[pos + 8:pos + 12])[0] == masked_crc32c(header), f"{path}: bad length CRC"
        payload = data[pos + 12:pos + 12 + length]
        assert struct.unpack("<I", data[pos + 12 + length:pos + 16 + length])[0] == masked_crc32c(payload)
        yield payload
        pos += 16 + length


def event_files(tb_dir: Path) -> list[Path]:
    return sorted((p for p in tb_dir.iterdir() if "tfevents" in p.name), key=lambda p: p.name)


def raw_scalars(path: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar point of one file as written (no purging)."""
    out: dict[str, list[tuple[int, float]]] = {}
    for payload in records(path):
        event = Event.FromString(payload)
        for value in event.summary.value:
            if value.WhichOneof("value") == "simple_value":
                out.setdefault(value.tag, []).append((event.step, value.simple_value))
    return out


def read_with_protobufs(tb_dir: Path) -> Board:
    scalars: dict[str, list[tuple[int, float]]] = {}
    content: dict[str, bytes] = {}
    files = event_files(tb_dir)
    for path in files:
        for payload in records(path):
            event = Event.FromString(payload)
            if event.HasField("session_log") and event.session_log.status == SessionLog.START:
                scalars = {tag: [p for p in points if p[0] < event.step] for tag, points in scalars.items()}
            for value in event.summary.value:
                if value.metadata.plugin_data.plugin_name == "hparams" and value.tag not in content:
                    content[value.tag] = value.metadata.plugin_data.content
                if value.WhichOneof("value") == "simple_value":
                    scalars.setdefault(value.tag, []).append((event.step, value.simple_value))
    return Board({tag: points for tag, points in scalars.items() if points}, content, files)


def read_with_tensorboard(tb_dir: Path) -> Board | None:
    try:
        from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    except ImportError:
        return None
    accumulator = EventAccumulator(str(tb_dir), size_guidance={"scalars": 0, "tensors": 0})
    accumulator.Reload()
    scalars = {tag: [(e.step, e.value) for e in accumulator.Scalars(tag)] for tag in accumulator.Tags()["scalars"]}
    return Board({t: p for t, p in scalars.items() if p}, dict(accumulator.PluginTagToContent("hparams")))


def read_board(run_folder: Path) -> Board:
    board = read_with_protobufs(run_folder / TB_DIR)
    official = read_with_tensorboard(run_folder / TB_DIR)
    if official is not None:
        assert official.scalars == board.scalars
        assert official.hparams_content == board.hparams_content
    return board


# ---------------------------------------------------------------------------------------------- checks
def f32(value: float) -> float:
    """What a TensorBoard scalar (a float32) holds for ``value``."""
    return float(np.float32(value))


def expected_hparams(config: dict[str, Any]) -> dict[str, Any]:
    """The config as the board's hparams: numbers as floats, a mapping (env_kwargs) as its sorted JSON text."""
    return {k: (v if isinstance(v, bool | str) else json.dumps(v, sort_keys=True) if isinstance(v, dict)
                else float(v)) for k, v in config.items() if v is not None}


def expected_episode_steps(global_steps: list[int]) -> list[int]:
    """The m episodes that ended at step G (one vector step) are drawn at G-m+1, ..., G: one point each."""
    out = []
    for i, step in enumerate(global_steps):
        m, j = global_steps.count(step), global_steps[:i].count(step)
        out.append(step - m + 1 + j)
    return out


def assert_board_matches_store(store: RunStore, run_id: int, board: Board) -> None:
    """Every update's scalars at its step = the store's metrics row; episodes, evaluations, hparams likewise."""
    rows = store.metrics(run_id)
    assert rows, "the run has no metrics"
    columns = {f"train/{name}": name for name in UPDATE_FIELDS}
    columns.update({"rollout/mean_return_100": "mean_return_100", "time/sps": "sps"})
    for tag, column in columns.items():
        expected = [(r["global_step"], f32(r[column])) for r in rows if r[column] is not None]
        assert board.scalars.get(tag, []) == expected, tag
    for name in {k for r in rows for k in r["extra"]}:
        expected = [(r["global_step"], f32(r["extra"][name])) for r in rows if name in r["extra"]]
        assert board.scalars[f"time/{name}"] == expected, name
    episodes = store.episodes(run_id)
    assert episodes
    steps = expected_episode_steps([e["global_step"] for e in episodes])
    assert len(set(steps)) == len(episodes)  # one step each: TensorBoard's loader keeps one point per step
    pairs = list(zip(steps, episodes, strict=True))
    assert board.scalars["rollout/episode_return"] == [(s, f32(e["ret"])) for s, e in pairs]
    assert board.scalars["rollout/episode_length"] == [(s, float(e["length"])) for s, e in pairs]
    evaluations = store.evaluations(run_id, source="training")
    assert board.scalars.get("eval/mean", []) == [(e["global_step"], f32(e["mean"])) for e in evaluations]
    assert board.scalars.get("eval/std", []) == [(e["global_step"], f32(e["std"])) for e in evaluations]
    assert board.hparams() == expected_hparams(store.get_run(run_id)["config"])


# ---------------------------------------------------------------------------------------------- local runs
def test_the_one_list_of_diagnostics_is_what_the_store_keeps_tensorboard_writes_and_the_charts_title() -> None:
    from dashboard.charts import DIAGNOSTIC_TITLES

    assert set(DIAGNOSTIC_NAMES) <= set(METRIC_FIELDS)  # UpdateRecord fields, each a metrics column
    assert set(UPDATE_FIELDS) == set(DIAGNOSTIC_NAMES) - {"sps"} | {"epochs_done"}  # sps is time/sps
    assert list(DIAGNOSTIC_TITLES) == list(DIAGNOSTIC_NAMES) and DIAGNOSTIC_TITLES["approx_kl"] == "approx KL"


def test_a_cli_run_writes_event_files_that_match_the_store(tmp_path: Path) -> None:
    home = tmp_path / "lab"
    env = {**os.environ, "PPO_LAB_HOME": str(home), "SDL_VIDEODRIVER": "dummy",
           "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    flags = [f"--{k.replace('_', '-')}={v}" for k, v in TINY.items()]
    proc = subprocess.run([sys.executable, "-m", "ppo_core", "train", *flags, "--total-timesteps", "1024",
                           "--eval-every", "512", "--eval-episodes", "2", "--learning-rate", "1e-3",
                           "--name", "tb-cli", "--no-progress"], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=HANG_GUARD_S)
    assert proc.returncode == 0, proc.stderr
    store = RunStore(home)
    run = store.find_run("tb-cli")
    assert run is not None and run["status"] == "completed"
    board = read_board(home / "tb-cli")
    assert len(board.files) == 1
    assert [s for s, _ in board.scalars["train/policy_loss"]] == [STEPS_PER_UPDATE * u for u in range(1, 9)]
    assert [s for s, _ in board.scalars["eval/mean"]] == [512, 1024]  # evaluations present
    assert_board_matches_store(store, run["id"], board)
    assert board.hparams()["learning_rate"] == 1e-3 and board.hparams()["env_id"] == "Pendulum-v1"
    assert board.end_status() == 1  # STATUS_SUCCESS: completed
    best = store.get_run(run["id"])["best_mean_return"]
    assert board.scalars["final/best_mean_return"] == [(1024, f32(best))]


class InterruptAfter(BaseSink):
    """Ctrl-C (as the second one, which aborts without a checkpoint) right after update ``n`` was reported."""

    def __init__(self, n: int) -> None:
        self.n = n

    def on_update(self, record: UpdateRecord) -> None:
        if record.update == self.n:
            raise KeyboardInterrupt


def test_a_resume_from_an_older_checkpoint_continues_the_curves_without_duplicated_steps(tmp_path: Path) -> None:
    """Updates 1-6 are written, latest.pt is from update 4; the resume rewrites 5-8. TensorBoard must show
    each step once, with the resumed session's values, as the store does."""
    home = tmp_path / "lab"
    store = RunStore(home)
    config = PPOConfig(**TINY, total_timesteps=1024, checkpoint_every=4)
    run_id = store.create_run(config, "tb-resume")
    with pytest.raises(KeyboardInterrupt):
        execute_run(home, run_id, extra_sinks=[InterruptAfter(6)])
    assert store.get_run(run_id)["status"] == "interrupted"
    folder = home / "tb-resume"
    [first] = event_files(folder / TB_DIR)
    written = [s for s, _ in raw_scalars(first)["train/policy_loss"]]
    assert written == [STEPS_PER_UPDATE * u for u in range(1, 7)]  # kept although training raised
    latest = folder / "latest.pt"
    assert load_checkpoint(latest)["global_step"] == 512

    store.set_status(run_id, "queued", "resume", resume_from=str(latest), stop_requested=0)
    result = execute_run(home, run_id)
    assert result.status == "completed" and result.global_step == 1024
    board = read_board(folder)
    assert len(board.files) == 2 and board.files[0] == first
    steps = [s for s, _ in board.scalars["train/policy_loss"]]
    assert steps == [STEPS_PER_UPDATE * u for u in range(1, 9)]  # 640 and 768 once each, not twice
    assert_board_matches_store(store, run_id, board)
    resumed = raw_scalars(board.files[1])["train/policy_loss"]
    assert resumed[0][0] == 640 and dict(board.scalars["train/policy_loss"])[640] == resumed[0][1]


def test_tensorboard_off_writes_no_tb_folder(tmp_path: Path) -> None:
    home = tmp_path / "lab"
    store = RunStore(home)
    run_id = store.create_run(PPOConfig(**TINY, total_timesteps=256, tensorboard=False), "tb-off")
    assert execute_run(home, run_id).status == "completed"
    folder = home / "tb-off"
    assert (folder / "final.pt").is_file() and store.metrics(run_id)
    assert not (folder / TB_DIR).exists()


# ---------------------------------------------------------------------------------------------- Ray
@pytest.fixture(scope="module")
def local_ray() -> Iterator[Any]:
    """A fresh local Ray instance on this machine (as tests/test_ray_executor.py starts it, from a thread that
    ends at once), or a skip when Ray is not installed."""
    ray = pytest.importorskip("ray", reason="Ray is not installed (pip install -r requirements-ray.txt)")
    from ppo_core.runs.ray_cluster import default_runtime_env, ensure_ray

    temp_dir = tempfile.mkdtemp(prefix="ray-", dir="/tmp")  # Ray's socket paths must stay short
    starter = threading.Thread(target=ensure_ray, args=("local", default_runtime_env(None)),
                               kwargs={"num_cpus": 1, "include_dashboard": False, "_temp_dir": temp_dir})
    starter.start()
    starter.join()
    assert ray.is_initialized()
    yield ray
    ray.shutdown()
    shutil.rmtree(temp_dir, ignore_errors=True)


@pytest.mark.slow
def test_a_ray_run_writes_event_files_and_history_into_the_lab_home(local_ray: Any, tmp_path: Path) -> None:
    from ppo_core.runs.manager import RunManager
    from ppo_core.runs.ray_executor import RayExecutor

    home = tmp_path / "lab"
    manager = RunManager(home, max_concurrent=1, executor=RayExecutor())
    try:
        config = PPOConfig(**TINY, total_timesteps=1024, eval_every=512, eval_episodes=2,
                           checkpoint_history_every=STEPS_PER_UPDATE, checkpoint_history_max=3)
        [run_id] = manager.launch(config, name="tb-ray")
        done = manager.wait(run_id, timeout=HANG_GUARD_S)
        assert done["status"] == "completed", done["message"]
        assert done["executor"] == "ray" and done["pid"] != os.getpid()
        folder = home / "tb-ray"
        board = read_board(folder)  # written by the bridge, in the lab home's run folder
        assert_board_matches_store(manager.store, run_id, board)
        assert board.end_status() == 1
        # Eight history files were written in the actor's private folder; the lab home keeps three of them,
        # thinned as a local run's are: the first and the newest always stay.
        kept = list_history(folder)
        assert len(kept) == 3
        assert kept[0].global_step == STEPS_PER_UPDATE and kept[-1].global_step == 1024
        for entry in kept:
            assert load_checkpoint(entry.path)["global_step"] == entry.global_step
        assert not [p for p in (folder / "history").iterdir() if not p.name.startswith("step_")]  # no temp files
    finally:
        manager.shutdown(timeout=20)
