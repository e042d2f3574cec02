"""The real ``python -m ppo_core`` in subprocesses, with PPO_LAB_HOME pointing at a temporary folder.

One tiny real training run on Pendulum-v1 (a few thousand steps) is shared by the tests that need a
checkpoint; bad input is checked for exit code, a single stderr line naming the field, and no traceback.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ppo_core.store.run_store import RunStore

pytestmark = pytest.mark.slow  # every test runs the CLI in its own Python process

REPO = Path(__file__).resolve().parents[1]
TINY_STEPS = 2048
RUN_NAME = "cli-tiny"

# Layered on top of the pendulum preset by the tiny run: small and quick, but a real PPO run.
TINY_YAML = """\
num_envs: 2
num_steps: 128
num_minibatches: 4
update_epochs: 2
hidden_size: 16
total_timesteps: 4096
checkpoint_every: 2
"""


def run_cli(home: Path, *args: str, timeout: float = 240) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PPO_LAB_HOME": str(home), "SDL_VIDEODRIVER": "dummy",
           "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.run([sys.executable, "-m", "ppo_core", *args], cwd=home, env=env, capture_output=True,
                          text=True, timeout=timeout)


def last_line(text: str) -> str:
    lines = [line for line in text.splitlines() if line.strip()]
    assert lines, "no output"
    return lines[-1]


@pytest.fixture(scope="module")
def home(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("lab_home")


@pytest.fixture(scope="module")
def tiny_run(home: Path) -> subprocess.CompletedProcess[str]:
    """``train --preset pendulum --config tiny.yaml --total-timesteps 2048 --set seed=3``: every layer."""
    config = home / "tiny.yaml"
    config.write_text(TINY_YAML)
    proc = run_cli(home, "train", "--preset", "pendulum", "--config", str(config),
                   "--total-timesteps", str(TINY_STEPS), "--set", "seed=3", "--name", RUN_NAME)
    assert proc.returncode == 0, proc.stderr
    return proc


# ---------------------------------------------------------------------------------------------- train
def test_train_prints_an_existing_final_checkpoint_as_its_last_line(home: Path, tiny_run) -> None:
    from ppo_core.sharing.policy import load_policy

    path = Path(last_line(tiny_run.stdout))
    assert path.is_absolute() and path.is_file()
    assert path == (home / RUN_NAME / "final.pt").resolve()
    policy = load_policy(path)
    assert policy.env_id == "Pendulum-v1"
    assert policy.global_step >= TINY_STEPS
    assert "Traceback" not in tiny_run.stderr


def test_train_shows_a_progress_bar_with_steps_sps_and_mean_return(tiny_run) -> None:
    bar = tiny_run.stderr
    assert re.search(r"\d+(\.\d+)?k?/\d+(\.\d+)?k? \[", bar), bar  # tqdm's "steps/total ["
    assert "sps=" in bar and "mean_return_100=" in bar


def test_train_layers_preset_then_config_file_then_flags_then_set(home: Path, tiny_run) -> None:
    from ppo_core.config.presets import get_preset

    store = RunStore(home)
    config = store.get_run(store.find_run(RUN_NAME)["id"])["config"]
    pendulum = get_preset("pendulum")
    assert config["env_id"] == "Pendulum-v1" and config["gamma"] == pendulum.gamma  # from the preset
    assert (config["num_envs"], config["num_steps"], config["hidden_size"]) == (2, 128, 16)  # from the file
    assert config["total_timesteps"] == TINY_STEPS  # the flag beats the file's 4096
    assert config["seed"] == 3  # --set


def test_train_records_the_run_in_the_store_as_a_cli_run(home: Path, tiny_run) -> None:
    store = RunStore(home)
    run = store.find_run(RUN_NAME)
    assert run is not None
    assert run["source"] == "cli"
    assert run["status"] == "completed"
    assert run["global_step"] == TINY_STEPS
    assert run["name"] in [r["name"] for r in store.list_runs()]
    episodes = store.episodes(run["id"])
    assert len(episodes) == TINY_STEPS // 200  # Pendulum episodes are cut at 200 steps
    assert len(store.metrics(run["id"])) == TINY_STEPS // (2 * 128)
    kinds = {c["kind"] for c in store.checkpoints(run["id"])}
    assert {"final", "latest"} <= kinds


def test_list_shows_the_run(home: Path, tiny_run) -> None:
    proc = run_cli(home, "list")
    assert proc.returncode == 0, proc.stderr
    line = next(line for line in proc.stdout.splitlines() if RUN_NAME in line)
    assert "completed" in line and "Pendulum-v1" in line and "(cli)" in line


def test_old_env_alias_prints_what_it_maps_to_and_trains_the_new_env(home: Path) -> None:
    proc = run_cli(home, "train", "--env", "LunarLanderContinuous-v2", "--total-timesteps", "32", "--num-envs", "1",
                   "--num-steps", "32", "--num-minibatches", "1", "--update-epochs", "1", "--hidden-size", "8",
                   "--name", "alias-run", "--no-progress")
    assert proc.returncode == 0, proc.stderr
    assert "LunarLanderContinuous-v2" in proc.stderr and "LunarLanderContinuous-v3" in proc.stderr
    run = RunStore(home).find_run("alias-run")
    assert run["env_id"] == "LunarLanderContinuous-v3"
    assert Path(last_line(proc.stdout)).is_file()


def test_ctrl_c_stops_cleanly_saving_and_printing_a_checkpoint(home: Path) -> None:
    from ppo_core.sharing.policy import load_policy

    env = {**os.environ, "PPO_LAB_HOME": str(home), "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "ppo_core", "train", "--env", "Pendulum-v1", "--total-timesteps", "10000000",
         "--num-envs", "1", "--num-steps", "64", "--num-minibatches", "1", "--update-epochs", "1",
         "--hidden-size", "8", "--name", "interrupted-run", "--no-progress"],
        cwd=home, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        store = RunStore(home)
        deadline = time.monotonic() + 120  # generous: only guards against a hang, never judges speed
        while time.monotonic() < deadline and proc.poll() is None:
            run = store.find_run("interrupted-run")
            if run is not None and run["global_step"] > 0:
                break
            time.sleep(0.2)
        assert proc.poll() is None, proc.communicate()[1]
        # Visible in the store while it trains, which is what the dashboard's runs table reads.
        assert (run["status"], run["source"]) == ("running", "cli")
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr
    assert "Traceback" not in stderr
    path = Path(last_line(stdout))
    assert path.is_file()
    policy = load_policy(path)
    run = store.find_run("interrupted-run")
    assert run["status"] == "stopped"
    assert 0 < policy.global_step < 10_000_000


# ---------------------------------------------------------------------------------------------- eval
def kept_row(home: Path, seed: int, episodes: int) -> dict:
    """The newest evaluation the CLI kept with these seeds."""
    return RunStore(home).evaluations(source="cli", seed=seed, episodes=episodes)[-1]


def test_eval_of_other_seeds_says_one_thing_the_seeds_and_where_the_mean_stands(home: Path, tiny_run) -> None:
    from ppo_core.sharing.evaluation import evaluate
    from ppo_core.sharing.policy import load_policy

    path = last_line(tiny_run.stdout)
    proc = run_cli(home, "eval", path, "--episodes", "3", "--seed", "0")
    assert proc.returncode == 0, proc.stderr
    row = kept_row(home, 0, 3)
    step = row["global_step"]
    assert proc.stdout.splitlines() == [
        f"Pendulum-v1 {path}",
        f"3 deterministic episodes on env seeds 0–2 at step {step:,}: mean {row['mean']:.1f} (std {row['std']:.1f}), "
        "below the solved threshold -200",  # a 2k-step Pendulum policy is nowhere near it
    ]
    # The same numbers as evaluating the checkpoint in this process: fixed seeds, deterministic actions.
    import torch

    torch.set_num_threads(1)
    expected = evaluate(load_policy(path), episodes=3, seed=0)
    assert row["mean"] == pytest.approx(expected.mean, rel=1e-9) and row["std"] == pytest.approx(expected.std, rel=1e-9)


def test_eval_of_the_standard_seeds_says_the_standard_sentence_every_page_says(home: Path, tiny_run) -> None:
    from ppo_core.sharing.results import run_result

    proc = run_cli(home, "eval", RUN_NAME, "--no-progress")  # the defaults: the standard evaluation
    assert proc.returncode == 0, proc.stderr
    row = kept_row(home, 1_000_000, 100)
    final = (home / RUN_NAME / "final.pt").resolve()
    sentence = (f"not solved at step {row['global_step']:,}: mean {row['mean']:.1f} on the standard evaluation "
                "(solved: ≥ -200)")
    assert proc.stdout.splitlines() == [f"Pendulum-v1 {final}", f"{sentence}; std {row['std']:.1f}"]
    store = RunStore(home)
    assert run_result(store, store.find_run(RUN_NAME)).text == sentence  # what list and every page say


def test_eval_never_says_both_not_solved_and_solved_of_one_evaluation() -> None:
    """The issue's case (mean 230.6 over 3 episodes on seeds 0-2 of a lander): one line, no verdict."""
    from ppo_core.sharing.results import evaluation_line, evaluation_sentence

    row = {"mean": 230.6, "std": 12.04, "global_step": 229_376, "seed": 0, "episodes": 3, "deterministic": True}
    line = evaluation_line(row, "LunarLander-v3")
    assert line == ("3 deterministic episodes on env seeds 0–2 at step 229,376: mean 230.6 (std 12.0), at or above "
                    "the solved threshold 200; only the standard evaluation says solved")
    assert evaluation_sentence(230.6, 229_376, "LunarLander-v3", standard=False) == (
        "mean 230.6 at step 229,376 on a non-standard evaluation (at or above the solved threshold 200; only the "
        "standard evaluation says solved)")
    standard = {**row, "seed": 1_000_000, "episodes": 100}
    assert evaluation_line(standard, "LunarLander-v3") == ("solved at step 229,376: mean 230.6 on the standard "
                                                           "evaluation; std 12.0")
    assert evaluation_line({**standard, "mean": 150.0}, "LunarLander-v3") == (
        "not solved at step 229,376: mean 150.0 on the standard evaluation (solved: ≥ 200); std 12.0")


def test_eval_is_kept_in_the_store_with_its_episodes_and_checkpoint(home: Path, tiny_run) -> None:
    from ppo_core.common.file_hash import file_sha256
    from ppo_core.sharing.evaluation import evaluate
    from ppo_core.sharing.policy import load_policy

    path = last_line(tiny_run.stdout)
    before = RunStore(home).evaluations(source="cli", seed=7)
    proc = run_cli(home, "eval", path, "--episodes", "3", "--seed", "7", "--no-progress")
    assert proc.returncode == 0, proc.stderr
    printed = re.match(r"^3 deterministic episodes on env seeds 7–9 at step [\d,]+: mean (-?\d+\.\d) "
                       r"\(std (\d+\.\d)\), below the solved threshold -200$", last_line(proc.stdout))
    assert printed, proc.stdout
    rows = RunStore(home).evaluations(source="cli", seed=7)
    assert len(rows) == len(before) + 1
    row = rows[-1]
    import torch

    torch.set_num_threads(1)
    policy = load_policy(path)
    expected = evaluate(policy, episodes=3, seed=7)
    assert row["returns"] == pytest.approx(expected.returns, rel=1e-9) and row["lengths"] == expected.lengths
    assert row["mean"] == pytest.approx(expected.mean, rel=1e-9) and f"{row['mean']:.1f}" == printed[1]
    assert (row["seed"], row["episodes"], row["deterministic"]) == (7, 3, True)
    assert row["checkpoint_sha256"] == file_sha256(path) and Path(row["checkpoint"]) == Path(path)
    run = RunStore(home).find_run(RUN_NAME)
    assert (row["run_id"], row["checkpoint_kind"], row["global_step"]) == (run["id"], "final", policy.global_step)
    assert row["env_id"] == "Pendulum-v1" and row["seconds"] > 0


def test_eval_accepts_a_run_name_under_the_lab_home(home: Path, tiny_run) -> None:
    proc = run_cli(home, "eval", RUN_NAME, "--episodes", "3", "--seed", "0", "--no-progress")
    assert proc.returncode == 0, proc.stderr
    assert last_line(proc.stdout).startswith("3 deterministic episodes on env seeds 0–2 at step ")
    assert str((home / RUN_NAME / "final.pt").resolve()) in proc.stdout


# ---------------------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["train", "--preset", "turbo"], "preset='turbo' is not allowed: one of 'seed', 'fast'"),
        (["train", "--set", "learning_rate"], "--set='learning_rate' is not allowed: KEY=VALUE"),
        (["train", "--set", "lerning_rate=1e-3"], "lerning_rate (in --set) is not allowed: unknown hyperparameter; "
                                                  "did you mean learning_rate?"),
        (["train", "--gamma", "1.5"], "gamma=1.5 is not allowed: a number in (0, 1]"),
        (["train", "--set", "learning_rate=-1"], "learning_rate=-1.0 is not allowed: a number in (0, 1]"),
        (["train", "--num-envs", "abc"], "num_envs='abc' is not allowed: an integer in [1, 256]"),
        (["train", "--num-minibatches", "7"], "num_minibatches=7 is not allowed: must divide the batch"),
        (["train", "--env", "NoSuchEnv-v0"], "env_id='NoSuchEnv-v0' is not allowed: a registered Gymnasium"),
        (["train", "--config", "missing.yaml"], "config='missing.yaml' is not allowed: a readable JSON or YAML"),
        (["train", "--name", "../escape"], "run name '../escape' is not allowed"),
        (["eval", "missing.pt"], "checkpoint='missing.pt' is not allowed: no such file"),
        (["eval", "corrupt.pt"], "corrupt.pt is truncated or corrupt (not a torch zip archive)"),
        (["eval", "corrupt.pt", "--episodes", "0"], "episodes=0 is not allowed: an integer in [1, 100000]"),
        (["eval", "corrupt.pt", "--episodes", "many"], "argument --episodes: invalid int value: 'many'"),
        (["fly"], "invalid choice: 'fly'"),
    ],
    ids=lambda v: " ".join(v) if isinstance(v, list) else None,
)
def test_bad_input_exits_non_zero_with_one_line_naming_the_field(home: Path, args: list[str], expected: str) -> None:
    (home / "corrupt.pt").write_bytes(b"this is not a checkpoint")
    proc = run_cli(home, *args, timeout=120)
    assert proc.returncode == 2
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    assert expected in lines[0]
    assert "Traceback" not in proc.stderr
    assert proc.stdout == ""


RULE = "1-80 characters of letters, digits, '.', '_' or '-', starting with a letter or digit, and no '..'"


@pytest.mark.parametrize(("name", "said"), [
    ("x\n", f"run name 'x\\n' is not allowed: {RULE}"),  # "$" of a match() would have let it through
    ("x\r", f"run name 'x\\r' is not allowed: {RULE}"),
    (" x", f"run name ' x' is not allowed: {RULE}"),
    ("n" * 81, f"run name '{'n' * 24}...' is 81 characters; at most 80 are allowed"),
], ids=["newline", "carriage-return", "leading-space", "81-characters"])
def test_a_run_name_that_is_not_wholly_safe_is_refused_and_nothing_is_made(tmp_path: Path, name: str,
                                                                           said: str) -> None:
    proc = run_cli(tmp_path, "train", "--preset", "cartpole", "--name", name, "--no-progress", timeout=120)
    assert (proc.returncode, proc.stdout, proc.stderr) == (2, "", f"error: {said}\n")
    assert [p.name for p in tmp_path.iterdir() if p.is_dir() and not p.name.startswith(("_", "."))] == []
    assert RunStore(tmp_path).list_runs() == []


def test_an_unknown_key_of_a_config_file_is_named_with_the_file_never_its_value(tmp_path: Path) -> None:
    path = tmp_path / "mine.yaml"
    path.write_text("num_envs: 2\nlerning_rate: SECRET-VALUE\n")
    proc = run_cli(tmp_path, "train", "--config", str(path), "--no-progress", timeout=120)
    assert proc.returncode == 2 and proc.stdout == "" and proc.stderr.count("\n") == 1
    assert proc.stderr.startswith(f"error: lerning_rate (in {path}) is not allowed: unknown hyperparameter; did you "
                                  "mean learning_rate? known: "), proc.stderr
    assert "SECRET" not in proc.stderr and RunStore(tmp_path).list_runs() == []


def test_a_taken_run_name_is_refused_before_training(home: Path, tiny_run) -> None:
    proc = run_cli(home, "train", "--env", "Pendulum-v1", "--name", RUN_NAME)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "already taken" in proc.stderr
    assert RunStore(home).find_run(RUN_NAME)["status"] == "completed"  # the old run is untouched


def test_eval_stochastic_says_so(home: Path, tiny_run) -> None:
    proc = run_cli(home, "eval", RUN_NAME, "--episodes", "2", "--seed", "10", "--stochastic", "--no-progress")
    assert proc.returncode == 0, proc.stderr
    assert re.match(r"^2 stochastic episodes on env seeds 10–11 at step [\d,]+: mean -?\d+\.\d \(std \d+\.\d\), "
                    r"below the solved threshold -200$", last_line(proc.stdout)), proc.stdout


# ---------------------------------------------------------------------------------------------- export, bundle
def test_export_writes_an_onnx_policy_that_onnxruntime_runs(home: Path, tiny_run, tmp_path: Path) -> None:
    import numpy as np
    import onnxruntime as ort

    from ppo_core.sharing.policy import load_policy

    out = tmp_path / "policy.onnx"
    proc = run_cli(home, "export", RUN_NAME, "--format", "onnx", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert last_line(proc.stdout) == str(out.resolve()) and "opset 18" in proc.stdout
    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    obs = np.random.default_rng(0).normal(size=(32, 3)).astype(np.float32)
    action, _ = session.run(None, {"obs": obs})
    policy = load_policy(home / RUN_NAME / "final.pt")
    assert np.abs(action - policy(obs)).max() <= 1e-5


def test_bundle_writes_an_agent_zip_and_bad_input_is_one_line(home: Path, tiny_run, tmp_path: Path) -> None:
    import zipfile

    out = tmp_path / "agent.zip"
    proc = run_cli(home, "bundle", RUN_NAME, "--out", str(out), "--episodes", "5", "--video-max-steps", "50",
                   "--no-progress")
    assert proc.returncode == 0, proc.stderr
    assert last_line(proc.stdout) == str(out.resolve())
    assert set(zipfile.ZipFile(out).namelist()) == {"README.md", "checkpoint.pt", "config.yaml", "evaluation.json",
                                                    "policy.onnx", "replay.mp4"}
    bad = run_cli(home, "export", "no-such-run", "--out", str(tmp_path / "x.onnx"))
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "no-such-run" in bad.stderr
    (tmp_path / "junk.pt").write_bytes(b"junk")
    junk = run_cli(home, "bundle", str(tmp_path / "junk.pt"), "--out", str(tmp_path / "y.zip"))
    assert junk.returncode == 2 and len(junk.stderr.strip().splitlines()) == 1 and "junk.pt" in junk.stderr


def test_a_damaged_store_is_one_line_and_exit_2_for_list_and_train(tmp_path: Path) -> None:
    from ppo_core.store.database import DB_FILENAME
    from ppo_core.store.run_store import RunStore
    from tests.test_store_recovery import damage

    home = tmp_path / "damaged"
    RunStore(home).close()
    damage(home / DB_FILENAME)
    for args in (("list",), ("train", "--preset", "cartpole", "--total-timesteps", "64")):
        proc = run_cli(home, *args)
        assert proc.returncode == 2, proc.stderr
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and "is damaged" in lines[0] and "store recover" in lines[0], proc.stderr
    recovered = run_cli(home, "store", "recover")
    assert recovered.returncode == 0 and "moved the damaged file aside" in recovered.stdout
    assert run_cli(home, "list").returncode == 0


# ---------------------------------------------------------------------------------------------- resume
def test_resume_starts_a_run_that_never_wrote_a_latest_pt_from_step_0_saying_so(tmp_path: Path) -> None:
    """The rule the dashboard's Resume follows too (ppo_core.runs.resume_rule.plan_resume; tests/test_runs.py)."""
    from tests.test_runs import BATCH, EARLY, interrupted_early, steps_of
    from tests.test_tensorboard import assert_board_matches_store, read_board

    store = RunStore(tmp_path)
    queued = store.create_run(EARLY, "never-ran")
    store.set_status(queued, "stopped", "stopped before it started")
    started = run_cli(tmp_path, "resume", "never-ran", "--no-progress")
    assert started.returncode == 0, started.stderr
    assert started.stderr == "note: run never-ran: start from step 0 (it had not trained yet)\n"
    assert started.stdout.splitlines()[-1] == str((tmp_path / "never-ran" / "final.pt").resolve())

    run_id = interrupted_early(tmp_path, "early", updates=3)
    over = run_cli(tmp_path, "resume", "early", "--no-progress")
    assert over.returncode == 0, over.stderr
    assert over.stderr == (f"note: run early: start over from step 0: it stopped before its first latest.pt, so its "
                           f"{3 * BATCH:,} steps are trained again and their curve is replaced\n")
    run = store.get_run(run_id)
    assert (run["status"], run["global_step"], run["attempt"]) == ("completed", EARLY.total_timesteps, 2)
    assert steps_of(store, run_id) == [BATCH * u for u in range(1, 9)]  # one history, not two from step 0
    assert_board_matches_store(store, run_id, read_board(tmp_path / "early"))


def test_the_store_and_list_commands_answer_without_loading_torch() -> None:
    """torch takes seconds to import: ``store`` (check, backup, recover, its usage line) and ``list`` only read
    the store and copy files, so they must not pay it (a checkpoint's tensors are loaded where one is read)."""
    probe = "import sys; import ppo_core.store.backup, ppo_core.cli.listing; print('torch' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120,
                          cwd=Path(__file__).resolve().parents[1])
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "False"
