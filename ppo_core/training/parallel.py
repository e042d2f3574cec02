"""workers=2: a second process that steps half of a run's envs and trains its critic, on the second core.

Why: one process is single-threaded Python + small matrices (stepping the Box2D envs, then the actor's and
critic's gradient steps), so a second core only helps if the work is split where it splits exactly:
- rollout: env columns [0, k) are stepped by the trainer's process and [k, num_envs) by this one, into
  one buffer in shared memory, with the same pre-drawn noise (rollout.draw_noise), so every transition
  is what one process would have produced;
- update: the loss is a sum of an actor term and a critic term and Adam is elementwise, so the trainer's
  process takes the actor's gradient steps and this one the critic's, on the same minibatch orders, over
  one flat weight vector in shared memory (networks.FlatAdam.part). The two sides meet only where the
  maths couples them: the global gradient norm when max_grad_norm clips (one exchange per minibatch)
  and the decision to stop after an epoch (target-KL, NaN); with norm_obs or scale_returns also after every
  vector step of the rollout (rollout.Lockstep).
Same seed, same numbers as workers=1, bit for bit (tests/test_parallel.py). The cost: both cores
busy, so two such runs side by side, or a dashboard on the same machine, slow each other down; that is
why it is opt-in. It needs the fused engine (config refuses workers=2 otherwise): the split gradient norm
is FlatAdam's per-network formula, while the autograd reference clips over both networks in one process.
"""

from __future__ import annotations

import dataclasses
import os
import pickle
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

import torch
import torch.multiprocessing as mp

from ppo_core.algorithm.buffer import RolloutBatch, RolloutBuffer
from ppo_core.algorithm.engines import make_engine
from ppo_core.algorithm.loss import LossSettings
from ppo_core.algorithm.networks import FlatAdam, bind_to_flat, build_networks, combined_norm, num_parameters
from ppo_core.algorithm.normalization import ObsNormalizer, ReturnScaler
from ppo_core.algorithm.ppo import UpdateResult, minibatch_orders, update_part
from ppo_core.algorithm.rollout import Lockstep, RolloutShard
from ppo_core.common.processes import ProcessLost
from ppo_core.config.ppo_config import PPOConfig, machine_problem
from ppo_core.config.values import ConfigError
from ppo_core.envs.factory import SpaceSpec
from ppo_core.sharing.evaluation import EvalResult, evaluate

#: How long one side waits for the other at a meeting point before giving up. Normal waits are
#: microseconds; this only bounds the hang when the other process died mid-rollout or mid-update.
MEET_TIMEOUT_SECONDS = 60.0
_START_TIMEOUT_SECONDS = 300.0  # importing torch + gymnasium on a loaded machine
_PARENT_CHECK_SECONDS = 1.0  # how often an idle second process checks that the trainer's process lives
#: Names a start method for the second process ("fork" or "spawn") instead of :func:`start_method`'s choice.
START_METHOD_ENV = "PPO_LAB_SECOND_WORKER_START"


class SecondWorkerError(RuntimeError):
    """The second process failed or died; the message says what it reported."""


class SecondWorkerLost(SecondWorkerError, ProcessLost):
    """The second process died or stopped answering: a process fault, not the run's. The run ends
    "interrupted" and resumes from its last checkpoint."""


class SharedPartner:
    """One side's end of the meeting points of the two processes: a value slot and a round counter per side
    in shared memory, polled by spinning.

    Why spinning, not a multiprocessing.Barrier: the meetings are frequent (every vector step in lockstep,
    every minibatch when max_grad_norm clips) and short, and a Barrier's semaphores plus waking a sleeping
    process cost more than an env step (docs/benchmarks-archive.md §1, §12). Spinning on a counter answers in about a
    microsecond while both processes run; after a short spin the waiter yields its core, so a descheduled
    partner is not starved. Rows alternate with the round's parity, so a side can write round r+1 while the
    other still reads round r (the counters keep them at most one round apart).

    Memory ordering: a side writes its value, then its counter, and the other reads the counter, then the
    value. x86 keeps stores in order (and loads in order), so a counter never becomes visible before the value
    written before it; weaker memory models (ARM, POWER) give no such guarantee and these plain numpy
    writes have no barrier. Hence workers=2 is refused on other machines (config, and here).
    """

    _SPIN_ROUNDS = 20_000  # polls before yielding the core between polls

    _ALIVE_EVERY_S = 0.25  # while waiting past the spin: how often to ask whether the other process still lives

    def __init__(self, side: int, slots: torch.Tensor, rounds: torch.Tensor,
                 other_alive: Callable[[], bool] | None = None) -> None:
        self.side = side
        self._slots, self._rounds = slots.numpy(), rounds.numpy()  # views of the shared memory
        self._round = 0
        #: Asked while a wait is long: a dead partner ends the wait at once rather than after the timeout.
        self.other_alive = other_alive

    def _exchange(self, value: float) -> float:
        row, other = self._round % 2, 1 - self.side
        self._round += 1
        self._slots[row, self.side] = value
        self._rounds[self.side] = self._round  # after the value: the other side reads the value once it sees this
        target, spins, deadline, next_check = self._round, 0, None, 0.0
        while self._rounds[other] < target:
            spins += 1
            if spins > self._SPIN_ROUNDS:
                now = time.monotonic()
                if deadline is None:
                    deadline, next_check = now + MEET_TIMEOUT_SECONDS, now + self._ALIVE_EVERY_S
                elif now > deadline:
                    raise SecondWorkerLost(f"the other process of this run did not reach the meeting point "
                                            f"within {MEET_TIMEOUT_SECONDS:.0f} s")
                elif now > next_check:
                    next_check = now + self._ALIVE_EVERY_S
                    if self.other_alive is not None and not self.other_alive():
                        raise SecondWorkerLost("the other process of this run (workers=2) died at a meeting "
                                                "point")
                time.sleep(0)  # yield the core
        return float(self._slots[row, other])

    def combined_grad_norm(self, own_norm: torch.Tensor) -> torch.Tensor:
        other = torch.tensor(self._exchange(float(own_norm)), dtype=own_norm.dtype)  # float32 -> 64 -> 32: exact
        return combined_norm(own_norm, other) if self.side == 0 else combined_norm(other, own_norm)

    def agree_to_stop(self, stop: bool) -> bool:
        return bool(self._exchange(1.0 if stop else 0.0)) or stop


@dataclass(frozen=True)
class CriticResult:
    """What the second process reports after its half of an update."""

    value_loss: float
    problem: str | None


def _shared(shape: tuple[int, ...], dtype: torch.dtype = torch.float32) -> torch.Tensor:
    return torch.zeros(shape, dtype=dtype).share_memory_()


class SecondWorker:
    """The trainer's handle on the second process: start it, hand it rollouts and updates, close it."""

    def __init__(self, config: PPOConfig, spec: SpaceSpec, buffer: RolloutBuffer, optimizer: FlatAdam,
                 actor_size: int, first: int, reset_seed: int, obs_normalizer: ObsNormalizer | None = None,
                 return_scaler: ReturnScaler | None = None) -> None:
        """Start the process (the buffer and the optimizer are moved to shared memory); :meth:`wait_ready`
        waits until its envs are reset (it imports torch and gymnasium first, which the caller can overlap
        with its own set-up). Envs [first, num_envs) are its share; the first ``actor_size``
        weights are the actor's, the rest the critic's."""
        require_x86()
        self.start_method = start_method()
        ctx = mp.get_context(self.start_method)
        buffer.share_memory_()
        optimizer.share_memory_()
        self._stop_flag = _shared((1,), torch.int32)
        self._orders = _shared((config.update_epochs, config.batch_size), torch.int64)
        slots, rounds = _shared((2, 2), torch.float64), _shared((2,), torch.int64)
        self.partner = SharedPartner(0, slots, rounds)
        # Running statistics that move every step (norm_obs, scale_returns) put the two shards in lockstep;
        # the second process starts from a pickled copy of them, kept equal by equal updates (rollout.py).
        self.lockstep: Lockstep | None = None
        if obs_normalizer is not None or return_scaler is not None:
            self.lockstep = Lockstep(self.partner, _shared((2, config.num_envs, spec.obs_dim), torch.float64))
        self._conn, child_conn = ctx.Pipe()
        self._process = ctx.Process(
            target=_second_main, name="ppo-lab-second-worker", daemon=True,
            args=(child_conn, config.to_dict(), spec.to_dict(), buffer.tensors(), optimizer.tensors(), actor_size,
                  first, config.num_envs - first, reset_seed, self._stop_flag, self._orders, slots, rounds,
                  obs_normalizer, return_scaler, self.lockstep.raw_obs if self.lockstep is not None else None))
        self._process.start()
        self.partner.other_alive = self._alive
        child_conn.close()
        self._busy: str | None = "start"

    def wait_ready(self) -> None:
        self._receive(timeout=_START_TIMEOUT_SECONDS)

    # ------------------------------------------------------------------ rollouts
    def begin_collect(self) -> None:
        """Start stepping this worker's envs through the rollout whose noise is already in the buffer."""
        self._stop_flag[0] = 0
        self._send("collect")

    def end_collect(self, stop: bool) -> bool:
        """Wait for the rollout (asking it to stop first if ``stop``); True if it ran to its end."""
        if stop:
            self._stop_flag[0] = 1
        return bool(self._receive())

    def begin_values(self) -> None:
        """Start filling the rollout's values and last values (the critic's half of RolloutBuffer.evaluate)."""
        self._send("values")

    def end_values(self) -> None:
        self._receive()

    # ------------------------------------------------------------------ updates
    def begin_update(self, settings: LossSettings, optimizer: FlatAdam, orders: torch.Tensor) -> None:
        """Start the critic's half of an update: same minibatch orders, learning rate and Adam step count."""
        self._orders.copy_(orders)
        self._send("update", settings, optimizer.lr, optimizer.eps, optimizer.steps)

    def end_update(self) -> CriticResult:
        return self._receive()

    def split_update(self, engine_name: str, actor: torch.nn.Module, optimizer: FlatAdam, batch: RolloutBatch,
                     settings: LossSettings, shuffle_generator: torch.Generator) -> UpdateResult:
        """ppo_update with the critic's gradient steps here, in the second process, the actor's in the caller's:
        the same minibatch orders on both sides, the critic's value loss and any problem merged into one result."""
        orders = minibatch_orders(batch.size, settings.update_epochs, shuffle_generator)
        self.begin_update(settings, optimizer, orders)
        actor_part = optimizer.part(0, num_parameters(actor))
        engine = make_engine(engine_name, actor, None, actor_part)
        try:
            stats = update_part(engine, batch, settings, orders, self.partner)
        finally:
            critic = self.end_update()
        optimizer.steps = actor_part.steps
        return dataclasses.replace(stats, value_loss=critic.value_loss, problem=stats.problem or critic.problem)

    # ------------------------------------------------------------------ evaluations
    def evaluate_beside(self, policy: Any, episodes: int, seed: int, env_id: str) -> Any:
        """A deterministic evaluation of ``policy`` (ppo_core.sharing.evaluation.evaluate), split over both processes.

        The second process plays the second half of the episodes while this one plays the first, so a
        periodic evaluation takes about half as long. Episode ``i`` still runs on seed ``seed + i`` in its
        fixed row of the policy's batch (evaluation.POLICY_BATCH_ROWS), so every episode, and so the
        mean, is bit for bit what one process would have got.
        """

        if episodes < 2:
            return evaluate(policy, episodes=episodes, seed=seed, env_id=env_id)
        first = episodes // 2
        # Plain pickle bytes: torch's pickler would move every tensor to a new shared-memory segment instead.
        self._send("evaluate", pickle.dumps(policy), episodes - first, seed + first, env_id)
        try:
            mine = evaluate(policy, episodes=first, seed=seed, env_id=env_id)
        finally:
            returns, lengths = self._receive()
        return EvalResult.from_episodes(mine.returns + returns, mine.lengths + lengths, seed=seed,
                                        deterministic=True, env_id=mine.env_id)

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        """Stop the process (it also exits by itself when this end of the pipe closes)."""
        self._stop_flag[0] = 1
        try:
            self._conn.send(("close",))
        except (BrokenPipeError, OSError):
            pass
        self._process.join(timeout=5.0)
        if self._process.is_alive():
            self._process.kill()  # it ignores SIGTERM (see _second_main)
            self._process.join(timeout=5.0)
        self._conn.close()

    def _send(self, *message: Any) -> None:
        assert self._busy is None, f"the second worker is still busy with {self._busy}"
        try:
            self._conn.send(message)
        except (BrokenPipeError, OSError):
            raise SecondWorkerLost(self._death_note()) from None
        self._busy = str(message[0])

    def _receive(self, timeout: float | None = None) -> Any:
        try:
            if timeout is not None and not self._conn.poll(timeout):
                raise SecondWorkerLost(f"the second worker did not start within {timeout:.0f} s")
            status, value = self._conn.recv()
        except (EOFError, OSError):
            raise SecondWorkerLost(self._death_note()) from None
        finally:
            self._busy = None
        if status == "error":
            raise SecondWorkerError(f"the second worker failed: {value}")
        return value

    def _alive(self) -> bool:
        """True while the process lives; once it died, SecondWorkerError saying how (its exit code)."""
        if self._process.is_alive():
            return True
        raise SecondWorkerLost(self._death_note())

    def _death_note(self) -> str:
        self._process.join(timeout=1.0)
        note = f"the second worker process (workers=2) died (exit code {self._process.exitcode})"
        if self._busy == "start" and self.start_method == "spawn":  # usually a script without a main guard
            note += ("; it is started with multiprocessing's 'spawn', so a script that trains must do so under "
                     "`if __name__ == '__main__':`")
        return note


def start_method() -> str:
    """How the second process starts: "fork" where that is safe, else "spawn".

    Why fork: a spawned process imports torch and gymnasium again before it can step an env, which costs
    more than a second of a run that lands in ten (BENCHMARKS.md, "Probes": second-start); a forked one starts
    at once with the modules already imported. It is safe here because the fork happens in
    ``Trainer.open_envs`` before any env (Box2D state) exists, the child only touches the tensors it was
    handed (shared memory) and its own envs, and it ends with ``os._exit`` (multiprocessing's fork start),
    so the parent's SQLite connections are never used or finalised in it. A fork copies only the calling
    thread, so it is refused where other threads than PPO Lab's own (named ``ppo-...``, which the child never
    needs) are running — a Streamlit server executing runs in threads, say — and wherever Ray is loaded (its
    gRPC threads are native, not in ``threading``), or the platform has no fork.
    ``$PPO_LAB_SECOND_WORKER_START`` ("fork" / "spawn") overrides.
    """

    chosen = os.environ.get(START_METHOD_ENV, "").strip().lower()
    if chosen in ("fork", "spawn"):
        return chosen
    if "fork" not in mp.get_all_start_methods() or "ray" in sys.modules:
        return "spawn"
    current = threading.current_thread()
    others = [t for t in threading.enumerate() if t is not current and not t.name.startswith("ppo-")]
    return "spawn" if others else "fork"


def require_x86() -> None:
    """ConfigError naming ``workers`` unless this machine keeps stores in order (SharedPartner says why).
    Checked here as well as in config validation: a run can be validated on one machine and run on another."""
    problem = machine_problem()
    if problem is not None:
        raise ConfigError("workers", 2, problem)


def _critic_batch(buffer: RolloutBuffer) -> RolloutBatch:
    """What the critic's half of the update reads: the rollout's observations, values and returns (the
    fields the actor needs are left empty)."""
    obs = buffer.obs.reshape(-1, buffer.obs.shape[-1])
    empty = torch.zeros(0)
    return RolloutBatch(obs, empty, empty, buffer.values.reshape(-1), empty, buffer.returns.reshape(-1))


def _second_main(conn: Connection, config: dict[str, Any], spec: dict[str, Any],
                 buffer_tensors: dict[str, torch.Tensor], adam_tensors: dict[str, torch.Tensor], actor_size: int,
                 first: int, count: int, reset_seed: int,
                 stop_flag: torch.Tensor, orders: torch.Tensor, slots: torch.Tensor, rounds: torch.Tensor,
                 obs_normalizer: ObsNormalizer | None, return_scaler: ReturnScaler | None,
                 raw_obs: torch.Tensor | None) -> None:
    """The second process: attach to the shared buffer and weights, then serve commands until closed."""
    # The trainer's process owns the stop: Ctrl-C in a terminal (SIGINT to the whole process group) or a
    # server's SIGTERM makes it finish the step, save and close this process through the pipe. Dying here
    # on the same signal would leave it waiting at a meeting point instead, so this process ignores both;
    # it still ends when the trainer's process goes (EOF on the pipe, or the meeting's liveness check).
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
    except ValueError:  # not this process's main thread (cannot happen after fork or spawn; be safe anyway)
        pass
    parent = os.getppid()
    torch.set_num_threads(1)
    shard = None
    try:
        cfg, space = PPOConfig.from_dict(config), SpaceSpec.from_dict(spec)
        actor, critic = build_networks(space, cfg)  # the structure; the values are the shared weights
        bind_to_flat([actor, critic], adam_tensors["flat"], adam_tensors["grad"], copy_values=False)
        buffer = RolloutBuffer.from_tensors(buffer_tensors)
        partner = SharedPartner(1, slots, rounds, other_alive=lambda: os.getppid() == parent)
        shard = RolloutShard(cfg, space, buffer, actor, critic, first, count, obs_normalizer=obs_normalizer,
                             return_scaler=return_scaler)
        if raw_obs is not None:
            shard.lockstep = Lockstep(partner, raw_obs)
        shard.open(reset_seed)
        total = adam_tensors["flat"].numel()
        conn.send(("ok", None))
        while True:
            # Waiting for the next command, ask now and then whether the trainer's process still lives: EOF
            # alone is not enough, because a forked child holds a copy of the trainer's end of the pipe.
            if not conn.poll(_PARENT_CHECK_SECONDS):
                if os.getppid() != parent:
                    return
                continue
            try:
                command, *args = conn.recv()
            except EOFError:  # the trainer's process is gone
                return
            if command == "close":
                return
            try:
                if command == "collect":
                    result: Any = shard.collect(lambda: bool(stop_flag[0]))
                elif command == "values":
                    result = buffer.evaluate(None, critic)
                elif command == "evaluate":

                    policy, episodes, seed, env_id = args
                    played = evaluate(pickle.loads(policy), episodes=episodes, seed=seed, env_id=env_id)
                    result = (played.returns, played.lengths)
                else:  # "update"
                    settings, lr, eps, steps = args
                    part = FlatAdam.attach(adam_tensors, lr, eps, steps).part(actor_size, total)
                    engine = make_engine("fused", None, critic, part)
                    stats = update_part(engine, _critic_batch(buffer), settings, orders, partner)
                    result = CriticResult(stats.value_loss, stats.problem)
                conn.send(("ok", result))
            except Exception as exc:
                conn.send(("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=3)}"))
    except Exception as exc:
        try:
            conn.send(("error", f"{type(exc).__name__}: {exc}"))
        except (BrokenPipeError, OSError):
            pass
    finally:
        if shard is not None:
            shard.close()
