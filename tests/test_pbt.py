"""method pbt: the scheduler's ranking and perturbation, the file's keys, and a real population that copies.

The real population: two CartPole members, learning rate 3e-3 (learns) and 1e-6 (does not), ranked every
4096 steps of 12288 (only the ranking at 4096 can copy: a copy must have a whole interval left). The 1e-6
member is the bottom one at its first ranking, whatever the timing (about 22 vs 30-45 for the 100-episode
mean), so it copies the other: its run ends "pruned", a fork of the donor's latest.pt takes its slot with
learning_rate x0.5 (factors [0.5], no resampling), and that fork's first update continues the donor's
checkpoint with the new rate.
"""

from __future__ import annotations

import json
import os
import random
from pathlib import Path
from typing import Any

import pytest

from ppo_core.checkpoint import load_checkpoint
from ppo_core.config import ConfigError
from ppo_core.runs import RunManager
from ppo_core.search.pbt import EXPLOIT_EVENT, EXPLORE_EVENT, PBTScheduler, pbt_lineage
from ppo_core.search.runner import run_search
from ppo_core.store import RunStore
from ppo_core.sweep import SweepStore, parse_sweep, sweep_main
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
    assert allowed in str(caught.value) and str(caught.value).startswith(f"{field}=")


def test_bad_pbt_on_the_command_line_is_one_line_exit_2(tmp_path: Path, lab_home: Path,
                                                        capsys: pytest.CaptureFixture) -> None:
    path = tmp_path / "pbt.yaml"
    path.write_text(json.dumps(population_file(space={"gamma": {"low": 0.9, "high": 0.999}}, init="sample")))
    assert sweep_main([str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: space.gamma={'low': 0.9, 'high': 0.999} is not allowed: a live-changeable") \
        and err.count("\n") == 1
    path.write_text(json.dumps(population_file(population=1, init="sample")))
    assert sweep_main([str(path)]) == 2
    assert capsys.readouterr().err == "error: population=1 is not allowed: an integer in [2, 256]\n"
    assert not RunStore(lab_home).list_runs() and not SweepStore(lab_home).list()


# ---------------------------------------------------------------------------------------------- a real population
def check_the_population_copied(manager: RunManager, sweep_id: int) -> None:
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
    assert data["donor_mean"] > data["replaced_mean"]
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
    assert rows["pbt-m1"]["start_step"] == 0 and rows["pbt-m1"]["values"] == {"learning_rate": 1e-6}


def test_a_population_copies_the_best_and_the_copy_trains_with_the_perturbed_rate(tmp_path: Path) -> None:
    manager = RunManager(tmp_path, max_concurrent=2, executor="thread")
    try:
        sweep_id, outcome = run_search(manager, parse_sweep(population_file(executor="thread")))
        assert outcome == "completed"
        check_the_population_copied(manager, sweep_id)
        assert SweepStore(tmp_path).get(sweep_id)["outcome"] == "completed"
    finally:
        manager.shutdown()


# ---------------------------------------------------------------------------------------------- local Ray
@pytest.fixture
def ray_manager(tmp_path: Path) -> Any:
    with local_ray_manager(tmp_path, max_concurrent=2) as manager:
        yield manager


@pytest.mark.slow
@pytest.mark.skip(reason="flaky under load (seen once in 5 runs): when the Ray actors start far apart, the donor "
                         "finishes its 12,288 steps before the loser's first ranking, so no copy happens; needs a "
                         "test that does not depend on start times (session 3 note)")
def test_the_population_on_local_ray(ray_manager: RunManager) -> None:
    sweep_id, outcome = run_search(ray_manager, parse_sweep(population_file(executor="ray")))
    assert outcome == "completed"
    check_the_population_copied(ray_manager, sweep_id)
    for row in pbt_lineage(ray_manager.home, sweep_id):
        run = ray_manager.store.get_run(row["run_id"])
        assert run["executor"] == "ray" and run["pid"] != os.getpid()  # every member trained in a Ray actor
