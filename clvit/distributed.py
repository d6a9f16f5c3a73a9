"""Several training processes (GPUs, machines) with PyTorch's own stack, started by torchrun.

    torchrun --nproc-per-node 4 -m clvit train --config run.yaml
    python -m torch.distributed.run --nnodes 2 --node-rank 0 --master-addr HOST --nproc-per-node 8 -m clvit train ...

torchrun sets RANK, WORLD_SIZE, LOCAL_RANK, LOCAL_WORLD_SIZE, MASTER_ADDR and MASTER_PORT for
every process; `setup()` reads them and joins the default process group (env://) once per
process: NCCL for CUDA tensors, gloo for CPU tensors (both at once on GPUs, so the small control
messages below never touch the GPU). Without torchrun (no WORLD_SIZE, or 1) every helper here is
a no-op for one process of rank 0, so the same code runs both ways.
"""

from __future__ import annotations

import atexit
import os
from dataclasses import dataclass
from datetime import timedelta

import torch
import torch.distributed as dist

from .errors import ClvitError

DEVICES = ("auto", "cpu", "cuda", "mps")


@dataclass(frozen=True)
class Context:
    """Where this process stands: `world` processes in all, this one is `rank` (0..world-1),
    `local_rank` among the `local_world` processes of its machine; `device` is the one it uses."""

    world: int = 1
    rank: int = 0
    local_rank: int = 0
    local_world: int = 1
    device: torch.device = torch.device("cpu")

    @property
    def distributed(self) -> bool:
        return self.world > 1

    @property
    def is_rank0(self) -> bool:
        return self.rank == 0


def _env_int(name: str, default: int) -> int:
    text = os.environ.get(name)
    if text is None or text == "":
        return default
    try:
        return int(text)
    except ValueError:
        raise ClvitError(f"environment variable {name}={text!r}: expected an integer (set by torchrun)") from None


def env_ranks() -> tuple[int, int, int, int]:
    """(world, rank, local_rank, local_world) from torchrun's environment; (1, 0, 0, 1) without it."""
    world = _env_int("WORLD_SIZE", 1)
    rank = _env_int("RANK", 0)
    local_rank = _env_int("LOCAL_RANK", 0)
    local_world = _env_int("LOCAL_WORLD_SIZE", world)
    if world < 1 or not 0 <= rank < world or not 0 <= local_rank < max(local_world, 1):
        raise ClvitError(
            f"RANK={rank}, LOCAL_RANK={local_rank}, WORLD_SIZE={world}: inconsistent "
            "(start several processes with torchrun, not by hand)"
        )
    return world, rank, local_rank, local_world


def resolve_device(name: str, local_rank: int = 0, world: int = 1) -> torch.device:
    """'auto' | 'cpu' | 'cuda' | 'cuda:N' | 'mps' -> a torch.device. auto picks CUDA, then (in a
    single process) Apple's MPS, then the CPU. With several processes, CUDA means the GPU
    LOCAL_RANK of this machine (one GPU per process, as torchrun intends)."""
    name = (name or "auto").strip().lower()
    base, _, index = name.partition(":")
    if base not in DEVICES or (index and (base != "cuda" or not index.isdigit())):
        raise ClvitError(f"--device {name!r}: choose one of {', '.join(DEVICES)} (or cuda:N)")
    has_mps = getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available()
    if base == "auto":
        base = "cuda" if torch.cuda.is_available() else "mps" if has_mps and world == 1 else "cpu"
    if base == "cuda":
        if not torch.cuda.is_available():
            raise ClvitError(
                f"--device {name}: no CUDA GPU visible to PyTorch (torch {torch.__version__}); use --device cpu"
            )
        if world > 1:
            if index:
                raise ClvitError(
                    f"--device {name}: with several processes each takes GPU LOCAL_RANK; "
                    "give --device cuda (choose GPUs with CUDA_VISIBLE_DEVICES)"
                )
            if local_rank >= torch.cuda.device_count():
                raise ClvitError(
                    f"LOCAL_RANK {local_rank}: this machine has only {torch.cuda.device_count()} "
                    "GPU(s); start at most that many processes per node"
                )
            return torch.device("cuda", local_rank)
        return torch.device(name if index else "cuda")
    if base == "mps":
        if not has_mps:
            raise ClvitError("--device mps: Apple MPS is not available here; use --device cpu")
        if world > 1:
            raise ClvitError("--device mps: multi-process training needs CUDA or the CPU")
        return torch.device("mps")
    return torch.device("cpu")


def setup(device: str = "auto") -> Context:
    """This process's Context; under torchrun, join the process group first (once per process:
    a later call, e.g. the next phase of the weak loop, reuses it)."""
    world, rank, local_rank, local_world = env_ranks()
    dev = resolve_device(device, local_rank, world)
    if world > 1 and not dist.is_initialized():
        # Others wait while rank 0 validates and writes checkpoints: allow it half an hour.
        timeout = timedelta(minutes=30)
        if dev.type == "cuda":
            torch.cuda.set_device(dev)
            dist.init_process_group("cpu:gloo,cuda:nccl", timeout=timeout, device_id=dev)
        else:
            dist.init_process_group("gloo", timeout=timeout)
        atexit.register(cleanup)
    return Context(world, rank, local_rank, local_world, dev)


def active() -> bool:
    return dist.is_available() and dist.is_initialized()


def is_rank0() -> bool:
    """True in the process that writes files and prints (rank 0, or the only process)."""
    return not active() or dist.get_rank() == 0


def barrier() -> None:
    """Wait until every process got here (no-op in a single process)."""
    if active():
        dist.barrier()


def broadcast(obj, src: int = 0):
    """Rank `src`'s `obj` (any picklable value this program made, never a user's file) on every rank."""
    if not active():
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=src, device=torch.device("cpu"))
    return box[0]


def broadcast_flags(*flags: bool) -> tuple[bool, ...]:
    """Rank 0's booleans on every rank: decisions taken on one clock (stop now, save now), so
    that all processes take the same number of steps and meet at the same collectives."""
    if not active():
        return tuple(bool(f) for f in flags)
    t = torch.tensor([int(bool(f)) for f in flags], dtype=torch.int32)
    dist.broadcast(t, src=0)
    return tuple(bool(v) for v in t.tolist())


def broadcast_buffers(module: torch.nn.Module, src: int = 0) -> None:
    """Copy rank `src`'s buffers (batch-norm running statistics) to every rank. DDP does so before
    each forward; after the last step each process has updated its own, so end on rank 0's."""
    if active():
        for buffer in module.buffers():
            dist.broadcast(buffer, src=src)


def gather(obj) -> list:
    """Every rank's `obj`, in rank order, on every rank ([obj] in a single process)."""
    if not active():
        return [obj]
    out = [None] * dist.get_world_size()
    dist.all_gather_object(out, obj)
    return out


def raise_if_any(error: str | None) -> None:
    """Raise the first rank's error on every rank, so a problem one process finds (a missing
    file, a bad flag) stops them all with one message instead of leaving the others waiting."""
    errors = [e for e in gather(error) if e]
    if errors:
        raise ClvitError(errors[0])


def on_rank0(work, *args, **kwargs):
    """`work(*args, **kwargs)` in rank 0 alone, its result on every rank. Under torchrun only one
    process may predict, write a labelling project or print; the others wait here, so every rank
    sees the same state afterwards. A ClvitError there is raised on every rank. Without torchrun:
    just the call."""
    if not active():
        return work(*args, **kwargs)
    result, error = None, None
    if is_rank0():
        try:
            result = work(*args, **kwargs)
        except ClvitError as e:
            error = str(e)
    result, error = broadcast((result, error))
    barrier()
    if error:
        raise ClvitError(error)
    return result


def cleanup() -> None:
    """Leave the process group (registered at exit by setup(); safe to call twice)."""
    if active():
        dist.destroy_process_group()
