"""The policy as a TensorDictModule: latent + instruction in, metric action chunks out.

Reads ``keys.LATENT`` (*B, n, d) (or ``keys.LATENT_CONTEXT`` (*B, w, n, d) for a
policy with a history, with an optional ``keys.HISTORY_MASK`` (*B, w); a shorter
context is left-padded) and either ``keys.INSTRUCTION`` (a str, or one str per
batch element) or pre-computed ``keys.INSTRUCTION_TOKENS`` (*B, L, d_text) with
``keys.INSTRUCTION_MASK`` (*B, L). Writes:

* ``keys.ACTION_CHUNKS`` (*B, N_pi, H, 4): N_pi sampled chunks, policy start
  frame, UNnormalised (metres, sin, cos), (sin, cos) projected on the unit circle;
* ``keys.ACTION_CHUNK_MEAN`` (*B, H, 4): their mean (dx, dy averaged, heading
  change as the circular mean of the samples').
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from pijepa_trl import keys
from pijepa_trl.normalization import BoundsNormalizer
from pijepa_trl.policy.diffusion import Variance, check_guidance_weight, check_variance
from pijepa_trl.policy.model import OctoPolicy

#: A text encoder maps a list of strings to (tokens (B, L, d_text), mask (B, L) bool).
TextEncoder = Callable[[list[str]], tuple[torch.Tensor, torch.Tensor]]


def check_guidance(guidance: float, policy: OctoPolicy) -> None:
    """A finite guidance weight, and a null instruction to guide with unless it is 1."""
    check_guidance_weight(guidance)
    if guidance != 1.0 and policy.config.instruction_dropout <= 0:
        raise ValueError(
            f"guidance: a weight of {guidance} needs a policy trained with instruction dropout "
            "(OctoPolicyConfig.instruction_dropout > 0); this one was trained without"
        )


def flatten_instructions(value, batch_shape: torch.Size | Sequence[int]) -> list[str]:
    """One instruction string per batch element, flattened in row-major order.

    Accepts a single ``str`` (shared by the whole batch), a (nested) list of
    strings matching ``batch_shape``, or tensordict's non-tensor wrappers.

    Example:
        >>> flatten_instructions("go", (2,))
        ['go', 'go']
        >>> flatten_instructions([["a", "b"], ["c", "d"]], (2, 2))
        ['a', 'b', 'c', 'd']
    """
    count = math.prod(batch_shape)
    if hasattr(value, "tolist") and not isinstance(value, str):
        value = value.tolist()
    if isinstance(value, str):
        return [value] * count

    def _flat(v):
        if isinstance(v, str):
            return [v]
        if hasattr(v, "tolist"):
            v = v.tolist()
        if isinstance(v, str):
            return [v]
        if not isinstance(v, (list, tuple)):
            raise TypeError(f"instruction: expected str or a list of str, found {type(v).__name__}")
        return [s for item in v for s in _flat(item)]

    flat = _flat(value)
    if not flat:
        raise ValueError(
            f"instruction: expected {count} instruction string(s) for batch shape {tuple(batch_shape)}, "
            "found an empty list"
        )
    if len(flat) == 1:
        return flat * count
    if len(flat) != count:
        raise ValueError(
            f"instruction: expected 1 or {count} strings for batch shape {tuple(batch_shape)}, "
            f"found {len(flat)}"
        )
    return flat


class CachedTextEncoder:
    """Wraps a text encoder with an LRU cache keyed by the instruction string.

    Planning calls the policy with the same few instructions again and again;
    the (often large, T5) text encoder then runs once per distinct string.
    """

    def __init__(self, encoder: TextEncoder, *, max_size: int = 4096):
        self.encoder = encoder
        self.max_size = int(max_size)
        self._cache: OrderedDict[str, tuple[torch.Tensor, torch.Tensor]] = OrderedDict()

    def __call__(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        missing = list(dict.fromkeys(t for t in texts if t not in self._cache))
        if missing:
            with torch.no_grad():
                tokens, mask = self.encoder(missing)  # (M, L, d), (M, L)
            for k, text in enumerate(missing):
                self._cache[text] = (tokens[k].detach(), mask[k].detach().bool())
        for t in texts:
            self._cache.move_to_end(t)
        out = [self._cache[t] for t in texts]
        while len(self._cache) > self.max_size:
            self._cache.popitem(last=False)
        return torch.stack([o[0] for o in out]), torch.stack([o[1] for o in out])


def project_to_circle(chunks: torch.Tensor) -> torch.Tensor:
    """Replace (sin, cos) of (..., 4) actions by the unit vector of their angle."""
    angle = torch.atan2(chunks[..., 2], chunks[..., 3])
    return torch.cat((chunks[..., :2], angle.sin()[..., None], angle.cos()[..., None]), dim=-1)


def chunk_mean(chunks: torch.Tensor) -> torch.Tensor:
    """(..., N, H, 4) samples -> (..., H, 4): mean displacement, circular-mean heading change."""
    disp = chunks[..., :2].mean(dim=-3)  # (..., H, 2)
    angle = torch.atan2(chunks[..., 2].mean(dim=-2), chunks[..., 3].mean(dim=-2))  # (..., H)
    return torch.cat((disp, angle.sin()[..., None], angle.cos()[..., None]), dim=-1)


class OctoPolicyModule(TensorDictModuleBase):
    """TensorDict front end of :class:`~pijepa_trl.policy.model.OctoPolicy`.

    Args:
        policy: the network (predicts normalised chunks).
        normalizer: start-frame bounds normaliser the policy was trained with.
        text_encoder: maps strings to (tokens, mask); needed only when the input
            holds ``keys.INSTRUCTION`` rather than tokens. Wrapped in a cache.
        num_samples: N_pi chunks per observation.
        sampler: ``"ddpm"`` or ``"ddim"``.
        ddim_steps: DDIM steps (default: the DDPM step count).
        variance: the DDPM sampler's noise variance, ``"beta"`` (Octo's) or
            ``"posterior"`` (:data:`~pijepa_trl.policy.diffusion.VARIANCES`).
        guidance: classifier-free guidance weight (1: none, Octo's); other values need a
            policy trained with ``instruction_dropout > 0`` (:meth:`OctoPolicy.sample`).
        generator: default noise source (a call's ``generator=`` overrides it).

    Example:
        >>> from tensordict import TensorDict
        >>> from pijepa_trl.policy.model import OctoPolicyConfig
        >>> from pijepa_trl.policy.transformer import TransformerConfig
        >>> from pijepa_trl.policy.diffusion import DiffusionHeadConfig
        >>> cfg = OctoPolicyConfig(latent_tokens=4, latent_dim=6, text_dim=5, text_tokens=3, horizon=2,
        ...     transformer=TransformerConfig(dim=8, depth=1, heads=2),
        ...     head=DiffusionHeadConfig(hidden_dim=8, num_blocks=1, diffusion_steps=4))
        >>> norm = BoundsNormalizer(low=-torch.ones(4), high=torch.ones(4))
        >>> module = OctoPolicyModule(policy=OctoPolicy(config=cfg), normalizer=norm, num_samples=3)
        >>> td = TensorDict({"latent": torch.zeros(2, 4, 6), "instruction_tokens": torch.zeros(2, 3, 5)}, [2])
        >>> out = module(td, generator=torch.Generator().manual_seed(0))
        >>> tuple(out["policy", "action_chunks"].shape), tuple(out["policy", "action_chunk_mean"].shape)
        ((2, 3, 2, 4), (2, 2, 4))
    """

    def __init__(
        self,
        *,
        policy: OctoPolicy,
        normalizer: BoundsNormalizer,
        text_encoder: TextEncoder | None = None,
        num_samples: int = 4,
        sampler: str = "ddpm",
        ddim_steps: int | None = None,
        variance: Variance = "beta",
        guidance: float = 1.0,
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        if num_samples < 1:
            raise ValueError(f"num_samples: expected >= 1, found {num_samples}")
        check_variance(variance)
        check_guidance(guidance, policy)
        cfg = policy.config
        expected = (cfg.horizon, cfg.action_dim) if normalizer.per_step else (cfg.action_dim,)
        if tuple(normalizer.low.shape) != expected:
            raise ValueError(
                f"normalizer: expected bounds of shape {expected} for this policy, "
                f"found {tuple(normalizer.low.shape)}"
            )
        self.policy = policy
        self.normalizer = normalizer
        if text_encoder is not None and not isinstance(text_encoder, CachedTextEncoder):
            text_encoder = CachedTextEncoder(text_encoder)
        self.text_encoder = text_encoder
        self.num_samples = int(num_samples)
        self.sampler = sampler
        self.ddim_steps = ddim_steps
        self.variance = variance
        self.guidance = float(guidance)
        self.generator = generator
        self.latent_key = keys.LATENT if cfg.history == 1 else keys.LATENT_CONTEXT
        self.in_keys = [self.latent_key, keys.INSTRUCTION]
        self.out_keys = [keys.ACTION_CHUNKS, keys.ACTION_CHUNK_MEAN]

    def with_variance(self, variance: Variance) -> OctoPolicyModule:
        """The same networks, normaliser and text encoder, sampling with another DDPM variance."""
        return self.with_sampling(variance=variance)

    def with_sampling(
        self, *, variance: Variance | None = None, guidance: float | None = None
    ) -> OctoPolicyModule:
        """The same networks, normaliser and text encoder, sampling with another DDPM
        variance and / or guidance weight (None keeps this module's)."""
        other = OctoPolicyModule(
            policy=self.policy,
            normalizer=self.normalizer,
            text_encoder=self.text_encoder,
            num_samples=self.num_samples,
            sampler=self.sampler,
            ddim_steps=self.ddim_steps,
            variance=self.variance if variance is None else variance,
            guidance=self.guidance if guidance is None else guidance,
            generator=self.generator,
        )
        other.extras = getattr(self, "extras", None)
        return other

    def instruction_tokens(
        self, tensordict: TensorDictBase
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(*B, L, d_text) tokens and (*B, L) mask for the batch, from tokens or text."""
        batch = tensordict.batch_size
        if keys.INSTRUCTION_TOKENS in tensordict.keys(include_nested=True):
            tokens = tensordict.get(keys.INSTRUCTION_TOKENS)
            mask = tensordict.get(keys.INSTRUCTION_MASK, None)
            return tokens, mask
        if keys.INSTRUCTION not in tensordict:
            raise KeyError(
                f"OctoPolicyModule: expected {keys.INSTRUCTION!r} (text) or "
                f"{keys.INSTRUCTION_TOKENS!r} in the input, found keys {sorted(map(str, tensordict.keys()))}"
            )
        if self.text_encoder is None:
            raise ValueError(
                "OctoPolicyModule: the input holds instruction text but the module has no "
                "text_encoder; pass text_encoder=load_text_encoder(...) or provide instruction_tokens"
            )
        texts = flatten_instructions(tensordict[keys.INSTRUCTION], batch)
        tokens, mask = self.text_encoder(texts)  # (M, L, d), (M, L)
        device = self.policy.obs_proj.weight.device
        return (
            tokens.to(device).view(*batch, *tokens.shape[1:]),
            mask.to(device).view(*batch, mask.shape[-1]),
        )

    def _latent(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor | None]:
        cfg = self.policy.config
        if cfg.history == 1:
            if keys.LATENT not in tensordict:
                raise KeyError(
                    f"OctoPolicyModule: expected {keys.LATENT!r} (..., n, d) in the input"
                )
            return tensordict.get(keys.LATENT), None
        if keys.LATENT_CONTEXT not in tensordict:
            raise KeyError(
                f"OctoPolicyModule: a policy with history {cfg.history} expects "
                f"{keys.LATENT_CONTEXT!r} (..., w, n, d) in the input"
            )
        ctx = tensordict.get(keys.LATENT_CONTEXT)  # (*B, w, n, d)
        if ctx.ndim < 3:
            raise ValueError(
                f"{keys.LATENT_CONTEXT}: expected (..., w, n, d), found shape {tuple(ctx.shape)}"
            )
        w = ctx.shape[-3]
        given = tensordict.get(keys.HISTORY_MASK, None)  # (*B, w) bool, optional
        if w >= cfg.history:
            mask = None if given is None else given[..., w - cfg.history :].bool()
            return ctx[..., w - cfg.history :, :, :], mask
        pad = ctx.new_zeros(*ctx.shape[:-3], cfg.history - w, *ctx.shape[-2:])
        lead = ctx.shape[:-3]
        mask = torch.cat(
            (
                torch.zeros(*lead, cfg.history - w, dtype=torch.bool, device=ctx.device),
                torch.ones(*lead, w, dtype=torch.bool, device=ctx.device),
            ),
            dim=-1,
        )
        if given is not None:
            mask = mask & torch.cat((mask[..., : cfg.history - w], given.bool()), dim=-1)
        return torch.cat((pad, ctx), dim=-3), mask

    def forward(
        self, tensordict: TensorDictBase, *, generator: torch.Generator | None = None
    ) -> TensorDictBase:
        latent, history_mask = self._latent(tensordict)
        tokens, mask = self.instruction_tokens(tensordict)
        normed = self.policy.sample(
            latent,
            tokens,
            mask,
            num_samples=self.num_samples,
            generator=self.generator if generator is None else generator,
            sampler=self.sampler,
            steps=self.ddim_steps,
            variance=self.variance,
            history_mask=history_mask,
            guidance=self.guidance,
        )  # (*B, N, H, A) in [-1, 1]
        chunks = project_to_circle(self.normalizer.unnormalize(normed))  # (*B, N, H, 4) metric
        tensordict.set(keys.ACTION_CHUNKS, chunks)
        tensordict.set(keys.ACTION_CHUNK_MEAN, chunk_mean(chunks))
        return tensordict
