"""Sweep files, their validation, the sweeps tables, time to solve, and real tiny sweeps through the CLI entry.

No Ray needed here: the real sweeps use the thread executor (the Ray executor has its own test file).
"""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from ppo_core.config.values import ConfigError
from ppo_core.runs.manager import RunManager
from ppo_core.search.cli import sweep_main
from ppo_core.search.grid import best_run, launch_sweep, stop_sweep, sweep_table, time_to_solve
from ppo_core.search.records import SweepStore
from ppo_core.search.spec import load_sweep_file, parse_sweep
from ppo_core.sharing.policy import load_policy
from ppo_core.store.run_store import RunStore
from tests.shown import shown
from tests.waiting import wait_until

REPO_ROOT = Path(__file__).resolve().parents[1]
TINY = {"env_id": "Pendulum-v1", "num_envs": 2, "num_steps": 64, "num_minibatches": 2, "update_epochs": 2,
        "hidden_size": 32, "checkpoint_every": 2}


def sweep(**extra: Any) -> dict[str, Any]:
    return {"name": "s", "config": dict(TINY), "budget": 512, **extra}


# ---------------------------------------------------------------------------------------------- the file
def test_grid_is_every_combination_times_every_seed() -> None:
    spec = parse_sweep(sweep(grid={"learning_rate": [1e-3, 3e-4], "ent_coef": [0, 0.01], "activation": ["tanh"]},
                             seeds=[0, 7]))
    assert spec.params == ["learning_rate", "ent_coef", "activation"]
    assert [t.params for t in spec.trials] == [
        {"learning_rate": 1e-3, "ent_coef": 0.0, "activation": "tanh"},
        {"learning_rate": 1e-3, "ent_coef": 0.01, "activation": "tanh"},
        {"learning_rate": 3e-4, "ent_coef": 0.0, "activation": "tanh"},
        {"learning_rate": 3e-4, "ent_coef": 0.01, "activation": "tanh"},
    ]
    assert spec.seeds == (0, 7) and spec.num_runs == 8
    assert spec.base.total_timesteps == 512 and spec.base.num_envs == 2
    assert spec.trial_config(spec.trials[3]).learning_rate == 3e-4


def test_random_search_is_reproducible_and_stays_in_its_ranges() -> None:
    space = {"learning_rate": {"low": 1e-5, "high": 1e-2, "log": True}, "gae_lambda": {"low": 0.8, "high": 0.99},
             "hidden_size": {"low": 16, "high": 64}, "activation": ["relu", "tanh"]}
    spec = parse_sweep(sweep(random=space, trials=40, sample_seed=3))
    again = parse_sweep(sweep(random=space, trials=40, sample_seed=3))
    other = parse_sweep(sweep(random=space, trials=40, sample_seed=4))
    draws = [t.params for t in spec.trials]
    assert draws == [t.params for t in again.trials] and draws != [t.params for t in other.trials]
    assert len(draws) == 40
    for params in draws:
        assert 1e-5 <= params["learning_rate"] <= 1e-2 and 0.8 <= params["gae_lambda"] <= 0.99
        assert isinstance(params["hidden_size"], int) and 16 <= params["hidden_size"] <= 64
        assert params["activation"] in ("relu", "tanh")
    # log: true spreads draws over the decades (uniform would put ~90% in the top one)
    decades = {math.floor(math.log10(p["learning_rate"])) for p in draws}
    assert len(decades) >= 3


def test_a_sweep_of_seeds_only_is_one_trial_of_the_base() -> None:
    spec = parse_sweep({"preset": "pendulum", "seeds": [1, 2, 3]})
    assert [t.params for t in spec.trials] == [{}] and spec.num_runs == 3
    assert spec.base.env_id == "Pendulum-v1" and spec.preset == "pendulum"


@pytest.mark.parametrize(("data", "field", "allowed"), [
    (sweep(grid={"learnin_rate": [1e-3]}), "learnin_rate", "did you mean learning_rate"),
    (sweep(grid={"learning_rate": [2.0]}), "learning_rate", "a number in (0, 1]"),
    (sweep(grid={"learning_rate": []}), "grid.learning_rate", "a non-empty list"),
    (sweep(grid={"seed": [1, 2]}), "seed", "list the seeds under seeds"),
    (sweep(grid={"num_minibatches": [3]}), "num_minibatches", "must divide the batch"),
    (sweep(random={"learning_rate": {"low": 0.0, "high": 0.1, "log": True}}, trials=2), "random.learning_rate.low",
     "> 0 with log"),
    (sweep(random={"learning_rate": {"low": 0.1, "high": 0.01}}, trials=2), "random.learning_rate", "low < high"),
    (sweep(random={"num_envs": {"low": 1, "high": 1000}}, trials=2), "random.num_envs", "an integer in [1, 256]"),
    (sweep(random={"activation": {"low": 0, "high": 1}}, trials=2), "random.activation", "a list of choices"),
    (sweep(random={"learning_rate": [1e-3]}), "trials", "required"),
    (sweep(grid={"learning_rate": [1e-3]}, trials=3), "trials", "only with method random or optuna"),
    (sweep(grid={"learning_rate": [1e-3]}, random={"ent_coef": [0.0]}, trials=1), "random", "not together"),
    (sweep(seeds=[1, 1]), "seeds", "distinct"),
    (sweep(seeds=[-1]), "seeds", "integers in [0, 2147483647]"),
    (sweep(executor="cluster"), "executor", "one of process, thread, ray"),
    (sweep(max_concurrent=0), "max_concurrent", "an integer in [1, 256]"),
    (sweep(budget=0), "budget", "env steps per run"),
    (sweep(name="../evil"), "name", "letters, digits"),
    (sweep(grids={"learning_rate": [1e-3]}), "grids", "did you mean grid"),
    ({**sweep(), "preset": "nope"}, "preset", "seed"),
    ({**sweep(), "config": {"env_id": "NoSuchEnv-v9"}}, "env_id", "registered Gymnasium environment"),
    (sweep(grid={"env_id": ["Pendulum-v1", "NoSuchEnv-v9"]}), "env_id", "registered Gymnasium environment"),
    (sweep(grid={"ent_coef": [0.0] * 1001}), "grid", "at most 1000 runs"),
])
def test_bad_sweeps_name_the_field_and_what_is_allowed(data: dict[str, Any], field: str, allowed: str) -> None:
    with pytest.raises(ConfigError) as caught:
        parse_sweep(data)
    assert caught.value.field_name == field
    assert allowed in str(caught.value)
    # A key that has no place there is named alone; a key that is right with a wrong value is quoted with it.
    misplaced = (field, allowed) in MISPLACED_KEYS
    assert str(caught.value).startswith(f"{field} is not allowed: " if misplaced else f"{field}=")


#: The cases above whose key is itself the mistake (a typo, a key of another method).
MISPLACED_KEYS = {("learnin_rate", "did you mean learning_rate"), ("seed", "list the seeds under seeds"),
                  ("trials", "only with method random or optuna"), ("random", "not together"),
                  ("grids", "did you mean grid")}

SECRET = "SECRET-VALUE"
UNKNOWN_KEY_FILES = [  # (sweep file text, the key the error names): each value is one the error must not quote
    (f"grd: {{learning_rate: [{SECRET}]}}\n", "grd"),
    (f"grid: {{learning_rate: [0.001]}}\npopulation: {SECRET}\n", "population"),
    (f"config: {{lerning_rate: {SECRET}}}\ngrid: {{learning_rate: [0.001]}}\n", "lerning_rate"),
    (f"config: {{7: {SECRET}}}\n", "7"),
    (f"grid: {{learnin_rate: [{SECRET}]}}\n", "learnin_rate"),
    (f"random: {{learning_rate: {{low: 0.001, high: 0.01, lg: {SECRET}}}}}\ntrials: 2\n", "random.learning_rate.lg"),
    (f"method: optuna\nspace: {{learning_rate: [0.001]}}\ntrials: 2\npruner: {{type: median, warmup: {SECRET}}}\n",
     "pruner.warmup"),
    (f"method: optuna\nspace: {{learning_rate: [0.001]}}\ntrials: 2\nenqueue: [{{ent_coef: {SECRET}}}]\n",
     "enqueue[0].ent_coef"),
    (f"method: optuna\nspace: {{learning_rate: [0.001]}}\ntrials: 2\neval_episodes: {SECRET}\n", "eval_episodes"),
    (f"method: pbt\nspace: {{gamma: [{SECRET}]}}\npopulation: 2\ninterval: 64\n", "space.gamma"),
    (f"grid: {{learning_rate: [0.001]}}\nrandom: {{ent_coef: [{SECRET}]}}\n", "random"),
]


@pytest.mark.parametrize(("text", "key"), UNKNOWN_KEY_FILES, ids=[key for _, key in UNKNOWN_KEY_FILES])
def test_a_sweep_files_unknown_key_is_named_with_the_file_never_its_value(tmp_path: Path, text: str,
                                                                         key: str) -> None:
    path = tmp_path / "mine.yaml"
    path.write_text(f"config: {json.dumps(TINY)}\nbudget: 512\n{text}" if "config:" not in text else text)
    with pytest.raises(ConfigError) as caught:
        load_sweep_file(path)
    message = str(caught.value)
    assert message.startswith(f"{key} (in {path}) is not allowed: "), message
    assert SECRET not in message and caught.value.value is None


def test_unknown_keys_of_a_config_file_a_sweep_names_are_refused_naming_that_file(tmp_path: Path) -> None:
    (tmp_path / "base.yaml").write_text(f"num_envs: 2\nlerning_rate: {SECRET}\n")
    (tmp_path / "s.yaml").write_text("config: base.yaml\ngrid: {learning_rate: [0.001]}\n")
    with pytest.raises(ConfigError) as caught:
        load_sweep_file(tmp_path / "s.yaml")
    assert str(caught.value).startswith(f"lerning_rate (in {tmp_path / 'base.yaml'}) is not allowed: unknown "
                                        "hyperparameter; did you mean learning_rate?")
    assert SECRET not in str(caught.value)
    (tmp_path / "list.yaml").write_text(f"- {SECRET}\n")  # not a mapping: the file is named, not quoted
    with pytest.raises(ConfigError, match=r"^sweep='.*list\.yaml' is not allowed: a mapping") as listed:
        load_sweep_file(tmp_path / "list.yaml")
    assert SECRET not in str(listed.value)


@pytest.mark.slow  # CLI processes or real training: the fast loop leaves it out
def test_the_cli_sweep_names_an_unknown_key_and_its_file_in_one_line_without_its_value(tmp_path: Path) -> None:
    path = tmp_path / "typo.yaml"
    path.write_text(f"name: typo\nconfig: {json.dumps(TINY)}\ngrid: {{learning_rate: [0.001]}}\n"
                    f"max_concurent: {SECRET}\n")
    env = {**os.environ, "PPO_LAB_HOME": str(tmp_path / "home"), "PYTHONPATH": str(REPO_ROOT)}
    proc = subprocess.run([sys.executable, "-m", "ppo_core", "sweep", str(path), "--dry-run"], cwd=tmp_path,
                          env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.startswith(f"error: max_concurent (in {path}) is not allowed: unknown sweep key; did you "
                                  "mean max_concurrent? known: name, method, "), proc.stderr
    assert proc.stderr.count("\n") == 1 and SECRET not in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.parametrize("name", ["x\n", "x\r", " x", "s" * 61, "a/b"])
def test_a_sweep_name_follows_the_run_name_rule_in_full(name: str) -> None:
    with pytest.raises(ConfigError) as caught:
        parse_sweep(sweep(name=name))
    message = str(caught.value)
    assert caught.value.field_name == "name" and "\n" not in message and "\r" not in message
    if len(name) > 60:
        assert message.endswith("is not allowed: 61 characters; at most 60, so that its runs' names "
                                "(<name>-t<trial>-seed<seed>) stay within 80"), message
    else:
        assert f"name={name!r} is not allowed: 1-60 characters of letters, digits" in message


def test_yaml_and_json_files_and_a_config_file_beside_them(tmp_path: Path) -> None:
    (tmp_path / "base.json").write_text(json.dumps(TINY))
    (tmp_path / "lr.yaml").write_text("config: base.json\nbudget: 256\ngrid:\n  learning_rate: [0.001, 0.0003]\n")
    spec = load_sweep_file(tmp_path / "lr.yaml")
    assert spec.name == "lr" and spec.base.hidden_size == 32 and len(spec.trials) == 2
    (tmp_path / "lr.json").write_text(json.dumps({"name": "other", "config": TINY, "grid": {"ent_coef": [0, 1]}}))
    assert load_sweep_file(tmp_path / "lr.json").name == "other"
    (tmp_path / "broken.yaml").write_text("grid: [unclosed\n")
    with pytest.raises(ConfigError, match=r"^sweep=.*a readable YAML or JSON sweep file"):
        load_sweep_file(tmp_path / "broken.yaml")
    changed = spec.with_options(executor="thread", max_concurrent=3, name="renamed")
    assert (changed.executor, changed.max_concurrent, changed.name) == ("thread", 3, "renamed")
    with pytest.raises(ConfigError, match="^max_concurrent=0"):
        spec.with_options(max_concurrent=0)


# ---------------------------------------------------------------------------------------------- time to solve
def test_time_to_solve_is_the_first_full_100_episode_mean_at_200() -> None:
    def episodes(returns: list[float]) -> list[dict[str, Any]]:
        return [{"ret": r, "wall_time": float(i)} for i, r in enumerate(returns)]

    assert time_to_solve(episodes([300.0] * 99), 200.0) is None  # a mean over fewer than 100 episodes does not count
    assert time_to_solve(episodes([300.0] * 100), 200.0) == 99.0
    # 100 bad, then good ones: the window mean crosses 200 once 2/3 of it are 300s (-> 67 good episodes)
    assert time_to_solve(episodes([0.0] * 100 + [300.0] * 100), 200.0) == 100.0 + 66
    assert time_to_solve(episodes([199.0] * 500), 200.0) is None
    assert time_to_solve(episodes([10.0] * 100), threshold=10.0, window=100) == 99.0


# ---------------------------------------------------------------------------------------------- real sweeps
def test_sweep_on_a_manager_is_recorded_with_its_runs_and_results(tmp_path: Path) -> None:
    manager = RunManager(tmp_path, max_concurrent=1, executor="thread")
    try:
        spec = parse_sweep(sweep(grid={"learning_rate": [1e-3, 3e-4]}, seeds=[0, 1]))
        sweep_id = launch_sweep(manager, spec)
        runs = SweepStore(tmp_path).runs(sweep_id)
        assert [(r["trial"], r["seed"], r["name"]) for r in runs] == [
            (0, 0, "s-t000-seed0"), (0, 1, "s-t000-seed1"), (1, 0, "s-t001-seed0"), (1, 1, "s-t001-seed1")]
        assert runs[0]["group_id"] == runs[1]["group_id"] != runs[2]["group_id"]  # a trial = a run group
        for run in runs:
            done = manager.wait(run["id"], timeout=120)
            assert done["status"] == "completed" and done["global_step"] == 512
            assert done["config"]["learning_rate"] == run["params"]["learning_rate"]
            assert done["config"]["seed"] == run["seed"]
        table = sweep_table(tmp_path, sweep_id)
        assert len(table) == 4 and {"learning_rate", "best_mean_return", "time_to_solve_s"} <= set(table[0])
        bests = [r["best_mean_return"] for r in table]
        assert bests == sorted(bests, reverse=True)  # best first
        assert best_run(tmp_path, sweep_id)["run_id"] == table[0]["run_id"]
        recorded = SweepStore(tmp_path).get(sweep_id)
        assert recorded["params"] == ["learning_rate"] and recorded["spec"]["grid"] == {"learning_rate": [1e-3, 3e-4]}
        assert SweepStore(tmp_path).list()[0]["completed"] == 4
        # the same name again is refused before anything is queued
        with pytest.raises(ConfigError, match="^name='s'"):
            launch_sweep(manager, spec)
        assert len(manager.store.list_runs()) == 4
        # fork the best: an ordinary fork of its best checkpoint
        fork_id = manager.fork(table[0]["run_id"], "best", {"total_timesteps": 1024})
        assert manager.wait(fork_id, timeout=120)["status"] == "completed"
    finally:
        manager.shutdown()


def test_stopping_a_sweep_stops_its_queued_and_running_runs(tmp_path: Path) -> None:
    manager = RunManager(tmp_path, max_concurrent=1, executor="thread")
    try:
        spec = parse_sweep(sweep(budget=10_000_000, grid={"learning_rate": [1e-3, 3e-4, 1e-4]}))
        sweep_id = launch_sweep(manager, spec)
        runs = SweepStore(tmp_path).runs(sweep_id)
        first = runs[0]["id"]
        wait_until(lambda: manager.store.metrics(first), "the first run's first update", timeout=60)
        # max_concurrent=1: the first trains, the others wait in the queue
        assert [r["status"] for r in SweepStore(tmp_path).runs(sweep_id)][1:] == ["queued", "queued"]
        assert sorted(stop_sweep(manager, sweep_id)) == sorted(r["id"] for r in runs)
        ended = [manager.wait(r["id"], timeout=60) for r in runs]
        assert [r["status"] for r in ended] == ["stopped", "stopped", "stopped"]
        assert load_policy(tmp_path / ended[0]["name"] / "latest.pt").global_step == ended[0]["global_step"]
    finally:
        manager.shutdown()


def test_sweep_main_runs_a_file_to_the_end(tmp_path: Path, lab_home: Path, capsys: pytest.CaptureFixture) -> None:
    path = tmp_path / "cli.yaml"
    path.write_text(json.dumps(sweep(name="cli", grid={"learning_rate": [1e-3, 3e-4]})))
    assert sweep_main([str(path), "--executor", "thread", "--max-concurrent", "2"]) == 0
    out = capsys.readouterr().out
    assert "sweep cli (id 1): 2 runs, 2 at a time on thread" in out
    assert "cli-t000: completed" in out and "cli-t001: completed" in out and "best: cli-t00" in out
    store = RunStore(lab_home)
    assert sorted(r["name"] for r in store.list_runs()) == ["cli-t000", "cli-t001"]
    assert all(r["status"] == "completed" for r in store.list_runs())


def test_sweep_main_bad_input_is_one_line_and_exit_2(tmp_path: Path, lab_home: Path,
                                                       capsys: pytest.CaptureFixture) -> None:
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(sweep(grid={"learning_rate": [5.0]})))
    assert sweep_main([str(path)]) == 2
    err = capsys.readouterr().err
    assert err == "error: learning_rate=5.0 is not allowed: a number in (0, 1]\n"
    assert sweep_main([str(tmp_path / "missing.yaml")]) == 2
    assert "sweep=" in capsys.readouterr().err
    good = tmp_path / "good.json"
    good.write_text(json.dumps(sweep(grid={"learning_rate": [1e-3]})))
    assert sweep_main([str(good), "--max-concurrent", "0"]) == 2
    assert capsys.readouterr().err.startswith("error: max_concurrent=0 is not allowed")
    with pytest.raises(SystemExit) as exited:
        sweep_main([str(good), "--executor", "bogus"])
    assert exited.value.code == 2
    assert capsys.readouterr().err.count("\n") == 1  # one line, not argparse's usage block
    assert sweep_main([str(good), "--dry-run"]) == 0
    assert "trial 0: learning_rate=0.001 x seeds 0" in capsys.readouterr().out
    assert not RunStore(lab_home).list_runs()  # nothing was queued by any of these


def test_a_ray_address_where_no_cluster_answers_is_one_line_and_exit_2(tmp_path: Path, lab_home: Path,
                                                                      monkeypatch: pytest.MonkeyPatch,
                                                                      capsys: pytest.CaptureFixture) -> None:
    """Ray itself dials an address where nothing listens for ever (printing its own low-level warnings): the
    sweep says so in one line, naming the setting, before anything is recorded."""
    pytest.importorskip("ray", reason="Ray is not installed (pip install -r requirements-ray.txt)")
    with socket.socket() as probe:  # a port nothing listens on once this closes
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    good = tmp_path / "good.json"
    good.write_text(json.dumps(sweep(grid={"learning_rate": [1e-3]})))
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    assert sweep_main([str(good), "--executor", "ray", "--ray-address", f"127.0.0.1:{port}"]) == 2
    assert capsys.readouterr().err == (f"error: ray_address='127.0.0.1:{port}' is not allowed: no Ray cluster "
                                       f"answers at 127.0.0.1:{port} (nothing listens on port {port} there): start "
                                       "one with `ray start --head`, or give the address it printed\n")
    monkeypatch.setenv("RAY_ADDRESS", f"localhost:{port}")
    assert sweep_main([str(good), "--executor", "ray"]) == 2
    assert capsys.readouterr().err.startswith(f"error: RAY_ADDRESS='localhost:{port}' is not allowed: no Ray")
    assert not RunStore(lab_home).list_runs()


# ---------------------------------------------------------------------------------------------- Ray stays optional
@pytest.mark.slow  # CLI processes or real training: the fast loop leaves it out
def test_nothing_imports_ray_and_a_missing_ray_gives_the_install_hint(tmp_path: Path) -> None:
    code = (
        "import sys\n"
        "sys.modules['ray'] = None  # as if Ray were not installed: import ray raises ImportError\n"
        "import ppo_core, ppo_core.runs, ppo_core.store.run_store, ppo_core.search.cli\n"
        "import ppo_core.runs.ray_executor as rx\n"
        "from ppo_core.config.ppo_config import ConfigError\n"
        "try:\n"
        "    rx.RayExecutor()\n"
        "except RuntimeError as exc:\n"
        "    print('hint:', exc)\n"
        "try:\n"
        "    ppo_core.search.cli.make_executor('ray')\n"
        "except ConfigError as exc:\n"
        "    print('config:', exc)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, timeout=60,
                            env={"PYTHONPATH": str(REPO_ROOT), "PATH": "/usr/bin:/bin"})
    assert result.returncode == 0, result.stderr
    assert "hint: the 'ray' executor needs Ray, which is not installed: pip install -r requirements-ray.txt" \
        in result.stdout
    assert "config: executor='ray' is not allowed: the 'ray' executor needs Ray" in result.stdout
    # and with Ray installed, importing everything still does not import it
    check = subprocess.run([sys.executable, "-c", "import sys, ppo_core.search.cli, ppo_core.runs.ray_executor, "
                            "ppo_core.runs; print('ray' in sys.modules)"], cwd=REPO_ROOT, capture_output=True,
                           text=True, timeout=60, env={"PYTHONPATH": str(REPO_ROOT), "PATH": "/usr/bin:/bin"})
    assert check.stdout.strip() == "False", check.stderr


# ---------------------------------------------------------------------------------------------- the Sweeps page
@pytest.mark.slow
def test_sweeps_page_validates_launches_a_runner_shows_results_and_forks_the_best(lab_home: Path) -> None:
    from streamlit.testing.v1 import AppTest

    from ppo_core.runs.manager import _managers, get_manager

    # The page's manager (state.manager() -> get_manager) trains the fork; a thread executor keeps it in this
    # process: no worker start-up to wait for, and the test stops it on the way out.
    get_manager(lab_home, executor="thread")
    at = AppTest.from_file(str(REPO_ROOT / "app.py"), default_timeout=90).run()
    at.switch_page("pages/5_Sweeps.py").run()
    assert not at.exception
    assert any("No sweeps yet" in m.value for m in at.markdown)
    at.text_area(key="sweep_text").set_value("grid: {learning_rate: [3.0]}\n").run()
    assert [shown(e.value) for e in at.error] == ["learning_rate=3.0 is not allowed: a number in (0, 1]"]
    assert at.button(key="sweep_launch_disabled").disabled

    text = json.dumps(sweep(name="ui", grid={"learning_rate": [1e-3, 3e-4]}))
    at.text_area(key="sweep_text").set_value(text)
    at.selectbox(key="sweep_exec").set_value("thread")
    at.run()
    assert not at.error and any("2 runs" in c.value for c in at.caption)
    at.button(key="sweep_launch").click().run()  # starts `python -m ppo_core sweep` and waits for its record
    assert not at.exception and not at.error
    sweep_id = SweepStore(lab_home).find("ui")["id"]
    assert at.query_params["sweep"] == str(sweep_id)  # the page now shows the new sweep
    assert (lab_home / "sweeps" / "ui.json").is_file()

    store = RunStore(lab_home)
    wait_until(lambda: len(store.list_runs()) == 2 and all(r["status"] == "completed" for r in store.list_runs()),
               "both sweep runs to complete", timeout=120)
    assert [r["status"] for r in store.list_runs()] == ["completed", "completed"]
    at.run()
    assert not at.exception
    table = at.dataframe[-1].value
    assert sorted(table["name"]) == ["ui-t000", "ui-t001"] and "learning_rate" in table.columns
    assert at.metric[0].value == "2" and at.metric[2].value == "2"
    best = best_run(lab_home, sweep_id)
    try:
        at.button(key="sweep_fork").click().run()  # forks, then switches to the Live page of the fork
        assert not at.exception, [e.value for e in at.exception]
        fork = store.find_run(f"{best['name']}-fork")
        assert fork is not None and fork["parent_run_id"] == best["run_id"] and fork["parent_checkpoint"] == "best"
        assert at.query_params["run"] == str(fork["id"])
        assert fork["total_timesteps"] == 2 * 512  # by default twice the sweep's budget
        assert _managers[lab_home.resolve()].wait(fork["id"], timeout=120)["status"] == "completed"
    finally:  # the fork trains under the page's (process-wide) manager: stop it with the test
        manager = _managers.get(lab_home.resolve())
        if manager is not None:
            manager.shutdown(timeout=20)


def test_parallel_coordinates_draw_a_line_per_trial_with_its_seeds_mean_and_no_seed_axis() -> None:
    from dashboard.sweeps import parallel_coordinates, search_axes, trial_lines

    rows = [{"trial": 0, "learning_rate": 1e-5, "activation": "tanh", "seed": 0, "best_mean_return": -3.5},
            {"trial": 0, "learning_rate": 1e-5, "activation": "tanh", "seed": 1, "best_mean_return": -1.0},
            {"trial": 1, "learning_rate": 1e-3, "activation": "relu", "seed": 0, "best_mean_return": 5.0},
            {"trial": 1, "learning_rate": 1e-3, "activation": "relu", "seed": 1, "best_mean_return": None},
            {"trial": 2, "learning_rate": 1e-4, "activation": "relu", "seed": 0, "best_mean_return": None}]
    lines = trial_lines(rows, ["learning_rate", "activation"])
    assert [(line["trial"], line["value"], line["seeds"]) for line in lines] == [(0, -2.25, 2), (1, 5.0, 1)]
    axes = search_axes({"grid": {"learning_rate": [1e-5, 1e-4, 1e-3], "activation": ["tanh", "relu"]}})
    figure = parallel_coordinates(lines, ["learning_rate", "activation"], axes=axes)
    dims = {d.label: d for d in figure.data[0].dimensions}
    assert list(dims) == ["learning_rate (log scale)", "activation", "best mean return"]  # no seed axis
    assert dims["learning_rate (log scale)"].values == (-5.0, -3.0)  # decades apart: a log axis ...
    assert dims["learning_rate (log scale)"].ticktext == ("1e-5", "0.001")  # ... labelled with the grid's values
    assert dims["activation"].ticktext == ("relu", "tanh") and dims["activation"].values == (1, 0)
    assert list(figure.data[0].line.color) == [-2.25, 5.0]
    assert dims["best mean return"].ticktext[0] == "-2.2" and dims["best mean return"].ticktext[-1] == "5.0"
    assert not parallel_coordinates(trial_lines([rows[4]], ["learning_rate"]), ["learning_rate"]).data  # none scored


def test_a_searched_range_reads_in_round_ticks_on_its_own_scale() -> None:
    from dashboard.sweeps import parallel_coordinates, search_axes, study_lines, tick_text

    space = {"learning_rate": {"low": 1e-6, "high": 1e-2, "log": True}, "gamma": {"low": 0.98, "high": 0.9995},
             "hidden_size": {"low": 16, "high": 256}}
    trials = [{"number": n, "state": state, "value": value, "superseded": False, "params": params,
               "user_attrs": {"seed_values": {"0": value, "1": value}} if value is not None else {}}
              for n, state, value, params in [
                  (0, "complete", 64.2, {"learning_rate": 0.00155708, "gamma": 0.98123, "hidden_size": 77}),
                  (1, "complete", 12.5, {"learning_rate": 3.2e-5, "gamma": 0.99912, "hidden_size": 200}),
                  (2, "pruned", 7.0, {"learning_rate": 2e-6, "gamma": 0.99, "hidden_size": 64}),
                  (3, "running", None, {"learning_rate": 1e-4, "gamma": 0.99, "hidden_size": 64})]]
    lines = study_lines(trials)
    assert [line["trial"] for line in lines] == [0, 1] and lines[0]["seeds"] == 2  # completed trials only
    figure = parallel_coordinates(lines, list(space), axes=search_axes({"space": space}), value_label="objective")
    dims = {d.label: d for d in figure.data[0].dimensions}
    assert list(dims) == ["learning_rate (log scale)", "gamma", "hidden_size", "objective"]
    lr = dims["learning_rate (log scale)"]
    assert lr.range == (-6.0, -2.0) and lr.ticktext == ("1e-6", "1e-5", "0.0001", "0.001", "0.01")
    assert dims["gamma"].range == (0.98, 0.9995) and dims["gamma"].ticktext == ("0.980", "0.985", "0.990", "0.995")
    assert dims["hidden_size"].ticktext == ("50", "100", "150", "200", "250")
    assert dims["objective"].values == (64.2, 12.5) and dims["objective"].ticktext[-1] == "64.2"  # the best's value
    assert tick_text(0.995, 0.005) == "0.995" and tick_text(16384.0) == "16,384" and tick_text(2e-7) == "2e-7"


@pytest.mark.slow
def test_ctrl_c_in_a_sweep_runner_interrupts_its_runs_and_stops_the_queued_ones(tmp_path: Path) -> None:
    import os
    import signal

    home = tmp_path / "lab"
    path = tmp_path / "long.json"
    path.write_text(json.dumps(sweep(name="long", budget=10_000_000, grid={"learning_rate": [1e-3, 3e-4, 1e-4]},
                                     executor="thread", max_concurrent=1)))
    env = dict(os.environ, PPO_LAB_HOME=str(home), PYTHONPATH=str(REPO_ROOT), SDL_VIDEODRIVER="dummy")
    runner = subprocess.Popen([sys.executable, "-m", "ppo_core", "sweep", str(path)], cwd=REPO_ROOT, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_until(lambda: (home / "long-t000" / "latest.pt").is_file(), "the first run's first checkpoint")
        runner.send_signal(signal.SIGINT)
        out, err = runner.communicate(timeout=60)
    finally:
        if runner.poll() is None:
            runner.kill()
    assert runner.returncode == 130, err
    assert "interrupted: stopped the sweep's runs (resumable: sweep FILE --resume)" in err
    runs = {r["name"]: r for r in RunStore(home).list_runs()}
    assert runs["long-t000"]["status"] == "interrupted"  # checkpointed and resumable
    assert [runs[n]["status"] for n in ("long-t001", "long-t002")] == ["stopped", "stopped"]
    assert runs["long-t001"]["message"] == "the sweep was interrupted before it started"


@pytest.mark.slow
def test_an_interrupted_grid_sweep_resumes_its_unfinished_runs(tmp_path: Path) -> None:
    import threading

    from ppo_core.search.runner import run_search

    spec = parse_sweep(sweep(budget=8192, grid={"learning_rate": [1e-3, 3e-4]}, max_concurrent=1))
    manager = RunManager(tmp_path, max_concurrent=1, executor="thread")
    interrupted = threading.Event()
    result: list[Any] = []
    runner = threading.Thread(target=lambda: result.append(run_search(manager, spec, interrupted=interrupted)))
    runner.start()
    wait_until(lambda: (tmp_path / "s-t000" / "latest.pt").is_file(), "the first run's first checkpoint")
    interrupted.set()  # what Ctrl-C / SIGTERM does to the runner
    runner.join(timeout=60)
    sweep_id, outcome = result[0]
    assert outcome == "interrupted" and manager.closed
    store = RunStore(tmp_path)
    assert [store.find_run(n)["status"] for n in ("s-t000", "s-t001")] == ["interrupted", "stopped"]

    again = RunManager(tmp_path, max_concurrent=1, executor="thread")
    try:
        assert run_search(again, spec, resume=True) == (sweep_id, "completed")
        first, second = store.find_run("s-t000"), store.find_run("s-t001")
        assert first["status"] == second["status"] == "completed"
        assert first["attempt"] == 2 and first["global_step"] == second["global_step"] == 8192  # continued
        assert SweepStore(tmp_path).get(sweep_id)["outcome"] == "completed"
    finally:
        again.shutdown()
