"""Evaluation units: fingerprints, the per-unit result cache, cached units are not recomputed."""

import torch

from pijepa_trl.evaluation.jobs import (
    EvaluationContext,
    ResultCache,
    evaluation_units,
    run_units,
    unit_fingerprint,
)
from pijepa_trl.evaluation.pipeline import Budget, PlanCastConfig


def _config(tmp_path, **budget):
    out = tmp_path / "run"
    for folder, content in (("world_model", b"wm"), ("policy", b"pi")):
        (out / folder).mkdir(parents=True, exist_ok=True)
        (out / folder / "checkpoint.pt").write_bytes(content)
    (out / "features" / "navworld").mkdir(parents=True, exist_ok=True)
    (out / "features" / "navworld" / "cache.json").write_text("{}")
    return PlanCastConfig(out=str(out), budget=Budget(**budget), progress=False)


def test_units_cover_the_four_methods_and_the_navworld_reports(tmp_path):
    config = _config(tmp_path)
    assert evaluation_units(config, navworld=False) == [
        ("open_loop", m) for m in ("Octo", "MPPI", "Octo-WM", "PiJEPA")
    ]
    units = evaluation_units(config, navworld=True)
    assert ("instruction_following", "policy") in units
    assert {u for u in units if u[0] == "closed_loop"} == {
        ("closed_loop", "Octo"),
        ("closed_loop", "PiJEPA"),
    }


def test_fingerprint_follows_what_a_unit_depends_on(tmp_path):
    config = _config(tmp_path)
    octo, pijepa = ("open_loop", "Octo"), ("open_loop", "PiJEPA")
    base = {u: unit_fingerprint(config, u) for u in (octo, pijepa)}
    assert base[octo] != base[pijepa]
    config.budget.mppi = {"num_samples": 64}  # MPPI settings: only the MPPI-based units change
    assert unit_fingerprint(config, octo) == base[octo]
    assert unit_fingerprint(config, pijepa) != base[pijepa]
    config.budget.mppi = {}
    config.budget.windows = 17  # open-loop windows: every open-loop unit changes
    assert unit_fingerprint(config, octo) != base[octo]
    config.budget.windows = 200
    (tmp_path / "run" / "world_model" / "checkpoint.pt").write_bytes(b"retrained")
    assert unit_fingerprint(config, octo) != base[octo]


def test_fingerprint_follows_the_source_code(tmp_path, monkeypatch):
    from pijepa_trl.evaluation import jobs

    config = _config(tmp_path)
    unit = ("open_loop", "Octo")
    before = unit_fingerprint(config, unit)
    monkeypatch.setattr(jobs, "code_digest", lambda: "edited")
    assert unit_fingerprint(config, unit) != before


def test_result_cache_round_trip_and_refusals(tmp_path):
    cache = ResultCache(tmp_path / "evaluation")
    unit = ("open_loop", "Octo")
    assert cache.load(unit, "abc") is None
    cache.save(unit, "abc", torch.arange(3))
    assert torch.equal(cache.load(unit, "abc"), torch.arange(3))
    assert cache.load(unit, "other") is None  # computed from other inputs
    cache.path(unit).write_bytes(b"not a torch file")
    assert cache.load(unit, "abc") is None  # damaged: recomputed, never trusted


class _CountingContext(EvaluationContext):
    def __init__(self, config):
        super().__init__(config)
        self.calls = []

    def run(self, unit, *, progress=False):
        self.calls.append(unit)
        return torch.tensor(float(len(unit[1])))


def test_run_units_computes_once_then_reads_the_cache(tmp_path):
    config = _config(tmp_path)
    units = evaluation_units(config, navworld=False)
    first = _CountingContext(config)
    results = run_units(first, units, processes=1, progress=False)
    assert sorted(first.calls) == sorted(units)
    assert first.calls[0] == ("open_loop", "PiJEPA")  # longest first
    again = _CountingContext(config)
    cached = run_units(again, units, processes=1, progress=False)
    assert again.calls == []
    assert all(torch.equal(results[u], cached[u]) for u in units)
    config.budget.mppi = {"iterations": 2}
    changed = _CountingContext(config)
    run_units(changed, units, processes=1, progress=False)
    assert sorted(changed.calls) == [("open_loop", "MPPI"), ("open_loop", "PiJEPA")]


def _fake_checkpoint(path, *, step, batch_size, rollout_steps=None):
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {"step": step, "trainer_config": {"batch_size": batch_size}, "extras": {}}
    if rollout_steps is not None:
        state["extras"]["loss_config"] = {"rollout_steps": rollout_steps}
    torch.save(state, path)


def test_finished_checkpoints_are_reused_only_when_trained_with_the_same_settings(tmp_path):
    import pytest

    from pijepa_trl.evaluation.pipeline import train_stages

    budget = Budget()
    config = PlanCastConfig(out=str(tmp_path), budget=budget, progress=False)
    wm, policy = tmp_path / "world_model" / "checkpoint.pt", tmp_path / "policy" / "checkpoint.pt"
    _fake_checkpoint(wm, step=budget.wm_steps, batch_size=budget.wm_batch_size, rollout_steps=8)
    _fake_checkpoint(policy, step=budget.policy_steps, batch_size=budget.policy_batch_size)
    train_stages(config, tmp_path, tmp_path, tmp_path)  # both finished: nothing to train
    config.budget.wm_rollout_steps = 4
    with pytest.raises(ValueError, match="rollout_steps: checkpoint=8 asked=4"):
        train_stages(config, tmp_path, tmp_path, tmp_path)
    assert wm.is_file() and policy.is_file()  # nothing written over
