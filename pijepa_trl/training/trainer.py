"""The one training loop shared by the world model and the policy."""

from __future__ import annotations

import math
import random
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn
from torch.nn.parallel import DistributedDataParallel

from pijepa_trl.configuration import check_reuse, result_fields, write_config
from pijepa_trl.progress import progress_bar
from pijepa_trl.training.checkpoint import (
    CHECKPOINT_NAME,
    config_mismatch,
    config_to_dict,
    load_checkpoint,
    save_checkpoint,
)
from pijepa_trl.training.config import TrainerConfig
from pijepa_trl.training.distributed import (
    DistInfo,
    any_rank,
    barrier,
    gather_objects,
    init_distributed,
    shard_batch,
)
from pijepa_trl.training.interrupt import StopRequests, TrainingInterrupted
from pijepa_trl.training.schedule import warmup_cosine


def _param_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """AdamW groups: decay on matrices, none on biases / norms / 1-d parameters."""
    decay, no_decay = [], []
    for p in model.parameters():
        if not p.requires_grad:
            continue
        (decay if p.ndim >= 2 else no_decay).append(p)
    groups = [{"params": decay, "weight_decay": weight_decay}]
    if no_decay:
        groups.append({"params": no_decay, "weight_decay": 0.0})
    return groups


def _make_logger(config: TrainerConfig, info: DistInfo):
    if config.logger == "none" or config.out_dir is None or not info.is_main:
        return None
    log_dir = str(Path(config.out_dir) / "logs")
    if config.logger == "csv":
        from torchrl.record.loggers import CSVLogger

        return CSVLogger(exp_name=config.exp_name, log_dir=log_dir)
    from torchrl.record.loggers import TensorboardLogger

    return TensorboardLogger(exp_name=config.exp_name, log_dir=log_dir)


class Trainer:
    """AdamW + warm-up/cosine + clipping + resumable checkpoints + logging + DDP.

    The trainer owns nothing model-specific: ``loss_module(batch)`` returns a
    TensorDict whose ``loss_*`` entries are summed and minimised; any other
    scalar entry is logged as a diagnostic. The optimiser holds ``model``'s
    parameters only (never a planner's or an env's).

    Data parallelism: launched under ``torchrun`` the trainer joins the process
    group (gloo on CPU) and wraps ``loss_module`` in torch's
    ``DistributedDataParallel``: the loss module owns the model, so every call
    of the model inside the loss's forward runs under DDP (rank 0's weights
    broadcast at the start, gradients all-reduced in buckets while backward
    runs). ``sample_batch(generator)`` must return the GLOBAL batch of
    ``config.batch_size`` (every rank draws the same one from identically
    seeded generators) and each rank trains on its contiguous shard; DDP
    averages the gradients, so N processes reproduce one process over the
    same batch.

    Args:
        model: the module whose parameters are trained (and saved).
        loss_module: callable ``TensorDict -> TensorDict`` of ``loss_*`` terms,
            usually a ``torchrl.objectives.LossModule`` wrapping ``model``. Under
            torchrun it must be an ``nn.Module`` holding ``model`` (DDP wraps it).
        sample_batch: ``torch.Generator -> TensorDict`` (batch dim 0 first), the
            global batch.
        config: a :class:`TrainerConfig`.
        evaluate: optional ``model -> Mapping[str, float]`` run on rank 0 under
            ``torch.no_grad`` and ``model.eval()``; results are logged as ``val/<name>``.
        checkpoint_extras: JSON-able dict saved in the checkpoint (normalisation
            statistics, data provenance...).
        model_config: the component's config (dataclass or dict) saved in the
            checkpoint and checked by :func:`load_checkpoint` and on resume.
        kind: what is trained, stored in the checkpoint (``"world_model"``, ``"policy"``).

    Example:
        >>> from tensordict import TensorDict
        >>> model = nn.Linear(2, 1)
        >>> def sample(g):
        ...     x = torch.randn(8, 2, generator=g)
        ...     return TensorDict({"x": x, "y": x.sum(-1, keepdim=True)}, [8])
        >>> def loss(td):
        ...     return TensorDict({"loss_mse": ((model(td["x"]) - td["y"]) ** 2).mean()}, [])
        >>> cfg = TrainerConfig(steps=200, batch_size=8, lr=0.05, progress=False, logger="none")
        >>> out = Trainer(model=model, loss_module=loss, sample_batch=sample, config=cfg).fit()
        >>> out["step"], out["train"]["loss_mse"] < 1e-3
        (200, True)
    """

    def __init__(
        self,
        *,
        model: nn.Module,
        loss_module: Callable[[TensorDictBase], TensorDictBase],
        sample_batch: Callable[[torch.Generator], TensorDictBase],
        config: TrainerConfig,
        evaluate: Callable[[nn.Module], Mapping[str, float]] | None = None,
        checkpoint_extras: dict | None = None,
        model_config: Any = None,
        kind: str = "model",
    ) -> None:
        if not isinstance(config, TrainerConfig):
            raise TypeError(f"config: expected a TrainerConfig, found {type(config).__name__}")
        self.config = config
        self.info = init_distributed(config.device)
        self.device = torch.device(config.device)
        if self.device.type == "cuda" and self.info.enabled:
            self.device = torch.device("cuda", self.info.local_rank)
        self.model = model.to(self.device)
        self.loss_module = loss_module
        if isinstance(loss_module, nn.Module):
            loss_module.to(self.device)
        self.sample_batch = sample_batch
        self.evaluate = evaluate
        self.checkpoint_extras = dict(checkpoint_extras or {})
        self.model_config = config_to_dict(model_config)
        self.kind = kind
        self.params = [p for p in model.parameters() if p.requires_grad]
        if not self.params:
            raise ValueError("model: expected at least one trainable parameter, found none")
        self.optimizer = torch.optim.AdamW(
            _param_groups(model, config.weight_decay), lr=config.lr, betas=config.betas
        )
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer,
            lambda s: warmup_cosine(
                s, total=config.steps, warmup=config.warmup, min_ratio=config.min_lr_ratio
            ),
        )
        self.generator = torch.Generator().manual_seed(config.seed)
        torch.manual_seed(config.seed + self.info.rank)
        self.step = 0
        #: Training throughput (global samples per second) of the last fit; None before.
        self.samples_per_s: float | None = None
        self.last_eval: dict[str, float] = {}
        #: The last optimisation step's scalars (loss, grad_norm, lr), kept across resumes.
        self.last_train: dict[str, float] = {}
        self.logger = _make_logger(config, self.info)
        if config.resume and self.checkpoint_path is not None and self.checkpoint_path.is_file():
            self.load(self.checkpoint_path)
        self.forward_loss = self._data_parallel(loss_module)

    def _data_parallel(self, loss_module):
        """``loss_module`` itself, or wrapped in ``DistributedDataParallel`` under torchrun."""
        if not self.info.enabled:
            return loss_module
        owned = (
            {id(p) for p in loss_module.parameters()}
            if isinstance(loss_module, nn.Module)
            else set()
        )
        if not all(id(p) in owned for p in self.params):
            raise TypeError(
                "loss_module: under torchrun expected an nn.Module holding the model (it is "
                f"wrapped in DistributedDataParallel), found {type(loss_module).__name__} "
                "that does not own the model's parameters"
            )
        device_ids = [self.device.index] if self.device.type == "cuda" else None
        return DistributedDataParallel(loss_module, device_ids=device_ids)

    # ------------------------------------------------------------------ state
    @property
    def checkpoint_path(self) -> Path | None:
        """``out_dir/checkpoint.pt``, or None without an ``out_dir``."""
        return None if self.config.out_dir is None else Path(self.config.out_dir) / CHECKPOINT_NAME

    def state_dict(self) -> dict:
        """Everything a checkpoint holds (see :mod:`pijepa_trl.training.checkpoint`)."""
        return {
            "kind": self.kind,
            "model_config": self.model_config,
            "model": {k: v.detach().cpu() for k, v in self.model.state_dict().items()},
            "extras": self.checkpoint_extras,
            "trainer_config": config_to_dict(self.config),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "step": self.step,
            "rng": {
                "generator": self.generator.get_state(),
                "torch": torch.get_rng_state(),
                "python": random.getstate(),
            },
            "last_eval": self.last_eval,
            "last_train": self.last_train,
        }

    def save(self, path: str | Path | None = None) -> Path | None:
        """Write the checkpoint atomically (rank 0 only); returns its path.

        Under torchrun every rank must call it: the checkpoint also holds every
        rank's torch RNG state (``rng.torch_per_rank``), so that a resumed run
        draws the same per-rank random numbers (dropout, diffusion noise) as an
        uninterrupted one.
        """
        path = Path(path) if path is not None else self.checkpoint_path
        per_rank = gather_objects(torch.get_rng_state(), self.info)
        if path is not None and self.info.is_main:
            state = self.state_dict()
            state["rng"]["torch_per_rank"] = per_rank
            state["samples_per_s"] = self.samples_per_s
            save_checkpoint(path, state)
        barrier(self.info)
        return path

    def load(self, path: str | Path) -> None:
        """Restore a checkpoint written by :meth:`save` (same model config required)."""
        state = load_checkpoint(path, self.model_config or None, expected_kind=self.kind)
        stored = state.get("trainer_config", {})
        # the one rule (pijepa_trl.configuration): every field that is not RUNTIME must match
        wanted = result_fields(self.config)
        diffs = config_mismatch({k: stored.get(k) for k in wanted}, wanted)
        if diffs:
            raise ValueError(
                f"{path}: cannot resume with a different optimisation setup: "
                + "; ".join(diffs)
                + ". Use another out_dir, or resume=False to start over."
            )
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.step = int(state["step"])
        self.generator.set_state(state["rng"]["generator"])
        self._restore_torch_rng(state["rng"])
        random.setstate(state["rng"]["python"])
        self.last_eval = dict(state.get("last_eval", {}))
        self.last_train = dict(state.get("last_train", {}))
        self.samples_per_s = state.get("samples_per_s")

    def _restore_torch_rng(self, rng: dict) -> None:
        """This rank's torch RNG state from a checkpoint's ``rng`` entry.

        Same world size: each rank gets back its own stream. Otherwise rank 0
        takes the saved main state and every other rank a fresh stream seeded
        by (seed, rank, step), distinct across ranks.
        """
        per_rank = rng.get("torch_per_rank")
        rank, world = self.info.rank, self.info.world_size
        if per_rank is not None and len(per_rank) == world:
            torch.set_rng_state(per_rank[rank])
        elif rank == 0:
            torch.set_rng_state(rng["torch"])
        else:
            torch.manual_seed(self.config.seed + rank + 1_000_003 * (self.step + 1))

    # ------------------------------------------------------------------ loop
    def train_step(self) -> dict[str, float]:
        """One optimisation step on a fresh global batch; returns the logged scalars."""
        batch = self.sample_batch(self.generator)
        batch = shard_batch(batch, self.info).to(self.device)
        self.model.train()
        out = self.forward_loss(batch)
        loss_keys = [k for k in out.keys() if isinstance(k, str) and k.startswith("loss_")]  # noqa: SIM118 (TensorDict iterates its batch dim)
        if not loss_keys:
            raise ValueError(
                f"loss_module: expected a TensorDict with loss_* entries, found keys {list(out.keys())}"
            )
        total = sum(out.get(k) for k in loss_keys)
        if not torch.isfinite(total):
            raise FloatingPointError(
                f"non-finite loss {total.item()} at step {self.step}: "
                + ", ".join(f"{k}={out.get(k).item():.4g}" for k in loss_keys)
            )
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()  # under DDP the gradients are averaged over ranks here
        clip = self.config.grad_clip if self.config.grad_clip is not None else math.inf
        grad_norm = torch.nn.utils.clip_grad_norm_(self.params, clip)
        self.optimizer.step()
        self.scheduler.step()
        self.step += 1
        scalars = {
            "loss": float(total.detach()),
            "grad_norm": float(grad_norm),
            "lr": self.scheduler.get_last_lr()[0],
        }
        for k, v in out.items():
            if isinstance(k, str) and isinstance(v, torch.Tensor) and v.numel() == 1:
                scalars[k] = float(v.detach())
        return scalars

    def run_evaluation(self) -> dict[str, float]:
        """Run ``evaluate`` on rank 0 (no grad, eval mode) and log ``val/*``."""
        if self.evaluate is None:
            return {}
        result: dict[str, float] = {}
        if self.info.is_main:
            rng = torch.get_rng_state()  # evaluation never shifts the training RNG stream
            self.model.eval()
            try:
                with torch.no_grad():
                    result = {k: float(v) for k, v in dict(self.evaluate(self.model)).items()}
            finally:
                self.model.train()
                torch.set_rng_state(rng)
            self._log({f"val/{k}": v for k, v in result.items()})
            self.last_eval = result
        barrier(self.info)
        return result

    def _log(self, scalars: Mapping[str, float]) -> None:
        if self.logger is not None:
            for k, v in scalars.items():
                self.logger.log_scalar(k, v, step=self.step)

    def _record_throughput(self, trained: int, train_s: float, scalars: dict) -> None:
        if trained:
            self.samples_per_s = trained * self.config.batch_size / train_s
            self.last_train = dict(scalars)

    def _interrupted(self, stop: int) -> TrainingInterrupted:
        """Write the checkpoint of the step reached (every rank) and say where it is."""
        path = self.save()
        where = f"its checkpoint is {path}" if path is not None else "no out_dir: nothing saved"
        return TrainingInterrupted(
            f"stopped by a signal at step {self.step} of {stop}; {where}"
            + ("; the same command resumes from it" if path is not None else "")
        )

    def fit(self) -> dict:
        """Train to ``config.steps`` (or ``config.stop_after``), resuming where it stood.

        Returns:
            ``{"step", "trained_steps" (this call's), "train" (the last step's scalars),
            "eval" (the last evaluation), "elapsed_s" (this call's), "samples_per_s"}``: the
            throughput counts the global batch of every step this call trained, over the time
            spent in those steps (evaluation and checkpoints excluded); a call that trained no
            step (a finished run) reports the training's, as its checkpoint recorded it.
        """
        cfg = self.config
        stop = cfg.stop_after or cfg.steps
        start = time.perf_counter()
        first_step, train_s = self.step, 0.0

        scalars: dict[str, float] = {}
        bar = progress_bar(
            total=stop,
            initial=self.step,
            desc=cfg.exp_name,
            disable=not (cfg.progress and self.info.is_main),
            dynamic_ncols=True,
        )
        try:
            with StopRequests() as signals:
                while self.step < stop:
                    t = time.perf_counter()
                    scalars = self.train_step()
                    train_s += time.perf_counter() - t
                    bar.update(1)
                    if self.step % cfg.log_every == 0 or self.step == stop:
                        self._log({f"train/{k}": v for k, v in scalars.items()})
                        bar.set_postfix(loss=f"{scalars['loss']:.4g}")
                    if any_rank(signals.requested, self.info, self.device):
                        self._record_throughput(self.step - first_step, train_s, scalars)
                        raise self._interrupted(stop)
                    if cfg.eval_every and self.step % cfg.eval_every == 0 and self.step < stop:
                        self.run_evaluation()
                    if cfg.ckpt_every and self.step % cfg.ckpt_every == 0 and self.step < stop:
                        self.save()
        finally:
            bar.close()
        trained = self.step - first_step
        self._record_throughput(trained, train_s, scalars)
        self.run_evaluation()
        self.save()
        return {
            "step": self.step,
            "trained_steps": trained,
            "train": dict(self.last_train),
            "eval": dict(self.last_eval),
            "elapsed_s": time.perf_counter() - start,
            "samples_per_s": self.samples_per_s,
        }


#: The action normaliser's file beside a component's checkpoint.
NORMALIZER_NAME = "normalizer.json"


def fit_in_run_folder(trainer: Trainer, settings: Any, *, normalizer) -> dict:
    """``trainer.fit()`` under the one reuse rule of a run folder (``trainer.config.out_dir``).

    A folder holding a training of other ``settings`` is refused before any step, and
    nothing in it is rewritten; otherwise rank 0 records ``settings`` (``config.json``,
    section ``trainer.kind``) before training and ``normalizer`` (a
    :class:`~pijepa_trl.normalization.BoundsNormalizer`, ``normalizer.json``) after it.
    Without an ``out_dir`` it is ``trainer.fit()``. Returns what ``fit`` returns.
    """
    out = trainer.config.out_dir
    if out is not None:
        check_reuse(out, {trainer.kind: settings}, what="the training")
        if trainer.info.is_main:
            write_config(out, {trainer.kind: settings})
    summary = trainer.fit()
    if out is not None and trainer.info.is_main:
        normalizer.save(Path(out) / NORMALIZER_NAME)
    return summary
