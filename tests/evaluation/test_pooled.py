"""Per-case result files and pooling runs (``pijepa pool``)."""

from __future__ import annotations

import json

import pytest
import torch

from pijepa_trl.cli import main
from pijepa_trl.evaluation.cases import (
    CLOSED_LOOP_CASES,
    OPEN_LOOP_CASES,
    read_closed_loop_cases,
    read_open_loop_cases,
    write_closed_loop_cases,
    write_open_loop_cases,
)
from pijepa_trl.evaluation.closed_loop import ClosedLoopResult, paired_closed_loop
from pijepa_trl.evaluation.open_loop import paired_differences
from pijepa_trl.evaluation.pooled import (
    RunCases,
    load_run,
    pool_runs,
    pooled_markdown,
    settings_differences,
)
from pijepa_trl.metrics import ERROR_KEYS

METHODS = ("Octo", "Octo-WM", "PiJEPA")


def open_errors(windows: int, seeds: int, *, shift: float = 0.0, seed: int = 0):
    """{method: {key: (N, S) float32}}; PiJEPA errs ``shift`` less than Octo on average."""
    g = torch.Generator().manual_seed(seed)
    base = torch.rand(windows, seeds, generator=g) + 0.5
    out = {}
    for i, method in enumerate(METHODS):
        noise = 0.1 * torch.rand(windows, seeds, generator=g)
        value = base + noise - (shift * i / (len(METHODS) - 1))
        out[method] = {k: (value * (j + 1)).float() for j, k in enumerate(ERROR_KEYS)}
    return out


def closed_results(tasks: int, *, seed: int = 0, rates=(0.6, 0.8)):
    g = torch.Generator().manual_seed(seed)
    out = {}
    for method, rate in zip(("Octo", "PiJEPA"), rates, strict=True):
        out[method] = ClosedLoopResult(
            success=torch.rand(tasks, generator=g) < rate,
            final_distance=torch.rand(tasks, generator=g).float(),
            steps=torch.randint(1, 20, (tasks,), generator=g),
            behaviour=[("stop", "turn")[t % 2] for t in range(tasks)],
        )
    return out


def plan_config(folder, seed: int, **budget) -> dict:
    """A main job's config.json as it writes one, reduced to what pooling reads."""
    trainer = {"seed": seed, "out_dir": str(folder / "world_model"), "steps": 2150}
    return {
        "plan": {
            "seed": seed,
            "out": str(folder),
            "data": None,
            "threads": 1,
            "weights": None,
            "world_model": {"trainer": trainer, "predictor": {"width": 64}},
            "budget": {"windows": 12, "mppi": {"std_max": 1.0}, **budget},
        }
    }


def write_run(folder, *, windows=12, seeds=2, tasks=16, seed=0, shift=0.1, run_seed=None):
    folder.mkdir(parents=True)
    behaviours = [f"b{w % 3}" for w in range(windows)]
    write_open_loop_cases(
        folder / OPEN_LOOP_CASES, open_errors(windows, seeds, shift=shift, seed=seed), behaviours
    )
    write_closed_loop_cases(folder / CLOSED_LOOP_CASES, closed_results(tasks, seed=seed))
    run_seed = seed if run_seed is None else run_seed
    (folder / "config.json").write_text(json.dumps(plan_config(folder, run_seed)))
    return folder


def test_open_loop_cases_round_trip_exactly(tmp_path):
    errors = open_errors(5, 3)
    behaviours = ["stop", "turn", "stop", "forward", "turn"]
    write_open_loop_cases(tmp_path / OPEN_LOOP_CASES, errors, behaviours)
    back, back_behaviours = read_open_loop_cases(tmp_path / OPEN_LOOP_CASES)
    assert back_behaviours == behaviours and list(back) == list(errors)
    for method in errors:
        for key in ERROR_KEYS:
            assert torch.equal(back[method][key].float(), errors[method][key])


def test_closed_loop_cases_round_trip_exactly(tmp_path):
    results = closed_results(9)
    g = torch.Generator().manual_seed(5)
    for r in results.values():
        r.closest_distance = torch.rand(9, generator=g)
        r.closest_heading_deg = 180 * torch.rand(9, generator=g)
    explorer = next(iter(results.values()))  # one method explores, the other does not
    explorer.explored_share = torch.rand(9, generator=g)
    write_closed_loop_cases(tmp_path / CLOSED_LOOP_CASES, results)
    back = read_closed_loop_cases(tmp_path / CLOSED_LOOP_CASES)
    for method, r in results.items():
        assert torch.equal(back[method].success, r.success)
        assert torch.equal(back[method].final_distance.float(), r.final_distance)
        assert torch.equal(back[method].steps, r.steps)
        assert back[method].behaviour == r.behaviour
        assert torch.equal(back[method].closest_distance, r.closest_distance)
        assert torch.equal(back[method].closest_heading_deg, r.closest_heading_deg)
        if r is explorer:
            assert torch.equal(back[method].explored_share, r.explored_share)
        else:
            assert back[method].explored_share is None


def test_closed_loop_cases_without_closest_approaches_read_back_without_them(tmp_path):
    """Results with no closest approach, and files of runs from before the columns existed."""
    path = tmp_path / CLOSED_LOOP_CASES
    write_closed_loop_cases(path, closed_results(4))
    assert all(r.closest_distance is None for r in read_closed_loop_cases(path).values())
    old = [",".join(line.split(",")[:6]) for line in path.read_text().splitlines()]
    assert old[0] == "method,task,behaviour,success,final_distance,steps"
    path.write_text("\n".join(old) + "\n")
    back = read_closed_loop_cases(path)
    assert [r.success.numel() for r in back.values()] == [4, 4]
    assert all(r.closest_heading_deg is None for r in back.values())


def replace_cell(path, row: int, column: int, value: str) -> None:
    """Overwrite one cell of a CSV file (row 1 is the first case)."""
    lines = path.read_text().splitlines()
    cells = lines[row].split(",")
    cells[column] = value
    lines[row] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda text: text.replace("ate_xy_final", "ate_final", 1), "expected the columns"),
        (lambda text: text + text.splitlines()[1] + "\n", "twice"),
        (lambda text: "\n".join(text.splitlines()[:-1]) + "\n", "same 12 windows"),
        (lambda text: text.replace("\nOcto,1,", "\nOcto,x,", 1), "expected an integer"),
    ],
)
def test_a_damaged_open_loop_file_is_refused_with_what_was_expected(tmp_path, edit, message):
    path = write_run(tmp_path / "run") / OPEN_LOOP_CASES
    path.write_text(edit(path.read_text()))
    with pytest.raises(ValueError, match=message):
        read_open_loop_cases(path)


def test_a_nan_error_is_refused(tmp_path):
    path = write_run(tmp_path / "run") / OPEN_LOOP_CASES
    replace_cell(path, 1, 6, "nan")
    with pytest.raises(ValueError, match="row 2: expected a number in 'ate_xy_final', found NaN"):
        read_open_loop_cases(path)


def test_a_missing_or_damaged_closed_loop_file_is_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="per-case file the main job writes"):
        read_closed_loop_cases(tmp_path / CLOSED_LOOP_CASES)
    path = write_run(tmp_path / "run") / CLOSED_LOOP_CASES
    replace_cell(path, 1, 3, "yes")
    with pytest.raises(ValueError, match="expected success 0 or 1, found 'yes'"):
        read_closed_loop_cases(path)


def test_each_run_row_is_that_runs_own_paired_figures(tmp_path):
    folder = write_run(tmp_path / "s3", run_seed=3)
    run = load_run(folder)
    assert (run.name, run.seed, run.windows, run.tasks) == ("s3", 3, 12, 16)
    result = pool_runs([run])
    row = result["open_loop"]["per_run"][0]
    expected = paired_differences(
        run.open_loop,
        reference="PiJEPA",
        error_keys=("ate_xy_final",),
        generator=torch.Generator().manual_seed(0),
    )["Octo"]["ate_xy_final"]
    got = row["diffs"]["Octo"]
    assert got["mean"] == pytest.approx(-expected["mean"])
    assert (got["low"], got["high"]) == pytest.approx((-expected["high"], -expected["low"]))
    closed = result["closed_loop"]["per_run"][0]["diffs"]["Octo"]
    assert (
        closed
        == paired_closed_loop(run.closed_loop, generator=torch.Generator().manual_seed(0))["Octo"]
    )


def constant_run(name: str, windows: int, diff: float) -> RunCases:
    """PiJEPA errs exactly ``diff`` m more than Octo (and Octo-WM) on every window."""
    octo = torch.full((windows, 1), 1.0)
    errs = {m: {k: octo + (diff if m == "PiJEPA" else 0.0) for k in ERROR_KEYS} for m in METHODS}
    return RunCases(name=name, seed=None, open_loop=errs, closed_loop={})


def test_every_run_weighs_the_same_whatever_its_size():
    result = pool_runs([constant_run("a", 10, -1.0), constant_run("b", 30, -3.0)])
    pooled = result["open_loop"]["pooled"]["diffs"]["Octo"]
    # the mean of the two runs' means, not of their 40 windows (-2.5)
    assert pooled["mean"] == pytest.approx(-2.0)
    assert (pooled["low"], pooled["high"]) == pytest.approx((-2.0, -2.0))
    assert pooled["relative"] == pytest.approx(-2.0)
    assert pooled["runs_excluding_zero"] == 2
    assert "closed_loop" not in result


def test_pooling_more_worlds_narrows_the_interval(tmp_path):
    runs = [load_run(write_run(tmp_path / f"s{s}", seed=s, windows=40)) for s in range(4)]
    one = pool_runs(runs[:1])["open_loop"]["pooled"]["diffs"]["Octo"]
    four = pool_runs(runs)["open_loop"]["pooled"]["diffs"]["Octo"]
    assert four["low"] <= four["mean"] <= four["high"]
    assert four["high"] - four["low"] < 0.75 * (one["high"] - one["low"])
    closed = pool_runs(runs)["closed_loop"]["pooled"]["diffs"]["Octo"]
    assert closed["tasks"] == 64
    assert closed["success_diff_low"] <= closed["success_diff"] <= closed["success_diff_high"]


def test_pooling_is_deterministic_given_the_generator(tmp_path):
    runs = [load_run(write_run(tmp_path / f"s{s}", seed=s)) for s in range(2)]
    a = pool_runs(runs, generator=torch.Generator().manual_seed(5))
    b = pool_runs(runs, generator=torch.Generator().manual_seed(5))
    assert a == b


def test_runs_must_share_their_methods_and_name_the_reference(tmp_path):
    a = constant_run("a", 5, -1.0)
    b = constant_run("b", 5, -1.0)
    del b.open_loop["Octo-WM"]
    with pytest.raises(ValueError, match="expected the same methods"):
        pool_runs([a, b])
    with pytest.raises(ValueError, match="reference: expected one of"):
        pool_runs([a], reference="Dreamer")
    with pytest.raises(ValueError, match="metric: expected one of"):
        pool_runs([a], metric="success")
    uneven = load_run(write_run(tmp_path / "r"))
    uneven.closed_loop["Octo"] = closed_results(5)["Octo"]
    with pytest.raises(ValueError, match="same tasks"):
        pool_runs([uneven])


def closed_only_run(name: str, tasks: int, octo: int, pijepa: int) -> RunCases:
    """A run whose closed loop has Octo succeed on its first ``octo`` tasks, PiJEPA on ``pijepa``."""
    results = {}
    for method, wins in (("Octo", octo), ("PiJEPA", pijepa)):
        results[method] = ClosedLoopResult(
            success=torch.arange(tasks) < wins,
            final_distance=torch.zeros(tasks),
            steps=torch.ones(tasks, dtype=torch.long),
            behaviour=["stop"] * tasks,
        )
    return RunCases(
        name=name, seed=None, open_loop=constant_run(name, 4, -1.0).open_loop, closed_loop=results
    )


def test_the_closed_loop_counts_the_runs_whose_interval_lies_above_zero():
    # PiJEPA wins every task Octo loses in runs a and b, none in c: a and b exclude 0
    runs = [
        closed_only_run("a", 64, 32, 64),
        closed_only_run("b", 64, 40, 64),
        closed_only_run("c", 64, 40, 40),
    ]
    result = pool_runs(runs)
    assert result["closed_loop"]["pooled"]["diffs"]["Octo"]["runs_excluding_zero"] == 2
    text = pooled_markdown(result)
    assert "Runs whose interval lies above 0: 2 of 3 against Octo." in text
    assert "Runs whose interval lies below 0: 3 of 3 against Octo" in text


def test_markdown_has_a_row_per_run_and_the_pooled_row(tmp_path):
    runs = [load_run(write_run(tmp_path / f"s{s}", seed=s, run_seed=s)) for s in range(3)]
    text = pooled_markdown(pool_runs(runs))
    assert "# PiJEPA over 3 runs" in text
    for s in range(3):
        assert f"| s{s} (seed {s}) | 12 |" in text
        assert f"| s{s} (seed {s}) | 16 |" in text
    assert text.count("| **pooled** |") == 2
    assert "PiJEPA - Octo-WM [95%]" in text


def test_the_pooled_failures_join_every_runs_tasks_when_the_runs_give_the_radius(tmp_path):
    folders = [write_run(tmp_path / f"s{s}", seed=s) for s in range(2)]
    assert "failures" not in pool_runs([load_run(f) for f in folders])["closed_loop"]
    results = {}
    for s, folder in enumerate(folders):
        results[s] = closed_results(16, seed=s)
        for r in results[s].values():
            r.closest_distance = torch.linspace(0.1, 1.6, 16) + 0.01 * s
            r.closest_heading_deg = torch.full((16,), 10.0 * (s + 1))
        write_closed_loop_cases(folder / CLOSED_LOOP_CASES, results[s])
        radius = {"success_radius": 0.3}
        (folder / "summary.json").write_text(
            json.dumps({"closed_loop_failures": {"Octo": radius, "PiJEPA": radius}})
        )
    runs = [load_run(f) for f in folders]
    assert runs[0].closed_loop["Octo"].success_radius == 0.3
    failures = pool_runs(runs)["closed_loop"]["failures"]
    for method in ("Octo", "PiJEPA"):
        failed = [~results[s][method].success for s in range(2)]
        closest = torch.cat([torch.linspace(0.1, 1.6, 16) + 0.01 * s for s in range(2)])
        closest = closest[torch.cat(failed)]
        assert failures[method]["failed"] == int(sum(f.sum() for f in failed))
        assert failures[method]["far"] == int((closest > 1.0).sum())
        assert failures[method]["reached_radius"] == int((closest <= 0.3).sum())
    text = pooled_markdown(pool_runs(runs))
    assert "how the failed tasks missed" in text and "| PiJEPA |" in text
    # runs with different radii are not counted together
    (folders[1] / "summary.json").write_text(
        json.dumps({"closed_loop_failures": {"Octo": {"success_radius": 0.5}}})
    )
    failures = pool_runs([load_run(f) for f in folders])["closed_loop"].get("failures", {})
    assert failures.get("Octo") is None


def test_pool_command_writes_the_report_and_refuses_bad_input(tmp_path, capsys):
    runs = [str(write_run(tmp_path / f"s{s}", seed=s)) for s in range(2)]
    out = tmp_path / "pooled"
    assert main(["pool", *runs, "--out", str(out), "--resamples", "200"]) == 0
    assert "| **pooled** |" in capsys.readouterr().out
    for name in ("pooled.md", "pooled.json", "pooled.png"):
        assert (out / name).is_file(), name
    assert json.loads((out / "pooled.json").read_text())["runs"] == 2
    assert main(["pool", runs[0], str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holding open_loop_windows.csv" in err[0]
    assert main(["pool", runs[0], "--resamples", "10"]) == 2
    assert "resamples: expected >= 100, found 10" in capsys.readouterr().err
    assert main(["pool", *runs, "--reference", "Dreamer"]) == 2  # was exit 1, after reading
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "reference: expected one of" in err[0] and "'Dreamer'" in err[0]


def test_a_pooled_folder_is_never_written_over_by_another_pooling(tmp_path, capsys, monkeypatch):
    """``--out`` holding the pooling of other runs (or of another metric or seed), or a run
    folder, is refused before any work and left as it was; the same runs named from another
    working folder are the same pooling."""
    runs = [str(write_run(tmp_path / f"s{s}", seed=s)) for s in range(3)]
    out = tmp_path / "pooled"
    assert main(["pool", *runs[:2], "--out", str(out), "--resamples", "200"]) == 0
    capsys.readouterr()
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    for extra in ([runs[2]], ["--seed", "1"], ["--metric", "ate_xy_rmse"]):
        assert main(["pool", *runs[:2], *extra, "--out", str(out), "--resamples", "200"]) == 2
        assert "the pooling in" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    plan = json.loads((tmp_path / "s0" / "config.json").read_text())
    assert main(["pool", *runs[1:], "--out", runs[0], "--resamples", "200"]) == 2
    assert "holds the output of another command (plan" in capsys.readouterr().err
    assert json.loads((tmp_path / "s0" / "config.json").read_text()) == plan
    assert not (tmp_path / "s0" / "pooled.md").exists()
    monkeypatch.chdir(tmp_path)  # relative names of the same runs: the same pooling
    assert main(["pool", "s0", "s1", "--out", "pooled", "--resamples", "200"]) == 0
    assert (out / "pooled.md").read_bytes() == before["pooled.md"]


def test_runs_of_other_settings_are_named_and_per_run_ones_ignored(tmp_path):
    a, b = plan_config(tmp_path / "s0", 0), plan_config(tmp_path / "s1", 1)
    b["plan"]["threads"], b["plan"]["weights"] = 2, "/elsewhere/enc.pt"
    b["plan"]["data"] = "/stores/s1"
    assert settings_differences([a, b], ["s0", "s1"]) == []  # seed, paths, threads
    c = plan_config(tmp_path / "s2", 2, windows=6, mppi={"num_samples": 16})
    c["plan"]["world_model"]["trainer"]["steps"] = 4
    assert settings_differences([a, b, c], ["s0", "s1", "s2"]) == [
        "s2: plan.budget.mppi.num_samples '<absent>' -> 16",
        "s2: plan.budget.mppi.std_max 1.0 -> '<absent>'",
        "s2: plan.budget.windows 12 -> 6",
        "s2: plan.world_model.trainer.steps 2150 -> 4",
    ]
    # a field added to the code after one run matches the other's at its declared default
    b["plan"]["gnm"] = {"skip_damaged": False}
    assert settings_differences([a, b], ["s0", "s1"]) == []
    b["plan"]["gnm"]["skip_damaged"] = True
    assert settings_differences([a, b], ["s0", "s1"]) == [
        "s1: plan.gnm.skip_damaged '<absent>' -> True"
    ]
    evaluate = {"evaluate": {"seed": 7, "budget": a["plan"]["budget"]}}
    assert settings_differences([a, evaluate, None], ["s0", "e", "x"]) == [
        "e: command plan -> evaluate",
        "x: no config.json",
    ]


def test_pool_refuses_runs_of_other_settings_unless_told_and_then_lists_them(tmp_path, capsys):
    runs = [write_run(tmp_path / f"s{s}", seed=s) for s in range(2)]
    config = plan_config(runs[1], 1, windows=6)
    (runs[1] / "config.json").write_text(json.dumps(config))
    out = tmp_path / "pooled"
    assert main(["pool", *map(str, runs), "--out", str(out), "--resamples", "200"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "plan.budget.windows 12 -> 6" in err[0], err
    assert "--mixed-settings" in err[0] and not out.exists()
    argv = ["pool", *map(str, runs), "--out", str(out), "--resamples", "200", "--mixed-settings"]
    assert main(argv) == 0
    assert "- s1: plan.budget.windows 12 -> 6" in (out / "pooled.md").read_text()
    assert json.loads((out / "pooled.json").read_text())["settings_differ"] == [
        "s1: plan.budget.windows 12 -> 6"
    ]
    (runs[1] / "config.json").write_text(json.dumps(plan_config(runs[1], 1)))
    assert main(["pool", *map(str, runs), "--out", str(out), "--resamples", "200"]) == 0
    assert "Every run has the same settings but its seed" in (out / "pooled.md").read_text()
