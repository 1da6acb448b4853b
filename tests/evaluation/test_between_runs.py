"""The margins' spread between runs and what they follow (``pijepa pool``'s "Between runs")."""

from __future__ import annotations

import json
import math

import pytest
import torch

from pijepa_trl.evaluation.between_runs import (
    Z95,
    permutation_correlation,
    run_diagnostics,
    spread,
)
from pijepa_trl.evaluation.pooled import RunCases, load_run, pool_runs, pooled_markdown
from pijepa_trl.metrics import ERROR_KEYS
from tests.evaluation.test_pooled import METHODS, write_run


def test_the_spread_sets_the_runs_sampling_error_beside_their_standard_deviation():
    # three runs, each with a standard error of 0.01 (interval +-1.96 * 0.01)
    means = [-0.02, -0.01, -0.03]
    lows = [m - Z95 * 0.01 for m in means]
    highs = [m + Z95 * 0.01 for m in means]
    s = spread(means, lows, highs)
    assert s["runs"] == 3 and s["mean"] == pytest.approx(-0.02)
    assert (s["min"], s["max"]) == pytest.approx((-0.03, -0.01))
    assert s["sd"] == pytest.approx(0.01)
    assert s["sampling"] == pytest.approx(0.01)
    assert s["beyond_sampling"] == pytest.approx(0.0, abs=1e-9)
    wide = spread([0.0, 0.1, 0.2], [-0.01, 0.09, 0.19], [0.01, 0.11, 0.21])
    assert wide["beyond_sampling"] == pytest.approx(math.sqrt(0.1**2 - (0.01 / Z95) ** 2))
    one = spread([0.5], [0.4], [0.6])
    assert one["sd"] is None and one["beyond_sampling"] is None


def test_a_permutation_test_finds_a_linear_relation_and_not_an_unrelated_one():
    g = torch.Generator().manual_seed(0)
    x = [0.40, 0.41, 0.42, 0.43, 0.44, 0.45, 0.46, 0.47]
    r, p = permutation_correlation(x, [2 * v - 1 for v in x], generator=g)
    assert r == pytest.approx(1.0) and p < 0.01
    r, p = permutation_correlation(x, [-v for v in x], generator=g)
    assert r == pytest.approx(-1.0) and p < 0.01
    # a parabola over x symmetric about its middle: related, but not linearly (r = 0)
    bowl = [(v - 0.435) ** 2 for v in x]
    r, p = permutation_correlation(x, bowl, generator=g)
    assert r == pytest.approx(0.0, abs=1e-9) and p > 0.9
    noise = torch.rand(8, generator=torch.Generator().manual_seed(3)).tolist()
    assert permutation_correlation(x, [1.0] * 8, generator=g) is None
    again = [
        permutation_correlation(x, noise, generator=torch.Generator().manual_seed(9))
        for _ in range(2)
    ]
    assert again[0] == again[1]
    with pytest.raises(ValueError, match="the same length"):
        permutation_correlation(x, noise[:3], generator=g)


def write_figures(folder, *, ratio=None, oracle=True):
    if ratio is not None:
        summary = {"world_model_quality": {"final_ratio_to_copy": ratio}}
        (folder / "summary.json").write_text(json.dumps(summary))
    if oracle:
        (folder / "oracle.json").write_text(
            json.dumps(
                {
                    "recovery": {"Octo-WM (oracle)": 0.6, "PiJEPA (world model)": 0.7},
                    "separation": {"unexplained_difference": 0.85},
                }
            )
        )


def test_a_runs_figures_are_read_from_its_summary_and_oracle_files(tmp_path):
    assert run_diagnostics(tmp_path) == {}  # neither file
    write_figures(tmp_path, ratio=0.42)
    assert run_diagnostics(tmp_path) == {
        "world_model_ratio": 0.42,
        "plain_pick_recovery": 0.6,
        "pijepa_recovery": 0.7,
        "unexplained_difference": 0.85,
    }
    (tmp_path / "oracle.json").write_text("{not json")
    (tmp_path / "summary.json").write_text('{"world_model_quality": {"final_ratio_to_copy": NaN}}')
    assert run_diagnostics(tmp_path) == {}


def run_following(name: str, ratio: float, windows: int = 30) -> RunCases:
    """PiJEPA's margin over Octo-WM grows with the world model's ratio: -0.1 + ratio."""
    g = torch.Generator().manual_seed(len(name) + int(1000 * ratio))
    base = torch.rand(windows, 1, generator=g) + 1.0
    errs = {}
    for m in METHODS:
        shift = (-0.1 + ratio) if m == "PiJEPA" else 0.0
        noise = 0.001 * torch.rand(windows, 1, generator=g)
        errs[m] = {k: base + shift + noise for k in ERROR_KEYS}
    return RunCases(
        name=name,
        seed=None,
        open_loop=errs,
        closed_loop={},
        diagnostics={"world_model_ratio": ratio},
    )


def test_pool_reports_what_the_margins_follow_across_runs():
    runs = [run_following(f"r{i}", 0.38 + 0.01 * i) for i in range(8)]
    result = pool_runs(runs, n_resamples=200)
    section = result["between_runs"]
    margin = section["margins"]["open_loop/Octo-WM"]
    assert margin["runs"] == 8
    assert margin["mean"] == pytest.approx(-0.1 + 0.415, abs=2e-3)
    follows = section["correlations"]["world_model_ratio"]["open_loop/Octo-WM"]
    assert follows["r"] > 0.99 and follows["p"] < 0.001 and follows["runs"] == 8
    text = pooled_markdown(result)
    assert "## Between runs" in text
    assert "| r0 | 0.380 |" in text
    assert "| world model / copy (8 steps) | 8 | +1.00 (p < 0.001) |" in text


def test_the_between_runs_section_leaves_the_pooled_figures_as_they_were(tmp_path):
    folders = [write_run(tmp_path / f"s{s}", seed=s, windows=20) for s in range(3)]
    plain = pool_runs([load_run(f) for f in folders])
    for s, folder in enumerate(folders):
        write_figures(folder, ratio=(0.40, 0.42, 0.44)[s], oracle=s != 1)
    runs = [load_run(f) for f in folders]
    assert runs[1].diagnostics == {"world_model_ratio": 0.42}
    with_figures = pool_runs(runs)
    for kind in ("open_loop", "closed_loop"):
        assert with_figures[kind]["pooled"] == plain[kind]["pooled"]
    correlations = with_figures["between_runs"]["correlations"]
    assert correlations["world_model_ratio"]["closed_loop/Octo"]["runs"] == 3
    assert "plain_pick_recovery" not in correlations  # two runs hold it: too few
    text = pooled_markdown(with_figures)
    assert "| s1 (seed 1) | 0.420 |  |  |  |" in text
    assert "closed loop, PiJEPA - Octo (success)" in text
    assert "between_runs" not in pool_runs([runs[0]])  # one run: no spread to show


def test_pool_command_draws_the_margins_against_the_world_models_error(tmp_path, capsys):
    from pijepa_trl.cli import main

    folders = [write_run(tmp_path / f"s{s}", seed=s) for s in range(3)]
    out = tmp_path / "pooled"
    assert main(["pool", *map(str, folders), "--out", str(out), "--resamples", "200"]) == 0
    assert not (out / "pooled_world_model.png").exists()  # no run reports its model's error
    assert "pooled_world_model.png" not in capsys.readouterr().out
    for s, folder in enumerate(folders):
        write_figures(folder, ratio=(0.40, 0.42, 0.44)[s])
    out = tmp_path / "pooled2"
    assert main(["pool", *map(str, folders), "--out", str(out), "--resamples", "200"]) == 0
    assert (out / "pooled_world_model.png").stat().st_size > 0
    assert "pooled_world_model.png" in capsys.readouterr().out
    saved = json.loads((out / "pooled.json").read_text())["between_runs"]
    assert saved["correlations"]["world_model_ratio"]["open_loop/Octo-WM"]["runs"] == 3
