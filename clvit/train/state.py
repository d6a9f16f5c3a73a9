"""The training state: what `--resume` reads to carry on where a run stopped.

state.safetensors holds tensors `model.*` (the weights), `optim.<param>.<key>` (the optimiser's
per-parameter state), `rng.torch` (rank 0's RNG; `rng.torch.<rank>` for the other processes)
and one metadata entry `loop`: JSON of the LoopPosition plus `param_groups` (the optimiser's
settings), `model` (its registry name), `scaler` (fp16 loss scaling) and `world_size`.
It is written atomically, so a run killed at any moment finds the last complete one.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import torch

from ..checkpoint import read_safetensors, tensors_to_bytes
from ..errors import ClvitError
from ..io import write_bytes
from .sampler import steps_per_epoch


@dataclass
class LoopPosition:
    """Where a run stands. Counted in samples, not batches, so a run may resume with another
    number of processes (see EpochSampler)."""

    epoch: int = 0  # epochs completed
    samples_in_epoch: int = 0  # of the current epoch, all processes together
    samples: int = 0  # in total
    step: int = 0  # optimiser steps in total
    seconds: float = 0.0  # training time so far
    best_score: float | None = None  # val IoU (or -train loss) of best.safetensors
    history: list[dict] = field(default_factory=list)  # one record per epoch end (metrics.jsonl)

    def steps_left(self, n: int, epochs: int, batch: int, world: int) -> int:
        """Optimiser steps from here to the end of the last epoch with `world` processes."""
        if self.epoch >= epochs:
            return 0
        this_epoch = steps_per_epoch(n - self.samples_in_epoch, batch, world)
        return this_epoch + (epochs - self.epoch - 1) * steps_per_epoch(n, batch, world)


def write_state(
    path: Path,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    rng_states: list[torch.Tensor],
    position: LoopPosition,
    *,
    model_name: str,
    scaler_state: dict,
    world_size: int,
) -> None:
    """Write the state file (rank 0 only; `rng_states` holds every process's RNG, rank 0's first)."""
    loop = {
        **asdict(position),
        "param_groups": optimizer.state_dict()["param_groups"],
        "model": model_name,
        "scaler": scaler_state,
        "world_size": world_size,
    }
    tensors = {f"model.{k}": v for k, v in model.state_dict().items()}
    for idx, st in optimizer.state_dict()["state"].items():
        for key, value in st.items():
            tensors[f"optim.{idx}.{key}"] = value if torch.is_tensor(value) else torch.tensor(value)
    tensors["rng.torch"] = rng_states[0]
    for rank, state in enumerate(rng_states[1:], start=1):
        tensors[f"rng.torch.{rank}"] = state
    write_bytes(path, tensors_to_bytes(tensors, {"loop": json.dumps(loop)}))


def read_state(
    path: Path,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    *,
    n: int,
    batch: int,
    rank: int = 0,
    seed: int = 0,
) -> tuple[LoopPosition, dict | None]:
    """Load weights, optimiser and this process's RNG from the state file into `model` and
    `optimizer`; returns the loop position and the saved loss-scaler state (or None).
    `n` and `batch` convert states written before positions were counted in samples."""
    tensors, metadata = read_safetensors(path)
    if "loop" not in metadata:
        raise ClvitError(f"{path}: not a clvit training state")
    loop = json.loads(metadata["loop"])
    own = {k[len("model.") :]: v for k, v in tensors.items() if k.startswith("model.")}
    try:
        model.load_state_dict(own)
    except RuntimeError:
        raise ClvitError(f"{path}: training state is for another model than {loop['model']!r}") from None
    optim_state = optimizer.state_dict()
    optim_state["param_groups"] = loop["param_groups"]
    state: dict[int, dict] = {}
    for k, v in tensors.items():
        if k.startswith("optim."):
            _, idx, key = k.split(".", 2)
            state.setdefault(int(idx), {})[key] = v
    optim_state["state"] = state
    optimizer.load_state_dict(optim_state)
    rng_key = "rng.torch" if rank == 0 else f"rng.torch.{rank}"
    if rng_key in tensors:
        torch.set_rng_state(tensors[rng_key])
    else:  # a process the saved run did not have: a fresh stream of its own
        torch.manual_seed(seed + rank + 7919 * loop.get("step", 0))
    if "samples_in_epoch" not in loop:  # written when positions were batches of one process
        loop["samples_in_epoch"] = min(n, loop.pop("batch_in_epoch", 0) * batch)
    loop.setdefault("samples", loop["epoch"] * n + loop["samples_in_epoch"])
    position = LoopPosition(**{f.name: loop[f.name] for f in fields(LoopPosition) if f.name in loop})
    return position, loop.get("scaler")
