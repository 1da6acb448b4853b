"""Evaluation units: fingerprints, the per-unit result cache, cached units are not recomputed."""

import pytest
import torch

from pijepa_trl.evaluation.config import Budget, PlanCastConfig
from pijepa_trl.evaluation.jobs import (
    EvaluationContext,
    EvaluationSetup,
    ResultCache,
    evaluation_units,
    run_units,
    unit_fingerprint,
)
from pijepa_trl.evaluation.layout import RunLayout
from pijepa_trl.evaluation.methods import build_methods
from pijepa_trl.evaluation.stages import WorldModelInterface
from pijepa_trl.planners import MPPIConfig
from pijepa_trl.policy.train import PolicyTrainingConfig

#: The world model's window and normaliser state (the stand-in checkpoints hold neither).
INTERFACE = WorldModelInterface(3, {"low": torch.zeros(4), "high": torch.ones(4)})


class _Config:
    """A mutable stand-in: the tests change the budget between fingerprints."""

    def __init__(self, out, budget):
        self.out, self.budget, self.interface = out, budget, INTERFACE


def _setup(config) -> EvaluationSetup:
    return EvaluationSetup(
        layout=RunLayout.for_run(config.out),
        budget=config.budget,
        wm_encoder="navworld",
        policy_encoder="navworld",
        world_model_interface=config.interface,
    )


def _config(tmp_path, **budget):
    out = tmp_path / "run"
    for folder, content in (("world_model", b"wm"), ("policy", b"pi")):
        (out / folder).mkdir(parents=True, exist_ok=True)
        (out / folder / "checkpoint.pt").write_bytes(content)
    (out / "features" / "navworld").mkdir(parents=True, exist_ok=True)
    (out / "features" / "navworld" / "cache.json").write_text("{}")
    return _Config(out, Budget(**budget))


def unit_fp(config, unit):
    return unit_fingerprint(_setup(config), unit)


def test_units_cover_the_four_methods_and_the_navworld_reports(tmp_path):
    config = _config(tmp_path)
    assert evaluation_units(_setup(config), navworld=False) == [
        ("open_loop", m) for m in ("Octo", "MPPI", "Octo-WM", "PiJEPA")
    ] + [("policy_inputs", "policy")]
    units = evaluation_units(_setup(config), navworld=True)
    assert ("instruction_following", "policy") in units and ("policy_inputs", "policy") in units
    # 128 tasks = 8 rounds of 16; PiJEPA's (MPPI-based, the longest) in 2 parts of 4 rounds
    assert {u for u in units if u[0] == "closed_loop"} == {
        ("closed_loop", "Octo"),
        ("closed_loop", "PiJEPA", 0, 2),
        ("closed_loop", "PiJEPA", 1, 2),
    }
    config.budget.closed_loop_parts = 1
    assert ("closed_loop", "PiJEPA") in evaluation_units(_setup(config), navworld=True)
    config.budget.closed_loop_parts, config.budget.closed_loop_episodes = 4, 20  # 2 rounds
    units = evaluation_units(_setup(config), navworld=True)
    assert {u for u in units if u[:2] == ("closed_loop", "PiJEPA")} == {
        ("closed_loop", "PiJEPA", 0, 2),
        ("closed_loop", "PiJEPA", 1, 2),
    }


def test_parts_of_a_closed_loop_join_into_one_result_in_round_order():
    from pijepa_trl.evaluation.closed_loop import ClosedLoopResult
    from pijepa_trl.evaluation.jobs import merge_parts, part_rounds

    assert [list(part_rounds(i, 3, 8)) for i in range(3)] == [[0, 1], [2, 3, 4], [5, 6, 7]]

    def outcome(*steps):
        steps = torch.tensor(steps)
        return ClosedLoopResult(steps > 1, steps.float(), steps)

    results = {
        ("open_loop", "Octo"): "plans",
        ("closed_loop", "PiJEPA", 1, 2): outcome(3, 4),
        ("closed_loop", "PiJEPA", 0, 2): outcome(1, 2),
    }
    merged = merge_parts(results)
    assert set(merged) == {("open_loop", "Octo"), ("closed_loop", "PiJEPA")}
    assert merged["closed_loop", "PiJEPA"].steps.tolist() == [1, 2, 3, 4]
    with pytest.raises(ValueError, match="expected parts 0..1"):
        merge_parts({("closed_loop", "PiJEPA", 1, 2): outcome(3)})


def test_fingerprint_follows_what_a_unit_depends_on(tmp_path):
    config = _config(tmp_path)
    octo, pijepa = ("open_loop", "Octo"), ("open_loop", "PiJEPA")
    base = {u: unit_fp(config, u) for u in (octo, pijepa)}
    assert base[octo] != base[pijepa]
    config.budget.mppi = {"num_samples": 64}  # MPPI settings: only the MPPI-based units change
    assert unit_fp(config, octo) == base[octo]
    assert unit_fp(config, pijepa) != base[pijepa]
    config.budget.mppi = {}
    config.budget.windows = 17  # open-loop windows: every open-loop unit changes
    assert unit_fp(config, octo) != base[octo]
    config.budget.windows = 200


def test_closed_loop_plan_cost_changes_only_the_closed_loops_with_a_world_model(tmp_path):
    config = _config(tmp_path)
    units = [("closed_loop", "Octo"), ("closed_loop", "PiJEPA", 0, 2), ("open_loop", "PiJEPA")]
    base = {u: unit_fp(config, u) for u in units}
    config.budget.closed_loop_plan_cost = "terminal"  # the default is "min"
    assert {u for u in units if unit_fp(config, u) != base[u]} == {units[1]}
    with pytest.raises(ValueError, match="closed_loop_plan_cost: expected one of"):
        Budget(closed_loop_plan_cost="sum")


def test_policy_variance_changes_only_the_units_that_sample_the_policy(tmp_path):
    config = _config(tmp_path)
    units = [
        ("open_loop", "Octo"),
        ("open_loop", "MPPI"),
        ("open_loop", "PiJEPA"),
        ("instruction_following", "policy"),
    ]
    base = {u: unit_fp(config, u) for u in units}
    assert config.budget.policy_variance == "posterior"  # the main job's default
    config.budget.policy_variance = "beta"
    changed = {u for u in units if unit_fp(config, u) != base[u]}
    assert changed == set(units) - {("open_loop", "MPPI")}
    with pytest.raises(ValueError, match="policy_variance: expected one of"):
        Budget(policy_variance="fixed")


def test_closed_loop_policy_variance_changes_only_the_closed_loops_with_the_policy(tmp_path):
    config = _config(tmp_path)
    units = [
        ("open_loop", "Octo"),
        ("open_loop", "PiJEPA"),
        ("instruction_following", "policy"),
        ("closed_loop", "Octo"),
        ("closed_loop", "PiJEPA", 0, 2),
    ]
    # the main job's defaults: the posterior's variance, Octo's in the closed loop
    assert config.budget.sampling_variance() == "posterior"
    assert config.budget.sampling_variance(closed_loop=True) == "beta"
    config.budget.closed_loop_policy_variance = None  # the open loop's
    base = {u: unit_fp(config, u) for u in units}
    config.budget.closed_loop_policy_variance = config.budget.policy_variance  # the same
    assert all(unit_fp(config, u) == base[u] for u in units)
    config.budget.closed_loop_policy_variance = "beta"
    changed = {u for u in units if unit_fp(config, u) != base[u]}
    assert changed == {("closed_loop", "Octo"), ("closed_loop", "PiJEPA", 0, 2)}
    with pytest.raises(ValueError, match="closed_loop_policy_variance: expected one of"):
        Budget(closed_loop_policy_variance="fixed")


def test_policy_guidance_changes_only_the_units_that_sample_the_policy(tmp_path):
    config = _config(tmp_path)
    units = [
        ("open_loop", "Octo"),
        ("open_loop", "MPPI"),
        ("instruction_following", "policy"),
        ("closed_loop", "PiJEPA", 0, 2),
    ]
    base = {u: unit_fp(config, u) for u in units}
    config.budget.policy_guidance = 1.0  # the default, written out: nothing changes
    assert all(unit_fp(config, u) == base[u] for u in units)
    config.budget.policy_guidance = 2.0
    changed = {u for u in units if unit_fp(config, u) != base[u]}
    assert changed == set(units) - {("open_loop", "MPPI")}
    with pytest.raises(ValueError, match="policy_guidance: expected a finite weight >= 0"):
        Budget(policy_guidance=float("nan"))


def test_plan_config_refuses_guidance_for_a_policy_without_instruction_dropout(tmp_path):
    budget = Budget(policy_guidance=2.0)
    with pytest.raises(ValueError, match="policy_guidance: a weight of 2 needs a policy trained"):
        PlanCastConfig(out=str(tmp_path), budget=budget)
    policy = PolicyTrainingConfig(instruction_dropout=0.1)
    assert (
        PlanCastConfig(out=str(tmp_path), budget=budget, policy=policy).budget.policy_guidance == 2
    )
    # the model overrides win over the training config's field, as when the model is built
    overridden = PolicyTrainingConfig(
        instruction_dropout=0.1, model_overrides={"instruction_dropout": 0.0}
    )
    with pytest.raises(ValueError, match="policy_guidance: a weight of 2 needs a policy trained"):
        PlanCastConfig(out=str(tmp_path), budget=budget, policy=overridden)
    only_overrides = PolicyTrainingConfig(model_overrides={"instruction_dropout": 0.2})
    PlanCastConfig(out=str(tmp_path), budget=budget, policy=only_overrides)


def test_fingerprint_counts_only_the_models_a_unit_loads(tmp_path):
    """Octo and the report read the policy, MPPI the world model: retraining one keeps the rest."""
    config = _config(tmp_path)
    units = [
        ("open_loop", "Octo"),
        ("closed_loop", "Octo"),
        ("instruction_following", "policy"),
        ("policy_inputs", "policy"),
        ("open_loop", "MPPI"),
        ("open_loop", "Octo-WM"),
        ("open_loop", "PiJEPA"),
    ]
    base = {u: unit_fp(config, u) for u in units}
    (tmp_path / "run" / "world_model" / "checkpoint.pt").write_bytes(b"retrained")
    changed = {u for u in units if unit_fp(config, u) != base[u]}
    assert changed == {("open_loop", "MPPI"), ("open_loop", "Octo-WM"), ("open_loop", "PiJEPA")}
    base = {u: unit_fp(config, u) for u in units}
    (tmp_path / "run" / "policy" / "checkpoint.pt").write_bytes(b"retrained")
    changed = {u for u in units if unit_fp(config, u) != base[u]}
    assert changed == set(units) - {("open_loop", "MPPI")}
    # what the units without the world model read of it: its window and its normaliser
    base = {u: unit_fp(config, u) for u in units}
    low = INTERFACE.normalizer["low"].clone()
    low[0] = 1e-7
    for other in (
        INTERFACE._replace(window=4),
        INTERFACE._replace(normalizer={**INTERFACE.normalizer, "low": low}),
    ):
        config.interface = other
        changed = {u for u in units if unit_fp(config, u) != base[u]}
        assert changed == {("open_loop", "Octo"), ("closed_loop", "Octo")}
    config.interface = WorldModelInterface(
        3, {k: v.clone() for k, v in INTERFACE.normalizer.items()}
    )
    assert unit_fp(config, ("open_loop", "Octo")) == base["open_loop", "Octo"]  # by value


def test_fingerprint_follows_the_source_code(tmp_path, monkeypatch):
    from pijepa_trl.evaluation import jobs

    config = _config(tmp_path)
    unit = ("open_loop", "Octo")
    before = unit_fp(config, unit)
    monkeypatch.setattr(jobs, "code_digest", lambda entries, leaves=(): "edited")
    assert unit_fp(config, unit) != before


def test_code_digest_reads_what_a_unit_runs_not_docstrings_or_other_modules():
    import ast

    from pijepa_trl.evaluation import fingerprint

    digest = fingerprint.code_digest.__wrapped__  # uncached
    base = digest(("pijepa_trl.evaluation.open_loop",))
    assert base == digest(("pijepa_trl.evaluation.open_loop",))
    assert base != digest(("pijepa_trl.evaluation.closed_loop",))
    # docstrings and comments do not count, code does
    tree = ast.parse('"""One."""\nX = 1  # a\n')
    same = ast.parse('"""Two."""\nX = 1  # b\n')
    other = ast.parse('"""One."""\nX = 2\n')
    assert fingerprint.code_of(tree) == fingerprint.code_of(same) != fingerprint.code_of(other)
    # nor do the field docstrings of a dataclass (bare strings after the fields)
    fields = 'class C:\n    a: int = 1\n    """{}"""\n    b: int = {}\n'
    assert (
        fingerprint.code_of(ast.parse(fields.format("A.", 2)))
        == fingerprint.code_of(ast.parse(fields.format("Another.", 2)))
        != fingerprint.code_of(ast.parse(fields.format("A.", 3)))
    )
    # the report (and the job's orchestration) is not part of an open-loop unit's code
    source = fingerprint.module_file("pijepa_trl.evaluation.open_loop").read_text()
    closure, _ = fingerprint.imported_modules(ast.parse(source))
    assert "pijepa_trl.evaluation.report" not in closure
    assert "pijepa_trl.evaluation.pipeline" not in closure


def test_code_digest_parses_each_file_once_and_sees_its_edits(tmp_path, monkeypatch):
    import os

    from pijepa_trl.evaluation import fingerprint

    files = {"pijepa_trl.a": tmp_path / "a.py", "pijepa_trl.b": tmp_path / "b.py"}
    files["pijepa_trl.a"].write_text("from pijepa_trl.b import f\nY = f()\n")
    files["pijepa_trl.b"].write_text('"""B."""\ndef f():\n    return 1\n')
    monkeypatch.setattr(fingerprint, "module_file", files.get)
    digest = fingerprint.code_digest.__wrapped__  # uncached
    misses = fingerprint._parse.cache_info().misses
    base = digest(("pijepa_trl.a",))
    assert digest(("pijepa_trl.a",)) == base
    assert digest(("pijepa_trl.b",)) != base
    assert fingerprint._parse.cache_info().misses == misses + 2  # a.py and b.py, once each

    def edit(text: str) -> None:  # a new version of b.py, whatever the clock's resolution
        path = files["pijepa_trl.b"]
        stamp = path.stat().st_mtime_ns
        path.write_text(text)
        os.utime(path, ns=(stamp + 10**9, stamp + 10**9))

    edit('"""Another docstring."""\ndef f():\n    return 1\n')
    assert digest(("pijepa_trl.a",)) == base  # docstrings do not count
    edit('"""B."""\ndef f():\n    return 2\n')
    assert digest(("pijepa_trl.a",)) != base  # the imported module's code does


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
        super().__init__(_setup(config))
        self.calls = []

    def run(self, unit, *, progress=False):
        self.calls.append(unit)
        return torch.tensor(float(len(unit[1])))


def test_run_units_computes_once_then_reads_the_cache(tmp_path):
    config = _config(tmp_path)
    units = evaluation_units(_setup(config), navworld=False)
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


def test_result_cache_loads_with_weights_only(tmp_path):
    """Entries are plain data: a pickled object of another class is refused (and recomputed)."""
    from pijepa_trl.evaluation.closed_loop import ClosedLoopResult

    cache = ResultCache(tmp_path / "evaluation")
    unit = ("closed_loop", "Octo")
    result = ClosedLoopResult(torch.tensor([True]), torch.tensor([0.5]), torch.tensor([3]))
    cache.save(unit, "fp", result)
    loaded = cache.load(unit, "fp")
    assert isinstance(loaded, ClosedLoopResult) and torch.equal(loaded.steps, result.steps)
    torch.save({"fingerprint": "fp", "result": _Config(1, 2)}, cache.path(unit))
    assert cache.load(unit, "fp") is None


def test_unit_cost_scales_with_the_budget():
    """128 closed-loop tasks cost 4x 32: the long closed loop starts first, not last."""
    from pijepa_trl.evaluation.config import Budget
    from pijepa_trl.evaluation.jobs import unit_cost

    small, large = Budget(closed_loop_episodes=32), Budget(closed_loop_episodes=128)
    unit = ("closed_loop", "PiJEPA")
    assert unit_cost(unit, large) == 4 * unit_cost(unit, small)
    assert unit_cost(unit, large) > unit_cost(("open_loop", "PiJEPA"), large)
    assert unit_cost(("instruction_following", "policy"), large) == 1.0


def test_closed_loop_env_renders_with_the_stores_camera(tmp_path):
    """The closed loop's frames must come from the camera the store was recorded with
    (field of view, rays per pixel), or the encoder sees another kind of image."""
    import numpy as np

    from pijepa_trl.navworld import generate_dataset
    from pijepa_trl.normalization import BoundsNormalizer

    config = _config(tmp_path)
    normalizer = BoundsNormalizer(-torch.ones(4), torch.ones(4))
    config.interface = WorldModelInterface(3, normalizer.state_dict())
    generate_dataset(
        RunLayout.for_run(config.out).store,
        episodes=3,
        seed=0,
        fov_deg=60.0,
        supersample=2,
        workers=1,
        progress=False,
    )
    context = EvaluationContext(_setup(config))
    env = context.closed_loop_env(2)
    camera = env.renderer.config
    assert (camera.resolution, camera.fov_deg, camera.supersample) == (64, 60.0, 2)
    assert camera.fov_deg == env.config.fov_deg
    frame = env.reset()["pixels"]
    assert frame.shape[-3:] == (64, 64, 3) and np.isfinite(frame.float().numpy()).all()


def test_compile_rollout_reaches_the_world_model_env_and_the_fingerprints(tmp_path):
    """``--compile-rollout``: the world-model units score through the compiled rollout
    (their rounding differs, so their cached results do not count); the others keep theirs."""
    from pijepa_trl.normalization import BoundsNormalizer
    from tests.world_model.conftest import make_predictor

    config = _config(tmp_path)
    units = [("open_loop", "Octo"), ("open_loop", "MPPI"), ("closed_loop", "PiJEPA", 0, 2)]
    base = {u: unit_fp(config, u) for u in units}
    config.budget.compile_rollout = True
    assert {u for u in units if unit_fp(config, u) != base[u]} == set(units[1:])
    normalizer = BoundsNormalizer(-torch.ones(4), torch.ones(4))
    config.interface = WorldModelInterface(3, normalizer.state_dict())
    context = EvaluationContext(_setup(config))
    context.__dict__["predictor"] = make_predictor(window=3)  # no checkpoint to load
    assert context.method("MPPI").env.compile_rollout
    assert context.method("MPPI", plan_cost="min").env.compile_rollout


def test_closed_loop_mppi_overrides_reach_the_closed_loop_planners_only(tmp_path):
    """``closed_loop_mppi`` (the main job: keep the previous plan): the closed loop's
    MPPI-based units get it, in their planner and their fingerprint; the open loop and
    Octo do not."""
    from pijepa_trl.normalization import BoundsNormalizer
    from tests.world_model.conftest import make_predictor

    config = _config(tmp_path)
    units = [
        ("open_loop", "PiJEPA"),
        ("closed_loop", "Octo", 0, 2),
        ("closed_loop", "PiJEPA", 0, 2),
    ]
    base = {u: unit_fp(config, u) for u in units}
    config.budget.closed_loop_mppi = {"keep_previous_plan": False, "iterations": 3}
    assert {u for u in units if unit_fp(config, u) != base[u]} == {units[2]}
    normalizer = BoundsNormalizer(-torch.ones(4), torch.ones(4))
    config.interface = WorldModelInterface(3, normalizer.state_dict())
    context = EvaluationContext(_setup(config))
    context.__dict__["predictor"] = make_predictor(window=3)  # no checkpoint to load
    closed = context.method("MPPI", plan_cost="min", closed_loop=True).config
    assert (closed.iterations, closed.keep_previous_plan) == (3, False)
    assert closed.std_max == context.mppi.std_max  # the rest comes from ``mppi``
    assert closed.num_samples == config.budget.default_mppi["num_samples"]  # and its own
    assert context.method("MPPI").config.iterations == context.mppi.iterations


def test_the_main_job_keeps_the_previous_plan_in_closed_loop_only():
    budget = Budget()
    assert budget.closed_loop_mppi == {
        "keep_previous_plan": True,
        "explore_fraction": 0.5,
        "explore_min_sample_std": 0.15,
        "selection": "best",
    }
    assert "keep_previous_plan" not in budget.mppi
    assert budget.mppi_config().selection == "sample"  # the open loop draws, as the paper
    # the exploring Gaussian: PiJEPA's closed loop only, gated on the policy's spread;
    # Default MPPI, even closed loop, keeps its single broad search
    closed = budget.mppi_config(closed_loop=True)
    assert (closed.explore_samples, closed.explore_min_sample_std) == (16, 0.15)
    assert budget.mppi_config().explore_samples == 0
    assert budget.mppi_config(closed_loop=True, default_mppi=True).explore_samples == 0
    # Default MPPI has no samples to gate on: refused before any work when it would
    Budget(closed_loop_methods=("Octo", "MPPI"))  # the default keeps it out of the search
    with pytest.raises(ValueError, match="default_mppi: Default MPPI, driven closed loop"):
        Budget(closed_loop_methods=("Octo", "MPPI"), default_mppi={})
    Budget(default_mppi={})  # not driven closed loop: nothing to refuse
    with pytest.raises(
        ValueError, match=r"closed_loop_mppi: unknown MPPIConfig fields \['keep_prevous_plan'\]"
    ):
        Budget(closed_loop_mppi={"keep_prevous_plan": True})
    with pytest.raises(ValueError, match="closed_loop_mppi: expected a JSON object"):
        Budget(closed_loop_mppi=[1])


def test_default_mppi_overrides_reach_default_mppi_only(tmp_path):
    """``default_mppi`` (the main job: coloured noise): Default MPPI's units get it, in
    their planner (open and closed loop) and their fingerprint; PiJEPA and Octo do not."""
    from pijepa_trl.normalization import BoundsNormalizer
    from tests.world_model.conftest import make_predictor

    config = _config(tmp_path)
    units = [
        ("open_loop", "Octo"),
        ("open_loop", "PiJEPA"),
        ("closed_loop", "PiJEPA", 0, 2),
        ("open_loop", "MPPI"),
        ("closed_loop", "MPPI", 0, 2),
    ]
    base = {u: unit_fp(config, u) for u in units}
    config.budget.default_mppi = {"noise_beta": 1.5, "iterations": 3}
    assert {u for u in units if unit_fp(config, u) != base[u]} == set(units[3:])
    normalizer = BoundsNormalizer(-torch.ones(4), torch.ones(4))
    config.interface = WorldModelInterface(3, normalizer.state_dict())
    context = EvaluationContext(_setup(config))
    context.__dict__["predictor"] = make_predictor(window=3)  # no checkpoint to load
    for closed_loop in (False, True):
        mppi = context.method("MPPI", plan_cost="min", closed_loop=closed_loop).config
        assert (mppi.noise_beta, mppi.iterations) == (1.5, 3)
        assert mppi.std_max == context.mppi.std_max  # the rest comes from ``mppi``
    assert context.method("MPPI", closed_loop=True).config.keep_previous_plan
    assert context.mppi.noise_beta == 0.0  # PiJEPA's
    env = context.method("MPPI").env
    for default, beta in ((None, 0.5), (MPPIConfig(noise_beta=2.0), 2.0)):
        built, _ = build_methods(
            wm_env=env,
            wm_normalizer=normalizer,
            generator=torch.Generator(),
            mppi=MPPIConfig(noise_beta=0.5),
            default_mppi=default,
            names=("MPPI",),
        )
        assert built["MPPI"].config.noise_beta == beta  # None: PiJEPA's settings


def test_the_main_jobs_default_mppi_departures_reach_default_mppi_only():
    budget = Budget()
    assert budget.default_mppi == {
        "noise_beta": 2.0,
        "selection": "mean",
        "num_samples": 128,
        "num_elites": 16,
        "explore_fraction": 0.0,
    }
    pijepa, default = budget.mppi_config(), budget.mppi_config(default_mppi=True)
    assert (pijepa.noise_beta, pijepa.selection, pijepa.num_elites) == (0.0, "sample", 4)
    assert pijepa.num_samples == 32  # the paper's: PiJEPA searches around the policy's samples
    assert (default.noise_beta, default.selection) == (2.0, "mean")
    assert (default.num_samples, default.num_elites) == (128, 16)
    closed = budget.mppi_config(closed_loop=True)  # PiJEPA's closed loop takes the best
    assert (closed.noise_beta, closed.selection, closed.num_elites) == (0.0, "best", 4)
    closed_default = budget.mppi_config(closed_loop=True, default_mppi=True)
    assert closed_default.selection == "mean"  # Default MPPI's own choice wins over it
    assert budget.mppi_config(default_mppi=True).std_max == budget.mppi_config().std_max
    with pytest.raises(ValueError, match=r"default_mppi: unknown MPPIConfig fields \['beta'\]"):
        Budget(default_mppi={"beta": 2.0})
    with pytest.raises(ValueError, match="noise_beta: expected a finite value >= 0"):
        Budget(default_mppi={"noise_beta": -2.0})


def test_planner_settings_name_every_departure_from_the_paper():
    from pijepa_trl.evaluation.tables import planner_settings

    text = planner_settings({"std_max": 1.0, "num_samples": 32}, {"std_max": 0.5}, "min")
    assert "- open and closed loop: `std_max` 1.0 (paper: 0.05)" in text  # 32 is the paper's
    assert "- closed loop only: `std_max` 0.5 (paper: 0.05); candidates scored by the 'min'" in text
    assert planner_settings({}, {}, "terminal").endswith("unchanged.")
    text = planner_settings({"std_max": 1.0}, {}, "terminal", {"std_max": 1.0, "noise_beta": 2.0})
    assert text.endswith(
        "- Default MPPI only: `noise_beta` 2.0 (paper: 0.0)"
    )  # std_max: everywhere


def test_policy_settings_name_every_departure_from_octo():
    from pijepa_trl.evaluation.tables import policy_settings

    assert policy_settings("epsilon", 0.0).endswith("the diffusion loss alone).")
    text = policy_settings("v", 0.5)
    assert "`diffusion_prediction` 'v' (Octo: 'epsilon')" in text
    assert "`readout_regression` 0.5 (Octo: none)" in text
    assert "readout_regression" not in policy_settings("v", 0.0)


class _PiecewiseContext(EvaluationContext):
    """Units of three pieces each; ``stop_at`` = (unit, piece index) raises Ctrl-C there once."""

    def __init__(self, config, stop_at=None):
        super().__init__(_setup(config))
        self.computed, self.stop_at = [], stop_at

    def run(self, unit, *, progress=False):
        def piece(i):
            if self.stop_at == (unit, i):
                raise KeyboardInterrupt
            self.computed.append((unit, i))
            return torch.tensor([float(i), float(len(unit[1]))])

        pieces = {f"seed{i}": (lambda i=i: piece(i)) for i in range(3)}
        return torch.stack(self._in_pieces(unit, pieces, "seeds"))


def test_a_stopped_unit_keeps_its_finished_pieces_and_the_next_run_computes_the_rest(tmp_path):
    config = _config(tmp_path)
    units = [("open_loop", "Octo"), ("open_loop", "Octo-WM")]  # one name begins the other
    whole = run_units(_PiecewiseContext(_config(tmp_path / "whole")), units, processes=1)
    stopped = _PiecewiseContext(config, stop_at=(("open_loop", "Octo-WM"), 2))
    with pytest.raises(
        KeyboardInterrupt, match=r"stopped with 2 of 3 seeds done, kept in .*partial"
    ):
        run_units(stopped, units, processes=1, progress=False)
    cache = ResultCache(RunLayout.for_run(config.out).evaluation)
    kept = cache.pieces_folder(("open_loop", "Octo-WM"))
    assert sorted(p.name for p in kept.iterdir()) == ["seed0.pt", "seed1.pt"]
    again = _PiecewiseContext(config)
    results = run_units(again, units, processes=1, progress=False)
    # Octo-WM (the first to run) computes only the seed it stopped in; Octo never ran
    assert again.computed == [(("open_loop", "Octo-WM"), 2)] + [(units[0], i) for i in range(3)]
    assert all(torch.equal(results[u], whole[u]) for u in units)
    assert not kept.parent.exists()  # the pieces go once the unit is stored whole


def test_pieces_of_other_inputs_are_computed_again(tmp_path):
    config = _config(tmp_path)
    unit = ("open_loop", "MPPI")
    stopped = _PiecewiseContext(config, stop_at=(unit, 1))
    with pytest.raises(KeyboardInterrupt, match="stopped with 1 of 3 seeds done"):
        run_units(stopped, [unit], processes=1, progress=False)
    config.budget.mppi = {"iterations": 2}  # another fingerprint: the kept seed is stale
    again = _PiecewiseContext(config)
    run_units(again, [unit], processes=1, progress=False)
    assert again.computed == [(unit, 0), (unit, 1), (unit, 2)]


def test_pieces_left_beside_a_stored_unit_go_at_the_next_run(tmp_path):
    """A run stopped after storing a unit, before removing its pieces, leaves them: the next
    run, which reads the unit from the cache, removes them."""
    config = _config(tmp_path)
    unit = ("open_loop", "Octo")
    run_units(_PiecewiseContext(config), [unit], processes=1, progress=False)
    cache = ResultCache(RunLayout.for_run(config.out).evaluation)
    cache.save_piece(unit, "seed0", "stale", torch.zeros(1))  # as a stop would leave it
    again = _PiecewiseContext(config)
    run_units(again, [unit], processes=1, progress=False)
    assert again.computed == [] and not cache.pieces_folder(unit).parent.exists()
