"""One training loop for every model in the registry (CL-ViT and the baselines alike).

    cfg = TrainConfig(model="clvit-light", data="data", train_sites=["florida", "spain"],
                      val_site="mexico", out="runs/light")
    result = train(cfg)            # result.best -> runs/light/best.safetensors

The same call runs in one process or in several started by torchrun (one per GPU, on one or many
machines): DistributedDataParallel averages the gradients, each process trains on its share of
every epoch (`batch` is per process), batch norm is synchronised across GPUs, and only rank 0
validates and writes files. See the README, 'clvit train'.

A run folder holds: best.safetensors and last.safetensors (weights + metadata, what every other
command takes as --weights), state.safetensors (weights, optimiser, RNG and loop position: what
--resume reads), config.yaml + config.json (the configuration used, clvit version, git commit),
metrics.jsonl (one line per validation) and tb/ (TensorBoard).
The state is saved every `save_every_s` seconds and at the end of every epoch, atomically, so a
run killed at any moment resumes from its last save and then follows the same path it would
have taken without the kill (sample order and augmentation are seeded per epoch and sample).
The loop position is counted in samples, not batches, so a run may resume with another number
of processes (see EpochSampler).
"""

from __future__ import annotations

import json
import math
import os
import time
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader, Sampler

from . import distributed
from .checkpoint import ModelMeta, load_weights, read_safetensors, save_checkpoint, tensors_to_bytes
from .data.dataset import CavelineDataset, Sample, find_samples
from .errors import ClvitError
from .io import atomic_open, write_bytes
from .losses import skeleton_recall_loss
from .metrics import SegmentationScores

# Recipes set the optimiser and defaults; explicit flags override them.
RECIPES = {
    # The paper's: RMSprop, lr 1e-5, momentum 0.9, weight decay 1e-8, 960x540. Made for
    # pretrained backbones; from scratch it learns very slowly.
    "paper": dict(optimizer="rmsprop", lr=1e-5, weight_decay=1e-8, size=(960, 540), schedule="constant",
                  augment="basic", lambda_thin=0.0),
    # From scratch on a CPU: AdamW with warm-up and cosine decay at a small size.
    "cpu": dict(optimizer="adamw", lr=2e-3, weight_decay=1e-4, size=(320, 180), schedule="cosine",
                augment="strong", lambda_thin=0.0),  # the skeleton-recall term measured no gain (BENCHMARKS)
}
AMP_MODES = ("auto", "bf16", "fp16", "off")


@dataclass
class TrainConfig:
    model: str = "clvit-light"
    data: str | None = None                 # dataset root (ROOT/<site>/images, masks)
    train_sites: list[str] = field(default_factory=lambda: ["florida", "spain"])
    val_site: str | None = "mexico"
    out: str = "runs/clvit"
    recipe: str = "cpu"
    size: tuple[int, int] | None = None     # (width, height); None: the recipe's
    epochs: int = 20
    batch: int = 8                          # per process: a run of N processes steps on N * batch
    lr: float | None = None                 # None: the recipe's
    weight_decay: float | None = None
    lambda_ce: float = 1.0                  # paper Eq. 3
    lambda_dice: float = 1.0
    lambda_thin: float | None = None        # skeleton-recall term (clvit.losses); None: the recipe's
    augment: str | None = None              # strong | basic (clvit.data.augment); None: the recipe's
    threshold: float = 0.5
    seed: int = 0
    pretrained: str | None = None           # local .safetensors backbone weights
    init_weights: str | None = None         # start from a whole clvit checkpoint (e.g. the previous weak phase)
    model_kwargs: dict = field(default_factory=dict)
    workers: int | None = None              # data-loading processes; None: 0 on the CPU, several on a GPU
    device: str = "auto"                    # auto | cpu | cuda | mps (under torchrun: GPU LOCAL_RANK)
    amp: str = "auto"                       # mixed precision: auto (bf16, else fp16, on CUDA; off elsewhere) | bf16 | fp16 | off
    compile: bool = False                   # torch.compile the model (slow first steps, faster later)
    sync_bn: bool = True                    # SyncBatchNorm across GPUs when several processes train
    max_minutes: float | None = None        # stop (and save) after this much training time
    max_steps: int | None = None            # stop after this many optimiser steps in total
    save_every_s: float = 60.0
    progress: bool = True
    # Explicit sample lists (used by the weak-supervision loop) replace data/train_sites/val_site.
    train_samples: list[Sample] | None = None
    val_samples: list[Sample] | None = None

    def resolved(self) -> "TrainConfig":
        """A copy with the recipe's defaults filled in."""
        if self.recipe not in RECIPES:
            raise ClvitError(f"recipe {self.recipe!r}: choose one of {', '.join(RECIPES)}")
        if self.amp not in AMP_MODES:
            raise ClvitError(f"amp {self.amp!r}: choose one of {', '.join(AMP_MODES)}")
        for name in ("epochs", "batch"):
            if getattr(self, name) < 1:
                raise ClvitError(f"{name} {getattr(self, name)}: must be at least 1")
        if self.workers is not None and self.workers < 0:
            raise ClvitError(f"workers {self.workers}: must be 0 or more")
        r = RECIPES[self.recipe]
        d = asdict(self)
        d["train_samples"], d["val_samples"] = self.train_samples, self.val_samples
        d["size"] = tuple(self.size or r["size"])
        d["lr"] = self.lr if self.lr is not None else r["lr"]
        d["weight_decay"] = self.weight_decay if self.weight_decay is not None else r["weight_decay"]
        d["lambda_thin"] = self.lambda_thin if self.lambda_thin is not None else r["lambda_thin"]
        d["augment"] = self.augment or r["augment"]
        return TrainConfig(**d)

    def to_json(self) -> dict:
        d = asdict(self)
        for k in ("train_samples", "val_samples"):
            d[k] = None if d[k] is None else len(d[k])
        return d


@dataclass
class TrainResult:
    best: Path
    last: Path
    history: list[dict]
    model: torch.nn.Module | None = field(default=None, repr=False)  # the trained model, in memory


def caveline_loss(logits: torch.Tensor, target: torch.Tensor, weight: torch.Tensor | None = None,
                  lambda_ce: float = 1.0, lambda_dice: float = 1.0, smooth: float = 1.0,
                  lambda_thin: float = 0.0) -> torch.Tensor:
    """λ_CE·BCE + λ_D·Dice (paper Eq. 1-3), per image, then averaged with per-sample weights.

    Dice = 1 - (2Σyŷ + s) / (Σy² + Σŷ² + s); the smoothing s makes an empty mask predicted empty
    cost nothing instead of 0/0.
    """
    bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none").mean(dim=(1, 2, 3))
    p = torch.sigmoid(logits)
    inter = (p * target).sum(dim=(1, 2, 3))
    dice = 1 - (2 * inter + smooth) / ((target ** 2).sum(dim=(1, 2, 3)) + (p ** 2).sum(dim=(1, 2, 3)) + smooth)
    per_image = lambda_ce * bce + lambda_dice * dice
    if lambda_thin:  # pays for every part of a thin line found, not for most pixels of a thick one
        per_image = per_image + lambda_thin * skeleton_recall_loss(logits, target)
    if weight is None:
        return per_image.mean()
    return (per_image * weight).sum() / weight.sum().clamp_min(1e-8)


class EpochSampler(Sampler):
    """A fresh seeded permutation of the n samples per epoch, the same in every process.

    `skip` is how many samples of this epoch the run has already trained on, all processes
    together. What is left is padded to a multiple of `world` (repeating its first samples) and
    dealt round-robin: process `rank` gets every world-th sample, every process the same count.
    So after k steps of `batch` the run has used exactly the first k * batch * world samples of
    the permutation, whatever `world` is: a run resumes with any number of processes without
    repeating or leaving out a sample of the epoch. Yields `epoch * n + i` so the dataset can
    seed each sample's augmentation from it, in any worker process.
    """

    def __init__(self, n: int, seed: int, epoch: int = 0, skip: int = 0, world: int = 1, rank: int = 0):
        self.n, self.seed, self.world, self.rank = n, seed, world, rank
        self.set_epoch(epoch, skip)

    def set_epoch(self, epoch: int, skip: int = 0) -> None:
        self.epoch, self.skip = epoch, skip

    def order(self) -> list[int]:
        g = torch.Generator().manual_seed(self.seed * 100003 + self.epoch)
        left = torch.randperm(self.n, generator=g).tolist()[self.skip:]
        if not left:
            return []
        padded = math.ceil(len(left) / self.world) * self.world
        left = (left * self.world)[:padded]  # equal share per process
        return left[self.rank::self.world]

    def __iter__(self):
        return iter([self.epoch * self.n + i for i in self.order()])

    def __len__(self) -> int:
        return len(self.order())


class SeededDataset(torch.utils.data.Dataset):
    """Wraps CavelineDataset: index `epoch * n + i` -> sample i, augmentation seeded by (seed, index)."""

    def __init__(self, base: CavelineDataset, seed: int):
        self.base, self.seed = base, seed

    def __len__(self):
        return len(self.base)

    def __getitem__(self, index: int) -> dict:
        if self.base.augment is not None:
            self.base.augment.set_random_seed(self.seed * 1_000_003 + index)
        return self.base[index % len(self.base)]


def make_optimizer(name: str, params, lr: float, weight_decay: float) -> torch.optim.Optimizer:
    if name == "rmsprop":
        return torch.optim.RMSprop(params, lr=lr, momentum=0.9, weight_decay=weight_decay)
    return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay)


def lr_factor(step: int, total: int, schedule: str, warmup: int = 20, time_share: float = 0.0) -> float:
    """Warm-up then cosine decay over the run; `time_share` (elapsed / --max-minutes) lets a
    time-limited run finish its decay when its time, not its epochs, runs out."""
    if schedule == "constant":
        return 1.0
    if step < warmup:
        return (step + 1) / warmup
    progress = min(max((step - warmup) / max(total - warmup, 1), time_share), 1.0)
    return 0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * progress))


def resolve_samples(cfg: TrainConfig) -> tuple[list[Sample], list[Sample]]:
    if cfg.train_samples is not None:
        train_samples, val_samples = cfg.train_samples, cfg.val_samples or []
    else:
        if cfg.data is None:
            raise ClvitError("no training data: give --data ROOT")
        if cfg.val_site and cfg.val_site in cfg.train_sites:
            raise ClvitError(f"site {cfg.val_site!r} is both a training and the validation site")
        train_samples = find_samples(cfg.data, cfg.train_sites)
        val_samples = find_samples(cfg.data, [cfg.val_site]) if cfg.val_site else []
    if not train_samples:
        raise ClvitError("no training samples")
    return train_samples, val_samples


def amp_dtype(mode: str, device: torch.device) -> torch.dtype | None:
    """The autocast dtype for --amp on this device; None means full fp32. 'auto' uses bf16 on GPUs
    that have it (no loss scaling needed), fp16 with loss scaling on older GPUs, fp32 elsewhere."""
    if mode == "off":
        return None
    if mode == "auto":
        if device.type != "cuda":
            return None
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    if mode == "fp16":
        if device.type != "cuda":
            raise ClvitError(f"--amp fp16 needs a CUDA GPU (device is {device}); use --amp bf16 or off")
        return torch.float16
    if mode == "bf16":
        if device.type == "cuda" and not torch.cuda.is_bf16_supported():
            raise ClvitError(f"--amp bf16: {torch.cuda.get_device_name(device)} has no bfloat16; use --amp fp16")
        return torch.bfloat16
    raise ClvitError(f"amp {mode!r}: choose one of {', '.join(AMP_MODES)}")


def data_workers(requested: int | None, device: torch.device, local_world: int = 1) -> int:
    """Data-loading processes per training process. On the CPU the model needs every core
    (0: load in the training process); on a GPU, enough workers to keep it fed, sharing this
    machine's cores among its training processes."""
    if requested is not None:
        return requested
    if device.type == "cpu":
        return 0
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(8, cores // max(local_world, 1) - 1))


def _quiet_worker(_worker_id: int) -> None:
    """One thread per data-loading worker: many workers each starting a thread pool would
    fight over the cores the GPU's feeder needs."""
    import cv2

    cv2.setNumThreads(1)
    torch.set_num_threads(1)


def _has_batch_norm(model: torch.nn.Module) -> bool:
    return any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in model.modules())


@torch.no_grad()
def validate(model, loader, cfg: TrainConfig, device, amp: torch.dtype | None = None) -> dict:
    """Validation loss and caveline metrics at the training size."""
    model.eval()
    scores, losses = SegmentationScores(), []
    for batch in loader:
        x, y = batch["image"].to(device, non_blocking=True), batch["mask"].to(device, non_blocking=True)
        with torch.autocast(device.type, dtype=amp) if amp else nullcontext():
            logits = model(x)
        logits = logits.float()
        losses.append(caveline_loss(logits, y, None, cfg.lambda_ce, cfg.lambda_dice, lambda_thin=cfg.lambda_thin).item() * len(x))
        pred = (torch.sigmoid(logits) > cfg.threshold).cpu().numpy()
        for p, t in zip(pred[:, 0], y.cpu().numpy()[:, 0]):
            scores.update(p, t)
    model.train()
    return {"val_loss": sum(losses) / max(len(loader.dataset), 1), **{f"val_{k}": v for k, v in scores.result().items()}}


def _state_tensors(model, optimizer, rng_states: list[torch.Tensor]) -> dict[str, torch.Tensor]:
    tensors = {f"model.{k}": v for k, v in getattr(model, "module", model).state_dict().items()}
    for idx, st in optimizer.state_dict()["state"].items():
        for key, value in st.items():
            tensors[f"optim.{idx}.{key}"] = value if torch.is_tensor(value) else torch.tensor(value)
    tensors["rng.torch"] = rng_states[0]  # rank 0's, the only one of a single-process run
    for rank, state in enumerate(rng_states[1:], start=1):
        tensors[f"rng.torch.{rank}"] = state
    return tensors


def _load_state(path: Path, model, optimizer, rank: int = 0, seed: int = 0) -> dict:
    tensors, metadata = read_safetensors(path)
    if "loop" not in metadata:
        raise ClvitError(f"{path}: not a clvit training state")
    loop = json.loads(metadata["loop"])
    target = getattr(model, "module", model)
    own = {k[len("model."):]: v for k, v in tensors.items() if k.startswith("model.")}
    try:
        target.load_state_dict(own)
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
    return loop


def _loop_position(loop: dict, n: int, batch: int) -> dict:
    """States written before positions were counted in samples held batches of one process."""
    if "samples_in_epoch" not in loop:
        loop["samples_in_epoch"] = min(n, loop.pop("batch_in_epoch", 0) * batch)
    loop.setdefault("samples", loop["epoch"] * n + loop["samples_in_epoch"])
    return loop


def _steps_left(loop: dict, n: int, cfg: TrainConfig, world: int) -> int:
    """Optimiser steps from this position to the end of the last epoch, with `world` processes."""
    if loop["epoch"] >= cfg.epochs:
        return 0
    per_epoch = math.ceil(math.ceil(n / world) / cfg.batch)
    this_epoch = math.ceil(math.ceil((n - loop["samples_in_epoch"]) / world) / cfg.batch)
    return this_epoch + (cfg.epochs - loop["epoch"] - 1) * per_epoch


def _compile_supported() -> bool:
    import torch._dynamo

    return torch._dynamo.is_dynamo_supported()


def _compile_error(e: Exception) -> ClvitError:
    first = (str(e).strip().splitlines() or [""])[0][:200]
    return ClvitError(f"--compile: torch.compile failed on this machine ({type(e).__name__}: {first}); "
                      "train without --compile")


def train(cfg: TrainConfig, resume: bool = False) -> TrainResult:
    """Train cfg.model; with resume=True continue the run in cfg.out from its last saved state.
    Under torchrun every process calls this with the same cfg; all of them return the same
    history, and only rank 0 writes the run folder."""
    from torch.nn.parallel import DistributedDataParallel

    from .config import save_run_config
    from .models import create_model

    cfg = cfg.resolved()
    ctx = distributed.setup(cfg.device)
    device, rank0 = ctx.device, ctx.is_rank0
    out = Path(cfg.out)
    state_path = out / "state.safetensors"

    # Checks that can fail on bad input run in every process; one failure stops them all.
    error = None
    try:
        if resume and not state_path.is_file():
            raise ClvitError(f"{out}: nothing to resume (no state.safetensors)")
        if not resume and state_path.is_file():
            raise ClvitError(f"{out}: already holds a run; use --resume to continue it or choose another --out")
        train_samples, val_samples = resolve_samples(cfg)
        amp = amp_dtype(cfg.amp, device)
        if cfg.compile and not _compile_supported():
            raise ClvitError(f"--compile: torch.compile does not support this Python/PyTorch "
                             f"(torch {torch.__version__}); train without --compile")
    except ClvitError as e:
        error = str(e)
    distributed.raise_if_any(error)
    if rank0:
        out.mkdir(parents=True, exist_ok=True)
    # Rank 0 seeds as a single process would, so a 1-process run is the run it always was;
    # DDP copies rank 0's initial weights to the others, the other seeds only drive their noise.
    torch.manual_seed(cfg.seed + ctx.rank)
    np.random.seed(cfg.seed + ctx.rank)
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True  # one input size for the whole run: let cuDNN pick kernels

    workers = data_workers(cfg.workers, device, ctx.local_world)
    loader_options = dict(num_workers=workers, pin_memory=device.type == "cuda", persistent_workers=workers > 0,
                          worker_init_fn=_quiet_worker if workers else None)
    train_set = SeededDataset(CavelineDataset(train_samples, cfg.size, augment=cfg.augment), cfg.seed)
    n = len(train_set)
    sampler = EpochSampler(n, cfg.seed, world=ctx.world, rank=ctx.rank)
    loader = DataLoader(train_set, batch_size=cfg.batch, sampler=sampler, drop_last=False, **loader_options)
    val_loader = (DataLoader(CavelineDataset(val_samples, cfg.size), batch_size=cfg.batch, **loader_options)
                  if rank0 and val_samples else None)

    net = create_model(cfg.model, pretrained=cfg.pretrained, **cfg.model_kwargs)
    if cfg.init_weights and not resume:  # on resume the saved state has the weights
        load_weights(net, read_safetensors(cfg.init_weights)[0], Path(cfg.init_weights))
    # Per-GPU batches at 960x540 are small: batch statistics over all GPUs' samples are steadier.
    # (SyncBatchNorm runs on CUDA only; CPU processes keep their own, DDP copies rank 0's buffers.)
    sync_bn = cfg.sync_bn and ctx.distributed and device.type == "cuda" and _has_batch_norm(net)
    if sync_bn:
        net = torch.nn.SyncBatchNorm.convert_sync_batchnorm(net)  # same state_dict keys as BatchNorm
    net = net.to(device).train()
    recipe = RECIPES[cfg.recipe]
    optimizer = make_optimizer(recipe["optimizer"], net.parameters(), cfg.lr, cfg.weight_decay)
    # fp16 needs loss scaling (small gradients underflow); bf16 has fp32's range and does not.
    scaler = torch.amp.GradScaler("cuda", enabled=amp is torch.float16)
    meta = ModelMeta(model=cfg.model, width=cfg.size[0], height=cfg.size[1], threshold=cfg.threshold,
                     model_kwargs=cfg.model_kwargs,
                     extra={"train_sites": sorted({s.site for s in train_samples}),
                            "val_sites": sorted({s.site for s in val_samples}), "recipe": cfg.recipe})

    loop = {"epoch": 0, "samples_in_epoch": 0, "samples": 0, "step": 0, "seconds": 0.0, "best_score": None,
            "history": []}
    if resume:
        loop = _loop_position(_load_state(state_path, net, optimizer, ctx.rank, cfg.seed), n, cfg.batch)
        if loop.get("scaler") and scaler.is_enabled():
            scaler.load_state_dict(loop["scaler"])
    if cfg.compile:
        net.compile()  # compile the module itself, then wrap it (PyTorch's advice for DDP)
    model = (DistributedDataParallel(net, device_ids=[device.index] if device.type == "cuda" else None)
             if ctx.distributed else net)
    global_batch = cfg.batch * ctx.world
    if rank0:
        gpu = torch.cuda.get_device_name(device) if device.type == "cuda" else None
        save_run_config(out, cfg, runtime={
            "world_size": ctx.world, "device": str(device), "gpu": gpu, "amp": str(amp).replace("torch.", "") if amp else "off",
            "compile": cfg.compile, "sync_bn": sync_bn, "workers": workers, "batch_per_process": cfg.batch,
            "global_batch": global_batch, "torch": str(torch.__version__), "resumed": resume})

    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm
    tb = SummaryWriter(str(out / "tb")) if rank0 else None

    def save_state():
        rng_states = distributed.gather(torch.get_rng_state())  # every process takes part
        if not rank0:
            return
        loop.update(param_groups=optimizer.state_dict()["param_groups"], model=cfg.model,
                    scaler=scaler.state_dict(), world_size=ctx.world)
        # last first: whenever a state file exists, its last.safetensors does too
        save_checkpoint(out / "last.safetensors", net, _meta_with(meta, loop))
        write_bytes(state_path, tensors_to_bytes(_state_tensors(net, optimizer, rng_states), {"loop": json.dumps(loop)}))

    steps_per_epoch = math.ceil(math.ceil(n / ctx.world) / cfg.batch)
    total_steps = loop["step"] + _steps_left(loop, n, cfg, ctx.world)
    start, last_save = time.perf_counter() - loop["seconds"], time.perf_counter()
    # Checked before a step too: a resumed run that already reached its limit takes no step.
    stopped = distributed.broadcast_flags(_out_of_budget(loop, cfg))[0]
    while loop["epoch"] < cfg.epochs and not stopped:
        sampler.set_epoch(loop["epoch"], skip=loop["samples_in_epoch"])
        bar = tqdm(loader, desc=f"epoch {loop['epoch'] + 1}/{cfg.epochs}", disable=not (cfg.progress and rank0),
                   initial=steps_per_epoch - len(loader), total=steps_per_epoch, leave=False, unit="batch")
        step_end = time.perf_counter()
        for batch in bar:
            t0 = time.perf_counter()
            data_wait_s = t0 - step_end  # > 0 means the GPU waited for data: add --workers
            for group in optimizer.param_groups:
                time_share = loop["seconds"] / (cfg.max_minutes * 60) if cfg.max_minutes else 0.0
                group["lr"] = cfg.lr * lr_factor(loop["step"], total_steps, recipe["schedule"], time_share=time_share)
            x = batch["image"].to(device, non_blocking=True)
            y = batch["mask"].to(device, non_blocking=True)
            w = batch["weight"].to(device, non_blocking=True)
            try:
                with torch.autocast(device.type, dtype=amp) if amp else nullcontext():
                    logits = model(x)
                loss = caveline_loss(logits.float(), y, w, cfg.lambda_ce, cfg.lambda_dice, lambda_thin=cfg.lambda_thin)
                optimizer.zero_grad(set_to_none=True)
                scaler.scale(loss).backward()  # DDP averages the gradients over processes here
            except Exception as e:  # compilation happens here, at the first step (and on a new batch size)
                if cfg.compile and type(e).__module__.startswith(("torch._dynamo", "torch._inductor")):
                    raise _compile_error(e) from None
                raise
            scaler.step(optimizer)
            scaler.update()
            loop["step"] += 1
            loop["samples"] += len(x) * ctx.world
            loop["samples_in_epoch"] = min(n, loop["samples_in_epoch"] + len(x) * ctx.world)
            loop["seconds"] = time.perf_counter() - start
            loss_value = loss.item()  # this process's batch; rank 0's is what gets logged
            step_end = time.perf_counter()
            images_per_s = len(x) * ctx.world / (step_end - t0 + data_wait_s)  # all processes together
            if rank0:
                tb.add_scalar("train/loss", loss_value, loop["step"])
                tb.add_scalar("train/images_per_s", images_per_s, loop["step"])
                tb.add_scalar("train/data_wait_ms", 1000 * data_wait_s, loop["step"])
                bar.set_postfix(loss=f"{loss_value:.3f}", img_s=f"{images_per_s:.1f}",
                                wait_ms=f"{1000 * data_wait_s:.0f}")
            # Rank 0's clock decides for all, so every process stops and saves at the same step.
            save_due = time.perf_counter() - last_save > cfg.save_every_s
            stop, save_now = distributed.broadcast_flags(_out_of_budget(loop, cfg), save_due)
            if stop:
                stopped = True
                break
            if save_now:
                save_state()
                last_save = time.perf_counter()
        bar.close()
        epoch_done = loop["samples_in_epoch"] >= n
        if epoch_done:
            loop["epoch"] += 1
            loop["samples_in_epoch"] = 0
        if epoch_done or stopped:
            record = {"epoch": loop["epoch"], "step": loop["step"], "seconds": round(loop["seconds"], 1),
                      "train_loss": loss_value}
            if val_loader is not None:  # rank 0 only; the others wait for its record
                record.update(validate(net, val_loader, cfg, device, amp))
            record = distributed.broadcast(record)
            score = record.get("val_iou", -record["train_loss"])
            loop["history"].append(record)
            is_best = loop["best_score"] is None or score > loop["best_score"]
            if is_best:
                loop["best_score"] = score
            if rank0:
                for k, v in record.items():
                    if isinstance(v, float):
                        tb.add_scalar(k, v, loop["step"])
                with atomic_open(out / "metrics.jsonl") as f:
                    f.writelines(json.dumps(r) + "\n" for r in loop["history"])
                if is_best:
                    save_checkpoint(out / "best.safetensors", net, _meta_with(meta, loop, record))
            save_state()
            last_save = time.perf_counter()
            if cfg.progress and rank0:
                shown = {k: (round(v, 4) if isinstance(v, float) else v) for k, v in record.items()
                         if k in ("epoch", "train_loss", "val_loss", "val_iou", "val_f1")}
                tqdm.write(json.dumps(shown))
    if tb is not None:
        tb.close()
    distributed.broadcast_buffers(net)  # every process returns rank 0's model, the one saved
    distributed.barrier()  # the files exist for every process once train() returns
    return TrainResult(out / "best.safetensors", out / "last.safetensors", loop["history"], model=net)


def _out_of_budget(loop: dict, cfg: TrainConfig) -> bool:
    """True once the run has used its --max-minutes or --max-steps."""
    out_of_time = cfg.max_minutes is not None and loop["seconds"] > cfg.max_minutes * 60
    return out_of_time or (cfg.max_steps is not None and loop["step"] >= cfg.max_steps)


def _meta_with(meta: ModelMeta, loop: dict, record: dict | None = None) -> ModelMeta:
    extra = {**meta.extra, "epoch": loop["epoch"], "step": loop["step"]}
    if record:
        extra["metrics"] = {k: v for k, v in record.items() if isinstance(v, (int, float))}
    return ModelMeta(**{**meta.__dict__, "extra": extra})
