"""One training loop for every model in the registry (CL-ViT and the baselines alike).

    cfg = TrainConfig(model="clvit-light", data="data", train_sites=["florida", "spain"],
                      val_site="mexico", out="runs/light")
    result = train(cfg)            # result.best -> runs/light/best.safetensors

A run folder holds: best.safetensors and last.safetensors (weights + metadata, what every other
command takes as --weights), state.safetensors (weights, optimiser, RNG and loop position: what
--resume reads), config.json, metrics.jsonl (one line per validation) and tb/ (TensorBoard).
The state is saved every `save_every_s` seconds and at the end of every epoch, atomically, so a
run killed at any moment resumes from its last save and then follows the same path it would
have taken without the kill (sample order and augmentation are seeded per epoch and sample).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader, Sampler

from . import __version__
from .checkpoint import ModelMeta, load_weights, read_safetensors, save_checkpoint, tensors_to_bytes
from .data.dataset import CavelineDataset, Sample, find_samples
from .errors import ClvitError
from .io import atomic_open, write_bytes, write_json
from .metrics import SegmentationScores

# Recipes set the optimiser and defaults; explicit flags override them.
RECIPES = {
    # The paper's: RMSprop, lr 1e-5, momentum 0.9, weight decay 1e-8, 960x540. Made for
    # pretrained backbones; from scratch it learns very slowly.
    "paper": dict(optimizer="rmsprop", lr=1e-5, weight_decay=1e-8, size=(960, 540), schedule="constant"),
    # From scratch on a CPU: AdamW with warm-up and cosine decay at a small size.
    "cpu": dict(optimizer="adamw", lr=2e-3, weight_decay=1e-4, size=(320, 180), schedule="cosine"),
}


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
    batch: int = 8
    lr: float | None = None                 # None: the recipe's
    weight_decay: float | None = None
    lambda_ce: float = 1.0                  # paper Eq. 3
    lambda_dice: float = 1.0
    threshold: float = 0.5
    seed: int = 0
    pretrained: str | None = None           # local .safetensors backbone weights
    init_weights: str | None = None         # start from a whole clvit checkpoint (e.g. the previous weak phase)
    model_kwargs: dict = field(default_factory=dict)
    workers: int = 0
    device: str = "cpu"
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
        r = RECIPES[self.recipe]
        d = asdict(self)
        d["train_samples"], d["val_samples"] = self.train_samples, self.val_samples
        d["size"] = tuple(self.size or r["size"])
        d["lr"] = self.lr if self.lr is not None else r["lr"]
        d["weight_decay"] = self.weight_decay if self.weight_decay is not None else r["weight_decay"]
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


def caveline_loss(logits: torch.Tensor, target: torch.Tensor, weight: torch.Tensor | None = None,
                  lambda_ce: float = 1.0, lambda_dice: float = 1.0, smooth: float = 1.0) -> torch.Tensor:
    """λ_CE·BCE + λ_D·Dice (paper Eq. 1-3), per image, then averaged with per-sample weights.

    Dice = 1 - (2Σyŷ + s) / (Σy² + Σŷ² + s); the smoothing s makes an empty mask predicted empty
    cost nothing instead of 0/0.
    """
    bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none").mean(dim=(1, 2, 3))
    p = torch.sigmoid(logits)
    inter = (p * target).sum(dim=(1, 2, 3))
    dice = 1 - (2 * inter + smooth) / ((target ** 2).sum(dim=(1, 2, 3)) + (p ** 2).sum(dim=(1, 2, 3)) + smooth)
    per_image = lambda_ce * bce + lambda_dice * dice
    if weight is None:
        return per_image.mean()
    return (per_image * weight).sum() / weight.sum().clamp_min(1e-8)


class EpochSampler(Sampler):
    """A fresh seeded permutation per epoch; yields `epoch * n + i` so the dataset can seed each
    sample's augmentation from it, in any worker process. `skip` resumes mid-epoch."""

    def __init__(self, n: int, seed: int, epoch: int = 0, skip: int = 0, world: int = 1, rank: int = 0):
        self.n, self.seed, self.epoch, self.skip, self.world, self.rank = n, seed, epoch, skip, world, rank

    def order(self) -> list[int]:
        g = torch.Generator().manual_seed(self.seed * 100003 + self.epoch)
        perm = torch.randperm(self.n, generator=g).tolist()
        per_rank = math.ceil(self.n / self.world)
        perm = (perm * self.world)[: per_rank * self.world]  # equal share per rank (pads by repeating)
        return perm[self.rank::self.world]

    def __iter__(self):
        return iter([self.epoch * self.n + i for i in self.order()[self.skip:]])

    def __len__(self) -> int:
        return max(len(self.order()) - self.skip, 0)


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


@torch.no_grad()
def validate(model, loader, cfg: TrainConfig, device) -> dict:
    """Validation loss and caveline metrics at the training size."""
    model.eval()
    scores, losses = SegmentationScores(), []
    for batch in loader:
        x, y = batch["image"].to(device), batch["mask"].to(device)
        logits = model(x)
        losses.append(caveline_loss(logits, y, None, cfg.lambda_ce, cfg.lambda_dice).item() * len(x))
        pred = (torch.sigmoid(logits) > cfg.threshold).cpu().numpy()
        for p, t in zip(pred[:, 0], y.cpu().numpy()[:, 0]):
            scores.update(p, t)
    model.train()
    return {"val_loss": sum(losses) / max(len(loader.dataset), 1), **{f"val_{k}": v for k, v in scores.result().items()}}


def _state_tensors(model, optimizer) -> dict[str, torch.Tensor]:
    tensors = {f"model.{k}": v for k, v in getattr(model, "module", model).state_dict().items()}
    for idx, st in optimizer.state_dict()["state"].items():
        for key, value in st.items():
            tensors[f"optim.{idx}.{key}"] = value if torch.is_tensor(value) else torch.tensor(value)
    tensors["rng.torch"] = torch.get_rng_state()
    return tensors


def _load_state(path: Path, model, optimizer) -> dict:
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
    torch.set_rng_state(tensors["rng.torch"])
    return loop


def train(cfg: TrainConfig, resume: bool = False) -> TrainResult:
    """Train cfg.model; with resume=True continue the run in cfg.out from its last saved state."""
    from .models import create_model

    cfg = cfg.resolved()
    out = Path(cfg.out)
    state_path = out / "state.safetensors"
    if resume and not state_path.is_file():
        raise ClvitError(f"{out}: nothing to resume (no state.safetensors)")
    if not resume and state_path.is_file():
        raise ClvitError(f"{out}: already holds a run; use --resume to continue it or choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    device = torch.device(cfg.device)

    train_samples, val_samples = resolve_samples(cfg)
    train_set = SeededDataset(CavelineDataset(train_samples, cfg.size, augment=True), cfg.seed)
    val_loader = DataLoader(CavelineDataset(val_samples, cfg.size), batch_size=cfg.batch, num_workers=cfg.workers)

    model = create_model(cfg.model, pretrained=cfg.pretrained, **cfg.model_kwargs).to(device).train()
    if cfg.init_weights and not resume:  # on resume the saved state has the weights
        load_weights(model, read_safetensors(cfg.init_weights)[0], Path(cfg.init_weights))
    recipe = RECIPES[cfg.recipe]
    optimizer = make_optimizer(recipe["optimizer"], model.parameters(), cfg.lr, cfg.weight_decay)
    steps_per_epoch = math.ceil(len(train_set) / cfg.batch)
    total_steps = cfg.epochs * steps_per_epoch
    meta = ModelMeta(model=cfg.model, width=cfg.size[0], height=cfg.size[1], threshold=cfg.threshold,
                     model_kwargs=cfg.model_kwargs,
                     extra={"train_sites": sorted({s.site for s in train_samples}),
                            "val_sites": sorted({s.site for s in val_samples}), "recipe": cfg.recipe})

    loop = {"epoch": 0, "batch_in_epoch": 0, "step": 0, "seconds": 0.0, "best_score": None, "history": []}
    if resume:
        loop = _load_state(state_path, model, optimizer)
    write_json(out / "config.json", {**cfg.to_json(), "version": __version__})

    from torch.utils.tensorboard import SummaryWriter
    tb = SummaryWriter(str(out / "tb"))

    def save_state():
        loop["param_groups"] = optimizer.state_dict()["param_groups"]
        loop["model"] = cfg.model
        write_bytes(state_path, tensors_to_bytes(_state_tensors(model, optimizer), {"loop": json.dumps(loop)}))
        save_checkpoint(out / "last.safetensors", model, _meta_with(meta, loop))

    from tqdm import tqdm
    start, last_save = time.perf_counter() - loop["seconds"], time.perf_counter()
    stopped = False
    while loop["epoch"] < cfg.epochs and not stopped:
        sampler = EpochSampler(len(train_set), cfg.seed, loop["epoch"], skip=loop["batch_in_epoch"] * cfg.batch)
        loader = DataLoader(train_set, batch_size=cfg.batch, sampler=sampler, num_workers=cfg.workers, drop_last=False)
        bar = tqdm(loader, desc=f"epoch {loop['epoch'] + 1}/{cfg.epochs}", disable=not cfg.progress,
                   initial=loop["batch_in_epoch"], total=steps_per_epoch, leave=False, unit="batch")
        for batch in bar:
            t0 = time.perf_counter()
            for group in optimizer.param_groups:
                time_share = loop["seconds"] / (cfg.max_minutes * 60) if cfg.max_minutes else 0.0
                group["lr"] = cfg.lr * lr_factor(loop["step"], total_steps, recipe["schedule"], time_share=time_share)
            x, y, w = batch["image"].to(device), batch["mask"].to(device), batch["weight"].to(device)
            loss = caveline_loss(model(x), y, w, cfg.lambda_ce, cfg.lambda_dice)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            loop["step"] += 1
            loop["batch_in_epoch"] += 1
            loop["seconds"] = time.perf_counter() - start
            tb.add_scalar("train/loss", loss.item(), loop["step"])
            bar.set_postfix(loss=f"{loss.item():.3f}", img_s=f"{len(x) / (time.perf_counter() - t0):.1f}")
            out_of_time = cfg.max_minutes is not None and loop["seconds"] > cfg.max_minutes * 60
            out_of_steps = cfg.max_steps is not None and loop["step"] >= cfg.max_steps
            if out_of_time or out_of_steps:
                stopped = True
                break
            if time.perf_counter() - last_save > cfg.save_every_s:
                save_state()
                last_save = time.perf_counter()
        bar.close()
        epoch_done = loop["batch_in_epoch"] >= steps_per_epoch
        if epoch_done:
            loop["epoch"] += 1
            loop["batch_in_epoch"] = 0
        if epoch_done or stopped:
            record = {"epoch": loop["epoch"], "step": loop["step"], "seconds": round(loop["seconds"], 1),
                      "train_loss": loss.item()}
            if len(val_samples):
                record.update(validate(model, val_loader, cfg, device))
            score = record.get("val_iou", -record["train_loss"])
            for k, v in record.items():
                if isinstance(v, float):
                    tb.add_scalar(k, v, loop["step"])
            loop["history"].append(record)
            with atomic_open(out / "metrics.jsonl") as f:
                f.writelines(json.dumps(r) + "\n" for r in loop["history"])
            if loop["best_score"] is None or score > loop["best_score"]:
                loop["best_score"] = score
                save_checkpoint(out / "best.safetensors", model, _meta_with(meta, loop, record))
            save_state()
            last_save = time.perf_counter()
            if cfg.progress:
                shown = {k: (round(v, 4) if isinstance(v, float) else v) for k, v in record.items()
                         if k in ("epoch", "train_loss", "val_loss", "val_iou", "val_f1")}
                tqdm.write(json.dumps(shown))
    tb.close()
    return TrainResult(out / "best.safetensors", out / "last.safetensors", loop["history"])


def _meta_with(meta: ModelMeta, loop: dict, record: dict | None = None) -> ModelMeta:
    extra = {**meta.extra, "epoch": loop["epoch"], "step": loop["step"]}
    if record:
        extra["metrics"] = {k: v for k, v in record.items() if isinstance(v, (int, float))}
    return ModelMeta(**{**meta.__dict__, "extra": extra})
