"""method pbt: population-based training on top of ordinary runs, weight loads, forks and prunes.

A population of N members trains side by side (each member a run). Every ``interval`` env steps of a
member, the members are ranked by their recent 100-episode training mean (once every training member has
one); a member in the bottom ``fraction`` exploits a member of the top fraction (once that donor's latest
checkpoint has reached the same step, and unless the loser has less than an interval left). Its live
hyperparameters become the donor's explored: each one multiplied by a factor drawn from ``factors`` (or
moved to a neighbouring choice), or resampled from ``space`` with ``resample_probability``, then kept inside
``space``.

How the copy happens, where the executor allows it (process, thread, local or remote Ray): in the loser's
own process. ``RunManager.load_weights`` asks its trainer to load the donor's latest checkpoint (weights,
optimiser, normalisers) at its next update boundary and apply the explored values; the run keeps its id,
step count, RNG and budget, and its trainer answers with a ``weights_loaded`` event (or ``load_rejected``).
Otherwise (a run that cannot load, a refused or untaken load): the loser's run is stopped ("pruned", with
the reason) and replaced by a fork of the donor's latest checkpoint (step count included; lineage = the
fork's parent_run_id). Either way the copy is an event pair on the member's run (``pbt_exploit`` with the
donor member / run / step / mean and ``mode`` in_process | fork, ``pbt_explore`` with the values and how
they moved), so Live marks them; the sweep's member row takes the new values and generation, and
``pbt_lineage`` draws one segment per generation.

Why our own small scheduler instead of a library's: Ray Tune's PBT drives Tune trials (its own trainables,
checkpoints and resources), not runs of a RunManager; what PBT adds on top of runs is the ranking and the
perturbation below, kept pure and tested on its own.
"""

from __future__ import annotations

import math
import random
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ppo_core.common.paths import run_dir
from ppo_core.common.records import ACTIVE_STATUSES
from ppo_core.runs.manager import FORKED_CHECKPOINT_NAME, RunError
from ppo_core.search.records import SweepStore
from ppo_core.search.spec import PBTSettings, RandomParam, SweepSpec, describe_params
from ppo_core.store.checkpoint import load_checkpoint
from ppo_core.store.run_store import RunStore

EXPLOIT_EVENT = "pbt_exploit"
EXPLORE_EVENT = "pbt_explore"
POLL_SECONDS = 0.5
LOAD_TIMEOUT_S = 120.0  # how long a member may take to reach its next update boundary and answer a weight load
LOAD_POLL_SECONDS = 0.1

Log = Callable[[str], None]


# ---------------------------------------------------------------------- the scheduler (pure)
class PBTScheduler:
    """Who copies whom, and how the copied values are perturbed. Deterministic for a given ``rng``."""

    def __init__(self, settings: PBTSettings, rng: random.Random) -> None:
        self.settings = settings
        self.rng = rng

    def initial_values(self, slot: int, base_values: dict[str, Any]) -> dict[str, Any]:
        """A first member's live values: drawn from the space (init sample), the base config's (init config), or
        the file's for this member (the fields it does not name drawn from the space)."""
        init = self.settings.init
        if init == "config":
            return {name: base_values[name] for name in self.settings.space}
        given = init[slot] if isinstance(init, tuple) else {}
        return {name: given[name] if name in given else param.sample(self.rng)
                for name, param in self.settings.space.items()}

    def quantiles(self, scores: dict[int, float]) -> tuple[list[int], list[int]]:
        """(bottom, top) member slots by score: ceil(N * fraction) each, at most half of the members each."""
        ranked = sorted(scores, key=lambda slot: (scores[slot], slot))
        count = min(math.ceil(len(ranked) * self.settings.fraction), len(ranked) // 2)
        if count == 0:
            return [], []
        return ranked[:count], ranked[-count:]

    def choose_donor(self, top: list[int]) -> int:
        return self.rng.choice(sorted(top))

    def explore(self, values: dict[str, Any]) -> tuple[dict[str, Any], dict[str, str]]:
        """The perturbed copy of ``values`` and, per field, how: "x1.25", "resampled", "choice +1", "(clipped)"."""
        out: dict[str, Any] = {}
        how: dict[str, str] = {}
        for name, param in self.settings.space.items():
            value = values.get(name)
            if value is None or self.rng.random() < self.settings.resample_probability:
                out[name], how[name] = param.sample(self.rng), "resampled"
            elif param.choices is not None:
                out[name], how[name] = self._neighbour(param, value)
            else:
                factor = self.rng.choice(self.settings.factors)
                raw = float(value) * factor
                out[name] = param.clip(raw)
                how[name] = f"x{factor:g}" + (" (clipped)" if out[name] != (round(raw) if param.is_int else raw)
                                               else "")
        return out, how

    def _neighbour(self, param: RandomParam, value: Any) -> tuple[Any, str]:
        assert param.choices is not None
        choices = list(param.choices)
        index = choices.index(value) if value in choices else 0
        shift = self.rng.choice((-1, 1))
        moved = min(max(index + shift, 0), len(choices) - 1)
        return choices[moved], f"choice {'+' if shift > 0 else '-'}1"


# ---------------------------------------------------------------------- the runner
@dataclass
class Member:
    """A slot of the population and the run that currently fills it."""

    slot: int
    run_id: int
    values: dict[str, Any]
    next_decision: int  # the member's env step at which it is ranked next
    generation: int = 0  # how many times this slot copied another member


@dataclass
class PBTRunner:
    """Drives one population: starts it, ranks it every interval, replaces the losers by perturbed copies."""

    manager: Any  # RunManager
    spec: SweepSpec
    sweep_id: int
    log: Log = print
    members: dict[int, Member] = field(default_factory=dict)
    exploits: int = 0

    def __post_init__(self) -> None:
        assert self.spec.pbt is not None
        self.settings: PBTSettings = self.spec.pbt
        self.store = self.manager.store
        self.sweeps = SweepStore(self.manager.home)
        self.scheduler = PBTScheduler(self.settings, random.Random(self.settings.sample_seed))

    @property
    def budget(self) -> int:
        return self.spec.base.total_timesteps

    def start(self) -> None:
        """Launch the first members ``<sweep>-m<slot>``."""
        base_values = self.spec.base.to_dict()
        for slot, seed in enumerate(self.spec.seeds):
            values = self.scheduler.initial_values(slot, base_values)
            config = self.spec.base.replace(**values, seed=seed)
            run_id = self.manager.launch(config, name=f"{self.spec.name}-m{slot}")[0]
            self.sweeps.add_run(self.sweep_id, run_id, slot, seed, values)
            self.members[slot] = Member(slot, run_id, values, next_decision=self.settings.interval)
            self.log(f"  member {slot}: {describe_params(values)} -> run {self.spec.name}-m{slot}")

    def resume(self) -> list[int]:
        """Take the population over from a dead or interrupted runner: the newest run of each slot, resumed
        from its latest.pt if it was stopped or interrupted. Returns the resumed run ids."""
        newest: dict[int, dict[str, Any]] = {}
        counts: dict[int, int] = {}
        all_runs = self.sweeps.runs(self.sweep_id)
        for run in all_runs:
            counts[run["trial"]] = counts.get(run["trial"], 0) + 1
            if run["trial"] not in newest or run["id"] > newest[run["trial"]]["id"]:
                newest[run["trial"]] = run
        resumed = []
        # Draws after a resume must not repeat the first runner's.
        self.scheduler.rng = random.Random(self.settings.sample_seed + len(all_runs))
        for slot, run in sorted(newest.items()):
            generation = max(counts[slot] - 1, int(run.get("generation") or 0))  # forks count runs, loads don't
            step = int(run["global_step"] or 0)
            self.members[slot] = Member(slot, run["id"], dict(run["params"]), generation=generation,
                                        next_decision=(step // self.settings.interval + 1) * self.settings.interval)
            if run["status"] in ("stopped", "interrupted"):
                self.manager.resume(run["id"])
                resumed.append(run["id"])
        return resumed

    def run(self, interrupted: threading.Event) -> str:
        """Poll until every member's run has ended ("completed", or "failed" if one failed), a stop was asked
        ("stopped") or ``interrupted`` is set ("interrupted")."""
        while not interrupted.is_set():
            stopping = self.sweeps.stop_requested(self.sweep_id)
            if not self.poll(decide=not stopping):
                if stopping:
                    return "stopped"
                ended = [self.store.get_run(m.run_id)["status"] for m in self.members.values()]
                return "failed" if any(s in ("failed", "diverged", "interrupted") for s in ended) else "completed"
            interrupted.wait(POLL_SECONDS)
        return "interrupted"

    def poll(self, decide: bool = True) -> bool:
        """One round: rank the members that reached their next interval, exploit/explore the losers.
        False once no member's run is active.

        A ranking waits (the member is ranked again at the next poll) while another member is training without
        a score yet, or while the chosen donor's latest checkpoint is behind the decision step: who is at the
        bottom must not depend on when the executor happened to start each member."""
        runs = {slot: self.store.get_run(m.run_id) for slot, m in self.members.items()}
        scores = {slot: run["last_mean_return"] for slot, run in runs.items() if run["last_mean_return"] is not None}
        for slot, member in sorted(self.members.items()):
            run = runs[slot]
            if not decide or run["status"] != "running" or run["global_step"] < member.next_decision:
                continue
            if any(other != slot and other not in scores and runs[other]["status"] in ACTIVE_STATUSES
                   for other in runs):
                continue  # a member has not reported yet: rank once everyone can be ranked
            decision = member.next_decision  # however late this poll sees it, the ranking is for this step
            while member.next_decision <= run["global_step"]:
                member.next_decision += self.settings.interval
            if slot not in scores:
                continue
            bottom, top = self.scheduler.quantiles(scores)
            if slot not in bottom or decision + self.settings.interval >= self.budget:
                continue  # not a loser, or in its last interval: a copy would not train a whole interval
            donor = self.members[self.scheduler.choose_donor(top)]
            donor_step = self._latest_step(donor.run_id)
            if donor_step is None or donor_step < decision:
                member.next_decision = decision  # the donor has not got this far yet: rank again at the next poll
                continue
            in_process = self._loads_in_process(member.run_id)
            if not in_process and max(donor_step, runs[donor.slot]["global_step"]) + self.settings.interval \
                    > self.budget:
                continue  # a fork continues the donor's step count: in its last interval it would not train one
            if self._exploit(member, run, donor, scores, in_process):
                runs[slot] = self.store.get_run(self.members[slot].run_id)
        return any(self.store.get_run(m.run_id)["status"] in ACTIVE_STATUSES for m in self.members.values())

    def _loads_in_process(self, run_id: int) -> bool:
        can = getattr(self.manager, "can_load_weights", None)
        return bool(can is not None and can(run_id))

    def _latest_step(self, run_id: int) -> int | None:
        return next((int(c["global_step"]) for c in self.store.checkpoints(run_id)
                     if c["kind"] == "latest" and c["exists"]), None)

    def _exploit(self, loser: Member, loser_run: dict[str, Any], donor: Member, scores: dict[int, float],
                 in_process: bool = False) -> bool:
        """Copy ``donor`` into ``loser``'s slot with perturbed values: in the loser's own process when it can
        take a weight load, else (or when the load is refused) by pruning it and forking the donor."""
        values, how = self.scheduler.explore(donor.values)
        if in_process:
            copied = self._exploit_in_process(loser, loser_run, donor, scores, values, how)
            if copied is not None:
                return copied
            donor_step = max(self._latest_step(donor.run_id) or 0, self.store.get_run(donor.run_id)["global_step"])
            if donor_step + self.settings.interval > self.budget:
                return False  # a fork would continue the donor's step count with less than an interval to train
        return self._exploit_by_fork(loser, loser_run, donor, scores, values, how)

    def _exploit_in_process(self, loser: Member, loser_run: dict[str, Any], donor: Member, scores: dict[int, float],
                            values: dict[str, Any], how: dict[str, str]) -> bool | None:
        """The loser's trainer loads the donor's latest checkpoint at its next update and goes on with its own
        step count and budget. True: copied; False: the run ended first (nothing to copy into); None: the
        load was refused or not taken in time (the caller forks instead)."""

        donor_run = self.store.get_run(donor.run_id)
        loser_mean, donor_mean = scores[loser.slot], scores[donor.slot]
        generation = loser.generation + 1
        source = Path(run_dir(self.manager.home, donor_run["name"])) / "latest.pt"
        try:
            request = self.manager.load_weights(
                loser.run_id, source, changes=values,
                data={"pbt_member": loser.slot, "donor_member": donor.slot, "donor_run_id": donor.run_id,
                      "generation": generation})
        except (RunError, ValueError) as exc:
            self.log(f"  member {loser.slot}: no in-process copy ({exc}); forking instead")
            return None
        outcome = self._await_load(request["id"], loser.run_id)
        if outcome is None:
            if self.store.get_run(loser.run_id)["status"] != "running":
                return False  # it ended (completed, stopped) before its next update: nothing to copy into
            self.log(f"  member {loser.slot}: the weight load was not taken within {LOAD_TIMEOUT_S:.0f} s; "
                     "forking instead")
            return None
        if outcome["kind"] != "weights_loaded":
            self.log(f"  member {loser.slot}: weight load refused ({outcome['data'].get('reason')}); forking instead")
            return None
        data, at = outcome["data"], int(outcome["global_step"])
        donor_step, checkpoint_mean = int(data["checkpoint_step"]), data.get("checkpoint_mean")
        name = loser_run["name"]
        self.store.record_event(loser.run_id, EXPLOIT_EVENT,
                                f"member {loser.slot} copied member {donor.slot} (run {donor_run['name']}, its step "
                                f"{donor_step:,}, mean {donor_mean:.1f}) at step {at:,} (mean {loser_mean:.1f}), "
                                "in its own process", at,
                                {"member": loser.slot, "donor_member": donor.slot, "donor_run_id": donor.run_id,
                                 "donor_step": donor_step, "donor_mean": donor_mean, "checkpoint_mean": checkpoint_mean,
                                 "replaced_run_id": loser.run_id, "replaced_step": at, "replaced_mean": loser_mean,
                                 "replaced_values": dict(loser.values), "generation": generation,
                                 "mode": "in_process", "start_step": at, "request_id": request["id"],
                                 "checkpoint": str(request["checkpoint"]),
                                 "weights_sha256": data.get("weights_sha256")})
        self.store.record_event(loser.run_id, EXPLORE_EVENT, "explored: " + ", ".join(
            f"{k} {_fmt(donor.values.get(k))} -> {_fmt(v)} ({how[k]})" for k, v in values.items()), at,
            {"member": loser.slot, "changes": values, "previous": dict(donor.values), "how": how,
             "generation": generation})
        self.sweeps.update_member(self.sweep_id, loser.run_id, values, generation)
        self.members[loser.slot] = Member(loser.slot, loser.run_id, values, generation=generation,
                                          next_decision=loser.next_decision)
        self.exploits += 1
        self.log(f"  step {at:,}: member {loser.slot} ({loser_mean:.1f}) copies member {donor.slot} "
                 f"({donor_mean:.1f}) at its step {donor_step:,}: {describe_params(values)} -> run {name} goes on")
        return True

    def _await_load(self, request_id: int, run_id: int) -> dict[str, Any] | None:
        """The trainer's answer to a load request (a ``weights_loaded`` / ``load_rejected`` event), or None if
        the run ended first or did not take it within LOAD_TIMEOUT_S (the request is withdrawn then)."""
        deadline = time.monotonic() + LOAD_TIMEOUT_S
        while True:
            outcome = self.manager.load_outcome(request_id)
            if outcome is not None:
                return outcome
            ended = self.store.get_run(run_id)["status"] != "running"
            if ended or time.monotonic() > deadline:
                if self.store.cancel_weight_load(request_id):
                    return None
                # Taken already: its answer is on the way (a Ray bridge relays it with the next poll).
                if time.monotonic() > deadline + LOAD_TIMEOUT_S:
                    return None
                if ended:
                    return self.manager.load_outcome(request_id)
            time.sleep(LOAD_POLL_SECONDS)

    def _exploit_by_fork(self, loser: Member, loser_run: dict[str, Any], donor: Member, scores: dict[int, float],
                         values: dict[str, Any], how: dict[str, str]) -> bool:

        donor_run = self.store.get_run(donor.run_id)
        step, loser_mean, donor_mean = loser_run["global_step"], scores[loser.slot], scores[donor.slot]
        reason = (f"replaced by PBT at step {step:,}: member {loser.slot}'s 100-episode mean {loser_mean:.1f} is in "
                  f"the bottom {self.settings.fraction:.0%}; it continues from member {donor.slot}'s weights "
                  f"(run {donor_run['name']}, mean {donor_mean:.1f})")
        ended = self.manager.prune(loser.run_id, reason)
        if ended["status"] != "pruned":
            return False  # it completed (or failed) meanwhile
        generation = loser.generation + 1
        name = f"{self.spec.name}-m{loser.slot}-g{generation}"
        changes = {**values, "total_timesteps": self.budget}
        try:
            new_id = self.manager.fork(donor.run_id, "latest", changes=changes, name=name)
        except RunError:  # the name is taken by a leftover: the manager's own fork name
            new_id = self.manager.fork(donor.run_id, "latest", changes=changes)
        new_run = self.store.get_run(new_id)
        copied = load_checkpoint(Path(run_dir(self.manager.home, new_run["name"])) / FORKED_CHECKPOINT_NAME)
        donor_step = int(copied["global_step"])
        self.store.record_event(new_id, EXPLOIT_EVENT,
                                f"member {loser.slot} copied member {donor.slot} (run {donor_run['name']}, step "
                                f"{donor_step:,}, mean {donor_mean:.1f}) in place of run {loser_run['name']} "
                                f"(step {step:,}, mean {loser_mean:.1f})", donor_step,
                                {"member": loser.slot, "donor_member": donor.slot, "donor_run_id": donor.run_id,
                                 "donor_step": donor_step, "donor_mean": donor_mean,
                                 "checkpoint_mean": copied.get("mean_return_100"), "replaced_run_id": loser.run_id,
                                 "replaced_step": step, "replaced_mean": loser_mean,
                                 "replaced_values": dict(loser.values), "generation": generation, "mode": "fork",
                                 "start_step": donor_step})
        self.store.record_event(new_id, EXPLORE_EVENT, "explored: " + ", ".join(
            f"{k} {_fmt(donor.values.get(k))} -> {_fmt(v)} ({how[k]})" for k, v in values.items()), donor_step,
            {"member": loser.slot, "changes": values, "previous": dict(donor.values), "how": how,
             "generation": generation})
        self.sweeps.add_run(self.sweep_id, new_id, loser.slot, int(new_run["config"]["seed"]), values, generation)
        self.members[loser.slot] = Member(loser.slot, new_id, values, generation=generation,
                                          next_decision=donor_step + self.settings.interval)
        self.exploits += 1
        self.log(f"  step {step:,}: member {loser.slot} ({loser_mean:.1f}) copies member {donor.slot} "
                 f"({donor_mean:.1f}) at step {donor_step:,}: {describe_params(values)} -> run {new_run['name']}")
        return True


def _fmt(value: Any) -> str:
    return f"{value:.3g}" if isinstance(value, float) else str(value)


# ---------------------------------------------------------------------- read side (the Sweeps page)
def pbt_lineage(home: Path | str, sweep_id: int) -> list[dict[str, Any]]:
    """Every generation the population has had, oldest run first: one row per stretch of a run with one set of
    values (a run that copied in its own process has several). Each row: member slot, run, status (``copied``
    for a stretch its run went on from), the donor it copied (parent_run_id, donor_member, donor_step), the
    step it started from and the step it reached, its values, generation, mode (start | in_process | fork)
    and the exploit/explore texts."""

    store, sweeps = RunStore(home), SweepStore(home)
    try:
        rows: list[dict[str, Any]] = []
        for run in sorted(sweeps.runs(sweep_id), key=lambda r: r["id"]):
            exploits = store.events(run["id"], kinds=[EXPLOIT_EVENT])
            explores = store.events(run["id"], kinds=[EXPLORE_EVENT])
            common = {"member": run["trial"], "run_id": run["id"], "name": run["name"],
                      "last_mean_return": run["last_mean_return"], "best_mean_return": run["best_mean_return"]}
            segments: list[dict[str, Any]] = []
            if not exploits or exploits[0]["data"].get("mode", "fork") != "fork":  # the run began on its own
                first = exploits[0]["data"] if exploits else {}
                values = first.get("replaced_values", run["params"]) if exploits else run["params"]
                generation = int(first["generation"]) - 1 if "generation" in first else int(run.get("generation") or 0)
                segments.append({**common, "parent_run_id": None, "donor_member": None, "donor_step": None,
                                 "start_step": 0, "values": values, "generation": generation, "mode": "start",
                                 "exploit": None, "explore": None, "how": None})
            for k, exploit in enumerate(exploits):
                data = exploit["data"]
                explore = explores[k] if k < len(explores) else None
                mode = data.get("mode", "fork")
                start = int(data.get("start_step", data.get("donor_step", 0) if mode == "fork" else
                                     exploit["global_step"] or 0))
                segments.append({**common, "parent_run_id": data.get("donor_run_id"),
                                 "donor_member": data.get("donor_member"), "donor_step": data.get("donor_step"),
                                 "start_step": start,
                                 "values": (explore["data"].get("changes") if explore else None) or run["params"],
                                 "generation": int(data.get("generation", 0)), "mode": mode,
                                 "exploit": exploit["message"], "explore": explore["message"] if explore else None,
                                 "how": explore["data"].get("how") if explore else None})
            end = int(run["global_step"] or 0)
            for k, segment in enumerate(segments):
                last = k == len(segments) - 1
                segment["end_step"] = end if last else segments[k + 1]["start_step"]
                segment["status"] = run["status"] if last else "copied"
            rows.extend(segments)
        return rows
    finally:
        store.close()
        sweeps.close()
