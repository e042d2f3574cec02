"""Agent bundles for real: a tiny real training run, a real 100-seed evaluation kept in a real store, a real
MP4 and ONNX file; read back on a second lab home through the dashboard's upload path. Hostile zips are built
byte by byte and must be refused with one sentence, leaving nothing behind anywhere.
"""

from __future__ import annotations

import io
import json
import os
import warnings
import zipfile
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import onnxruntime as ort
import pytest
import torch
import yaml

from dashboard.uploads import UploadError, list_uploads, save_upload, uploads_dir
from ppo_core.config.ppo_config import PPOConfig
from ppo_core.config.presets import get_preset
from ppo_core.sharing.bundle import (
    CHECKPOINT,
    CONFIG,
    EVALUATION,
    ONNX,
    README,
    VIDEO,
    BundleError,
    read_bundle,
)
from ppo_core.sharing.bundle_writer import make_bundle
from ppo_core.sharing.kept_evaluations import kept_evaluation
from ppo_core.sharing.model_card import closest_preset
from ppo_core.sharing.policy import load_policy
from ppo_core.sharing.replay import play_episodes
from ppo_core.sharing.results import STANDARD_SEED
from ppo_core.store.checkpoint import DIGEST_KEY, CheckpointError, content_sha256, load_checkpoint
from ppo_core.store.run_store import RunStore
from ppo_core.training.trainer import train

MEMBERS = {CHECKPOINT, CONFIG, EVALUATION, VIDEO, ONNX, README}
MB = 1024 * 1024
#: "Billion laughs": a few hundred bytes whose aliases expand to 10**9 strings when loaded.
YAML_BOMB = ("a: &a [lol, lol, lol, lol, lol, lol, lol, lol, lol, lol]\n" + "".join(
    f"{chr(98 + i)}: &{chr(98 + i)} [{', '.join(['*' + chr(97 + i)] * 10)}]\n" for i in range(8))).encode()


@pytest.fixture(scope="module")
def made(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A bundle of a tiny real `fast` run, made on lab home A (its evaluation kept there first)."""
    torch.set_num_threads(1)
    home = tmp_path_factory.mktemp("home_a")
    store = RunStore(home)
    cfg = get_preset("fast").replace(total_timesteps=4096, seed=5)
    result = train(cfg, home / "tiny")
    checkpoint = result.final_checkpoint
    assert kept_evaluation(store, checkpoint) is None
    out = make_bundle(store, checkpoint, home / "out" / "agent.zip")
    return {"home": home, "store": store, "checkpoint": checkpoint, "bundle": out, "data": out.read_bytes()}


def tree(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


# ------------------------------------------------------------------------------------------------ making
@pytest.mark.slow
def test_bundle_holds_exactly_the_documented_members(made) -> None:
    with zipfile.ZipFile(made["bundle"]) as archive:
        names = archive.namelist()
        assert set(names) == MEMBERS and len(names) == len(MEMBERS)
        assert archive.read(CHECKPOINT) == made["checkpoint"].read_bytes()
        config = yaml.safe_load(archive.read(CONFIG))
        card = archive.read(README).decode()
        evaluation = json.loads(archive.read(EVALUATION))
    assert config == PPOConfig.from_dict(load_checkpoint(made["checkpoint"])["config"]).to_dict()
    assert config["env_id"] == "LunarLanderContinuous-v3" and config["seed"] == 5
    kept = kept_evaluation(made["store"], made["checkpoint"])  # make_bundle evaluated and kept it
    assert kept is not None
    assert evaluation["returns"] == kept["returns"] and evaluation["lengths"] == kept["lengths"]
    assert evaluation["seeds"] == list(range(STANDARD_SEED, STANDARD_SEED + 100))  # the standard evaluation
    assert evaluation["deterministic"] is True
    assert evaluation["mean"] == pytest.approx(np.mean(kept["returns"]))
    assert evaluation["std"] == pytest.approx(np.std(kept["returns"]))
    assert evaluation["code_version"] and evaluation["created_utc"]
    # the model card: env, preset and what differs, steps/time, score, library, both ways to load it
    assert "`LunarLanderContinuous-v3`" in card and "`fast`" in card
    assert "`total_timesteps=4096` (preset: `1000000`)" in card and "`seed=5`" in card
    assert "4,096 env steps" in card and "of training" in card
    assert f"{kept['mean']:.2f} ± {kept['std']:.2f} mean return over 100 fixed env seeds (1000000-1000099" in card
    # the same sentence as every page: not solved (a barely trained lander), on the standard evaluation
    assert f"| Result | not solved at step {kept['global_step']:,}: mean {kept['mean']:.1f} on the standard " \
           "evaluation" in card
    assert "ppo_core 0.1.0" in card and 'load_policy("checkpoint.pt")' in card
    assert "ort.InferenceSession(\"policy.onnx\"" in card


def test_closest_preset_names_the_fields_that_differ() -> None:
    cfg = get_preset("fast").replace(learning_rate=1e-3, seed=7).to_dict()
    name, diffs = closest_preset(cfg)
    assert name == "fast" and diffs == {"learning_rate": (3e-4, 1e-3), "seed": (0, 7)}
    name, diffs = closest_preset(get_preset("cartpole").to_dict())
    assert name == "cartpole" and diffs == {}


@pytest.mark.slow
def test_a_second_bundle_reuses_the_kept_evaluation(made, tmp_path: Path) -> None:
    before = len(made["store"].evaluations())
    make_bundle(made["store"], made["checkpoint"], tmp_path / "again.zip", video_seeds=(1,), video_max_steps=20)
    assert len(made["store"].evaluations()) == before


def test_make_bundle_errors_are_one_sentence(made, tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(BundleError, match="cannot write the bundle") as caught:
        make_bundle(made["store"], made["checkpoint"], blocker / "agent.zip")
    assert str(blocker / "agent.zip") in str(caught.value)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="bad.pt is truncated or corrupt"):
        make_bundle(made["store"], bad, tmp_path / "agent.zip")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.pt", "file"]


# ------------------------------------------------------------------------------------------------ round trip
def test_round_trip_through_an_upload_on_another_lab_home(made, tmp_path: Path) -> None:
    home_b = tmp_path / "home_b"
    store_b = RunStore(home_b)
    kept = save_upload(home_b, "agent.zip", made["data"], store=store_b)
    assert kept.name == "agent.pt" and kept.env_id == "LunarLanderContinuous-v3"
    assert [u.name for u in list_uploads(home_b)] == ["agent.pt"]
    assert tree(uploads_dir(home_b)) == {"agent.pt"}  # the staging folder, video and ONNX file are gone
    # load_policy works and is the same policy
    original, copy = load_policy(made["checkpoint"]), load_policy(kept.path)
    obs = np.random.default_rng(0).normal(size=(64, 8)).astype(np.float32)
    np.testing.assert_array_equal(original(obs), copy(obs))
    # its evaluation is kept on home B (matched by content), equal to the original's: Replay shows the score
    score_a = kept_evaluation(made["store"], made["checkpoint"])
    score_b = kept_evaluation(store_b, kept.path)
    assert score_b is not None and score_b["checkpoint_kind"] == "uploaded"
    for key in ("returns", "lengths", "mean", "std", "seed", "episodes", "deterministic", "env_id", "global_step",
                "code_version", "checkpoint_sha256"):
        assert score_b[key] == score_a[key], key
    # uploading the same bundle again keeps a numbered copy but no duplicate evaluation
    again = save_upload(home_b, "agent.zip", made["data"], store=store_b)
    assert again.name == "agent-2.pt" and len(store_b.evaluations()) == 1


def test_read_bundle_unpacks_checked_members_and_they_work(made, tmp_path: Path) -> None:
    dest = tmp_path / "unpacked"
    info = read_bundle(made["bundle"], dest)
    assert tree(dest) == MEMBERS and info.folder == dest
    assert info.checkpoint == dest / CHECKPOINT and info.env_id == "LunarLanderContinuous-v3"
    policy = load_policy(info.checkpoint)
    assert info.global_step == policy.global_step == 4096
    # the MP4 decodes: one episode on seed 0, frame for frame
    frames = list(iio.imiter(info.video, plugin="FFMPEG", extension=".mp4"))
    (trace,) = play_episodes(policy, [0], render=False)
    assert len(frames) == trace.length and frames[0].shape == (400, 600, 3)
    # the ONNX file runs and acts like the checkpoint
    sess = ort.InferenceSession(str(info.onnx), providers=["CPUExecutionProvider"])
    obs = np.random.default_rng(1).normal(size=(32, 8)).astype(np.float32)
    action, value = sess.run(None, {"obs": obs})
    assert np.abs(action - policy(obs)).max() <= 1e-5
    assert info.evaluation["mean"] == kept_evaluation(made["store"], made["checkpoint"])["mean"]
    assert info.config["env_id"] == "LunarLanderContinuous-v3"


# ------------------------------------------------------------------------------------------------ hostile zips
def zip_of(members: list[tuple[str, bytes]]) -> bytes:
    buffer = io.BytesIO()
    with warnings.catch_warnings(), zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
        warnings.simplefilter("ignore", UserWarning)  # "Duplicate name": one case writes a member twice on purpose
        for name, data in members:
            archive.writestr(zipfile.ZipInfo(name), data, compress_type=zipfile.ZIP_DEFLATED)
    return buffer.getvalue()


def good_members(made) -> list[tuple[str, bytes]]:
    with zipfile.ZipFile(made["bundle"]) as archive:
        return [(name, archive.read(name)) for name in archive.namelist()]


class RunsCode:
    """Pickles to a call of os.system: unpickling it unsafely would create the marker file."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker / 'pwned.txt'}",))


def lying_sizes(data: bytes, name: str, declared: int) -> bytes:
    """The zip with ``name``'s uncompressed size rewritten to ``declared`` in its local and central headers."""
    raw = bytearray(data)
    encoded = name.encode()
    for signature, size_at in ((b"PK\x03\x04", 22), (b"PK\x01\x02", 24)):
        start = 0
        while (at := raw.find(signature, start)) >= 0:
            name_at = at + (30 if signature == b"PK\x03\x04" else 46)
            if raw[name_at:name_at + len(encoded)] == encoded:
                raw[at + size_at:at + size_at + 4] = declared.to_bytes(4, "little")
            start = at + 4
    return bytes(raw)


def hostile_cases(made, marker_folder: Path) -> dict[str, tuple[bytes, str]]:
    """label -> (zip bytes, what the refusal must say)."""
    good = good_members(made)
    ckpt = dict(good)[CHECKPOINT]
    marker = marker_folder
    evil_payload = io.BytesIO()
    torch.save({"format": "ppo-lab-checkpoint", "evil": RunsCode(marker)}, evil_payload)
    other = load_checkpoint(made["checkpoint"]) | {"global_step": 12}
    other_bytes = io.BytesIO()  # a sound checkpoint of its own (its content digest recomputed), not the evaluated one
    torch.save(other | {DIGEST_KEY: content_sha256(other)}, other_bytes)
    zeros = bytes(65 * MB)
    return {
        "path traversal": (zip_of([(CHECKPOINT, ckpt), ("../evil", b"x")]), "with a path ('../evil')"),
        "folder member": (zip_of([(CHECKPOINT, ckpt), ("sub/README.md", b"x")]), "with a path ('sub/README.md')"),
        "unexpected member": (zip_of([(CHECKPOINT, ckpt), ("evil.sh", b"rm -rf /")]), "unexpected member 'evil.sh'"),
        "hidden member": (zip_of([(CHECKPOINT, ckpt), (".bashrc", b"x")]), "with a path ('.bashrc')"),
        "duplicate member": (zip_of([(CHECKPOINT, ckpt), (CHECKPOINT, ckpt)]), "holds 'checkpoint.pt' twice"),
        "no checkpoint": (zip_of([(README, b"hi")]), "has no checkpoint.pt"),
        "not a zip": (b"PK but not really a zip file" * 10, "not a readable zip archive"),
        "oversized member": (zip_of([(CHECKPOINT, ckpt), (VIDEO, zeros)]),
                             "'replay.mp4' in the bundle unpacks to 65.0 MB; at most 64 MB is allowed"),
        "header lies about the size": (lying_sizes(zip_of([(CHECKPOINT, ckpt), (VIDEO, zeros[:20 * MB])]), VIDEO,
                                                   4096), "'replay.mp4' in the bundle is damaged"),
        "malicious pickle": (zip_of([(CHECKPOINT, evil_payload.getvalue())]),
                             "checkpoint.pt in the bundle is refused: the file is not a PPO Lab checkpoint: it "
                             "contains code (posix.system), which is never run"),
        "yaml alias bomb": (zip_of([(CHECKPOINT, ckpt), (CONFIG, YAML_BOMB)]), "config.yaml in the bundle uses YAML "
                                                                              "aliases"),
        "onnx that is not a policy": (zip_of([(CHECKPOINT, ckpt), (ONNX, b"\xff\xfe not protobuf")]),
                                      "policy.onnx in the bundle is not"),
        "video that is not an mp4": (zip_of([(CHECKPOINT, ckpt), (VIDEO, b"#!/bin/sh\necho hi\n")]),
                                     "replay.mp4 in the bundle is not an MP4 video"),
        "forged evaluation": (zip_of([(CHECKPOINT, other_bytes.getvalue()), (EVALUATION, dict(good)[EVALUATION])]),
                              "is of another checkpoint"),
    }


@pytest.mark.slow
def test_hostile_bundles_are_refused_with_one_sentence_and_nothing_is_written(made, tmp_path: Path) -> None:
    marker_folder = tmp_path / "marker"
    marker_folder.mkdir()
    for label, (data, message) in hostile_cases(made, marker_folder).items():
        root = tmp_path / label.replace(" ", "_")
        dest = root / "dest"
        (root / "neighbour").mkdir(parents=True)
        with pytest.raises(BundleError) as caught:
            read_bundle(data, dest)
        text = str(caught.value)
        assert message in text, (label, text)
        assert "\n" not in text and "Traceback" not in text, label
        assert tree(root) <= {"dest", "neighbour"}, (label, tree(root))  # nothing outside, nothing left inside
    assert not (marker_folder / "pwned.txt").exists()  # the pickled os.system never ran


@pytest.mark.slow
def test_the_sum_of_members_within_their_own_limits_is_still_capped(made, tmp_path: Path) -> None:
    zeros = memoryview(bytes(63 * MB))
    data = zip_of([(CHECKPOINT, zeros[:49 * MB]), (ONNX, zeros[:49 * MB]), (VIDEO, zeros)])
    with pytest.raises(BundleError, match=r"^the bundle unpacks to 161\.0 MB; at most 128 MB is allowed$"):
        read_bundle(data, tmp_path / "dest")
    assert tree(tmp_path) == set()  # refused from the zip's directory alone: not even dest was made


def test_an_upload_of_a_hostile_bundle_is_refused_and_keeps_nothing(made, tmp_path: Path) -> None:
    home = tmp_path / "home"
    store = RunStore(home)
    data, message = hostile_cases(made, tmp_path / "marker")["path traversal"]
    with pytest.raises(UploadError, match=r"'agent\.zip' is refused: .*with a path \('\.\./evil'\)"):
        save_upload(home, "agent.zip", data, store=store)
    assert tree(uploads_dir(home)) == set() and store.evaluations() == []
    assert not (home.parent / "evil").exists() and not (tmp_path / "evil").exists()
    # a torch checkpoint renamed .zip is a zip too, but not a bundle: refused, saying what to do
    with pytest.raises(UploadError, match="is a torch checkpoint file, not an agent bundle: upload it under a .pt"):
        save_upload(home, "renamed.zip", made["checkpoint"].read_bytes(), store=store)
    assert os.listdir(uploads_dir(home)) == []
