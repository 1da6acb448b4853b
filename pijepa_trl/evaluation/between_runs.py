"""How a method's margins vary between runs, and which of a run's own figures they follow.

:mod:`~pijepa_trl.evaluation.pooled` pools runs as fixed worlds: its interval
says how sure the pooled margin is on *these* worlds. A claim that must hold
on worlds not yet seen needs the other view, one value per run:

* the spread of the per-run margins (mean, standard deviation, range) beside
  the standard error one run's windows or tasks give on their own. When the
  spread is no larger than that, the worlds differ no more than their
  sampling does, and a per-run threshold at the mean is met about half the
  time, whatever the method;
* the correlation, across runs, of each margin with what a run measures of
  its own models: the world model's 8-step error over copying the last frame
  (``summary.json``) and, where ``examples/oracle_ceiling.py`` ran on the run
  (``oracle.json``), how much of the best-of-N gain selection recovers and how
  much of the samples' differences the world model leaves unexplained. Its
  p-value comes from permuting the runs (a generator-seeded test that needs
  no distributional assumption and no SciPy).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch

#: The normal quantile of a two-sided 95% interval: a run's standard error is read back
#: from its bootstrap interval as (high - low) / (2 * Z95).
Z95 = 1.959963984540054

#: A run's own figures that a margin may follow: key -> label in the report.
DIAGNOSTICS = {
    "world_model_ratio": "world model / copy (8 steps)",
    "plain_pick_recovery": "plain pick with true latents (recovery)",
    "pijepa_recovery": "PiJEPA with the world model (recovery)",
    "unexplained_difference": "samples' differences the world model leaves unexplained",
}

#: Below this many runs with a figure, no correlation is reported for it.
MIN_RUNS_FOR_CORRELATION = 3


def _read_json(path: Path) -> Mapping:
    try:
        value = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return value if isinstance(value, dict) else {}


def _number(value) -> float | None:
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    return float(value) if ok else None


def run_diagnostics(folder: str | Path) -> dict[str, float]:
    """The :data:`DIAGNOSTICS` a run folder holds; a figure it lacks is left out.

    ``world_model_ratio`` from ``summary.json`` (the main job's and ``pijepa
    evaluate``'s); the others from ``oracle.json``, which
    ``examples/oracle_ceiling.py --out RUN`` writes.
    """
    folder = Path(folder)
    summary, oracle = _read_json(folder / "summary.json"), _read_json(folder / "oracle.json")
    recovery = oracle.get("recovery") or {}
    separation = oracle.get("separation") or {}
    found = {
        "world_model_ratio": (summary.get("world_model_quality") or {}).get("final_ratio_to_copy"),
        "plain_pick_recovery": recovery.get("Octo-WM (oracle)"),
        "pijepa_recovery": recovery.get("PiJEPA (world model)"),
        "unexplained_difference": separation.get("unexplained_difference"),
    }
    return {k: float(v) for k, v in found.items() if _number(v) is not None}


def spread(means: Sequence[float], lows: Sequence[float], highs: Sequence[float]) -> dict:
    """The spread of per-run margins ``means`` beside their sampling error.

    ``sampling`` is the root mean square over runs of each run's standard
    error, read from its 95% interval; ``beyond_sampling`` is
    sqrt(max(0, sd^2 - sampling^2)), the spread the runs' worlds add to what
    their sampling gives (the between-study spread of a random-effects
    meta-analysis, method of moments). ``sd`` and ``beyond_sampling`` are None
    for a single run.
    """
    x = torch.tensor(means, dtype=torch.float64)
    se = (torch.tensor(highs, dtype=torch.float64) - torch.tensor(lows, dtype=torch.float64)) / (
        2 * Z95
    )
    sampling = float(se.pow(2).mean().sqrt())
    sd = float(x.std()) if x.numel() > 1 else None
    return {
        "runs": x.numel(),
        "mean": float(x.mean()),
        "sd": sd,
        "min": float(x.min()),
        "max": float(x.max()),
        "sampling": sampling,
        "beyond_sampling": None if sd is None else math.sqrt(max(0.0, sd**2 - sampling**2)),
    }


def _pearson(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Pearson r of ``x`` (..., R) with ``y`` (R,), along the last dim."""
    xc = x - x.mean(dim=-1, keepdim=True)
    yc = y - y.mean()
    return (xc * yc).sum(-1) / (xc.pow(2).sum(-1).sqrt() * yc.pow(2).sum().sqrt())


def permutation_correlation(
    x: Sequence[float],
    y: Sequence[float],
    *,
    permutations: int = 2000,
    generator: torch.Generator,
) -> tuple[float, float] | None:
    """Pearson r of ``x`` with ``y`` and its two-sided permutation p-value.

    p = (1 + #{permutations with |r| >= the observed |r|}) / (1 + permutations),
    ``x`` shuffled against ``y``. None when either is constant (r undefined).
    """
    if len(x) != len(y):
        raise ValueError(f"x, y: expected the same length, found {len(x)} and {len(y)}")
    xt, yt = torch.tensor(x, dtype=torch.float64), torch.tensor(y, dtype=torch.float64)
    if len(x) < 2 or float(xt.std()) == 0.0 or float(yt.std()) == 0.0:
        return None
    r = float(_pearson(xt, yt))
    order = torch.rand(permutations, len(x), generator=generator).argsort(dim=1)
    shuffled = _pearson(xt[order], yt).abs()  # (permutations,)
    p = (1 + int((shuffled >= abs(r) - 1e-12).sum())) / (1 + permutations)
    return r, p


def margin_rows(result: Mapping) -> dict[str, tuple[str, list[tuple[dict, Mapping]]]]:
    """``{margin key: (label, per run ({mean, low, high}, its diagnostics))}`` of every
    margin in a :func:`~pijepa_trl.evaluation.pooled.pool_runs` result (the closed loop's
    over the runs that ran one)."""
    ref = result["reference"]
    out = {}
    rows = result["open_loop"]["per_run"]
    for m in result["open_loop"]["pooled"]["diffs"]:
        per_run = [(r["diffs"][m], r.get("diagnostics", {})) for r in rows]
        out[f"open_loop/{m}"] = (f"open loop, {ref} - {m} (m)", per_run)
    closed = result.get("closed_loop")
    for m in closed["pooled"]["diffs"] if closed else ():
        per_run = [
            (
                {
                    "mean": r["diffs"][m]["success_diff"],
                    "low": r["diffs"][m]["success_diff_low"],
                    "high": r["diffs"][m]["success_diff_high"],
                },
                r.get("diagnostics", {}),
            )
            for r in closed["per_run"]
        ]
        out[f"closed_loop/{m}"] = (f"closed loop, {ref} - {m} (success)", per_run)
    return out


def between_runs(result: Mapping, *, permutations: int = 2000, generator: torch.Generator) -> dict:
    """Spread and correlations of a :func:`~pijepa_trl.evaluation.pooled.pool_runs` result
    whose per-run rows carry their :func:`run_diagnostics` (``"diagnostics"``).

    Returns ``{"margins": {key: label and spread}, "correlations": {figure: {margin key:
    {"r", "p", "runs"}}}}``; a figure is correlated with a margin over the runs that hold
    both, when at least :data:`MIN_RUNS_FOR_CORRELATION` do.
    """
    margins = margin_rows(result)
    out = {"margins": {}, "correlations": {}}
    for key, (label, per_run) in margins.items():
        diffs = [d for d, _ in per_run]
        out["margins"][key] = {
            "label": label,
            **spread(
                [d["mean"] for d in diffs], [d["low"] for d in diffs], [d["high"] for d in diffs]
            ),
        }
    for figure in DIAGNOSTICS:
        per_margin = {}
        for key, (_, per_run) in margins.items():
            held = [(diag[figure], d["mean"]) for d, diag in per_run if figure in diag]
            if len(held) < MIN_RUNS_FOR_CORRELATION:
                continue
            x, y = zip(*held, strict=True)
            found = permutation_correlation(x, y, permutations=permutations, generator=generator)
            if found is not None:
                per_margin[key] = {"r": found[0], "p": found[1], "runs": len(held)}
        if per_margin:
            out["correlations"][figure] = per_margin
    return out


def p_text(p: float) -> str:
    """``p 0.042``; below 0.001 (at most 1 in 2001 with the default permutations) as such."""
    return "p < 0.001" if p < 0.001 else f"p {p:.3f}"


def _correlation_cell(c: Mapping) -> str:
    return f"{c['r']:+.2f} ({p_text(c['p'])})"


def _fmt(value: float | None, digits: int = 3) -> str:
    return "" if value is None else f"{value:+.{digits}f}"


def between_runs_markdown(section: Mapping, rows: Sequence[Mapping]) -> list[str]:
    """The report's "Between runs" section: per-run figures, spread, correlations.

    ``rows``: the open loop's per-run rows (each with ``label`` and ``diagnostics``).
    """
    lines = ["## Between runs\n"]
    present = [f for f in DIAGNOSTICS if any(f in r.get("diagnostics", {}) for r in rows)]
    if present:
        lines += [
            "Each run's own figures (`summary.json`; the recoveries and the unexplained "
            "share from `oracle.json`, written by `examples/oracle_ceiling.py --out RUN`; "
            "blank where a run has none):\n",
            "| Run | " + " | ".join(DIAGNOSTICS[f] for f in present) + " |",
            "|" + "---|" * (len(present) + 1),
        ]
        for row in rows:
            d = row.get("diagnostics", {})
            cells = [f"{d[f]:.3f}" if f in d else "" for f in present]
            lines.append("| " + " | ".join([row["label"], *cells]) + " |")
        lines.append("")
    lines += [
        "One value per run, each run's own margin. `sd` is their standard deviation "
        "between runs; `sampling` the standard error one run's windows or tasks give on "
        "their own (root mean square over runs, from each run's 95% interval); `beyond "
        "sampling` = sqrt(max(0, sd^2 - sampling^2)), the spread the worlds add. Where it "
        "is near 0, runs differ as much as their sampling makes them.\n",
        "| margin | runs | mean | sd | min | max | sampling | beyond sampling |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for s in section["margins"].values():
        cells = [
            s["label"],
            str(s["runs"]),
            _fmt(s["mean"]),
            f"{s['sd']:.3f}" if s["sd"] is not None else "",
            _fmt(s["min"]),
            _fmt(s["max"]),
            f"{s['sampling']:.3f}",
            "" if s["beyond_sampling"] is None else f"{s['beyond_sampling']:.3f}",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    correlations = section["correlations"]
    if correlations:
        keys = list(section["margins"])
        lines += [
            "\nWhat the margins follow: Pearson r across runs of each margin with each run's "
            "figure, and its two-sided permutation p-value (runs shuffled).\n",
            "| run figure | runs | "
            + " | ".join(section["margins"][k]["label"] for k in keys)
            + " |",
            "|" + "---|" * (len(keys) + 2),
        ]
        for figure, per_margin in correlations.items():
            runs = next(iter(per_margin.values()))["runs"]
            cells = [_correlation_cell(per_margin[k]) if k in per_margin else "" for k in keys]
            lines.append("| " + " | ".join([DIAGNOSTICS[figure], str(runs), *cells]) + " |")
    return lines
