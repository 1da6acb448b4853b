"""The world model's per-token error report: the table in results.md and its figure."""

import pytest

from pijepa_trl.evaluation.figures import plot_action_use, plot_token_errors
from pijepa_trl.evaluation.tables import TOKEN_GRID_CELLS, world_model_token_table


def _tokens(n, grid):
    model = [0.01 * (i + 1) for i in range(n)]
    copy = [0.02 * (i + 1) if i % 2 else 0.04 * (i + 1) for i in range(n)]
    return {
        "step": 8,
        "grid": grid,
        "rollout_mse": model,
        "copy_mse": copy,
        "ratio_to_copy": [m / c for m, c in zip(model, copy)],
    }


def test_a_large_grid_is_reported_row_by_row():
    side = TOKEN_GRID_CELLS * 2  # DINOv2's 16 x 16
    t = _tokens(side * side, [side, side])
    lines = world_model_token_table(t).splitlines()
    assert lines[0] == "| token row | world model | copy last frame | ratio |"
    assert len(lines) == 2 + side
    assert lines[2].startswith("| 1 (top) |") and lines[-1].startswith(f"| {side} (bottom) |")
    row = lines[3].split("|")  # row 2: tokens side .. 2 side - 1
    model = sum(t["rollout_mse"][side : 2 * side]) / side
    copy = sum(t["copy_mse"][side : 2 * side]) / side
    assert float(row[2]) == pytest.approx(model, abs=5e-5)
    assert float(row[4]) == pytest.approx(model / copy, abs=5e-3)


def test_tokens_without_a_grid_get_the_range_of_ratios():
    t = _tokens(5, None)
    assert world_model_token_table(t) == (
        "5 tokens (no square grid): ratio to copying from 0.25 to 0.50, median 0.25.\n"
    )


@pytest.mark.parametrize("n, grid", [(16, [4, 4]), (5, None)])
def test_the_figure_is_written_for_grids_and_plain_tokens(tmp_path, n, grid):
    path = tmp_path / "world_model_error.png"
    plot_token_errors(path, _tokens(n, grid))
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temporary left behind


@pytest.mark.parametrize("train", [True, False])
def test_the_action_use_figure_is_written_with_or_without_training_windows(tmp_path, train):
    actions = {
        "steps": [1, 2, 3],
        "ratio_to_copy": {
            "true": [0.8, 0.6, 0.5],
            "swapped": [1.0, 1.0, 1.0],
            "mean_action": [0.9, 0.8, 0.7],
        },
    }
    if train:
        actions["train_ratio_to_copy"] = [0.7, 0.5, 0.4]
    path = tmp_path / "world_model_actions.png"
    plot_action_use(path, actions)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in tmp_path.iterdir()] == [path.name]
