"""What the ranks of one training run exchange beyond the gradients (``common.distributed`` has the world
and the gradient all-reduce): the step's logged sums, density statistics, the model's per-view caches,
agreement on stopping, and the checks that the ranks never fork. One process: each is a no-op."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import torch

from ..common.distributed import World
from .session import Session, parameters


@torch.no_grad()
def check_ranks_agree(world: World, s: Session, step: int) -> None:
    """After density control: every rank holds the same number of Gaussians and the same parameters (their
    sum, compared as min = max over the ranks); anything else would be a bug that silently forks the run."""
    params = parameters(s.optimizer)
    probe = torch.tensor([float(s.model.num_gaussians), *(float(p.double().sum()) for p in params)],
                         dtype=torch.float64, device=world.device)
    low = world.all_reduce_(probe.clone(), "min", what=f"the rank check of step {step}")
    high = world.all_reduce_(probe.clone(), "max", what=f"the rank check of step {step}")
    if not torch.equal(low, high):
        raise RuntimeError(f"ranks hold different models after density control at step {step} "
                           f"({int(low[0])}..{int(high[0])} Gaussians)")


@torch.no_grad()
def merge_buffers(world: World, before: list[torch.Tensor], after: list[torch.Tensor], step: int) -> None:
    """Every rank's copy of the model's caches gets the entries any rank changed this step (the ranks render
    different views, which write different entries; an entry two ranks wrote gets their mean)."""
    for old, new in zip(before, after):
        changed = new != old
        value = torch.where(changed, new, torch.zeros_like(new)).to(torch.float64)
        packed = torch.stack([value, changed.to(torch.float64)]).to(world.device)
        world.all_reduce_(packed, what=f"the model caches of step {step}")
        writers = packed[1].to(new.device)
        merged = torch.where(writers > 0, (packed[0].to(new.device) / writers.clamp_min(1)).to(new.dtype), new)
        new.copy_(merged)


def sum_step(world: World, loss_sum: float, psnr_sum: float, failed: int, sums: dict[str, float], step: int
             ) -> tuple[float, float, int, dict[str, float]]:
    """The step's loss, PSNR, failed views and logged terms summed over the ranks."""
    if not world.distributed:
        return loss_sum, psnr_sum, failed, sums
    keys = list(sums)  # the same terms in the same order on every rank
    summary = torch.tensor([loss_sum, psnr_sum, float(failed), *(sums[k] for k in keys)], dtype=torch.float64,
                           device=world.device)
    world.all_reduce_(summary, what=f"the loss of step {step}")
    return float(summary[0]), float(summary[1]), int(summary[2]), dict(zip(keys, summary[3:].tolist()))


def sum_statistics(world: World, view_stats: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]], step: int
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The density statistics (view-space gradient, count, radius) of the step's views, summed (radii: the
    maximum) over the views and the ranks."""
    grad2d, count, radius = view_stats[0]
    for g, c, r in view_stats[1:]:
        grad2d, count, radius = grad2d + g, count + c, torch.maximum(radius, r)
    if world.distributed:
        n = grad2d.shape[0]
        summed = world.all_reduce_(torch.cat([grad2d, count]).to(world.device),
                                   what=f"the density statistics of step {step}").to(grad2d.device)
        grad2d, count = summed[:n], summed[n:]
        radius = world.all_reduce_(radius.to(world.device), "max",
                                   what=f"the density statistics of step {step}").to(grad2d.device)
    return grad2d, count, radius


def agree(world: World, out_of_time: bool, interrupted: bool) -> tuple[bool, bool]:
    """(rank 0's out-of-time decision, whether any rank was interrupted), the same on every rank."""
    if not world.distributed:
        return out_of_time, interrupted
    flags = torch.tensor([float(out_of_time and world.is_main), float(interrupted)], device=world.device)
    world.all_reduce_(flags, "max", what="the end of the step")
    return bool(flags[0] > 0), bool(flags[1] > 0)


def from_rank0(world: World, value: float, what: str) -> float:
    if not world.distributed:
        return value
    return float(world.broadcast_(torch.tensor([value], dtype=torch.float64, device=world.device), what)[0])


# ---- test hooks (environment variables, read only by the tests) ----
def hook_kill_step(world: World) -> tuple[int, int] | None:
    """SCATTER_RECON_TEST_KILL="RANK:STEP[:stop]": at the start of that step that rank SIGKILLs itself (or,
    with ``stop``, SIGSTOPs itself: a rank that hangs). Returns (step, signal) for this rank."""
    spec = os.environ.get("SCATTER_RECON_TEST_KILL")
    if not spec:
        return None
    rank, step, *how = spec.split(":")
    sig = signal.SIGSTOP if how == ["stop"] else signal.SIGKILL
    return (int(step), sig) if int(rank) == world.rank else None


def hook_dump_rank_state(world: World, s: Session) -> None:
    """SCATTER_RECON_TEST_RANK_STATE=DIR: each rank writes its final model to DIR/rank-R.pt."""
    folder = os.environ.get("SCATTER_RECON_TEST_RANK_STATE")
    if folder:
        Path(folder).mkdir(parents=True, exist_ok=True)
        torch.save(s.model.state_dict(), Path(folder) / f"rank-{world.rank}.pt")
