"""The compiled planning rollout gives the eager rollout's costs and plans.

Tolerance: costs within 1e-5 relative, plans within 1e-5 absolute (normalised
actions), as for the eager inference rollout against the autograd one: the
compiler only reorders float arithmetic. One predictor per module keeps the
number of compilations (one per batch size and cost kind) small.
"""

from __future__ import annotations

import pytest
import torch

from pijepa_trl.planners import MPPIConfig, PolicyPriorMPPIPlanner
from pijepa_trl.world_model import JEPAWorldModelEnv
from pijepa_trl.world_model.compiled_rollout import CompiledPlanRollout
from pijepa_trl.world_model.predictor import plan_rollout
from tests.planners.conftest import latent_observation
from tests.world_model.conftest import make_predictor

W, N_TOK, DIM = 3, 3, 4


@pytest.fixture(scope="module")
def predictor():
    return make_predictor(window=W, depth=2).requires_grad_(False).eval()


@pytest.fixture(scope="module")
def compiled(predictor):
    return CompiledPlanRollout(predictor)


def _inputs(predictor, batch, cached_frames, seed=0):
    g = torch.Generator().manual_seed(seed)
    cfg = predictor.config
    context = torch.randn(batch, cached_frames + 1, N_TOK, DIM, generator=g)
    past = torch.rand(batch, cached_frames, 4, generator=g) * 2 - 1
    with torch.no_grad():
        cache = predictor.prefill(context, past if cached_frames else None)
    actions = torch.rand(batch, 6, cfg.action_dim, generator=g) * 2 - 1
    goal = torch.randn(batch, N_TOK, DIM, generator=g)
    return context[:, -1], actions, cache, goal


def _check_against_eager(rollout, predictor, latent, actions, cache, goal) -> torch.Tensor:
    """Both kinds of rollout equal the eager ones; returns the eager step costs."""
    with torch.no_grad():
        ref_costs = plan_rollout(predictor, latent, actions, cache, goal=goal)
        ref_final = plan_rollout(predictor, latent, actions, cache)
    torch.testing.assert_close(
        rollout(latent, actions, cache, goal), ref_costs, rtol=1e-5, atol=1e-6
    )
    torch.testing.assert_close(rollout(latent, actions, cache), ref_final, rtol=1e-5, atol=1e-6)
    assert rollout.compiled  # the graphs ran, not the eager fallback
    return ref_costs


@pytest.mark.parametrize("cached_frames", [0, 1, 2])
def test_compiled_rollout_matches_the_eager_one(predictor, compiled, cached_frames):
    _check_against_eager(compiled, predictor, *_inputs(predictor, 5, cached_frames))


def test_compiled_rollout_follows_the_weights(predictor, compiled):
    """The weights are graph inputs, not constants: a change reaches the next call."""
    latent, actions, cache, goal = _inputs(predictor, 5, 2, seed=1)
    before = compiled(latent, actions, cache, goal)
    out_bias = predictor.out_proj.bias
    saved = out_bias.clone()
    with torch.no_grad():
        out_bias.add_(0.5)
        ref = plan_rollout(predictor, latent, actions, cache, goal=goal)
        got = compiled(latent, actions, cache, goal)
        out_bias.copy_(saved)
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(got, before)


def test_compiled_env_gives_the_eager_env_costs_and_plans(predictor):
    eager = JEPAWorldModelEnv(predictor=predictor, candidate_chunk=7)
    fast = JEPAWorldModelEnv(predictor=predictor, candidate_chunk=7, compile_rollout=True)
    state = eager.reset(latent_observation((2,), window=W, tokens=N_TOK, dim=DIM))
    actions = torch.rand(2, 5, 8, 4, generator=torch.Generator().manual_seed(2)) * 2 - 1
    with torch.no_grad():
        torch.testing.assert_close(
            fast.candidate_costs(state, actions),
            eager.candidate_costs(state, actions),
            rtol=1e-5,
            atol=1e-6,
        )
    plans = []
    for env in (eager, fast):
        planner = PolicyPriorMPPIPlanner(
            env, config=MPPIConfig(), generator=torch.Generator().manual_seed(0)
        )
        td = planner(latent_observation((2,), window=W, tokens=N_TOK, dim=DIM, seed=3))
        plans.append((td["action"], td["planner", "plan"], td["planner", "costs"]))
    for got, ref in zip(*plans):
        torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-5)


def test_bad_arguments(predictor, compiled):
    with pytest.raises(TypeError, match="compile_rollout"):
        JEPAWorldModelEnv(predictor=predictor, compile_rollout="yes")
    with pytest.raises(TypeError, match="compile_rollout"):
        JEPAWorldModelEnv(predictor=predictor, compile_rollout=-2)
    with pytest.raises(TypeError, match="FrameCausalPredictor"):
        CompiledPlanRollout(torch.nn.Linear(2, 2))
    with pytest.raises(ValueError, match="steps_per_graph: expected >= 1, found 0"):
        CompiledPlanRollout(predictor, steps_per_graph=0)
    with pytest.raises(TypeError, match="steps_per_graph: expected an int"):
        CompiledPlanRollout(predictor, steps_per_graph=2.0)
    latent, actions, cache, goal = _inputs(predictor, 2, 2)
    too_long = torch.cat((cache, cache), dim=-2)  # 4 cached frames, w - 1 = 2
    with pytest.raises(ValueError, match="at most w-1=2 frames"):
        compiled(latent, actions, too_long, goal)


@pytest.mark.parametrize("window", [1, 2])
def test_short_windows(window):
    """w=1 (no ring: a frame attends to itself) and w=2 (a ring of one frame)."""
    predictor = make_predictor(window=window, depth=1).requires_grad_(False).eval()
    latent, actions, cache, goal = _inputs(predictor, 3, window - 1, seed=4)
    with torch.no_grad():
        ref = plan_rollout(predictor, latent, actions, cache, goal=goal)
    got = CompiledPlanRollout(predictor)(latent, actions, cache, goal)
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-6)


_NO_COMPILER = """
import torch, torch._inductor.config as inductor_config, pytest
from tests.world_model.conftest import make_predictor
from tests.world_model.test_compiled_rollout import W, _inputs
from pijepa_trl.world_model.compiled_rollout import CompiledPlanRollout
from pijepa_trl.world_model.predictor import plan_rollout

inductor_config.cpp.cxx = ("/nonexistent/c++",)
predictor = make_predictor(window=W, depth=1, seed=5).requires_grad_(False).eval()
rollout = CompiledPlanRollout(predictor)
latent, actions, cache, goal = _inputs(predictor, 3, 2, seed=6)
with pytest.warns(RuntimeWarning, match="No working C\\+\\+ compiler"):
    got = rollout(latent, actions, cache, goal)
assert not rollout.compiled
with torch.no_grad():
    ref = plan_rollout(predictor, latent, actions, cache, goal=goal)
torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-6)
print("fell back")
"""


def test_a_failed_compilation_falls_back_to_the_eager_step():
    """No working C++ compiler: one warning, then the eager step, with the same costs.

    In a process of its own: inductor keeps what it learnt about the compiler (its
    vector ISA checks), so a missing compiler here made later tests' graphs fail.
    """
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    proc = subprocess.run(
        [sys.executable, "-c", _NO_COMPILER], capture_output=True, text=True, cwd=root, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "fell back" in proc.stdout


def test_one_graph_serves_every_batch_size_and_both_kinds_of_rollout():
    from torch._dynamo.testing import CompileCounter

    predictor = make_predictor(window=W, depth=1, seed=7).requires_grad_(False).eval()
    counter = CompileCounter()  # a backend that counts the graphs it is given
    rollout = CompiledPlanRollout(predictor, backend=counter)
    for batch, cached in ((4, 2), (9, 2), (1, 1), (6, 0)):
        latent, actions, cache, goal = _inputs(predictor, batch, cached, seed=batch)
        assert rollout(latent, actions, cache, goal).shape == (batch, actions.shape[1])
        assert rollout(latent, actions, cache).shape == latent.shape
    assert counter.frame_count == 1


@pytest.fixture(scope="module")
def shallow():
    return make_predictor(window=W, depth=1, seed=8).requires_grad_(False).eval()


@pytest.fixture(scope="module")
def multi_step(shallow):
    """4-step graphs, compiled once for the module."""
    return CompiledPlanRollout(shallow, steps_per_graph=4)


@pytest.mark.parametrize("cached_frames", [0, 1, 2])
def test_multi_step_graphs_match_the_eager_rollout(shallow, multi_step, cached_frames):
    """4-step graphs on 6-step rollouts: one 4-step call, then two one-step calls; the
    frames made inside a graph and those passed between calls are both attended to."""
    latent, actions, cache, goal = _inputs(shallow, 5, cached_frames, seed=9)
    ref_costs = _check_against_eager(multi_step, shallow, latent, actions, cache, goal)
    # a horizon shorter than a graph runs one-step graphs only
    torch.testing.assert_close(
        multi_step(latent, actions[:, :3], cache, goal), ref_costs[:, :3], rtol=1e-5, atol=1e-6
    )
    assert multi_step.compiled


def test_multi_step_rollouts_use_two_graphs_for_every_batch_size():
    """A k-step graph and the one-step graph of the remainder, whatever the batch,
    the cached frames or the kind of rollout."""
    from torch._dynamo.testing import CompileCounter

    predictor = make_predictor(window=W, depth=1, seed=10).requires_grad_(False).eval()
    counter = CompileCounter()
    rollout = CompiledPlanRollout(predictor, steps_per_graph=4, backend=counter)
    for batch, cached in ((4, 2), (9, 2), (1, 1), (6, 0)):
        latent, actions, cache, goal = _inputs(predictor, batch, cached, seed=batch)
        assert rollout(latent, actions, cache, goal).shape == (batch, actions.shape[1])
        assert rollout(latent, actions, cache).shape == latent.shape
    assert counter.frame_count == 2


def test_an_env_with_multi_step_graphs_gives_the_eager_costs(shallow):
    """``compile_rollout=4``: the env builds 4-step graphs (inductor's cache holds the
    graphs of the test above: the same predictor shapes)."""
    eager = JEPAWorldModelEnv(predictor=shallow)
    fast = JEPAWorldModelEnv(predictor=shallow, compile_rollout=4)
    state = eager.reset(latent_observation((2,), window=W, tokens=N_TOK, dim=DIM, seed=11))
    actions = torch.rand(2, 5, 4, 4, generator=torch.Generator().manual_seed(12)) * 2 - 1
    with torch.no_grad():
        torch.testing.assert_close(
            fast.step_costs(state, actions), eager.step_costs(state, actions), rtol=1e-5, atol=1e-6
        )
    assert fast._compiled.steps_per_graph == 4 and fast._compiled.compiled


def test_many_rollouts_in_one_process_stay_under_dynamos_recompile_limit():
    """Dynamo allows 8 graphs per code object; each rollout compiles its own copy."""
    from torch._dynamo.testing import CompileCounter

    predictor = make_predictor(window=W, depth=1, seed=13).requires_grad_(False).eval()
    latent, actions, cache, goal = _inputs(predictor, 3, 2, seed=14)
    counter = CompileCounter()
    for _ in range(10):
        rollout = CompiledPlanRollout(predictor, steps_per_graph=4, backend=counter)
        assert rollout(latent, actions, cache, goal).shape == (3, actions.shape[1])
    assert counter.frame_count == 20
