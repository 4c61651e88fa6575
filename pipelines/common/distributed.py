"""Data-parallel training on torch.distributed: the process group, the few collectives the train loop
needs, and the launcher behind ``train --devices N``.

A run is N ranks started by torchrun (or by :func:`launch`, which is torchrun's own elastic launcher called
from Python). Each rank reads its place from the variables torchrun sets (RANK, WORLD_SIZE, LOCAL_RANK,
MASTER_ADDR, MASTER_PORT); a process started without them is a world of one and never touches
torch.distributed. Backends: NCCL when the rank trains on CUDA (one GPU per local rank), gloo on the CPU.

Every collective has the group's timeout (``--dist-timeout``): a rank that dies or hangs makes the others
fail inside it. Such a failure becomes a one-line :class:`RankLost` naming the rank that saw it and what it
was doing; torchrun (or :func:`launch`) then stops the remaining ranks and names the rank that died.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from datetime import timedelta
from typing import Iterable

import torch

from .errors import UserError

DEFAULT_TIMEOUT_S = 1800.0  # torch's own default for gloo and NCCL


class RankLost(UserError):
    """A collective failed: another rank died, hung past the timeout or left."""

    exit_code = 1


class Interrupted(UserError):
    exit_code = 130


@dataclass
class World:
    """This process's place in the run. ``size == 1``: no process group, every collective is a no-op."""

    rank: int = 0
    size: int = 1
    local_rank: int = 0
    backend: str | None = None  # "gloo" / "nccl" once the group is up
    timeout_s: float = DEFAULT_TIMEOUT_S

    @property
    def distributed(self) -> bool:
        return self.size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    # ---- collectives (each a no-op in a world of one) ----
    def all_reduce_(self, tensor: torch.Tensor, op: str = "sum", what: str = "all-reduce") -> torch.Tensor:
        """In-place sum / max of ``tensor`` over the ranks (every rank ends with the same values)."""
        if self.distributed:
            import torch.distributed as dist

            ops = {"sum": dist.ReduceOp.SUM, "max": dist.ReduceOp.MAX, "min": dist.ReduceOp.MIN}
            self._guard(lambda: dist.all_reduce(tensor, op=ops[op]), what)
        return tensor

    def broadcast_(self, tensor: torch.Tensor, what: str = "broadcast") -> torch.Tensor:
        """In-place copy of rank 0's ``tensor`` to every rank."""
        if self.distributed:
            import torch.distributed as dist

            self._guard(lambda: dist.broadcast(tensor, src=0), what)
        return tensor

    def barrier(self, what: str = "barrier") -> None:
        """Wait for every rank: an all-reduce of one number, under the same guard and timeout as the others."""
        if self.distributed:
            self.all_reduce_(torch.zeros(1, device=self.device), what=what)

    def broadcast_int(self, value: int, what: str) -> int:
        """Rank 0's ``value`` on every rank."""
        t = torch.tensor([int(value)], dtype=torch.int64, device=self.device)
        return int(self.broadcast_(t, what)[0])

    @property
    def device(self) -> torch.device:
        """Where collective buffers live: the rank's GPU under NCCL, else the CPU."""
        return torch.device("cuda", torch.cuda.current_device()) if self.backend == "nccl" else torch.device("cpu")

    def _guard(self, fn, what: str) -> None:
        try:
            fn()
        except Exception as exc:  # gloo: RuntimeError / DistBackendError; NCCL: DistError subclasses
            raise RankLost(f"rank {self.rank} of {self.size}: {what} failed, another rank died, hung for more "
                           f"than --dist-timeout {self.timeout_s:g} s or left ({_first_line(exc)})") from None

    def close(self) -> None:
        if self.distributed:
            import torch.distributed as dist

            if dist.is_initialized():
                dist.destroy_process_group()


def _first_line(exc: Exception) -> str:
    """The first non-empty line of a backend's (often many-line) error, at most 200 characters."""
    return next((line.strip() for line in str(exc).splitlines() if line.strip()), type(exc).__name__)[:200]


def env_world() -> tuple[int, int, int]:
    """(rank, world size, local rank) from torchrun's variables; (0, 1, 0) without them."""
    try:
        size = int(os.environ.get("WORLD_SIZE", "1"))
        rank = int(os.environ.get("RANK", "0"))
        local = int(os.environ.get("LOCAL_RANK", str(rank)))
    except ValueError:
        raise UserError("RANK, WORLD_SIZE and LOCAL_RANK must be integers (as torchrun sets them)") from None
    if size < 1 or not 0 <= rank < size:
        raise UserError(f"RANK={rank} does not fit WORLD_SIZE={size}")
    return rank, size, local


def init_world(device_type: str, timeout_s: float = DEFAULT_TIMEOUT_S) -> World:
    """Join the process group torchrun set up (NCCL for ``device_type`` cuda, else gloo), or a world of one."""
    rank, size, local = env_world()
    world = World(rank=rank, size=size, local_rank=local, timeout_s=float(timeout_s))
    if size == 1:
        return world
    import torch.distributed as dist

    if not dist.is_available():
        raise UserError("this torch build has no torch.distributed")
    for name in ("MASTER_ADDR", "MASTER_PORT"):
        if name not in os.environ:
            raise UserError(f"WORLD_SIZE={size} but {name} is not set: start the ranks with torchrun "
                            "(or `scatter-recon train --devices N`)")
    backend = "nccl" if device_type == "cuda" else "gloo"
    if backend == "nccl":
        torch.cuda.set_device(local)
    try:
        dist.init_process_group(backend=backend, timeout=timedelta(seconds=float(timeout_s)))
    except Exception as exc:
        raise RankLost(f"rank {rank} of {size}: could not join the process group ({_first_line(exc)})") from None
    world.backend = backend
    return world


# ---- gradients ----
def all_reduce_gradients(world: World, params: Iterable[torch.Tensor]) -> None:
    """Sum every parameter's ``.grad`` over the ranks in one flat buffer (a parameter without a gradient on
    some rank counts as zeros there; one that has none on any rank keeps None, so Adam skips it as it would
    in one process)."""
    if not world.distributed:
        return
    params = [p for p in params if p.requires_grad]
    if not params:
        return
    present = torch.tensor([p.grad is not None for p in params], dtype=torch.float32, device=world.device)
    world.all_reduce_(present, what="gradient presence")
    live = [p for p, flag in zip(params, present.tolist()) if flag > 0]
    if not live:
        return
    flat = torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1).to(world.device)
                      for p in live])
    world.all_reduce_(flat, what="gradient all-reduce")
    offset = 0
    for p in live:
        n = p.numel()
        p.grad = flat[offset:offset + n].view_as(p).to(p.device).clone()
        offset += n


def broadcast_parameters(world: World, params: Iterable[torch.Tensor]) -> None:
    """Rank 0's values of ``params`` on every rank (as DDP does when it wraps a model)."""
    if not world.distributed:
        return
    params = list(params)
    if not params:
        return
    with torch.no_grad():
        flat = torch.cat([p.detach().reshape(-1).to(world.device) for p in params])
        world.broadcast_(flat, what="parameter broadcast")
        offset = 0
        for p in params:
            n = p.numel()
            p.copy_(flat[offset:offset + n].view_as(p).to(p.device))
            offset += n


# ---- the launcher of `train --devices N` ----
def strip_option(argv: list[str], name: str, takes_value: bool = True) -> list[str]:
    """``argv`` without ``name`` (``--name V`` or ``--name=V``)."""
    out, skip = [], False
    for arg in argv:
        if skip:
            skip = False
            continue
        if arg == name:
            skip = takes_value
            continue
        if takes_value and arg.startswith(name + "="):
            continue
        out.append(arg)
    return out


SHUTDOWN_TIMEOUT_S = 10  # seconds from the launcher's stop signal to its SIGKILL (see launch)


def _stop_workers_within_the_shutdown_timeout(seconds: int) -> None:
    """torch's launcher waits between its stop signal and SIGKILL for ``--shutdown-timeout`` only at the very
    end of a run: after a rank fails it first closes the others twice with a hard-coded 30 s (torch 2.13:
    ``SubprocessContext._poll`` calls ``close()`` with its default, ``LocalElasticAgent._stop_workers`` calls
    ``_shutdown()`` with its default), which a hung rank always runs out. Those two calls get ``seconds``
    too; calls that name a timeout keep it, and a torch without these names is left as it is."""
    from torch.distributed.elastic.agent.server.local_elastic_agent import LocalElasticAgent
    from torch.distributed.elastic.multiprocessing.api import PContext

    if getattr(PContext, "_scatter_recon_timeout", None) is not None:
        PContext._scatter_recon_timeout = LocalElasticAgent._scatter_recon_timeout = seconds
        return
    if not (hasattr(PContext, "close") and hasattr(LocalElasticAgent, "_shutdown")):
        return
    close = PContext.close

    def close_within(self, death_sig=None, timeout=None) -> None:
        close(self, death_sig, PContext._scatter_recon_timeout if timeout is None else timeout)

    def stop_workers(self, worker_group) -> None:
        self._shutdown(timeout=LocalElasticAgent._scatter_recon_timeout)

    PContext.close = close_within
    LocalElasticAgent._stop_workers = stop_workers
    PContext._scatter_recon_timeout = LocalElasticAgent._scatter_recon_timeout = seconds


def launch(nprocs: int, argv: list[str], *, what: str = "train") -> None:
    """Run ``python -m scattercli ARGV`` as ``nprocs`` ranks on this machine with torchrun's own elastic
    launcher (standalone rendezvous on a free local port, no restarts). A rank that fails stops the others;
    the first failure comes back as one line naming the rank and how it ended."""
    import logging

    from torch.distributed.elastic.multiprocessing.api import SignalException
    from torch.distributed.elastic.multiprocessing.errors import ChildFailedError
    from torch.distributed.run import get_args_parser, run as torchrun

    # How long the launcher waits between its SIGTERM (or SIGINT) to the ranks and a SIGKILL: a rank stopped by
    # Ctrl-C writes its checkpoint in that time; a hung rank never answers, and the others have already
    # exited, so the whole wait is dead time (torch's default is 30 s). TORCH_ELASTIC_SHUTDOWN_TIMEOUT wins.
    shutdown = os.environ.get("TORCH_ELASTIC_SHUTDOWN_TIMEOUT", str(SHUTDOWN_TIMEOUT_S))
    args = get_args_parser().parse_args(
        ["--standalone", "--nnodes", "1", "--nproc-per-node", str(nprocs), "--max-restarts", "0",
         "--monitor-interval", "0.5", "--shutdown-timeout", shutdown, "-m", "scattercli", *argv])
    # torchrun's agent logs each start and stop, and a failure as a table; the one line below says it
    for name in list(logging.root.manager.loggerDict):
        if name.startswith("torch.distributed"):
            logging.getLogger(name).setLevel(logging.CRITICAL)
    _stop_workers_within_the_shutdown_timeout(int(shutdown))
    try:
        torchrun(args)
    except ChildFailedError as exc:
        rank, failure = exc.get_first_failure()
        raise UserError(f"{what} with {nprocs} processes stopped: rank {rank} {_how_it_ended(failure)}, and "
                        "the other ranks were stopped") from None
    except SignalException as exc:  # Ctrl-C or SIGTERM: the agent passed it on to the ranks and waited
        raise Interrupted(f"{what} with {nprocs} processes interrupted by {exc.sigval.name}; the ranks "
                          "were asked to checkpoint and stop (rank 0 says where, above)") from None
    finally:
        sys.stdout.flush()


def _how_it_ended(failure) -> str:
    code = int(failure.exitcode)
    if code < 0:
        import signal as _signal

        try:
            name = _signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        return f"was killed by {name}"
    return f"exited with status {code}"
