"""One training loop for every model in the registry (CL-ViT and the baselines alike).

    cfg = TrainConfig(model="clvit-light", data="data", train_sites=["florida", "spain"],
                      val_site="mexico", out="runs/light")
    result = train(cfg)            # result.best -> runs/light/best.safetensors
    result = train(cfg, train_samples=samples, val_samples=[])   # explicit lists (the weak loop)

The same call runs in one process or in several started by torchrun (one per GPU, on one or many
machines): DistributedDataParallel averages the gradients, each process trains on its share of
every epoch (`batch` is per process), batch norm is synchronised across GPUs, and only rank 0
validates and writes files.

`Trainer.run` is the loop; each of its parts reads top to bottom:
  1. setup      check the input, seed, build data loaders, model, optimiser; resume the state
  2. step       one optimiser step on one batch: learning rate, forward, loss, backward
  3. end_epoch  validate, keep the best checkpoint, write metrics.jsonl, save the state
  4. save_state last.safetensors, then state.safetensors (every `save_every_s` seconds too)

A run folder holds: best.safetensors and last.safetensors (weights + metadata, what every other
command takes as --weights), state.safetensors (weights, optimiser, RNG and loop position: what
--resume reads, see state.py), config.yaml + config.json (the configuration used, clvit version,
git commit), metrics.jsonl (one line per validation) and tb/ (TensorBoard).
A run killed at any moment resumes from its last save and then follows the same path it would
have taken without the kill (sample order and augmentation are seeded per epoch and sample).
"""

from __future__ import annotations

import json
import os
import sys
import time
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from .. import distributed
from ..checkpoint import ModelMeta, check_model, load_weights, read_safetensors, save_checkpoint
from ..data.dataset import CavelineDataset, Sample, check_samples, find_samples
from ..data.synth.writer import rope_path
from ..errors import ClvitError
from ..io import atomic_open, make_folder
from ..metrics import SegmentationScores
from ..progress import progress_bar
from .config import AMP_MODES, RECIPES, TrainConfig, save_run_config
from .loss import caveline_loss
from .sampler import EpochSampler, SeededDataset, steps_per_epoch
from .schedule import lr_factor, make_optimizer
from .state import LoopPosition, read_state, write_state


@dataclass
class TrainResult:
    best: Path
    last: Path
    history: list[dict]
    model: torch.nn.Module | None = field(default=None, repr=False)  # the trained model, in memory


def train(
    cfg: TrainConfig,
    *,
    train_samples: list[Sample] | None = None,
    val_samples: list[Sample] | None = None,
    resume: bool = False,
) -> TrainResult:
    """Train cfg.model; with resume=True continue the run in cfg.out from its last saved state.
    Samples come from cfg.data / train_sites / val_site, or from the lists given (which replace
    them). Under torchrun every process calls this with the same arguments; all of them return
    the same history, and only rank 0 writes the run folder."""
    return Trainer(cfg, train_samples, val_samples, resume=resume).run()


class Trainer:
    """The loop of `train`, in the parts listed in the module docstring."""

    def __init__(
        self,
        cfg: TrainConfig,
        train_samples: list[Sample] | None = None,
        val_samples: list[Sample] | None = None,
        resume: bool = False,
    ):
        self.cfg = cfg.resolved()
        self.given_samples, self.resume = (train_samples, val_samples), resume
        self.out = Path(self.cfg.out)
        self.state_path = self.out / "state.safetensors"
        self.position = LoopPosition()
        self.last_loss: float | None = None
        self.started = self.last_save = self.step_end = 0.0  # perf_counter() seconds, set by run()

    def setup(self) -> None:
        from torch.nn.parallel import DistributedDataParallel
        from torch.utils.tensorboard import SummaryWriter

        from ..models import create_model

        cfg = self.cfg
        size, lr, weight_decay = cfg.size, cfg.lr, cfg.weight_decay
        assert size is not None and lr is not None and weight_decay is not None  # resolved() filled them in
        self.lr = lr
        ctx = self.ctx = distributed.setup(cfg.device)
        device, self.rank0 = ctx.device, ctx.is_rank0
        self.device = device

        # Checks that can fail on bad input run in every process; one failure stops them all.
        error = None
        try:
            if self.resume and not self.state_path.is_file():
                raise ClvitError(f"{self.out}: nothing to resume (no state.safetensors)")
            if not self.resume and self.state_path.is_file():
                raise ClvitError(
                    f"{self.out}: already holds a run; use --resume to continue it or choose another --out"
                )
            self.train_samples, self.val_samples = resolve_samples(cfg, *self.given_samples)
            plain = sites_without_ropes(cfg, self.train_samples)
            if plain and self.rank0:
                sys.stderr.write(
                    f"note: --unseen-rope ignore: {', '.join(plain)} has no ropes/; its masks train as they are\n"
                )
            check_samples(self.train_samples + self.val_samples)  # before config.json and tb/ are written
            check_model(cfg.model, cfg.model_kwargs, size, "train")  # on the meta device: no memory
            self.amp = amp_dtype(cfg.amp, device)
            if cfg.compile and not _compile_supported():
                raise ClvitError(
                    f"--compile: torch.compile does not support this Python/PyTorch "
                    f"(torch {torch.__version__}); train without --compile"
                )
        except ClvitError as e:
            error = str(e)
        distributed.raise_if_any(error)
        # Rank 0 seeds as a single process would, so a 1-process run is the run it always was;
        # DDP copies rank 0's initial weights to the others, the other seeds only drive their noise.
        torch.manual_seed(cfg.seed + ctx.rank)
        np.random.seed(cfg.seed + ctx.rank)
        if device.type == "cuda":
            torch.backends.cudnn.benchmark = True  # one input size for the whole run: let cuDNN pick kernels

        workers = data_workers(cfg.workers, device, ctx.local_world)
        loader_options: dict[str, Any] = dict(
            num_workers=workers,
            pin_memory=device.type == "cuda",
            persistent_workers=workers > 0,
            worker_init_fn=_quiet_worker if workers else None,
        )
        train_set = SeededDataset(
            CavelineDataset(self.train_samples, size, augment=cfg.augment or False, unseen_rope=cfg.unseen_rope),
            cfg.seed,
        )
        self.n = len(train_set)
        self.sampler = EpochSampler(self.n, cfg.seed, world=ctx.world, rank=ctx.rank)
        self.loader = DataLoader(
            train_set, batch_size=cfg.batch, sampler=self.sampler, drop_last=False, **loader_options
        )
        self.val_loader = (
            DataLoader(CavelineDataset(self.val_samples, size), batch_size=cfg.batch, **loader_options)
            if self.rank0 and self.val_samples
            else None
        )

        net = create_model(cfg.model, pretrained=cfg.pretrained, **cfg.model_kwargs)
        if cfg.init_weights and not self.resume:  # on resume the saved state has the weights
            load_weights(net, read_safetensors(cfg.init_weights)[0], Path(cfg.init_weights))
        if self.rank0:  # only now: a bad model name or weights file leaves no empty run folder behind
            make_folder(self.out)
        # Per-GPU batches at 960x540 are small: batch statistics over all GPUs' samples are steadier.
        # (SyncBatchNorm runs on CUDA only; CPU processes keep their own, DDP copies rank 0's buffers.)
        sync_bn = cfg.sync_bn and ctx.distributed and device.type == "cuda" and _has_batch_norm(net)
        if sync_bn:
            net = torch.nn.SyncBatchNorm.convert_sync_batchnorm(net)  # same state_dict keys as BatchNorm
        self.net = net.to(device).train()
        self.recipe = RECIPES[cfg.recipe]
        self.optimizer = make_optimizer(self.recipe["optimizer"], net.parameters(), lr, weight_decay)
        # fp16 needs loss scaling (small gradients underflow); bf16 has fp32's range and does not.
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.amp is torch.float16)
        self.meta = ModelMeta(
            model=cfg.model,
            width=size[0],
            height=size[1],
            threshold=cfg.threshold,
            model_kwargs=cfg.model_kwargs,
            extra={
                "train_sites": sorted({s.site for s in self.train_samples}),
                "val_sites": sorted({s.site for s in self.val_samples}),
                "recipe": cfg.recipe,
            },
        )

        if self.resume:
            self.position, scaler_state = read_state(
                self.state_path, self.net, self.optimizer, n=self.n, batch=cfg.batch, rank=ctx.rank, seed=cfg.seed
            )
            if scaler_state and self.scaler.is_enabled():
                self.scaler.load_state_dict(scaler_state)
        if cfg.compile:
            net.compile()  # compile the module itself, then wrap it (PyTorch's advice for DDP)
        self.model = (
            DistributedDataParallel(net, device_ids=[device.index] if device.type == "cuda" else None)
            if ctx.distributed
            else net
        )
        self.steps_per_epoch = steps_per_epoch(self.n, cfg.batch, ctx.world)
        self.total_steps = self.position.step + self.position.steps_left(self.n, cfg.epochs, cfg.batch, ctx.world)
        if self.rank0:
            gpu = torch.cuda.get_device_name(device) if device.type == "cuda" else None
            save_run_config(
                self.out,
                cfg,
                runtime={
                    "world_size": ctx.world,
                    "device": str(device),
                    "gpu": gpu,
                    "amp": str(self.amp).replace("torch.", "") if self.amp else "off",
                    "compile": cfg.compile,
                    "sync_bn": sync_bn,
                    "workers": workers,
                    "batch_per_process": cfg.batch,
                    "global_batch": cfg.batch * ctx.world,
                    "torch": str(torch.__version__),
                    "resumed": self.resume,
                    "train_samples": len(self.train_samples),
                    "val_samples": len(self.val_samples),
                },
            )
        self.tb = SummaryWriter(str(self.out / "tb")) if self.rank0 else None

    def step(self, batch: dict) -> dict:
        """One optimiser step on `batch`; returns what the progress bar shows."""
        cfg, position, world = self.cfg, self.position, self.ctx.world
        t0 = time.perf_counter()
        data_wait_s = t0 - self.step_end  # > 0 means the GPU waited for data: add --workers
        time_share = position.seconds / (cfg.max_minutes * 60) if cfg.max_minutes else 0.0
        lr = self.lr * lr_factor(position.step, self.total_steps, self.recipe["schedule"], time_share=time_share)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        x = batch["image"].to(self.device, non_blocking=True)
        y = batch["mask"].to(self.device, non_blocking=True)
        w = batch["weight"].to(self.device, non_blocking=True)
        valid = batch["valid"].to(self.device, non_blocking=True) if "valid" in batch else None
        try:
            with torch.autocast(self.device.type, dtype=self.amp) if self.amp else nullcontext():
                logits = self.model(x)
            loss = caveline_loss(
                logits.float(), y, w, cfg.lambda_ce, cfg.lambda_dice, lambda_thin=cfg.lambda_thin or 0.0, valid=valid
            )
            self.optimizer.zero_grad(set_to_none=True)
            self.scaler.scale(loss).backward()  # DDP averages the gradients over processes here
        except Exception as e:  # compilation happens here, at the first step (and on a new batch size)
            if cfg.compile and type(e).__module__.startswith(("torch._dynamo", "torch._inductor")):
                raise _compile_error(e) from None
            raise
        self.scaler.step(self.optimizer)
        self.scaler.update()
        position.step += 1
        position.samples += len(x) * world
        position.samples_in_epoch = min(self.n, position.samples_in_epoch + len(x) * world)
        position.seconds = time.perf_counter() - self.started
        self.last_loss = loss.item()  # this process's batch; rank 0's is what gets logged
        self.step_end = time.perf_counter()
        images_per_s = len(x) * world / (self.step_end - t0 + data_wait_s)  # all processes together
        if self.tb is not None:  # rank 0
            self.tb.add_scalar("train/loss", self.last_loss, position.step)
            self.tb.add_scalar("train/images_per_s", images_per_s, position.step)
            self.tb.add_scalar("train/data_wait_ms", 1000 * data_wait_s, position.step)
        return {"loss": f"{self.last_loss:.3f}", "img_s": f"{images_per_s:.1f}", "wait_ms": f"{1000 * data_wait_s:.0f}"}

    def end_epoch(self, stopped: bool) -> None:
        """After the epoch's last step, or a stop mid-epoch: record, validate, save."""
        cfg, position = self.cfg, self.position
        epoch_done = position.samples_in_epoch >= self.n
        if epoch_done:
            position.epoch += 1
            position.samples_in_epoch = 0
        if not (epoch_done or stopped):
            return
        record = {
            "epoch": position.epoch,
            "step": position.step,
            "seconds": round(position.seconds, 1),
            "train_loss": self.last_loss,
        }
        if self.val_loader is not None:  # rank 0 only; the others wait for its record
            record.update(validate(self.net, self.val_loader, cfg, self.device, self.amp))
        record = distributed.broadcast(record)
        score = float(record.get("val_iou", -record["train_loss"]))
        position.history.append(record)
        is_best = position.best_score is None or score > position.best_score
        if is_best:
            position.best_score = score
        if self.tb is not None:  # rank 0
            for k, v in record.items():
                if isinstance(v, float):
                    self.tb.add_scalar(k, v, position.step)
            with atomic_open(self.out / "metrics.jsonl") as f:
                f.writelines(json.dumps(r) + "\n" for r in position.history)
            if is_best:
                save_checkpoint(self.out / "best.safetensors", self.net, _meta_with(self.meta, position, record))
        self.save_state()
        if cfg.progress and self.rank0:  # one line per epoch, on a terminal and in a log alike
            shown = {
                k: (round(v, 4) if isinstance(v, float) else v)
                for k, v in record.items()
                if k in ("epoch", "train_loss", "val_loss", "val_iou", "val_f1")
            }
            print(json.dumps(shown), file=sys.stderr, flush=True)  # stdout holds only --json's document

    def save_state(self) -> None:
        """last.safetensors, then state.safetensors: whenever a state file exists, its
        last.safetensors does too. Every process takes part (their RNG states are saved)."""
        rng_states = distributed.gather(torch.get_rng_state())
        if self.rank0:
            save_checkpoint(self.out / "last.safetensors", self.net, _meta_with(self.meta, self.position))
            write_state(
                self.state_path,
                self.net,
                self.optimizer,
                rng_states,
                self.position,
                model_name=self.cfg.model,
                scaler_state=self.scaler.state_dict(),
                world_size=self.ctx.world,
            )
        self.last_save = time.perf_counter()

    def run(self) -> TrainResult:
        self.setup()
        cfg, position = self.cfg, self.position
        self.started = time.perf_counter() - position.seconds
        self.last_save = time.perf_counter()
        # Checked before a step too: a resumed run that already reached its limit takes no step.
        stopped = distributed.broadcast_flags(self.out_of_budget())[0]
        while position.epoch < cfg.epochs and not stopped:
            self.sampler.set_epoch(position.epoch, skip=position.samples_in_epoch)
            bar = progress_bar(
                self.loader,
                desc=f"epoch {position.epoch + 1}/{cfg.epochs}",
                unit="batch",
                total=self.steps_per_epoch,
                initial=self.steps_per_epoch - len(self.loader),
                enabled=cfg.progress and self.rank0,
                leave=False,
                every=0,
            )
            self.step_end = time.perf_counter()
            for batch in bar:
                bar.set_postfix(**self.step(batch))
                # Rank 0's clock decides for all, so every process stops and saves at the same step.
                save_due = time.perf_counter() - self.last_save > cfg.save_every_s
                stop, save_now = distributed.broadcast_flags(self.out_of_budget(), save_due)
                if stop:
                    stopped = True
                    break
                if save_now:
                    self.save_state()
            bar.close()
            self.end_epoch(stopped)
        if self.tb is not None:
            self.tb.close()
        distributed.broadcast_buffers(self.net)  # every process returns rank 0's model, the one saved
        distributed.barrier()  # the files exist for every process once train() returns
        return TrainResult(
            self.out / "best.safetensors", self.out / "last.safetensors", position.history, model=self.net
        )

    def out_of_budget(self) -> bool:
        """True once the run has used its max_minutes or max_steps."""
        cfg, position = self.cfg, self.position
        out_of_time = cfg.max_minutes is not None and position.seconds > cfg.max_minutes * 60
        return out_of_time or (cfg.max_steps is not None and position.step >= cfg.max_steps)


def resolve_samples(
    cfg: TrainConfig, train_samples: list[Sample] | None = None, val_samples: list[Sample] | None = None
) -> tuple[list[Sample], list[Sample]]:
    """The lists given, else the samples of cfg.data's train_sites and val_site."""
    if train_samples is None:
        if cfg.data is None:
            raise ClvitError("no training data: give --data ROOT")
        if cfg.val_site and cfg.val_site in cfg.train_sites:
            raise ClvitError(f"site {cfg.val_site!r} is both a training and the validation site")
        train_samples = find_samples(cfg.data, cfg.train_sites)
        if val_samples is None:
            val_samples = find_samples(cfg.data, [cfg.val_site]) if cfg.val_site else []
    if not train_samples:
        raise ClvitError("no training samples")
    return list(train_samples), list(val_samples or [])


def sites_without_ropes(cfg: TrainConfig, samples: list[Sample]) -> list[str]:
    """With --unseen-rope ignore, the training sites none of whose samples has the whole rope beside
    its mask (SITE/ropes/); refused when that is every site, since the flag would change nothing."""
    if cfg.unseen_rope != "ignore":
        return []
    sites = sorted({s.site for s in samples})
    plain = sorted(set(sites) - {s.site for s in samples if s.mask is not None and rope_path(s.mask)})
    if plain == sites:
        raise ClvitError(
            f"{cfg.data or 'the training samples'}: --unseen-rope ignore needs ropes/ beside masks/ (the whole "
            f"rope, written by 'clvit synth --truth seen'), and no training site ({', '.join(sites)}) has them"
        )
    return plain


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
        losses.append(
            caveline_loss(logits, y, None, cfg.lambda_ce, cfg.lambda_dice, lambda_thin=cfg.lambda_thin or 0.0).item()
            * len(x)
        )
        pred = (torch.sigmoid(logits) > cfg.threshold).cpu().numpy()
        for p, t in zip(pred[:, 0], y.cpu().numpy()[:, 0], strict=True):
            scores.update(p, t)
    model.train()
    metrics = {f"val_{k}": v for k, v in scores.result().items()}
    return {"val_loss": sum(losses) / max(len(loader.dataset), 1), **metrics}


def _quiet_worker(_worker_id: int) -> None:
    """One thread per data-loading worker: many workers each starting a thread pool would
    fight over the cores the GPU's feeder needs."""
    import cv2

    cv2.setNumThreads(1)
    torch.set_num_threads(1)


def _has_batch_norm(model: torch.nn.Module) -> bool:
    return any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in model.modules())


def _compile_supported() -> bool:
    import torch._dynamo

    return torch._dynamo.is_dynamo_supported()


def _compile_error(e: Exception) -> ClvitError:
    first = (str(e).strip().splitlines() or [""])[0][:200]
    return ClvitError(
        f"--compile: torch.compile failed on this machine ({type(e).__name__}: {first}); train without --compile"
    )


def _meta_with(meta: ModelMeta, position: LoopPosition, record: dict | None = None) -> ModelMeta:
    extra = {**meta.extra, "epoch": position.epoch, "step": position.step}
    if record:
        extra["metrics"] = {k: v for k, v in record.items() if isinstance(v, (int, float))}
    return ModelMeta(**{**meta.__dict__, "extra": extra})
