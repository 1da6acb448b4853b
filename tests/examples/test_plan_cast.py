"""Smoke test of the main job (CleanRL style): every stage runs on a tiny budget."""

import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from pijepa_trl.evaluation.config import PlanCastConfig
from pijepa_trl.evaluation.pooled import load_run, pool_runs
from pijepa_trl.metrics import ERROR_KEYS
from pijepa_trl.navworld import generator_config_of
from pijepa_trl.policy.report import CSV_COLUMNS

ROOT = Path(__file__).resolve().parents[2]


def _smoke_command(out: Path) -> list[str]:
    script = str(ROOT / "examples" / "plan_cast.py")
    return [sys.executable, script, "--smoke", "--no-progress", "--out", str(out)]


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    """One smoke run of the main job, shared by this module's tests (the longest step of
    either): its folder and the finished process."""
    out = tmp_path_factory.mktemp("plan_cast") / "run"
    first = subprocess.run(_smoke_command(out), capture_output=True, text=True, timeout=900)
    assert first.returncode == 0, first.stderr[-3000:]
    return out, first


def test_plan_cast_smoke_then_cached(smoke_run):
    out, first = smoke_run
    cmd = _smoke_command(out)
    for name in (
        "results.md",
        "results.csv",
        "trajectories.png",
        "instruction_following.csv",
        "closed_loop.csv",
        "open_loop_windows.csv",
        "closed_loop_tasks.csv",
        "closed_loop_misses.png",
        "summary.json",
    ):
        assert (out / name).is_file(), name
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert [r["method"] for r in rows] == ["Octo", "MPPI", "Octo-WM", "PiJEPA"]
    assert set(ERROR_KEYS) <= set(rows[0]) and "latency_total_ms" in rows[0]
    with (out / "instruction_following.csv").open() as f:
        header = next(csv.reader(f))
    assert header == list(CSV_COLUMNS)  # the columns tests/policy/test_training.py spells out
    assert "ATE XY" in first.stdout
    first_summary = json.loads((out / "summary.json").read_text())
    # the per-case files give back the run's own paired figures (what `pijepa pool` reads)
    pooled = pool_runs([load_run(out)])
    ours = pooled["open_loop"]["per_run"][0]["diffs"]["Octo"]
    theirs = first_summary["open_loop_paired"]["Octo"]["ate_xy_final"]
    assert ours["mean"] == pytest.approx(-theirs["mean"], abs=1e-6)
    assert ours["low"] == pytest.approx(-theirs["high"], abs=1e-6)
    closed = pooled["closed_loop"]["per_run"][0]["diffs"]["Octo"]
    assert closed["success_diff"] == first_summary["closed_loop_paired"]["Octo"]["success_diff"]
    # how the failed tasks missed: in summary.json, and the same from the per-task file
    failures = first_summary["closed_loop_failures"]
    assert set(failures) == set(first_summary["closed_loop"])
    assert pooled["closed_loop"]["failures"] == failures
    for method, f in failures.items():
        rate = first_summary["closed_loop"][method]["success_rate"]
        tasks = first_summary["closed_loop"][method]["episodes"]
        assert f["failed"] == round((1 - rate) * tasks)
        assert f["reached_radius"] + f["near"] + f["mid"] + f["far"] == f["failed"]
    inputs = first_summary["policy_inputs"]  # the policy's loss with its inputs swapped
    assert inputs["windows"] > 0 and inputs["loss_instructions_swapped"] > inputs["loss"] > 0
    quality = first_summary["world_model_quality"]  # the checkpoint's validation rollout
    assert quality["steps"] == list(range(1, 9)) and len(quality["copy_mse"]) == 8
    assert quality["final_ratio_to_copy"] == quality["rollout_mse"][-1] / quality["copy_mse"][-1]
    # where in the frame it errs: the same windows, token by token (and a figure)
    tokens = first_summary["world_model_tokens"]
    assert tokens["step"] == 8 and tokens["grid"][0] * tokens["grid"][1] == len(tokens["copy_mse"])
    mean = sum(tokens["rollout_mse"]) / len(tokens["rollout_mse"])
    assert mean == pytest.approx(quality["rollout_mse"][-1], rel=1e-5)
    assert (out / "world_model_error.png").is_file()
    # what it acts on: the same windows with true, another window's and the mean actions
    actions = first_summary["world_model_actions"]
    assert actions["steps"] == quality["steps"] and actions["windows"] >= 2
    assert actions["ratio_to_copy"]["true"] == pytest.approx(quality["ratio_to_copy"], rel=1e-5)
    assert set(actions["ratio_to_copy"]) == {"true", "swapped", "mean_action"}
    assert len(actions["train_ratio_to_copy"]) == 8 and actions["train_windows"] > 0
    results_md = (out / "results.md").read_text()
    assert "## The world model on validation windows" in results_md
    assert "## Where in the frame the world model errs (step 8)" in results_md
    assert "| validation windows, another window's actions |" in results_md
    assert (out / "world_model_actions.png").is_file()
    # the failed closed-loop tasks' paths from above, when any task failed
    if any(f["failed"] for f in failures.values()):
        assert (out / "closed_loop_paths.png").is_file()
        assert "seen from above: `closed_loop_paths.png`" in results_md
    assert "## What the policy acts on (validation windows)" in results_md
    assert (
        "| Behaviour | n (episodes) | Accuracy [95%, by episode] | Straight ahead "
        "| n, straight fails | Accuracy there |" in results_md
    )
    # the smoke run's MPPI overrides and the main job's closed-loop departures, named
    assert (
        "- open and closed loop: `iterations` 2 (paper: 4), `num_samples` 8 (paper: 32)"
        in results_md
    )
    assert (
        "- closed loop only: `explore_fraction` 0.5 (paper: 0.0), `explore_min_sample_std` 0.15 "
        "(paper: 0.0), `keep_previous_plan` True (paper: False), `selection` best (paper: sample)"
        in results_md
    )
    assert "## Policy settings\n\nOcto's objective (epsilon prediction" in results_md
    assert "How the failed tasks missed" in results_md
    # the gated exploring search of PiJEPA's closed loop says where it explored
    assert "| Behaviour | tasks | Octo | MPPI | Octo-WM | PiJEPA | PiJEPA: steps exploring |" in (
        results_md
    )
    summary = json.loads((out / "summary.json").read_text())
    assert 0 <= summary["closed_loop"]["PiJEPA"]["explored_share"] <= 1
    assert "explored_share" not in summary["closed_loop"]["Octo"]
    # Second run: data, features and checkpoints come from the cache.
    stamp = (out / "world_model" / "checkpoint.pt").stat().st_mtime_ns
    second = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert second.returncode == 0, second.stderr[-3000:]
    assert (out / "world_model" / "checkpoint.pt").stat().st_mtime_ns == stamp
    # ... and so do the evaluation units. Recomputed in this process alone, they are the same.
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stage_times_s"]["evaluation_s"] < first_summary["stage_times_s"]["evaluation_s"]
    shutil.rmtree(out / "evaluation")
    serial = subprocess.run(
        [*cmd, "--no-parallel-evaluation"], capture_output=True, text=True, timeout=900
    )
    assert serial.returncode == 0, serial.stderr[-3000:]
    recomputed = json.loads((out / "summary.json").read_text())
    for key in ("open_loop", "closed_loop", "instruction_following"):
        assert recomputed[key] == first_summary[key], key
    # The oracle ceiling reads the finished run (NavWorld): every row, finite errors.
    oracle = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "oracle_ceiling.py"), "--out", str(out)]
        + ["--windows", "6", "--seeds", "0", "--quiet"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert oracle.returncode == 0, oracle.stderr[-3000:]
    table = json.loads((out / "oracle.json").read_text())["table"]
    assert {"PiJEPA (oracle)", "Octo-WM (oracle)", "best sample by true error"} <= set(table)
    # its world-model rows are the main job's own plans: the same windows, seeds and draws
    for method in ("Octo-WM", "PiJEPA"):
        assert table[f"{method} (world model)"]["ate_xy_final"] == pytest.approx(
            first_summary["open_loop"][method]["ate_xy_final"]["mean"], abs=1e-6
        ), method
    # Octo-WM picks one of the same N_pi samples: never better than the best of them.
    best = table["best sample by true error"]["ate_xy_final"]
    for scorer in ("world model", "oracle"):
        assert best <= table[f"Octo-WM ({scorer})"]["ate_xy_final"] + 1e-6
    assert set(json.loads((out / "oracle.json").read_text())["recovery"]) >= {
        "PiJEPA (oracle)",
        "Octo-WM (world model)",
    }
    sep = json.loads((out / "oracle.json").read_text())["separation"]
    assert sep["terminal_mse"] > 0 and sep["unexplained_difference"] >= 0
    assert 0 <= sep["pick_agreement"] <= 1 and -1 <= sep["rank_correlation"] <= 1
    assert sep["difference_power"] >= 0 and -1 <= sep["difference_cosine"] <= 1
    # The closed-loop ceiling: Octo and Octo-WM under every score and plan cost, on 16 tasks.
    ceiling = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "closed_loop_ceiling.py"), "--out", str(out)]
        + ["--tasks", "16", "--samples", "2", "--behaviours", "forward", "turn_left"]
        + ["--pijepa", "world model", "true poses", "--default-mppi", "true poses"]
        + ["--no-progress"]
        + ["--closed-loop-mppi", '{"keep_previous_plan": false}'],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert ceiling.returncode == 0, ceiling.stderr[-3000:]
    ceiling_json = json.loads((out / "closed_loop_ceiling.json").read_text())
    assert ceiling_json["closed_loop_mppi"]["keep_previous_plan"] is False
    rows = ceiling_json["table"]
    assert [(r["score"], r["plan_cost"]) for r in rows] == [("", "")] + [
        (score, cost)
        for score in ("world model", "true latents", "true poses")
        for cost in ("terminal", "min")
    ] + [("world model", "min"), ("true poses", "min"), ("true poses", "min")]
    assert [r["method"] for r in rows[-3:]] == ["PiJEPA", "PiJEPA", "MPPI"]
    assert all(0 <= r["success_rate"] <= 1 and r["samples"] == 2 for r in rows)
    assert all(
        len(r["success"]) == 16 and sum(r["success"]) / 16 == r["success_rate"] for r in rows
    )
    assert "| Octo-WM | true poses | min | 2 |" in ceiling.stdout
    # Tuning on worlds of another generator seed: its own seed is refused, a variant is scored.
    tune = [sys.executable, str(ROOT / "examples" / "tune_planner.py"), "--out", str(out)]
    tiny = ["--episodes", "8", "--windows", "4", "--no-progress"]
    variant = [
        "--variant",
        "keep",
        '{"num_samples": 8, "iterations": 2, "keep_prior_samples": true}',
    ]
    own = subprocess.run(tune + tiny + ["--tuning-seed", "0"], capture_output=True, text=True)
    assert own.returncode != 0 and "own seed" in own.stderr
    tuned = subprocess.run(
        tune + tiny + variant + ["--default-mppi"], capture_output=True, text=True, timeout=600
    )
    assert tuned.returncode == 0, tuned.stderr[-3000:]
    result = json.loads((out / "tuning" / "seed-7" / "tuning.json").read_text())
    assert {"Octo", "Octo-WM", "PiJEPA [keep]", "MPPI [keep]"} <= set(result["ate_xy_final"])
    # the tuning worlds are rendered like the run's own (camera, worlds, expert)
    tuned_like = generator_config_of(out / "tuning" / "seed-7" / "episodes-8" / "data").to_dict()
    run_like = generator_config_of(out / "data").to_dict()
    for made in (tuned_like, run_like):
        del made["episodes"], made["seed"]
    assert tuned_like == run_like
    assert (
        result["minus_octo"]["PiJEPA [keep]"]["low"]
        <= result["minus_octo"]["PiJEPA [keep]"]["high"]
    )
    both = subprocess.run(
        tune + tiny + ["--default-mppi", "--default-mppi-only"], capture_output=True, text=True
    )
    assert both.returncode == 2 and "not allowed with" in both.stderr
    alone = subprocess.run(
        tune + tiny + variant + ["--default-mppi-only"], capture_output=True, text=True, timeout=600
    )
    assert alone.returncode == 0, alone.stderr[-3000:]
    result_alone = json.loads((out / "tuning" / "seed-7" / "tuning.json").read_text())
    assert set(result_alone["ate_xy_final"]) == {"Octo", "Octo-WM", "MPPI [keep]"}
    # the generator is re-seeded per method: Default MPPI scores the same without PiJEPA
    assert result_alone["ate_xy_final"]["MPPI [keep]"] == result["ate_xy_final"]["MPPI [keep]"]


def test_evaluate_scores_the_checkpoints_of_a_run_with_the_same_numbers(smoke_run, tmp_path):
    """``pijepa evaluate`` on a finished run's checkpoints and store writes the same table."""
    out, _ = smoke_run
    evaluate = [sys.executable, "-m", "pijepa_trl", "evaluate", "--no-progress"]
    evaluate += ["--world-model", str(out / "world_model"), "--policy", str(out / "policy")]
    evaluate += ["--data", str(out / "data"), "--out", str(tmp_path / "eval")]
    evaluate += ["--windows", "6", "--seeds", "0", "--closed-loop-episodes", "0"]
    smoke = PlanCastConfig.smoke().budget
    evaluate += ["--latency-repeats", "1", "--report-starts", "6"]
    evaluate += ["--open-loop-batch", str(smoke.open_loop_batch)]
    evaluate += ["--mppi", json.dumps(smoke.mppi), "--default-mppi", json.dumps(smoke.default_mppi)]
    second = subprocess.run(evaluate, capture_output=True, text=True, timeout=900)
    assert second.returncode == 0, second.stderr[-3000:]
    planned = json.loads((out / "summary.json").read_text())
    evaluated = json.loads((tmp_path / "eval" / "summary.json").read_text())
    assert evaluated["open_loop"] == planned["open_loop"]
    assert evaluated["instruction_following"] == planned["instruction_following"]
    assert (tmp_path / "eval" / "config.json").is_file()


def test_a_run_of_other_settings_into_a_finished_folder_is_refused_and_rewrites_nothing(
    smoke_run,
):
    """Another world seed (the generated store), another training: refused before any
    work, exit 2, one line; the folder's config.json and results stay the run's own."""
    out, _ = smoke_run
    kept = {p: p.read_bytes() for p in (out / "config.json", out / "summary.json")}
    for flags, expected in (
        (["--seed", "1"], "holds a NavWorld dataset made with another configuration"),
        (["--policy.trainer.steps", "5"], "policy.trainer.steps: saved=4 asked=5"),
        (["--world-model.trainer.steps", "5"], "world_model.trainer.steps: saved=4 asked=5"),
    ):
        run = subprocess.run(
            [*_smoke_command(out), *flags], capture_output=True, text=True, timeout=300
        )
        assert run.returncode == 2, run.stderr[-2000:]
        assert "error:" in run.stderr and expected in run.stderr
        assert "Traceback" not in run.stderr
        assert {p: p.read_bytes() for p in kept} == kept


def test_oracle_ceiling_checks_its_arguments_against_the_run(smoke_run):
    out, _ = smoke_run
    script = str(ROOT / "examples" / "oracle_ceiling.py")
    for flags, expected in (
        (["--windows", "0"], "--windows: expected >= 1, found 0"),
        (["--threads", "100000"], "--threads: expected none or 1 to"),
        (["--mppi", "num_samples=-1"], "PiJEPA's open loop (mppi): num_samples"),
        (["--json", str(out)], "--json: expected a file path, found the folder"),
    ):
        run = subprocess.run(
            [sys.executable, script, "--out", str(out), *flags],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert run.returncode == 2 and expected in run.stderr, run.stderr[-2000:]
        assert "Traceback" not in run.stderr


def test_the_examples_do_not_read_a_run_that_a_command_writes(smoke_run, holder):
    """A main job still running into the folder (its lock held): the scripts that read a
    run and write into it stop at once (exit 2), before reading a half-written run."""
    out, _ = smoke_run
    holder(out)
    for name in ("oracle_ceiling.py", "tune_planner.py"):
        run = subprocess.run(
            [sys.executable, str(ROOT / "examples" / name), "--out", str(out)],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert run.returncode == 2, run.stderr[-2000:]
        assert "is in use by another pijepa command" in run.stderr


@pytest.mark.slow
def test_evaluate_warns_when_the_split_holds_fewer_windows_than_asked(smoke_run, tmp_path):
    """--windows 5000 on a split of a few dozen windows ran on all of them without a word."""
    out, _ = smoke_run
    cmd = [sys.executable, "-m", "pijepa_trl", "evaluate", "--no-progress"]
    cmd += ["--world-model", str(out / "world_model"), "--policy", str(out / "policy")]
    cmd += ["--data", str(out / "data"), "--out", str(tmp_path / "e"), "--windows", "5000"]
    cmd += ["--seeds", "0", "--closed-loop-episodes", "1", "--latency-repeats", "1"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    (line,) = [x for x in res.stderr.splitlines() if x.startswith("warning: windows:")]
    assert line.startswith("warning: windows: 5000 asked, the validation split holds ")
    found = int(line.split("holds ")[1].split()[0])
    assert 0 < found < 5000 and line.endswith(f"all {found} are used")
    results = (tmp_path / "e" / "results.md").read_text()
    assert f"Open loop: {found} windows x 1 seeds" in results  # what was run


def test_units_stopped_between_their_pieces_go_on_to_the_result_of_one_call(
    smoke_run, tmp_path, monkeypatch
):
    """An open loop kept seed by seed and a closed loop round by round, stopped after their
    first piece and run again, equal one call over every seed / round (the run's models)."""
    import torch

    from pijepa_trl.evaluation import jobs
    from pijepa_trl.evaluation.closed_loop import run_closed_loop
    from pijepa_trl.evaluation.open_loop import run_open_loop
    from pijepa_trl.evaluation.pipeline import setup_of

    out, _ = smoke_run
    shutil.copytree(out, tmp_path / "run")
    config = PlanCastConfig.from_run(tmp_path / "run")
    config.budget.seeds, config.budget.closed_loop_episodes = (0, 1), 2
    config.budget.closed_loop_parts = 1  # one unit of 2 rounds
    monkeypatch.setattr(jobs, "CLOSED_LOOP_ROUND", 1)  # 2 rounds of 1 task
    setup = setup_of(config)
    context = jobs.EvaluationContext(setup)
    open_unit, closed_unit = ("open_loop", "PiJEPA"), ("closed_loop", "PiJEPA")
    one_call = run_open_loop(
        {"PiJEPA": context.method("PiJEPA")},
        context.open_loop_batch,
        wm_normalizer=context.normalizer,
        generator=context.generator,
        seeds=(0, 1),
        batch_size=config.budget.open_loop_batch,
        progress=False,
    )
    tasks = run_closed_loop(
        context.closed_loop_env(1),
        {
            "PiJEPA": jobs.ClosedLoopPlanner(
                planner=context.method(
                    "PiJEPA", plan_cost=config.budget.closed_loop_plan_cost, closed_loop=True
                ),
                encoder=context.wm_encoder,
                normalizer=context.normalizer,
                context=context.context_frames,
            )
        },
        rounds=2,
        seed=config.seed,
        generator=context.generator,
        progress=False,
    )["PiJEPA"]

    def stop_on_second_call(real):
        calls = []

        def stopping(*args, **kwargs):
            calls.append(1)
            if len(calls) == 2:
                raise KeyboardInterrupt
            return real(*args, **kwargs)

        return stopping

    for unit in (open_unit, closed_unit):
        name = "run_open_loop" if unit[0] == "open_loop" else "run_closed_loop"
        with monkeypatch.context() as patch:
            patch.setattr(jobs, name, stop_on_second_call(getattr(jobs, name)))
            with pytest.raises(KeyboardInterrupt, match=r"stopped with 1 of 2 (seeds|rounds)"):
                jobs.run_units(jobs.EvaluationContext(setup), [unit], processes=1, progress=False)
    results = jobs.run_units(
        jobs.EvaluationContext(setup), [open_unit, closed_unit], processes=1, progress=False
    )
    assert torch.equal(results[open_unit].poses, one_call.poses["PiJEPA"])
    for key, value in one_call.diagnostics["PiJEPA"].items():
        assert torch.equal(results[open_unit].diagnostics[key], value), key
    assert torch.equal(results[closed_unit].final_distance, tasks.final_distance)
    torch.testing.assert_close(
        results[closed_unit].paths, tasks.paths, rtol=0, atol=0, equal_nan=True
    )
    assert not (setup.layout.evaluation / "partial" / "open_loop-PiJEPA").exists()
