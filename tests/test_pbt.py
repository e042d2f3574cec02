"""method pbt: the scheduler's ranking and perturbation, the file's keys, and a real population that copies.

The real population: two CartPole members, learning rate 3e-3 (learns) and 1e-6 (does not), ranked every
4096 steps. The 1e-6 member is the bottom one at its first ranking (about 22 vs 30-45 for the 100-episode
mean once the other has trained 4096 steps; a ranking waits until both members have a score and the donor's
latest.pt has reached the ranking's step), so it copies the other with learning_rate x0.5 (factors [0.5], no
resampling). Where the executor can load weights into a running trainer (worker processes, threads, Ray) the
copy happens in the member's own run: its next update starts from the donor's checkpoint (checked through the
hash of the weights the trainer holds right after the load, against the donor file's) with its own step count.
Otherwise (forced here with ``can_load_weights`` False) its run ends "pruned" and a fork of the donor's
latest.pt takes its slot, whose first update continues the donor's checkpoint with the new rate.
"""

from __future__ import annotations

import json
import os
import random
import time
from pathlib import Path
from typing import Any

import pytest

from ppo_core.config.values import ConfigError
from ppo_core.runs.manager import RunManager
from ppo_core.search.cli import sweep_main
from ppo_core.search.pbt import EXPLOIT_EVENT, EXPLORE_EVENT, PBTRunner, PBTScheduler, pbt_lineage
from ppo_core.search.records import SweepStore
from ppo_core.search.runner import run_search
from ppo_core.search.spec import parse_sweep
from ppo_core.sharing.policy import Policy
from ppo_core.store.checkpoint import load_checkpoint
from ppo_core.store.run_store import RunStore
from ppo_core.training.weights import parameters_sha256
from tests.local_ray import local_ray_manager

CARTPOLE = {"anneal_lr": False, "checkpoint_every": 1, "checkpoint_history_every": None}


def population_file(**extra: Any) -> dict[str, Any]:
    return {"name": "pbt", "method": "pbt", "preset": "cartpole", "config": dict(CARTPOLE), "budget": 12288,
            "population": 2, "interval": 4096, "space": {"learning_rate": {"low": 1e-6, "high": 1e-2, "log": True}},
            "init": [{"learning_rate": 3e-3}, {"learning_rate": 1e-6}], "factors": [0.5],
            "resample_probability": 0.0, **extra}


# ---------------------------------------------------------------------------------------------- the scheduler
def scheduler(**extra: Any) -> PBTScheduler:
    data = population_file(population=4, **extra)
    data.pop("init")
    return PBTScheduler(parse_sweep(data).pbt, random.Random(0))


def test_quantiles_take_the_bottom_and_top_fraction_at_most_half_each() -> None:
    assert scheduler().quantiles({0: 5.0, 1: 1.0, 2: 9.0, 3: 3.0}) == ([1], [2])  # ceil(4 x 0.25) = 1
    assert scheduler(fraction=0.5).quantiles({0: 5.0, 1: 1.0, 2: 9.0, 3: 3.0}) == ([1, 3], [0, 2])
    assert scheduler(fraction=0.5).quantiles({0: 5.0, 1: 1.0, 2: 9.0}) == ([1], [2])  # 3 members: one each
    assert scheduler().quantiles({0: 5.0}) == ([], [])  # one scored member: nobody to copy
    assert scheduler().quantiles({0: 2.0, 1: 2.0}) == ([0], [1])  # ties broken by slot, deterministically


def test_explore_multiplies_by_a_factor_clips_to_the_space_or_resamples() -> None:
    space = {"learning_rate": {"low": 1e-4, "high": 1e-2, "log": True}, "clip_coef": [0.1, 0.2, 0.3],
             "ent_coef": {"low": 0.0, "high": 0.1}}
    explorer = scheduler(space=space, factors=[0.8, 1.25])
    seen = set()
    for _ in range(40):
        values, how = explorer.explore({"learning_rate": 1e-3, "clip_coef": 0.2, "ent_coef": 0.05})
        assert values["learning_rate"] in (pytest.approx(8e-4), pytest.approx(1.25e-3))
        assert how["learning_rate"] in ("x0.8", "x1.25") and how["ent_coef"] in ("x0.8", "x1.25")
        assert (values["clip_coef"], how["clip_coef"]) in ((0.1, "choice -1"), (0.3, "choice +1"))
        seen.add(how["learning_rate"])
    assert seen == {"x0.8", "x1.25"}
    values, how = explorer.explore({"learning_rate": 9.9e-3, "clip_coef": 0.3, "ent_coef": 0.0})
    if how["learning_rate"] == "x1.25 (clipped)":
        assert values["learning_rate"] == 1e-2  # kept inside the space
    resampler = scheduler(space=space, resample_probability=1.0)
    values, how = resampler.explore({"learning_rate": 1e-3, "clip_coef": 0.2, "ent_coef": 0.05})
    assert set(how.values()) == {"resampled"} and 1e-4 <= values["learning_rate"] <= 1e-2
    # deterministic for a seeded generator
    again = [PBTScheduler(explorer.settings, random.Random(7)).explore({"learning_rate": 1e-3, "clip_coef": 0.2,
                                                                        "ent_coef": 0.05}) for _ in range(2)]
    assert again[0] == again[1]


# ---------------------------------------------------------------------------------------------- the runner's rules
class FakeStore:
    """The few store reads and writes PBTRunner.poll makes, over dicts the test sets."""

    def __init__(self) -> None:
        self.runs: dict[int, dict[str, Any]] = {}
        self.latest: dict[int, int] = {}
        self.events: list[tuple[int, str, int, dict[str, Any]]] = []

    def get_run(self, run_id: int) -> dict[str, Any]:
        return self.runs[run_id]

    def checkpoints(self, run_id: int) -> list[dict[str, Any]]:
        return ([{"kind": "latest", "exists": True, "global_step": self.latest[run_id]}]
                if run_id in self.latest else [])

    def record_event(self, run_id: int, kind: str, message: str, step: int, data: dict[str, Any]) -> None:
        self.events.append((run_id, kind, step, data))


class FakeManager:
    """Answers every weight load at once, as a trainer at its next update boundary would."""

    def __init__(self, home: Path, loads: bool = True) -> None:
        self.home, self.store, self.loads, self.requests = home, FakeStore(), loads, []

    def can_load_weights(self, run_id: int) -> bool:
        return self.loads and self.store.runs[run_id]["status"] == "running"

    def load_weights(self, run_id: int, checkpoint: Path, changes: dict[str, Any], data: dict[str, Any]) -> dict:
        self.requests.append((run_id, Path(checkpoint).parent.name, changes))
        return {"id": len(self.requests), "checkpoint": checkpoint}

    def load_outcome(self, request_id: int) -> dict[str, Any]:
        run_id = self.requests[request_id - 1][0]
        return {"kind": "weights_loaded", "global_step": self.store.runs[run_id]["global_step"],
                "data": {"checkpoint_step": 4096, "checkpoint_mean": 40.0, "weights_sha256": "x"}}


def fake_population(tmp_path: Path, loads: bool = True) -> tuple[PBTRunner, FakeManager]:
    from ppo_core.search.pbt import Member

    manager = FakeManager(tmp_path, loads)
    spec = parse_sweep(population_file())
    runner = PBTRunner(manager, spec, 1, log=lambda line: None)
    for slot, lr in ((0, 3e-3), (1, 1e-6)):
        manager.store.runs[10 + slot] = {"name": f"pbt-m{slot}", "status": "running", "global_step": 0,
                                         "last_mean_return": None}
        runner.members[slot] = Member(slot, 10 + slot, {"learning_rate": lr}, next_decision=4096)
    return runner, manager


def test_a_ranking_waits_for_every_training_member_to_have_a_score(tmp_path: Path) -> None:
    runner, manager = fake_population(tmp_path)
    runs = manager.store.runs
    runs[11].update(global_step=6000, last_mean_return=20.0)  # the loser is far ahead; the donor started late
    runner.poll()
    assert runner.members[1].next_decision == 4096 and not manager.requests  # not consumed: ranked later
    runs[10].update(global_step=2048, last_mean_return=25.0)
    manager.store.latest[10] = 2048
    runner.poll()
    assert runner.members[1].next_decision == 4096 and not manager.requests  # the donor's latest is behind
    runs[10].update(global_step=4352)
    manager.store.latest[10] = 4352
    runs[11].update(global_step=7168)
    runner.poll()
    assert manager.requests == [(11, "pbt-m0", {"learning_rate": pytest.approx(1.5e-3)})]
    member = runner.members[1]
    assert (member.run_id, member.generation, member.values) == (11, 1, {"learning_rate": pytest.approx(1.5e-3)})
    assert member.next_decision == 8192  # its own step count goes on
    kinds = [(run_id, kind, step) for run_id, kind, step, _ in manager.store.events]
    assert kinds == [(11, EXPLOIT_EVENT, 7168), (11, EXPLORE_EVENT, 7168)]


def test_a_donor_in_its_last_interval_is_copied_in_process_but_not_forked(tmp_path: Path) -> None:
    """The old flake: the donor had finished its budget before the loser's first ranking. A fork would
    continue the donor's step count with nothing left to train; an in-process copy keeps the loser's."""
    for loads in (True, False):
        runner, manager = fake_population(tmp_path / str(loads), loads)
        manager.store.runs[10].update(status="completed", global_step=12288, last_mean_return=45.0)
        manager.store.latest[10] = 12288
        manager.store.runs[11].update(global_step=4352, last_mean_return=20.0)
        runner.poll()
        assert bool(manager.requests) is loads and runner.exploits == int(loads)


# ---------------------------------------------------------------------------------------------- the file
@pytest.mark.parametrize(("extra", "field", "allowed"), [
    ({"population": 1, "init": "sample"}, "population", "an integer in [2, 256]"),
    ({"space": {"num_envs": {"low": 4, "high": 16}}}, "space.num_envs",
     "a live-changeable hyperparameter: one of learning_rate, ent_coef, clip_coef, target_kl"),
    ({"space": {"learnin_rate": [1e-3]}}, "learnin_rate", "did you mean learning_rate"),
    ({"space": {"ent_coef": {"low": 0.0, "high": 20.0}}, "init": "config"}, "space.ent_coef.high",
     "ent_coef is declared a number in [0, 10]"),
    ({"interval": 12288}, "interval", "fewer env steps than the budget"),
    ({"max_concurrent": 1}, "max_concurrent", "an integer >= population (2)"),
    ({"fraction": 0.75}, "fraction", "a number in (0, 0.5]"),
    ({"factors": [0.8, -1]}, "factors", "a non-empty list of positive numbers"),
    ({"resample_probability": 2}, "resample_probability", "a number in [0, 1]"),
    ({"init": "random"}, "init", "sample (each member's values drawn from space), config"),
    ({"init": [{"learning_rate": 3e-3}, {"learning_rate": 0.5}]}, "init[1].learning_rate", "inside the space"),
    ({"seeds": [0, 1, 2]}, "seeds", "one seed per member: 2 distinct seeds"),
    ({"trials": 4}, "trials", "only with method random or optuna"),
    ({"pruner": "median"}, "pruner", "only with method optuna"),
])
def test_bad_pbt_files_name_the_key_and_what_is_allowed(extra: dict[str, Any], field: str, allowed: str) -> None:
    with pytest.raises(ConfigError) as caught:
        parse_sweep(population_file(**extra))
    assert caught.value.field_name == field
    # A key that has no place there is named alone (its value is not quoted); a known key with its wrong value.
    prefix = f"{field} is not allowed: " if field in MISPLACED_KEYS else f"{field}="
    assert allowed in str(caught.value) and str(caught.value).startswith(prefix)


#: The cases above whose key is itself the mistake (not live-changeable, a typo, a key of another method).
MISPLACED_KEYS = ("space.num_envs", "learnin_rate", "trials", "pruner")


def test_bad_pbt_on_the_command_line_is_one_line_exit_2(tmp_path: Path, lab_home: Path,
                                                        capsys: pytest.CaptureFixture) -> None:
    path = tmp_path / "pbt.yaml"
    path.write_text(json.dumps(population_file(space={"gamma": {"low": 0.9, "high": 0.999}}, init="sample")))
    assert sweep_main([str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: space.gamma (in {path}) is not allowed: a live-changeable") \
        and err.count("\n") == 1 and "0.999" not in err
    path.write_text(json.dumps(population_file(population=1, init="sample")))
    assert sweep_main([str(path)]) == 2
    assert capsys.readouterr().err == "error: population=1 is not allowed: an integer in [2, 256]\n"
    assert not RunStore(lab_home).list_runs() and not SweepStore(lab_home).list()


# ---------------------------------------------------------------------------------------------- a real population
def check_the_population_forked(manager: RunManager, sweep_id: int) -> None:
    store = manager.store
    lineage = pbt_lineage(manager.home, sweep_id)
    by_name = {row["name"]: row for row in lineage}
    assert set(by_name) == {"pbt-m0", "pbt-m1", "pbt-m1-g1"}, [r["name"] for r in lineage]
    donor, loser, copy = (store.find_run(n) for n in ("pbt-m0", "pbt-m1", "pbt-m1-g1"))
    assert donor["status"] == "completed" and donor["config"]["learning_rate"] == 3e-3
    assert loser["status"] == "pruned" and loser["message"].startswith("replaced by PBT at step ")
    assert "it continues from member 0's weights" in loser["message"] and loser["global_step"] < 12288
    assert copy["status"] == "completed" and copy["global_step"] == 12288
    assert copy["parent_run_id"] == donor["id"] and copy["parent_checkpoint"] == "latest"  # the lineage

    [exploit] = store.events(copy["id"], kinds=(EXPLOIT_EVENT,))
    [explore] = store.events(copy["id"], kinds=(EXPLORE_EVENT,))
    data = exploit["data"]
    assert (data["member"], data["donor_member"], data["donor_run_id"], data["replaced_run_id"]) == (
        1, 0, donor["id"], loser["id"])
    assert data["donor_mean"] > data["replaced_mean"] and data["mode"] == "fork"
    assert explore["data"]["changes"] == {"learning_rate": pytest.approx(1.5e-3)}
    assert explore["data"]["previous"] == {"learning_rate": 3e-3}
    assert explore["data"]["how"] == {"learning_rate": "x0.5"}

    # The copy's first update starts from the donor's checkpoint (weights, optimiser, step count) ...
    copied = load_checkpoint(manager.home / "pbt-m1-g1" / "forked_from.pt")
    assert copied["global_step"] == data["donor_step"] == exploit["global_step"] and copied["global_step"] >= 4096
    assert copied["config"]["learning_rate"] == 3e-3 and copied["config"]["seed"] == donor["config"]["seed"]
    [resumed] = store.events(copy["id"], kinds=("resumed",))
    assert resumed["data"]["step"] == copied["global_step"]
    metrics = store.metrics(copy["id"])
    assert metrics[0]["update"] == copied["update"] + 1
    assert metrics[0]["global_step"] == copied["global_step"] + 256  # one CartPole batch further
    # ... and trains with the perturbed value: the trainer's own record of the rate each update used.
    assert [m["learning_rate"] for m in metrics] == [pytest.approx(1.5e-3)] * len(metrics)
    assert copy["config"]["learning_rate"] == pytest.approx(1.5e-3)

    rows = {r["name"]: r for r in lineage}
    assert rows["pbt-m1-g1"]["start_step"] == copied["global_step"] and rows["pbt-m1-g1"]["member"] == 1
    assert rows["pbt-m1-g1"]["parent_run_id"] == donor["id"] and rows["pbt-m1-g1"]["generation"] == 1
    assert rows["pbt-m1-g1"]["mode"] == "fork" and rows["pbt-m1"]["mode"] == "start"
    assert rows["pbt-m1"]["start_step"] == 0 and rows["pbt-m1"]["values"] == {"learning_rate": 1e-6}
    assert rows["pbt-m1"]["status"] == "pruned"


def check_the_population_copied_in_process(manager: RunManager, sweep_id: int, budget: int) -> None:
    """The 1e-6 member copied the 3e-3 one inside its own run: same run id and name, its own step count."""
    store = manager.store
    donor, member = store.find_run("pbt-m0"), store.find_run("pbt-m1")
    assert [r["name"] for r in store.list_runs()] == ["pbt-m1", "pbt-m0"]  # no new run: no fork
    assert member["status"] != "pruned" and member["config"]["learning_rate"] == pytest.approx(1.5e-3)

    [exploit] = store.events(member["id"], kinds=(EXPLOIT_EVENT,))
    [explore] = store.events(member["id"], kinds=(EXPLORE_EVENT,))
    data = exploit["data"]
    assert (data["member"], data["donor_member"], data["donor_run_id"], data["replaced_run_id"], data["mode"]) == (
        1, 0, donor["id"], member["id"], "in_process")
    assert data["donor_mean"] > data["replaced_mean"] and data["replaced_values"] == {"learning_rate": 1e-6}
    assert data["generation"] == 1 and data["donor_step"] >= 4096
    assert explore["data"]["changes"] == {"learning_rate": pytest.approx(1.5e-3)}
    assert explore["data"]["previous"] == {"learning_rate": 3e-3}
    assert explore["data"]["how"] == {"learning_rate": "x0.5"}

    # The trainer's answer: it loaded the donor's latest.pt as copied at the decision, and the weights in its
    # memory right after the load hash like that file's (the trainer ran in another process: the hash is
    # what crosses over).
    [loaded] = store.events(member["id"], kinds=("weights_loaded",))
    assert loaded["data"]["request_id"] == data["request_id"] and loaded["global_step"] == exploit["global_step"]
    copied = load_checkpoint(data["checkpoint"])
    assert Path(data["checkpoint"]).parent == manager.home / "pbt-m1" / "loads"
    assert copied["global_step"] == data["donor_step"] == loaded["data"]["checkpoint_step"]
    assert copied["config"]["learning_rate"] == 3e-3 and copied["config"]["seed"] == donor["config"]["seed"]
    policy = Policy.from_checkpoint(copied)
    assert loaded["data"]["weights_sha256"] == parameters_sha256(policy.actor, policy.critic) == data["weights_sha256"]
    # ... at an update boundary of the member's own run, which kept its step count: the next update is one
    # batch further and trains with the perturbed value (the trainer's own record of each update's rate).
    at = loaded["global_step"]
    assert at >= 4096 and at % 256 == 0
    metrics = store.metrics(member["id"])
    before = [m for m in metrics if m["global_step"] <= at]
    after = [m for m in metrics if m["global_step"] > at]
    assert before[-1]["global_step"] == at and after and after[0]["global_step"] == at + 256
    assert [m["learning_rate"] for m in before] == [pytest.approx(1e-6)] * len(before)
    assert [m["learning_rate"] for m in after] == [pytest.approx(1.5e-3)] * len(after)
    assert [m["update"] for m in metrics] == list(range(1, len(metrics) + 1))  # one curve, no restart

    member_row = next(r for r in SweepStore(manager.home).runs(sweep_id) if r["id"] == member["id"])
    assert member_row["params"] == {"learning_rate": pytest.approx(1.5e-3)} and member_row["generation"] == 1
    rows = [r for r in pbt_lineage(manager.home, sweep_id) if r["member"] == 1]
    assert [(r["run_id"], r["mode"], r["generation"], r["donor_member"]) for r in rows] == [
        (member["id"], "start", 0, None), (member["id"], "in_process", 1, 0)]
    assert rows[0]["values"] == {"learning_rate": 1e-6} and rows[0]["status"] == "copied"
    assert rows[0]["end_step"] == rows[1]["start_step"] == at and rows[1]["parent_run_id"] == donor["id"]
    assert rows[1]["values"] == {"learning_rate": pytest.approx(1.5e-3)}
    assert rows[1]["donor_step"] == copied["global_step"]
    assert rows[1]["end_step"] == store.get_run(member["id"])["global_step"] <= budget


@pytest.mark.slow
def test_a_population_copies_the_best_in_the_members_own_worker_process(tmp_path: Path,
                                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    manager = RunManager(tmp_path, max_concurrent=2, executor="process")
    try:
        sweep_id, outcome = run_search(manager, parse_sweep(population_file(executor="process")))
        assert outcome == "completed"
        check_the_population_copied_in_process(manager, sweep_id, 12288)
        assert manager.store.find_run("pbt-m1")["global_step"] == 12288  # its own budget, to the end
        assert SweepStore(tmp_path).get(sweep_id)["outcome"] == "completed"
    finally:
        manager.shutdown()
    check_the_sweeps_page_draws_the_lineage(tmp_path, sweep_id, monkeypatch)


def check_the_sweeps_page_draws_the_lineage(home: Path, sweep_id: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """The Sweeps page of that population: the lineage tree has a bar per generation (member 1's two in one
    run, joined where it copied, with an arrow from member 0) and the table lists the in-process copy."""
    from streamlit.testing.v1 import AppTest

    from ppo_core.runs.manager import _managers

    monkeypatch.setenv("PPO_LAB_HOME", str(home))
    try:
        at = AppTest.from_file(str(Path(__file__).resolve().parents[1] / "app.py"), default_timeout=90).run()
        at.switch_page("pages/5_Sweeps.py")
        at.query_params["sweep"] = str(sweep_id)
        at.run()
        assert not at.exception, [e.value for e in at.exception]
        assert {m.label: m.value for m in at.metric}["copies (exploits)"] == "1"
        lineage = json.loads(at.get_by_key("pbt_lineage_chart").proto.spec)
        bars = [(t["y"], t["x"]) for t in lineage["data"]]
        member = RunStore(home).find_run("pbt-m1")
        [loaded] = RunStore(home).events(member["id"], kinds=("weights_loaded",))
        at_step = loaded["global_step"]
        assert sorted(bars) == sorted([([0, 0], [0, 12288]), ([1, 1], [0, at_step]), ([1, 1], [at_step, 12288])])
        arrows = [a for a in lineage["layout"]["annotations"] if a.get("showarrow")]
        assert [(a["x"], a["y"], a["ay"]) for a in arrows] == [(at_step, 1, 0)]  # from member 0's row, at the copy
        curves = json.loads(at.get_by_key("pbt_curves_chart").proto.spec)
        assert len([t for t in curves["data"] if t.get("x")]) == 2  # one curve per run, not per generation
        [table] = [d for d in at.dataframe if "copied member" in d.value.columns]  # the table of copies
        rows = table.value.to_dict("records")
        assert len(rows) == 1 and rows[0]["run"] == "pbt-m1" and rows[0]["how"] == "in its own process"
        assert rows[0]["copied member"] == 0 and rows[0]["step"] == at_step and rows[0]["generation"] == 1
    finally:
        page_manager = _managers.get(home.resolve())
        if page_manager is not None:
            page_manager.shutdown(timeout=20)


@pytest.mark.slow
def test_a_population_that_cannot_load_in_process_forks_the_best(tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(RunManager, "can_load_weights", lambda self, run_id: False)  # an executor that cannot
    manager = RunManager(tmp_path, max_concurrent=2, executor="thread")
    try:
        sweep_id, outcome = run_search(manager, parse_sweep(population_file(executor="thread")))
        assert outcome == "completed"
        check_the_population_forked(manager, sweep_id)
        assert SweepStore(tmp_path).get(sweep_id)["outcome"] == "completed"
    finally:
        manager.shutdown()


# ---------------------------------------------------------------------------------------------- local Ray
@pytest.fixture
def ray_manager(tmp_path: Path) -> Any:
    with local_ray_manager(tmp_path, max_concurrent=2) as manager:
        yield manager


@pytest.mark.slow
def test_the_population_on_local_ray(ray_manager: RunManager) -> None:
    """Real training on local Ray, independent of when Ray starts each actor: the budget is far beyond what
    the test waits for (neither member can finish before the other has been ranked), the runner's own poll
    is driven here until the first copy, and a ranking waits for both members' scores and the donor's
    checkpoint; then both runs are stopped."""
    budget = 400 * 256
    spec = parse_sweep(population_file(executor="ray", budget=budget))
    sweeps = SweepStore(ray_manager.home)
    sweep_id = sweeps.create(spec)
    runner = PBTRunner(ray_manager, spec, sweep_id, log=lambda line: None)
    runner.start()
    deadline = time.monotonic() + 300
    while runner.exploits == 0:
        assert time.monotonic() < deadline, "no copy within 300 s"
        assert runner.poll(), "the population ended before a copy"
        time.sleep(0.2)
    for member in runner.members.values():
        ray_manager.stop(member.run_id)
    for member in runner.members.values():
        assert ray_manager.wait(member.run_id, 120)["status"] == "stopped"
    check_the_population_copied_in_process(ray_manager, sweep_id, budget)
    for row in pbt_lineage(ray_manager.home, sweep_id):
        run = ray_manager.store.get_run(row["run_id"])
        assert run["executor"] == "ray" and run["pid"] != os.getpid()  # every member trained in a Ray actor
