"""A run's evaluations, one part of the Trainer with its own state: the periodic deterministic evaluation (its time
kept out of the training clock), stop_when_solved's confirmation on the standard evaluation, and the delivery
(``deliver='best_eval'``): the weights whose periodic evaluation scored best are kept as best.pt and handed over at
the end with their standard evaluation as the run's result.

The choice is made on the periodic evaluation's seeds (eval_seed..., refused by validation where they overlap the
standard ones) and the run's result is the chosen file's standard evaluation, so the number every page shows is
not the one the choice was made on (SB3's EvalCallback keeps ``best_model`` the same way, but reports the score it
chose by). final.pt stays what the last update made. The best-so-far selection travels in every checkpoint
(``selection``), so a resume keeps choosing against it; a fork starts its own.

Its inputs are explicit: the Trainer hands each call the policy, the step and the second process (workers=2) it
is about; what this part keeps between calls is listed in ``__init__``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ppo_core.common.records import EvaluationRecord, RunStatus
from ppo_core.config.ppo_config import PPOConfig
from ppo_core.sharing.evaluation import EvalResult, evaluate
from ppo_core.sharing.kept_evaluations import record_of
from ppo_core.sharing.policy import Policy, load_policy
from ppo_core.sharing.results import (
    STANDARD_EPISODES,
    STANDARD_SEED,
    evaluation_sentence,
    is_standard,
    selection_text,
)
from ppo_core.store.checkpoint import load_checkpoint
from ppo_core.training.parallel import SecondWorker

#: Endings that hand over no standard evaluation: a stop is obeyed at once (the pages can evaluate it later).
UNEVALUATED_ENDINGS = ("stopped", "pruned")

#: How this part reports: ``emit(method, *args)`` to the sinks and ``event(kind, message, data)``, the Trainer's.
Emit = Callable[..., None]
Event = Callable[[str, str, dict[str, Any] | None], None]


def selection_of(result: EvalResult, step: int) -> dict[str, Any]:
    """What a checkpoint was chosen by, as saved in checkpoints and reported (plain values)."""
    return {"mean": float(result.mean), "std": float(result.std), "step": int(step), "seed": int(result.seed),
            "episodes": int(result.episodes)}


class RunEvaluations:
    """The evaluations of one run and the checkpoint they choose."""

    def __init__(self, config: Callable[[], PPOConfig], env_id: str, run_dir: Path, emit: Emit,
                 event: Event) -> None:
        self._config = config  # the run's current config (a live change replaces the Trainer's)
        self.env_id, self.run_dir = env_id, run_dir
        self._emit, self._event = emit, event
        self.last: EvalResult | None = None  # the newest evaluation (for the stop rules)...
        self.last_step: int | None = None  # ...and the step of the weights it measured (None: not those in memory)
        self.last_periodic: tuple[EvalResult, int] | None = None  # the newest periodic evaluation and its step
        self.selection: dict[str, Any] | None = None  # deliver='best_eval': the best periodic one so far (best.pt's)
        self.offset_seconds = 0.0  # evaluation seconds of earlier sessions
        self.session_seconds = 0.0  # evaluation seconds of this session (kept out of the Trainer's wall_time)

    @property
    def seconds(self) -> float:
        """Seconds spent in evaluations over all sessions of this run (not in the training clock)."""
        return self.offset_seconds + self.session_seconds

    @property
    def delivering(self) -> bool:
        return self._config().deliver == "best_eval"

    def evaluated(self, step: int) -> bool:
        """Whether the newest evaluation measured the weights of ``step`` (those in memory at that step)."""
        return self.last is not None and self.last_step == step

    def evaluate(self, policy: Policy, step: int, second: SecondWorker | None, episodes: int | None = None,
                 seed: int | None = None, source: str = "training") -> EvaluationRecord:
        """Evaluate ``policy`` (the weights of ``step``) deterministically on fixed seeds (default: the periodic
        evaluation's) and report it (``on_evaluation``); ``second`` (workers=2) plays half of the episodes."""
        cfg = self._config()
        episodes = cfg.eval_episodes if episodes is None else episodes
        seed = cfg.eval_seed if seed is None else seed
        result, seconds = self._play(policy, episodes, seed, second)
        record = record_of(result, env_id=self.env_id, global_step=step, seconds=seconds, source=source)
        self.last, self.last_step = result, step
        if source == "training":
            self.last_periodic = (result, step)
        self._emit("on_evaluation", record)
        return record

    def solved_on_standard(self, policy: Callable[[], Policy], step: int, second: SecondWorker | None) -> bool:
        """``stop_when_solved``: whether the weights just evaluated (of ``step``; ``policy`` snapshots them, called
        only if the standard evaluation has to be run) are solved by the standard evaluation.

        A periodic evaluation that is not the standard one (fewer episodes, other seeds) only nominates: the
        standard evaluation is then run (source ``standard``) and decides, so a run never ends "solved" on a
        score its final checkpoint would not get on the seeds every page and command shows."""
        last = self.last
        if last is None or not last.solved:
            return False
        if is_standard(last):
            return True
        self.evaluate(policy(), step, second, STANDARD_EPISODES, STANDARD_SEED, source="standard")
        standard = self.last
        assert standard is not None
        if not standard.solved:
            self._event("note", f"the periodic evaluation's mean {last.mean:.1f} reached the solved threshold, but "
                                f"{evaluation_sentence(standard.mean, step, self.env_id)}: training goes on", None)
        return bool(standard.solved)

    def improves_selection(self, step: int) -> bool:
        """With deliver='best_eval': whether the weights of ``step`` were just evaluated periodically (not on the
        standard seeds) with a mean above the best so far; if so they become the selection."""
        last = self.last
        if not self.delivering or not self.evaluated(step) or last is None or is_standard(last):
            return False
        if self.selection is not None and last.mean <= self.selection["mean"]:
            return False
        self.selection = selection_of(last, step)
        return True

    def choose_solved(self) -> None:
        """The weights the standard evaluation solved are delivered, whatever won the periodic ones."""
        if self.delivering and self.last_periodic is not None:
            self.selection = selection_of(*self.last_periodic)

    def kept_record(self, step: int, kind: str) -> EvaluationRecord | None:
        """The newest evaluation as the one kept with checkpoint ``kind`` written at ``step``, if it measured
        exactly those weights (the store keeps it as that file's)."""
        if not self.evaluated(step) or self.last is None:
            return None
        return record_of(self.last, env_id=self.env_id, global_step=step, seconds=0.0,
                         source="final" if kind == "final" else "training", checkpoint_kind=kind)

    def deliver(self, status: RunStatus, step: int, second: SecondWorker | None) -> tuple[str, Path | None]:
        """At the end (the run at ``step``): report which checkpoint is delivered and why (a ``delivered`` event;
        none when nothing was chosen, and final.pt is delivered as without the rule), run its standard evaluation
        unless the ending is a stop (kept as that file's), and return the sentence the run's message ends with
        and the delivered file. Without the rule: ("", None)."""
        if not self.delivering:
            return "", None
        best = self.run_dir / "best.pt"
        if self.selection is None or not best.is_file():
            final = self.run_dir / "final.pt"
            text = "no periodic evaluation was made, so final.pt is delivered"  # as without the rule: no event
            return f"; {text}", final if final.is_file() else None
        saved = load_checkpoint(best)
        chosen = saved.get("selection") or self.selection  # the file's own: a resume may have left an older one
        chosen_step = int(saved["global_step"])
        standard = (None if status in UNEVALUATED_ENDINGS
                    else self._standard_evaluation(best, chosen_step, step, second))
        text = f"delivers best.pt of step {chosen_step:,}, chosen by its {selection_text(chosen)}"
        if standard is not None:
            text += f"; {evaluation_sentence(standard.mean, chosen_step, self.env_id)}"
        else:
            text += "; not yet evaluated on the standard seeds (the run was stopped)"
        data = {"kind": "best", "path": str(best), "step": chosen_step, "selection_mean": chosen["mean"],
                "selection_seed": chosen["seed"], "selection_episodes": chosen["episodes"],
                "standard_mean": None if standard is None else standard.mean,
                "standard_std": None if standard is None else standard.std}
        self._event("delivered", text, data)
        return f"; {text}", best

    def _standard_evaluation(self, path: Path, chosen_step: int, step: int,
                             second: SecondWorker | None) -> EvalResult:
        """The standard evaluation of the file at ``path`` (trained to ``chosen_step``; the run is at ``step``),
        reported as that file's; reused when exactly these weights were just evaluated on the standard seeds
        (stop_when_solved's check)."""
        last = self.last
        if last is not None and self.last_step == chosen_step == step and is_standard(last):
            return last  # the solved weights: best.pt and final.pt are one payload, kept with this evaluation
        result, seconds = self._play(load_policy(path), STANDARD_EPISODES, STANDARD_SEED, second)
        self._emit("on_evaluation", record_of(result, env_id=self.env_id, global_step=chosen_step, seconds=seconds,
                                              source="delivered", checkpoint=path, checkpoint_kind="best"))
        return result

    def _play(self, policy: Policy, episodes: int, seed: int, second: SecondWorker | None) -> tuple[EvalResult, float]:
        """Play the episodes (with workers=2 the second process plays half of them meanwhile) and add their wall
        time to the evaluation clock; the result and those seconds."""
        started = time.perf_counter()
        if second is not None:
            result = second.evaluate_beside(policy, episodes, seed, self.env_id)
        else:
            result = evaluate(policy, episodes=episodes, seed=seed, env_id=self.env_id)
        seconds = time.perf_counter() - started
        self.session_seconds += seconds
        return result, seconds


__all__ = ["UNEVALUATED_ENDINGS", "RunEvaluations", "selection_of"]
