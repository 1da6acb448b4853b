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

import math

import torch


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
    if not (math.isfinite(beta) and beta >= 0):
        raise ValueError(f"beta: expected a finite value >= 0, found {beta!r}")
    if len(shape) < 2:
        raise ValueError(f"shape: expected (..., H, A), found {tuple(shape)}")
    if beta == 0:
        return torch.randn(shape, generator=generator, dtype=dtype, device=device)
    *lead, H, A = shape
    # series of twice the horizon, cropped to H: an FFT series is periodic, and its
    # first and last steps would otherwise be as correlated as neighbours
    n = 2 * H
    freqs = torch.fft.rfftfreq(n, dtype=torch.float64)  # (F,) F = H + 1
    scale = freqs.clamp(min=1.0 / n).pow(-beta / 2)  # (F,)
    # a real series has no imaginary part at f = 0 nor at the Nyquist frequency (n is even)
    has_imag = torch.ones_like(scale)
    has_imag[0] = 0
    twice = torch.full_like(scale, 2.0)  # interior frequencies appear twice in the full spectrum
    twice[0] = 1
    has_imag[-1], twice[-1] = 0, 1
    # x_t = (1/n) sum over the full spectrum: each interior term 2 Re(c_k e^(i w t)) has
    # variance 4 s_k^2, the real-only ones s_k^2
    var = (twice.pow(2) * scale.pow(2)).sum() / n**2
    draws = torch.randn(
        (*lead, A, 2, freqs.numel()), generator=generator, dtype=torch.float64, device=device
    )
    scale = scale.to(draws.device)
    coeffs = torch.complex(
        draws[..., 0, :] * scale, draws[..., 1, :] * scale * has_imag.to(draws.device)
    )
    series = torch.fft.irfft(coeffs, n=n, dim=-1)[..., :H] / var.sqrt()  # (*lead, A, H)
    return series.transpose(-1, -2).to(dtype)  # (*lead, H, A)
