"""The MADDPG/DDPG learner in a child process, so that its updates no longer wait for the GIL the environments hold.

``fleet train`` (in process) passes :class:`ProcessLearner` to :func:`agents.maddpg.train` as its update runner
(:class:`agents.maddpg.UpdateRunner`). The child builds its own :class:`~agents.maddpg.Trainer` from the same
settings, takes the parent's learner state (fresh or resumed), and from then on runs the updates the parent owes
while the parent steps the environments, with the results of the learner thread:

- the replay buffer and the parent's learning actors are tensors in shared memory: the parent writes each step's
  transitions into the buffer, the child samples them and writes its actors' weights back after every batch of
  updates (the parent's acting actors then take them, as with the thread);
- while the parent waits for the updates (its environments stepped), the child runs them on every core
  (:class:`ThreadSwitch`), on one thread (``torch_threads``) while the environments step (a forked child
  only when its parent says it never ran torch on more threads: ``fleet train`` does);
- control messages are small tuples over a pipe; the learner state (every network, optimizer and the sampling
  RNG) crosses it as ``torch.save`` bytes, read with ``weights_only``, at the start and at every checkpoint.

The child ignores Ctrl-C (the parent stops it) and exits when the parent is gone (its pipe closes). An error in
the child, or its death, is a :class:`LearnerError` in the parent.
"""

from __future__ import annotations

import contextlib
import ctypes
import io
import signal
import traceback
from multiprocessing.connection import Connection

import torch
import torch.multiprocessing as mp

from agents.maddpg import Config, Trainer
from fleet.workers import cores

STOP_WAIT_S = 5.0  # how long close() waits for the child to stop before it is terminated


class LearnerError(RuntimeError):
    """The learner process failed or died; the message says how."""


def to_bytes(state: dict) -> bytes:
    """A learner state as ``torch.save`` bytes (tensors on the CPU)."""
    buf = io.BytesIO()
    torch.save(state, buf)
    return buf.getvalue()


def from_bytes(data: bytes) -> dict:
    """A learner state from :func:`to_bytes`, read with ``weights_only`` (never unpickling arbitrary objects)."""
    return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)


def start_method(device: torch.device, threads: int = 1) -> str:
    """fork on the CPU with one torch thread: the child starts at once, torch already imported (spawn takes
    seconds); spawn for a GPU, which a forked child cannot use, and for more threads: GNU OpenMP keeps the
    worker threads of this process's parallel regions, and a forked child's own parallel regions wait forever
    for workers that were not forked."""
    return "fork" if device.type == "cpu" and threads == 1 else "spawn"


def settle(device: torch.device) -> None:
    """Wait for this process's work on a GPU ``device`` to finish, so that the other process sees its writes."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class ProcessLearner:
    """Runs one trainer's updates in a child process (an :class:`agents.maddpg.UpdateRunner`)."""

    def __init__(self, trainer: Trainer, widen: bool = False) -> None:
        """``widen``: the caller's word that this process has run torch on one thread only (no OpenMP workers
        for a forked child to wait for, see :func:`start_method`), so that a forked child may run on every
        core while this process waits (:class:`ThreadSwitch`); a spawned child always may."""
        self.trainer = trainer
        buffer, actor = shared_tensors(trainer)
        ctx = mp.get_context(start_method(trainer.device, trainer.cfg.torch_threads))
        self.conn, child_end = ctx.Pipe()
        self.idle = ctx.RawValue("b", 0)  # 1 while this process waits for the child (see ThreadSwitch)
        self.widens = widen or ctx.get_start_method() == "spawn"
        self.process = ctx.Process(target=serve, name="learner", daemon=True,
                                   args=(child_end, self.conn, trainer.cfg, trainer.n, trainer.obs_dim,
                                         trainer.state_dim, buffer, actor, self.idle if self.widens else None))
        self.process.start()
        child_end.close()  # the child holds the only copy: its death closes the pipe
        try:
            self._send(("load",))
            self.conn.send_bytes(to_bytes(trainer.learner_state()))
            self._receive("loaded")
        except BaseException:
            self.close()
            raise

    def start(self, k: int) -> None:
        """Begin ``k`` updates on the ``trainer.buffer.count`` transitions stored so far."""
        settle(self.trainer.device)
        self._send(("update", k, self.trainer.buffer.count))

    def finish(self) -> list[dict[str, float]]:
        """Wait for the updates begun: their losses (the trainer's learning actors already hold their weights)."""
        self.idle.value = 1
        try:
            reply = self._receive("updated")
        finally:
            self.idle.value = 0
        return [{"critic_loss": c, "actor_loss": a} for c, a in reply[1]]

    def pull(self) -> None:
        """Give the trainer the child's learner state (networks, optimizers, sampling RNG)."""
        self._send(("state",))
        self._receive("state")
        self.trainer.load_learner_state(from_bytes(self._receive_bytes()))

    def close(self) -> None:
        """Ask the child to stop; terminate it if it has not within :data:`STOP_WAIT_S`."""
        if self.process.is_alive():
            with contextlib.suppress(OSError):  # already gone
                self.conn.send(("stop",))
            self.process.join(STOP_WAIT_S)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join()
        self.conn.close()

    def _send(self, message: tuple) -> None:
        try:
            self.conn.send(message)
        except OSError:
            raise self._died() from None

    def _receive(self, kind: str) -> tuple:
        """The child's next reply, which must be ``kind``; its error or death is a :class:`LearnerError`."""
        try:
            reply = self.conn.recv()
        except (EOFError, OSError):
            raise self._died() from None
        if reply[0] == "error":
            raise LearnerError(f"the learner process failed:\n{reply[1]}")
        if reply[0] != kind:
            raise LearnerError(f"the learner process replied {reply[0]!r} to a {kind!r} request")
        return reply

    def _receive_bytes(self) -> bytes:
        try:
            return self.conn.recv_bytes()
        except (EOFError, OSError):
            raise self._died() from None

    def _died(self) -> LearnerError:
        self.process.join(1.0)
        code = self.process.exitcode
        how = "is still running" if code is None else f"signal {-code}" if code < 0 else f"exit code {code}"
        return LearnerError(f"the learner process (pid {self.process.pid}) died ({how})")


def shared_tensors(trainer: Trainer) -> tuple[dict[str, torch.Tensor], list[torch.Tensor]]:
    """The trainer's replay buffer and learning actors' parameters, moved into shared memory (on the CPU; GPU
    tensors are shared as they are)."""
    if trainer.device.type == "cpu":
        try:
            for t in trainer.buffer.data.values():
                t.share_memory_()
            trainer.nets.actor.share_memory()
        except RuntimeError as exc:  # e.g. a container's small /dev/shm
            raise LearnerError(f"no shared memory for the replay buffer ({exc}); --learner-thread runs the "
                               "updates on a thread instead") from None
    return trainer.buffer.data, [p.detach() for p in trainer.nets.actor.parameters()]


def serve(conn: Connection, parent_end: Connection, cfg: Config, n: int, obs_dim: int, state_dim: int,
          buffer: dict[str, torch.Tensor], actor: list[torch.Tensor], idle: ctypes.c_byte | None) -> None:
    """The child: a trainer of its own on the shared buffer, answering the parent until told to stop or the
    parent is gone; ``idle`` (a shared byte) is 1 while the parent waits for its updates (``None``: the child
    keeps ``torch_threads``)."""
    parent_end.close()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the parent stops us
    torch.set_num_threads(cfg.torch_threads)
    torch.set_flush_denormal(True)  # as the learner thread runs (agents.maddpg.flushed_denormals)
    try:
        trainer = Trainer(cfg, n, obs_dim, state_dim, buffer_data=buffer)
        if idle is not None:
            trainer.phase_hook = ThreadSwitch(idle, cfg.torch_threads)
        while answer(conn, trainer, actor):
            pass
    except (EOFError, BrokenPipeError):
        return  # the parent is gone
    except Exception:
        with contextlib.suppress(OSError):
            conn.send(("error", traceback.format_exc()))
        raise SystemExit(1) from None


class ThreadSwitch:
    """Sets the child's torch threads before each phase of an update (:attr:`Trainer.phase_hook`): ``base`` while
    the parent steps the environments, every core of this process while the parent waits for the updates.

    An update's result does not depend on its thread count (tested), so this changes only the speed: on 2
    cores the parent waits for the learner about 40% of a step, and an update runs about 1.5x as fast on both.
    """

    def __init__(self, idle: ctypes.c_byte, base: int) -> None:
        self.idle, self.base, self.now = idle, base, base
        self.wide = max(base, cores())

    def __call__(self) -> None:
        want = self.wide if self.idle.value else self.base
        if want != self.now:
            torch.set_num_threads(want)
            self.now = want


def answer(conn: Connection, trainer: Trainer, actor: list[torch.Tensor]) -> bool:
    """Serve the parent's next request; whether to go on."""
    request = conn.recv()
    if request[0] == "update":
        _, k, count = request
        trainer.buffer.count = count
        losses = [trainer.update() for _ in range(k)]
        with torch.no_grad():
            torch._foreach_copy_(actor, list(trainer.nets.actor.parameters()))
        settle(trainer.device)
        conn.send(("updated", [(x["critic_loss"], x["actor_loss"]) for x in losses]))
    elif request[0] == "load":
        trainer.load_learner_state(from_bytes(conn.recv_bytes()))
        conn.send(("loaded",))
    elif request[0] == "state":
        conn.send(("state",))
        conn.send_bytes(to_bytes(trainer.learner_state()))
    return request[0] != "stop"
