"""Training health: a watchdog over the update diagnostics that names a collapsing run.

Why: NaN/inf alone is too late a sign; a run whose approx KL reaches 1e8 and whose action std falls to
0.0006 would "complete" with a green badge. :class:`HealthMonitor` is fed every :class:`UpdateRecord` (and the
recent episode returns) and reports each signal once, when it starts:

- ``approx_kl`` (fatal): approx KL above ``health_max_kl`` for ``health_kl_patience`` updates in a row. A
  healthy PPO update stays below ~0.1; one KL spike can be an outlier, a run of them is a blown-up policy.
- ``action_std`` (fatal, Box actions): the Gaussian's mean std below ``health_min_action_std``: the policy
  emits one fixed action and PPO cannot recover from it (the gradient of the ratio explodes).
- ``entropy`` (fatal, Discrete actions): the categorical's mean entropy below ``health_min_entropy``.
- ``explained_variance`` (warning): below ``health_min_explained_variance`` for ``health_ev_patience``
  updates in a row; early updates are often negative, persistently very negative means the critic is lost.
- ``return_crash`` (warning): the 100-episode mean fell below its own best by more than
  ``health_return_drop`` times the run's scale (scale-free: the larger of best - first full-window mean
  and the std of the returns of that first window, so an env's reward units do not matter and a run that
  never improved is judged against its episode noise), after ``health_return_min_episodes`` episodes.

A signal that stops holding re-arms, so a second crash is reported again. The state is saved in
checkpoints (:meth:`HealthMonitor.state_dict`) so a resumed run judges like the uninterrupted one.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ppo_core.common.records import UpdateRecord
from ppo_core.config.ppo_config import PPOConfig

SIGNALS = ("approx_kl", "action_std", "entropy", "explained_variance", "return_crash")
FATAL_SIGNALS = ("approx_kl", "action_std", "entropy")


@dataclass(frozen=True)
class HealthSignal:
    """One signal that started holding at ``update``."""

    signal: str
    value: float
    update: int
    global_step: int
    threshold: float
    fatal: bool
    message: str  # e.g. "approx KL 1.1e+08 > 1 for 3 updates in a row"

    def data(self) -> dict[str, Any]:
        """The ``health`` event's data (what the dashboard draws its marker and banner from)."""
        return {"signal": self.signal, "value": self.value, "update": self.update, "threshold": self.threshold,
                "fatal": self.fatal}

    def describe(self) -> str:
        """``health check approx_kl: approx KL 1.1e+08 > 1 for 3 updates in a row``."""
        return f"health check {self.signal}: {self.message}"


class HealthMonitor:
    """Feed it each update's record with :meth:`observe`; it returns the signals that started there."""

    def __init__(self, config: PPOConfig) -> None:
        self.config = config
        self.kl_streak = 0
        self.ev_streak = 0
        self.first_mean: float | None = None  # the 100-episode mean when the window first filled
        self.first_spread: float | None = None  # std of the returns in that window
        self.best_mean: float | None = None
        self.active: set[str] = set()  # signals holding now (reported once, re-armed when they stop)

    def observe(self, record: UpdateRecord, recent_returns: Sequence[float], episodes: int) -> list[HealthSignal]:
        """Judge one update. ``recent_returns``: the last (up to) 100 episode returns; ``episodes``: all so far."""
        cfg = self.config
        if not cfg.health_checks:
            return []
        self.kl_streak = self.kl_streak + 1 if record.approx_kl > cfg.health_max_kl else 0
        self.ev_streak = self.ev_streak + 1 if record.explained_variance < cfg.health_min_explained_variance else 0
        holding: dict[str, tuple[float, float, str]] = {}  # signal -> (value, threshold, message)
        if self.kl_streak >= cfg.health_kl_patience:
            holding["approx_kl"] = (record.approx_kl, cfg.health_max_kl,
                                    f"approx KL {record.approx_kl:.3g} > {cfg.health_max_kl:g} for "
                                    f"{self.kl_streak} updates in a row")
        if math.isnan(record.action_std):  # a Discrete policy has no std: watch its entropy
            if record.entropy < cfg.health_min_entropy:
                holding["entropy"] = (record.entropy, cfg.health_min_entropy,
                                      f"policy entropy {record.entropy:.3g} < {cfg.health_min_entropy:g} nats "
                                      "(collapsed to one action)")
        elif record.action_std < cfg.health_min_action_std:
            holding["action_std"] = (record.action_std, cfg.health_min_action_std,
                                     f"action std {record.action_std:.3g} < {cfg.health_min_action_std:g} "
                                     "(collapsed to a fixed action)")
        if self.ev_streak >= cfg.health_ev_patience:
            ev = record.explained_variance
            holding["explained_variance"] = (ev, cfg.health_min_explained_variance,
                                             f"explained variance {ev:.3g} < {cfg.health_min_explained_variance:g} "
                                             f"for {self.ev_streak} updates in a row")
        crash = self._return_crash(record.mean_return_100, recent_returns, episodes)
        if crash is not None:
            holding["return_crash"] = crash
        started = [HealthSignal(name, float(value), record.update, record.global_step, float(threshold),
                                name in FATAL_SIGNALS, message)
                   for name, (value, threshold, message) in holding.items() if name not in self.active]
        self.active = set(holding)
        return started

    def _return_crash(self, mean: float | None, recent: Sequence[float],
                      episodes: int) -> tuple[float, float, str] | None:
        """(mean, the level it fell below, message) while the 100-episode mean is crashed, else None."""
        if mean is None or len(recent) < 100 or not math.isfinite(mean):
            return None
        if self.first_mean is None:
            self.first_mean, self.first_spread = mean, float(np.std(recent))
        self.best_mean = mean if self.best_mean is None else max(self.best_mean, mean)
        if episodes < self.config.health_return_min_episodes:
            return None
        scale = max(self.best_mean - self.first_mean, self.first_spread or 0.0)
        floor = self.best_mean - self.config.health_return_drop * scale
        if scale <= 0 or mean >= floor:
            return None
        return mean, floor, (f"100-episode mean return {mean:.4g} fell below {floor:.4g} (best {self.best_mean:.4g}, "
                             f"first {self.first_mean:.4g}: more than {self.config.health_return_drop:g}x the "
                             f"scale {scale:.3g} below its best)")

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Plain data for the checkpoint payload (loadable with weights_only=True)."""
        return {"kl_streak": self.kl_streak, "ev_streak": self.ev_streak, "first_mean": self.first_mean,
                "first_spread": self.first_spread, "best_mean": self.best_mean, "active": sorted(self.active)}

    def load_state_dict(self, state: dict[str, Any] | None) -> None:
        """Continue from a checkpoint's state; None (a checkpoint from before the monitor) starts afresh."""
        if not state:
            return
        self.kl_streak = int(state.get("kl_streak", 0))
        self.ev_streak = int(state.get("ev_streak", 0))
        self.first_mean = state.get("first_mean")
        self.first_spread = state.get("first_spread")
        self.best_mean = state.get("best_mean")
        self.active = {str(name) for name in state.get("active", ())}
