"""Octo's diffusion action head: score network, cosine DDPM schedule, DDPM/DDIM samplers.

The score network follows Octo's ``ScoreActor``: learnable Fourier time
features and a small MLP encode the diffusion step; they are concatenated with
the readout embedding and the flattened noisy chunk and passed through a
residual MLP (``MLPResNet``: LayerNorm -> Dense(4h) -> SiLU -> Dense(h) per
block) that predicts the noise (epsilon parameterisation, Octo's), or the
velocity ``v = sqrt(abar) eps - sqrt(1 - abar) x0`` (Salimans & Ho's
v-parameterisation, an option).

Why v: the epsilon loss weighs an error of the clean chunk x0 by the
signal-to-noise ratio abar / (1 - abar), which vanishes at the noisy steps,
the steps where the chunk can only come from the observation. The v loss weighs
it by 1 + SNR, so at least 1 at every step; sampling is unchanged, the
prediction being turned back into epsilon.

Speed: the first dense layer is split into its time, observation and action
parts, so the observation part is computed once per observation and the time
part once per step for all steps; each diffusion step then costs one
``(B * N_pi, H * A) -> hidden`` matmul plus the residual blocks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, get_args

import torch
import torch.nn.functional as F
from torch import nn

SAMPLERS = ("ddpm", "ddim")
Prediction = Literal["epsilon", "v"]
PREDICTIONS: tuple[str, ...] = get_args(Prediction)
Variance = Literal["beta", "posterior"]
#: The DDPM sampler's noise variance at step t: ``"beta"``, sigma_t^2 = beta_t (Octo's, the
#: DDPM paper's Algorithm 2), or ``"posterior"``, sigma_t^2 = beta_t (1 - abar_{t-1}) /
#: (1 - abar_t), the variance of q(x_{t-1} | x_t, x_0) (Ho et al. 2020 found the two alike
#: on images). "posterior" adds less noise at every step (at t = 1 of the 20-step cosine
#: schedule, std 0.08 instead of 0.14), so its chunks gather closer to the modes the network
#: predicts: a colder sampler, more precise where the data's own spread is below the
#: schedule's smallest noise (a stop), less diverse elsewhere.
VARIANCES: tuple[str, ...] = get_args(Variance)


def check_prediction(value: str, name: str = "prediction") -> None:
    """Refuse a diffusion parameterisation other than :data:`PREDICTIONS`, naming the field."""
    if value not in PREDICTIONS:
        raise ValueError(f"{name}: expected one of {PREDICTIONS}, found {value!r}")


def check_variance(value: str, name: str = "variance") -> None:
    """Refuse a DDPM sampling variance other than :data:`VARIANCES`, naming the field."""
    if value not in VARIANCES:
        raise ValueError(f"{name}: expected one of {VARIANCES}, found {value!r}")


def check_guidance_weight(value: float, name: str = "guidance") -> None:
    """Refuse a classifier-free guidance weight that is not finite and >= 0, naming the field."""
    if not (math.isfinite(value) and value >= 0):
        raise ValueError(f"{name}: expected a finite weight >= 0, found {value!r}")


def check_dropout(value: float, name: str = "instruction_dropout") -> None:
    """Refuse an instruction-dropout probability outside [0, 1), naming the field."""
    if not 0 <= value < 1:
        raise ValueError(f"{name}: expected a probability in [0, 1), found {value!r}")


@dataclass
class DiffusionHeadConfig:
    """Sizes and schedule of the diffusion action head."""

    hidden_dim: int = 256
    """Width of the residual MLP."""
    num_blocks: int = 3
    """Residual MLP blocks (the paper's 3-layer MLP with residual connections)."""
    time_dim: int = 32
    """Fourier time-feature width."""
    diffusion_steps: int = 20
    """DDPM steps T (training and default sampling)."""
    dropout: float = 0.0
    """Dropout inside the residual blocks (training only)."""
    max_action: float = 1.0
    """Samples are clipped to [-max_action, max_action] (normalised actions)."""
    prediction: Prediction = "epsilon"
    """What the network predicts and its loss regresses: ``"epsilon"`` (the noise, Octo's)
    or ``"v"`` (the velocity; weighs the chunk's error at every noise level)."""

    def __post_init__(self) -> None:
        for name in ("hidden_dim", "num_blocks", "time_dim", "diffusion_steps"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(
                    f"DiffusionHeadConfig.{name}: expected a positive int, found {value!r}"
                )
        if self.time_dim % 2:
            raise ValueError(
                f"DiffusionHeadConfig.time_dim: expected an even int, found {self.time_dim}"
            )
        if not 0 <= self.dropout < 1:
            raise ValueError(
                f"DiffusionHeadConfig.dropout: expected in [0, 1), found {self.dropout}"
            )
        if self.max_action <= 0:
            raise ValueError(
                f"DiffusionHeadConfig.max_action: expected > 0, found {self.max_action}"
            )
        check_prediction(self.prediction, "DiffusionHeadConfig.prediction")


def cosine_beta_schedule(steps: int, s: float = 0.008) -> torch.Tensor:
    """Cosine noise schedule (Nichol & Dhariwal) as used by Octo: (steps,) betas in [0, 0.999].

    Example:
        >>> b = cosine_beta_schedule(20)
        >>> tuple(b.shape), bool((b[1:] >= b[:-1]).all()), round(float(b.max()), 3)
        ((20,), True, 0.999)
    """
    if steps < 1:
        raise ValueError(f"cosine_beta_schedule: expected steps >= 1, found {steps}")
    t = torch.linspace(0, steps, steps + 1, dtype=torch.float64) / steps
    alpha_bar = torch.cos((t + s) / (1 + s) * math.pi / 2) ** 2
    alpha_bar = alpha_bar / alpha_bar[0]
    betas = 1 - alpha_bar[1:] / alpha_bar[:-1]
    return betas.clamp(0, 0.999).float()


def randn(
    shape: tuple[int, ...],
    *,
    generator: torch.Generator | None,
    device: torch.device,
    dtype: torch.dtype,
) -> torch.Tensor:
    """Standard normal noise from ``generator`` (drawn on its device), moved to ``device``."""
    if generator is None:
        return torch.randn(shape, device=device, dtype=dtype)
    return torch.randn(shape, generator=generator, device=generator.device, dtype=dtype).to(device)


class FourierFeatures(nn.Module):
    """Learnable Fourier features of a scalar: ``[cos(2 pi t w), sin(2 pi t w)]``."""

    def __init__(self, dim: int):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(dim // 2, 1) * 0.2)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        f = 2 * math.pi * t[..., None] * self.weight[:, 0]  # (..., dim/2)
        return torch.cat((f.cos(), f.sin()), dim=-1)


class _ResBlock(nn.Module):
    def __init__(self, dim: int, dropout: float):
        super().__init__()
        self.net = nn.Sequential(
            nn.Dropout(dropout),
            nn.LayerNorm(dim),
            nn.Linear(dim, 4 * dim),
            nn.SiLU(),
            nn.Linear(4 * dim, dim),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.net(x)


class DiffusionActionHead(nn.Module):
    """Epsilon- (or v-) prediction network plus the DDPM schedule, loss and samplers.

    Works on normalised chunks ``(..., H, A)`` in ``[-1, 1]``.

    Args:
        config: head sizes and schedule.
        cond_dim: width of the conditioning (readout) embedding.
        horizon: chunk length H.
        action_dim: A (4 for ``dx, dy, sin, cos``).

    Example:
        >>> head = DiffusionActionHead(
        ...     config=DiffusionHeadConfig(hidden_dim=16, num_blocks=1, diffusion_steps=5),
        ...     cond_dim=8, horizon=3, action_dim=4)
        >>> g = torch.Generator().manual_seed(0)
        >>> chunks = head.sample(torch.zeros(2, 8), num_samples=4, generator=g)
        >>> tuple(chunks.shape), bool(chunks.abs().max() <= 1)
        ((2, 4, 3, 4), True)
    """

    def __init__(
        self, *, config: DiffusionHeadConfig, cond_dim: int, horizon: int, action_dim: int
    ):
        super().__init__()
        if horizon < 1 or action_dim < 1 or cond_dim < 1:
            raise ValueError(
                "DiffusionActionHead: expected positive cond_dim, horizon and action_dim, found "
                f"{cond_dim}, {horizon}, {action_dim}"
            )
        self.config = config
        self.horizon, self.action_dim = horizon, action_dim
        h = config.hidden_dim
        self.time_features = FourierFeatures(config.time_dim)
        self.time_mlp = nn.Sequential(
            nn.Linear(config.time_dim, 2 * config.time_dim),
            nn.SiLU(),
            nn.Linear(2 * config.time_dim, config.time_dim),
        )
        # The first dense layer of the MLP over [time, cond, noisy chunk], split in three.
        self.in_time = nn.Linear(config.time_dim, h)
        self.in_cond = nn.Linear(cond_dim, h, bias=False)
        self.in_action = nn.Linear(horizon * action_dim, h, bias=False)
        self.blocks = nn.Sequential(
            *(_ResBlock(h, config.dropout) for _ in range(config.num_blocks))
        )
        self.out = nn.Linear(h, horizon * action_dim)

        betas = cosine_beta_schedule(config.diffusion_steps)
        alphas = 1 - betas
        self.register_buffer("betas", betas, persistent=False)
        self.register_buffer("alphas", alphas, persistent=False)
        alpha_bars = torch.cumprod(alphas, 0)
        self.register_buffer("alpha_bars", alpha_bars, persistent=False)
        posterior = betas.clone()  # (T,); step 0 adds no noise, whichever variance
        posterior[1:] = betas[1:] * (1 - alpha_bars[:-1]) / (1 - alpha_bars[1:])
        self.register_buffer("posterior_variances", posterior, persistent=False)

    @property
    def chunk_shape(self) -> tuple[int, int]:
        """(H, A)."""
        return self.horizon, self.action_dim

    def _time_hidden(self, t: torch.Tensor) -> torch.Tensor:
        """(...,) integer steps -> (..., hidden) first-layer contribution of the time."""
        return self.in_time(self.time_mlp(self.time_features(t.to(self.betas.dtype))))

    def _output(
        self, x: torch.Tensor, cond_hidden: torch.Tensor, time_hidden: torch.Tensor
    ) -> torch.Tensor:
        """The network's prediction (epsilon or v, per ``config.prediction``) from a flat noisy
        chunk (M, H*A) and precomputed first-layer parts."""
        h = self.blocks(self.in_action(x) + cond_hidden + time_hidden)
        return self.out(F.silu(h))

    def _eps(
        self,
        x: torch.Tensor,
        cond_hidden: torch.Tensor,
        time_hidden: torch.Tensor,
        alpha_bar: torch.Tensor,
    ) -> torch.Tensor:
        """Noise prediction at a step with cumulative ``alpha_bar`` (scalar or (M, 1))."""
        out = self._output(x, cond_hidden, time_hidden)
        if self.config.prediction == "epsilon":
            return out
        # x = s x0 + r eps and v = s eps - r x0 with s^2 + r^2 = 1, so eps = r x + s v.
        return (1 - alpha_bar).sqrt() * x + alpha_bar.sqrt() * out

    def predict_noise(
        self, noisy: torch.Tensor, t: torch.Tensor, cond: torch.Tensor
    ) -> torch.Tensor:
        """Epsilon prediction.

        Args:
            noisy: (M, H, A) noisy normalised chunks.
            t: (M,) integer diffusion steps in ``[0, T)``.
            cond: (M, cond_dim) conditioning embeddings.

        Returns:
            (M, H, A) predicted noise.
        """
        flat = noisy.flatten(-2)  # (M, H*A)
        ab = self.alpha_bars[t].to(flat.dtype)[:, None]  # (M, 1)
        eps = self._eps(flat, self.in_cond(cond), self._time_hidden(t), ab)
        return eps.view_as(noisy)

    def loss(
        self,
        cond: torch.Tensor,
        actions: torch.Tensor,
        *,
        mask: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """DDPM loss: mean squared error of the predicted noise (or velocity, for ``"v"``).

        Args:
            cond: (M, cond_dim) conditioning embeddings.
            actions: (M, H, A) normalised target chunks.
            mask: optional (M, H) bool, False for padded chunk steps.
            generator: source of the diffusion steps and noise.

        Returns:
            A scalar loss.
        """
        m = actions.shape[0]
        t = torch.randint(
            0,
            self.config.diffusion_steps,
            (m,),
            generator=generator,
            device=generator.device if generator is not None else actions.device,
        ).to(actions.device)
        noise = randn(
            tuple(actions.shape), generator=generator, device=actions.device, dtype=actions.dtype
        )
        ab = self.alpha_bars[t].to(actions.dtype)[:, None, None]  # (M, 1, 1)
        noisy = ab.sqrt() * actions + (1 - ab).sqrt() * noise
        if self.config.prediction == "epsilon":
            target = noise
        else:
            target = ab.sqrt() * noise - (1 - ab).sqrt() * actions  # v
        flat = noisy.flatten(-2)  # (M, H*A)
        out = self._output(flat, self.in_cond(cond), self._time_hidden(t)).view_as(noisy)
        err = (out - target).pow(2)  # (M, H, A)
        if mask is None:
            return err.mean()
        weight = mask.to(err.dtype)[..., None].expand_as(err)
        return (err * weight).sum() / weight.sum().clamp_min(1.0)

    @torch.no_grad()
    def sample(
        self,
        cond: torch.Tensor,
        *,
        num_samples: int = 4,
        generator: torch.Generator | None = None,
        sampler: str = "ddpm",
        steps: int | None = None,
        eta: float = 0.0,
        variance: Variance = "beta",
        uncond: torch.Tensor | None = None,
        guidance: float = 1.0,
    ) -> torch.Tensor:
        """Draw ``num_samples`` chunks per conditioning vector, all in one batch.

        Args:
            cond: (B, cond_dim) conditioning embeddings.
            num_samples: N_pi chunks per row.
            generator: source of all noise (same seed, same chunks).
            sampler: ``"ddpm"`` (all T steps) or ``"ddim"`` (``steps`` evenly spaced steps).
            steps: DDIM steps (default T); ignored by DDPM.
            eta: DDIM stochasticity (0 = deterministic given the initial noise).
            variance: the DDPM sampler's noise variance (:data:`VARIANCES`); ignored by DDIM.
            uncond: (B, cond_dim) embeddings without the instruction, for classifier-free
                guidance: every step then predicts eps_u + guidance * (eps - eps_u).
            guidance: the guidance weight (1 with ``uncond`` None: plain conditional sampling).

        Returns:
            (B, N_pi, H, A) normalised chunks clipped to ``[-max_action, max_action]``.
        """
        if sampler not in SAMPLERS:
            raise ValueError(f"sampler: expected one of {SAMPLERS}, found {sampler!r}")
        check_variance(variance)
        if num_samples < 1:
            raise ValueError(f"num_samples: expected >= 1, found {num_samples}")
        if (uncond is None) != (guidance == 1.0):
            raise ValueError(
                f"guidance: expected uncond with a weight != 1, found weight {guidance} and "
                f"uncond {'given' if uncond is not None else 'None'}"
            )
        b = cond.shape[0]
        total = self.config.diffusion_steps
        cond_hidden = self.in_cond(cond).repeat_interleave(num_samples, dim=0)  # (B*N, hidden)
        if uncond is not None:
            # one batch of 2 B*N rows per step: conditional first, null instruction second
            cond_hidden = torch.cat(
                (cond_hidden, self.in_cond(uncond).repeat_interleave(num_samples, dim=0))
            )

        def eps_at(x, time_hidden, alpha_bar):
            if uncond is None:
                return self._eps(x, cond_hidden, time_hidden, alpha_bar)
            eps, eps_null = self._eps(x.repeat(2, 1), cond_hidden, time_hidden, alpha_bar).chunk(2)
            return eps_null + guidance * (eps - eps_null)

        x = randn(
            (b * num_samples, self.horizon * self.action_dim),
            generator=generator,
            device=cond.device,
            dtype=cond.dtype,
        )  # (B*N, H*A)
        lim = self.config.max_action
        if sampler == "ddpm":
            ts = torch.arange(total - 1, -1, -1, device=cond.device)
            time_hidden = self._time_hidden(ts).to(cond.dtype)  # (T, hidden), step order
            noise = randn(
                (total, *x.shape), generator=generator, device=cond.device, dtype=cond.dtype
            )  # (T, B*N, H*A), drawn at once
            sigmas = (self.betas if variance == "beta" else self.posterior_variances).sqrt()
            betas, alphas, abar, sigmas = (
                v.to(cond.dtype) for v in (self.betas, self.alphas, self.alpha_bars, sigmas)
            )
            for i, t in enumerate(ts.tolist()):
                eps = eps_at(x, time_hidden[i], abar[t])
                x = (x - betas[t] / (1 - abar[t]).sqrt() * eps) / alphas[t].sqrt()
                if t > 0:
                    x = x + sigmas[t] * noise[i]
                x = x.clamp(-lim, lim)
        else:
            n = total if steps is None else int(steps)
            if not 1 <= n <= total:
                raise ValueError(f"steps: expected DDIM steps in [1, {total}], found {steps}")
            ts = (
                torch.linspace(total - 1, 0, n, device=cond.device).round().long()
            )  # (n,) descending
            time_hidden = self._time_hidden(ts).to(cond.dtype)  # (n, hidden)
            abar = self.alpha_bars.to(cond.dtype)
            noise = randn((n, *x.shape), generator=generator, device=cond.device, dtype=cond.dtype)
            for i, t in enumerate(ts.tolist()):
                a_t = abar[t]
                eps = eps_at(x, time_hidden[i], a_t)
                a_prev = abar[ts[i + 1]] if i + 1 < n else abar.new_tensor(1.0)
                x0 = ((x - (1 - a_t).sqrt() * eps) / a_t.sqrt()).clamp(-lim, lim)
                eps = (x - a_t.sqrt() * x0) / (1 - a_t).sqrt()  # consistent with the clipped x0
                sigma = eta * ((1 - a_prev) / (1 - a_t) * (1 - a_t / a_prev)).clamp_min(0).sqrt()
                x = a_prev.sqrt() * x0 + (1 - a_prev - sigma**2).clamp_min(0).sqrt() * eps
                if eta > 0 and i + 1 < n:
                    x = x + sigma * noise[i]
            x = x.clamp(-lim, lim)
        return x.view(b, num_samples, self.horizon, self.action_dim)  # (B, N, H, A)
