"""Temporally correlated ("coloured") sampling noise for MPPI, as in iCEM (Pinneri et al., 2020).

White noise draws every step of a plan independently, so a candidate jitters from
step to step: action sequences that neither an expert nor a trained world model
has seen. Noise whose power spectrum falls as ``1 / f**beta`` along the horizon
varies slowly instead: ``beta = 0`` is white noise, ``beta = 2`` a random walk
over the H steps (smooth turns and speed changes). Every step keeps unit variance,
so ``std`` means the same thing for every ``beta``.

Why by hand: the one maintained package for this (``colorednoise``) draws from
NumPy's global state, not from a ``torch.Generator``, and works on arrays.
"""

from __future__ import annotations

import functools
import math

import torch


def check_noise_beta(beta: float, name: str = "beta") -> None:
    """Raise unless ``beta`` is a finite value >= 0 (the one check of the noise's colour)."""
    if not (math.isfinite(beta) and beta >= 0):
        raise ValueError(f"{name}: expected a finite value >= 0, found {beta!r}")


@functools.lru_cache(maxsize=32)
def _spectrum(H: int, beta: float) -> tuple[torch.Tensor, torch.Tensor, float]:
    """Scales of the real and imaginary Fourier parts (F,) for 2H-point series, and the
    per-step std of their inverse FFT (computed once per horizon and colour)."""
    n = 2 * H
    freqs = torch.fft.rfftfreq(n, dtype=torch.float64)  # (F,) F = H + 1
    scale = freqs.clamp(min=1.0 / n).pow(-beta / 2)  # the lowest frequency stands in for 0
    # a real series has no imaginary part at f = 0 nor at the Nyquist frequency (n is even)
    interior = torch.ones_like(scale, dtype=torch.bool)
    interior[0] = interior[-1] = False
    # x_t = (1/n) sum over the full spectrum: each interior term 2 Re(c_k e^(i w t)) has
    # variance 4 s_k^2, the two real-only ones s_k^2
    var = (scale.pow(2) * torch.where(interior, 4.0, 1.0)).sum() / n**2
    return scale, scale * interior, float(var.sqrt())


def coloured_noise(
    shape: tuple[int, ...],
    beta: float,
    *,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Gaussian noise of ``shape`` (..., H, A), unit variance per element, correlated along H.

    The spectrum ``S(f) ~ f**-beta`` is imposed on H-point sequences (one per
    leading index and per action dimension): random Fourier coefficients over 2H
    points scaled by ``f**(-beta/2)`` (the lowest frequency, 1/(2H), stands in for
    f = 0), the inverse real FFT, its first H steps, divided by their exact std.
    ``beta = 0`` returns ``torch.randn(shape)`` itself (the same draws as plain
    white noise).

    Example:
        >>> g = torch.Generator().manual_seed(0)
        >>> x = coloured_noise((20000, 8, 2), 2.0, generator=g)
        >>> round(float(x.var(0).mean()), 1)
        1.0
        >>> lag1 = float((x[:, 1:] * x[:, :-1]).mean())
        >>> lag1 > 0.5, abs(float((coloured_noise((20000, 8, 2), 0.0, generator=g)[:, 1:] * x[:, :-1]).mean())) < 0.05
        (True, True)
    """
    check_noise_beta(beta)
    if len(shape) < 2:
        raise ValueError(f"shape: expected (..., H, A), found {tuple(shape)}")
    if beta == 0:
        return torch.randn(shape, generator=generator, dtype=dtype, device=device)
    *lead, H, A = shape
    # series of twice the horizon, cropped to H: an FFT series is periodic, and its
    # first and last steps would otherwise be as correlated as neighbours
    scale_re, scale_im, std = _spectrum(H, float(beta))
    draws = torch.randn(
        (*lead, A, 2, H + 1), generator=generator, dtype=torch.float64, device=device
    )
    coeffs = torch.complex(
        draws[..., 0, :] * scale_re.to(draws.device), draws[..., 1, :] * scale_im.to(draws.device)
    )
    series = torch.fft.irfft(coeffs, n=2 * H, dim=-1)[..., :H] / std  # (*lead, A, H)
    return series.transpose(-1, -2).to(dtype)  # (*lead, H, A)
