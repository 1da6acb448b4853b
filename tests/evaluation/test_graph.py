"""The main job's task graph: dependencies, longest critical path first, no idle worker, errors.

The fast tests run stand-in tasks (sleeps); the slow one runs the main job on
the smoke budget as one graph and one task after the other, and compares.
"""

import dataclasses
import json
import os
import signal
import time
from pathlib import Path

import pytest
import torch

from pijepa_trl.evaluation.graph import Task, critical_paths, run_graph
from pijepa_trl.training.interrupt import interrupt_once_per_stop
from tests.evaluation._stopped_task import report_after_a_slow_stop, stop_after, stop_on_signal

# Worker tasks are standard-library functions: a spawned worker imports nothing else (fast).
_sleep = time.sleep
_fail = int  # int("boom") raises ValueError: invalid literal for int() ... 'boom'


def _records(run) -> dict:
    return {r.name: r for r in run.records}


def test_critical_paths_add_the_longest_chain_and_refuse_bad_graphs():
    tasks = [
        Task("wm", _sleep, cost=10),
        Task("policy", _sleep, cost=6),
        Task("octo", _sleep, needs=("policy",), cost=1),
        Task("pijepa", _sleep, needs=("wm", "policy"), cost=8),
    ]
    assert critical_paths(tasks) == {"wm": 18, "policy": 14, "octo": 1, "pijepa": 8}
    with pytest.raises(ValueError, match="not in the graph"):
        critical_paths([Task("a", _sleep, needs=("b",))])
    with pytest.raises(ValueError, match="cycle"):
        critical_paths([Task("a", _sleep, needs=("b",)), Task("b", _sleep, needs=("a",))])
    with pytest.raises(ValueError, match="unique names"):
        critical_paths([Task("a", _sleep), Task("a", _sleep)])


def test_in_process_the_longest_critical_path_goes_first_after_its_dependencies():
    order, delivered = [], {}

    def task(name, cost, needs=()):
        return Task(
            name,
            _fail,
            ("never in a worker",),
            needs=needs,
            cost=cost,
            local=lambda: order.append(name) or name.upper(),
            done=lambda result: delivered.__setitem__(name, result),
        )

    tasks = [task("short", 3), task("train", 1), task("long", 5, needs=("train",))]
    run = run_graph(tasks, processes=1)
    assert order == ["train", "long", "short"]  # train + long = 6 > 3
    assert delivered == {"short": "SHORT", "train": "TRAIN", "long": "LONG"}
    assert run.workers == 1 and all(r.worker is None for r in run.records)
    assert len(run.busy_s()) == 1 and 0 < run.utilisation() <= 1


def test_cached_tasks_complete_at_once_and_their_dependents_run():
    delivered = {}
    tasks = [
        Task("cached", _fail, ("not run",), lookup=lambda: 7, done=lambda r: delivered.update(a=r)),
        Task("next", _sleep, (0,), needs=("cached",), done=lambda r: delivered.update(b=r)),
    ]
    run = run_graph(tasks, processes=2)  # the one task left runs here: no worker spawned
    assert delivered == {"a": 7, "b": None}
    assert _records(run)["cached"].cached and _records(run)["next"].worker is None
    assert run.workers == 1


def test_a_policy_only_unit_starts_while_the_world_model_still_trains():
    """Two workers: the policy's units fill the gap before the world model is trained."""
    tasks = [
        Task("train world_model", _sleep, (3.0,), cost=10),
        Task("train policy", _sleep, (0.2,), cost=6),
        Task("open_loop Octo", _sleep, (0.2,), needs=("train policy",), cost=1),
        Task("closed_loop Octo", _sleep, (0.2,), needs=("train policy",), cost=2),
        Task(
            "open_loop PiJEPA", _sleep, (0.1,), needs=("train world_model", "train policy"), cost=8
        ),
    ]
    delivered = {}
    for task in tasks:
        task.done = lambda result, name=task.name: delivered.__setitem__(name, result)
    run = run_graph(tasks, processes=2)
    rec = _records(run)
    wm, policy = rec["train world_model"], rec["train policy"]
    assert {r.worker for r in run.records} == {0, 1} and run.workers == 2
    for unit in ("open_loop Octo", "closed_loop Octo"):
        assert policy.end <= rec[unit].start < wm.end  # while the world model trains
        assert rec[unit].worker != wm.worker
    assert rec["closed_loop Octo"].start <= rec["open_loop Octo"].start  # the longer first
    assert rec["open_loop PiJEPA"].start >= max(wm.end, policy.end)  # waits for both
    assert set(delivered) == {t.name for t in tasks}
    busy = run.busy_s()
    assert len(busy) == 2 and busy[wm.worker] >= 3.0 and 0 < run.utilisation() <= 1
    spans = run.summary(origin=run.start)["tasks"]
    assert {s["task"] for s in spans} == {t.name for t in tasks}
    assert all(0 <= s["start_s"] <= s["end_s"] <= run.wall_s + 1e-6 for s in spans)


def test_a_failing_task_stops_the_graph_the_running_one_finishes_and_its_error_is_raised():
    delivered = []
    tasks = [
        Task("slow", _sleep, (1.5,), cost=5),
        Task("bad", _fail, ("boom",), cost=4),
        Task("after bad", _sleep, (0,), needs=("bad",)),
        Task("after slow", _sleep, (0,), needs=("slow",)),
    ]
    for task in tasks:
        task.done = lambda result, name=task.name: delivered.append(name)
    with pytest.raises(ValueError, match="^invalid literal for int.*'boom'$"):
        run_graph(tasks, processes=2)
    assert delivered == ["slow"]  # finished and delivered; nothing started after the error


def test_a_failing_task_in_process_raises_at_once():
    ran = []
    tasks = [
        Task("bad", _fail, ("boom",), cost=2),
        Task("other", _sleep, (0,), local=lambda: ran.append("other")),
    ]
    with pytest.raises(ValueError, match="boom"):
        run_graph(tasks, processes=1)
    assert ran == []


@pytest.mark.slow
def test_main_job_graph_equals_the_sequential_run_and_respects_dependencies(tmp_path):
    """Smoke budget: one graph on 2 workers vs everything in this process, one after the other."""
    from pijepa_trl.evaluation.config import PlanCastConfig
    from pijepa_trl.evaluation.jobs import EvaluationContext, unit_needs
    from pijepa_trl.evaluation.pipeline import run_plan_cast, setup_of
    from pijepa_trl.evaluation.stages import TRAINING_TASKS, world_model_interface_of_checkpoint

    # 2 rounds of closed-loop tasks: the graph splits the MPPI-based closed loops in 2 parts
    budget = dataclasses.replace(PlanCastConfig.smoke().budget, closed_loop_episodes=20)
    graph = run_plan_cast(
        PlanCastConfig.smoke(out=str(tmp_path / "graph"), progress=False, budget=budget)
    )
    sequential = run_plan_cast(
        PlanCastConfig.smoke(
            out=str(tmp_path / "seq"),
            progress=False,
            parallel_training=False,
            parallel_evaluation=False,
            budget=dataclasses.replace(budget, closed_loop_parts=1),
        )
    )
    for key in (
        "open_loop",
        "closed_loop",
        "closed_loop_paired",
        "instruction_following",
        "policy_inputs",
    ):
        assert json.dumps(graph[key], default=str) == json.dumps(sequential[key], default=str), key
    assert graph["closed_loop"]["PiJEPA"]["episodes"] == 32
    # the schedule: both trainings first, every unit after the trainings of what it loads
    schedule = graph["schedule"]
    assert schedule["graph"] == "one" and schedule["workers"] == 2
    spans = {s["task"]: s for s in schedule["tasks"]}
    parts = {n for n in spans if n.endswith(("1/2", "2/2"))}
    assert parts == {f"closed_loop {m} {p}/2" for m in ("MPPI", "PiJEPA") for p in (1, 2)}
    # the last 1: the policy-inputs report
    assert set(TRAINING_TASKS.values()) <= set(spans) and len(spans) == 2 + 9 + 2 + 1
    for name, span in spans.items():
        if name in TRAINING_TASKS.values():
            continue
        kind, method = name.split(" ")[:2]
        for model in unit_needs((kind, method)):
            assert span["start_s"] >= spans[TRAINING_TASKS[model]]["end_s"], (name, model)
    assert len(schedule["busy_s"]) == 2 and 0 < schedule["utilisation"] <= 1
    times = graph["stage_times_s"]
    end = max(spans[t]["end_s"] for t in TRAINING_TASKS.values())
    assert times["training_s"] == pytest.approx(end - times["data_and_features_s"], abs=2.0)
    assert sequential["schedule"]["workers"] == 1

    # an Octo unit runs without the world model's checkpoint (it may still be training)
    config = PlanCastConfig.smoke(out=str(tmp_path / "graph"), progress=False, budget=budget)
    setup = setup_of(config)
    interface = world_model_interface_of_checkpoint(setup.layout.world_model_checkpoint)
    setup.layout.world_model_checkpoint.rename(tmp_path / "hidden.pt")
    context = EvaluationContext(dataclasses.replace(setup, world_model_interface=interface))
    octo = context.run(("open_loop", "Octo"))
    cached = torch.load(setup.layout.evaluation / "open_loop-Octo.pt", weights_only=True)
    assert torch.equal(octo.poses, cached["result"]["data"]["poses"])
    assert "predictor" not in vars(context)  # never loaded


def test_an_interrupted_graph_reports_what_every_stopped_task_said():
    tasks = [
        Task("world_model", stop_after, (0.2, "stopped at step 4; checkpoint A"), cost=5),
        Task("policy", stop_after, (0.6, "stopped at step 9; checkpoint B"), cost=4),
        Task("unit", _sleep, (0,), needs=("policy",)),
    ]
    with pytest.raises(KeyboardInterrupt) as info:
        run_graph(tasks, processes=2)
    assert str(info.value).split("\n  ") == [
        "",
        "world_model: stopped at step 4; checkpoint A",
        "policy: stopped at step 9; checkpoint B",
    ]


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_to_this_process_alone_stops_the_workers_and_reports_them(
    signum, tmp_path, ctrl_c_raises
):
    """``kill -INT`` or ``kill`` of the main job's process: the workers' tasks must stop
    (trainings with their checkpoints) rather than run on while it waits for them."""
    before = signal.getsignal(signal.SIGTERM)

    ready = [str(tmp_path / "world_model"), str(tmp_path / "policy")]

    def signal_here():  # the first wait for the workers: the signal lands in this process
        for _ in range(6000):  # once both tasks run (spawned workers start in seconds)
            if all(os.path.exists(r) for r in ready):
                break
            time.sleep(0.01)
        os.kill(os.getpid(), signum)
        time.sleep(1)  # Python runs the handler in this thread before the sleep ends

    tasks = [
        Task("world_model", stop_on_signal, (120, "stopped at step 4; A", ready[0]), cost=5),
        Task("policy", stop_on_signal, (120, "stopped at step 9; B", ready[1]), cost=4),
    ]
    with pytest.raises(KeyboardInterrupt) as info:
        run_graph(tasks, processes=2, prepare=signal_here)
    assert sorted(str(info.value).split("\n  ")) == [
        "",
        "policy: stopped at step 9; B",
        "world_model: stopped at step 4; A",
    ]
    assert signal.getsignal(signal.SIGTERM) is before


def test_a_terminals_ctrl_c_reaches_a_worker_twice_and_its_report_survives(tmp_path, ctrl_c_raises):
    """Ctrl-C in a terminal signals the workers directly, and the main process passes its own
    on: the copy must not land in the worker's report of the first (it lost the message)."""
    ready = [str(tmp_path / "a"), str(tmp_path / "b")]

    def ctrl_c():  # to the workers, then to this process, as a terminal's process group gets it
        for _ in range(6000):
            if all(os.path.exists(r) for r in ready):
                break
            time.sleep(0.01)
        for r in ready:
            os.kill(int(Path(r).read_text()), signal.SIGINT)
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(1)

    tasks = [
        Task("a", report_after_a_slow_stop, (120, "kept 2 of 3 seeds", ready[0]), cost=5),
        Task("b", report_after_a_slow_stop, (120, "kept 1 of 8 rounds", ready[1]), cost=4),
    ]
    with pytest.raises(KeyboardInterrupt) as info:
        run_graph(tasks, processes=2, prepare=ctrl_c, initializer=interrupt_once_per_stop)
    assert sorted(str(info.value).split("\n  ")) == [
        "",
        "a: kept 2 of 3 seeds",
        "b: kept 1 of 8 rounds",
    ]
