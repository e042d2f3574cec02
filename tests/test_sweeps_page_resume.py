"""The Sweeps page's "Resume sweep" button for an Optuna study whose runner was killed (AppTest, real runners).

A study's runner process is SIGKILLed while its first trial trains (nothing gets closed: the trial stays
RUNNING in Optuna's storage and its run "running" in the store). The page then says the runner is not running
and offers "Resume sweep"; clicking it starts a new runner (``python -m ppo_core sweep FILE --resume``), which
closes the dead runner's trial, re-queues its values so the same run resumes from its latest.pt, and finishes
the study: no trial is left running, and the page shows the runner finished.
"""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import optuna
import pytest

from ppo_core.search.optuna_search import load_study
from ppo_core.search.records import SweepStore
from ppo_core.store.run_store import RunStore
from tests.test_optuna_search import kill_a_sweep_runner_mid_trial
from tests.waiting import wait_until

pytestmark = pytest.mark.slow  # a sweep runner process killed and resumed

REPO_ROOT = Path(__file__).resolve().parents[1]
TrialState = optuna.trial.TrialState


def study_file() -> dict:
    return {"name": "opt", "method": "optuna", "preset": "cartpole", "budget": 8192, "executor": "thread",
            "config": {"anneal_lr": False, "checkpoint_every": 1, "checkpoint_history_every": None,
                       "target_return": None},
            "space": {"learning_rate": [3e-3, 1e-3]}, "trials": 2, "report_every": 1024, "pruner": "none",
            "sampler": "random", "max_concurrent": 1}


def kill_a_runner_mid_trial(home: Path) -> None:
    path = home / "opt-file.json"
    path.write_text(json.dumps(study_file()))
    kill_a_sweep_runner_mid_trial(home, path)


def test_resume_sweep_on_the_page_continues_a_study_whose_runner_was_killed(home: Path) -> None:
    from streamlit.testing.v1 import AppTest

    kill_a_runner_mid_trial(home)
    sweep = SweepStore(home).find("opt")
    killed = RunStore(home).find_run("opt-t000")
    assert killed["status"] == "running" and sweep["finished"] is None  # as the dead runner left them
    assert load_study(home, "opt").trials[0].state == TrialState.RUNNING

    at = AppTest.from_file(str(REPO_ROOT / "app.py"), default_timeout=90).run()
    at.switch_page("pages/5_Sweeps.py")
    at.query_params["sweep"] = str(sweep["id"])
    at.run()
    assert not at.exception, [e.value for e in at.exception]
    assert any("runner is not running" in str(w.value) for w in at.warning)
    new_runner = None
    try:
        at.button(key="sweep_resume").click().run()  # starts the runner and waits until it has taken over
        assert not at.exception and not at.error, [e.value for e in (*at.exception, *at.error)]
        new_runner = SweepStore(home).find("opt")["runner_pid"]
        assert new_runner not in (None, sweep["runner_pid"], os.getpid())
        assert (home / "sweeps" / "opt.json").is_file()  # the file the page wrote for the new runner

        def finished() -> dict | None:
            row = SweepStore(home).find("opt")
            return row if row["finished"] is not None else None

        done = wait_until(finished, "the resumed study to finish", timeout=240)
        assert done["outcome"] == "completed", (home / "sweeps" / "opt.log").read_text()[-2000:]
        trials = load_study(home, "opt").trials
        assert TrialState.RUNNING not in [t.state for t in trials]
        assert [t.state for t in trials] == [TrialState.FAIL, TrialState.COMPLETE, TrialState.COMPLETE]
        assert trials[0].user_attrs["superseded"] is True and trials[1].params == trials[0].params
        resumed = RunStore(home).get_run(trials[1].user_attrs["run_id"])
        assert resumed["id"] == killed["id"] and resumed["status"] == "completed"  # the same run went on
        assert resumed["global_step"] == 8192 and RunStore(home).events(killed["id"], kinds=("resumed",))

        at.run()
        assert not at.exception, [e.value for e in at.exception]
        assert any(c.value.startswith("Runner finished: **completed**") for c in at.caption)
        assert not [b for b in at.button if b.key == "sweep_resume"]  # nothing left to resume
    finally:
        if new_runner is not None and SweepStore(home).find("opt")["finished"] is None:  # a failed test's runner
            try:
                os.kill(new_runner, signal.SIGTERM)
            except ProcessLookupError:
                pass
