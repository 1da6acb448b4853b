"""On a CUDA device (skipped without one): the world-model env, the planners and the benchmark."""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from pijepa_trl import keys
from pijepa_trl.planners import OctoWMBaseline, PolicyPrior, PolicyPriorMPPIPlanner
from pijepa_trl.world_model import JEPAWorldModelEnv
from tests.planners.conftest import latent_observation
from tests.world_model.conftest import make_predictor

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device"),
]
ROOT = Path(__file__).resolve().parents[2]


def _obs(batch, seed=0):
    return latent_observation(batch, window=3, tokens=3, dim=4, seed=seed)


def test_candidate_costs_on_cuda_match_cpu():
    predictor = make_predictor(window=3, depth=2)
    cpu = JEPAWorldModelEnv(predictor=predictor)
    gpu = JEPAWorldModelEnv(predictor=copy.deepcopy(predictor).cuda(), candidate_chunk=None)
    obs = _obs((4,))
    actions = torch.rand(4, 6, 5, 4, generator=torch.Generator().manual_seed(1)) * 2 - 1
    ref = cpu.candidate_costs(cpu.reset(obs), actions)
    out = gpu.candidate_costs(gpu.reset(obs.to("cuda")), actions.cuda())
    assert out.device.type == "cuda"
    torch.testing.assert_close(out.cpu(), ref, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("batch", [(), (3,), (2, 2)])
def test_planner_plans_on_cuda_and_is_seeded(batch):
    env = JEPAWorldModelEnv(predictor=make_predictor(window=3, depth=2).cuda())
    gen = torch.Generator("cuda")
    planner = PolicyPriorMPPIPlanner(env, generator=gen)
    plans = []
    for _ in range(2):
        gen.manual_seed(0)
        td = planner(_obs(batch).to("cuda"))
        plans.append(td[keys.PLAN])
    assert plans[0].device.type == "cuda" and plans[0].shape == (*batch, 8, 4)
    assert torch.isfinite(plans[0]).all() and torch.isfinite(td[keys.PLAN_COSTS]).all()
    assert torch.equal(plans[0], plans[1])


def test_policy_prior_baseline_on_cuda():
    env = JEPAWorldModelEnv(predictor=make_predictor(window=3, depth=2).cuda())
    from pijepa_trl.normalization import BoundsNormalizer

    class ConstantPolicy(torch.nn.Module):
        in_keys = [keys.LATENT_CONTEXT]
        out_keys = [keys.ACTION_CHUNKS]

        def forward(self, td):
            chunks = torch.zeros(*td.batch_size, 4, 8, 4, device=td.device)
            chunks[..., 0] = torch.arange(1, 9, device=td.device) * 0.1  # forward, start frame
            chunks[..., 3] = 1.0  # cos of no turn
            return td.set(keys.ACTION_CHUNKS, chunks)

    norm = BoundsNormalizer(
        low=torch.tensor([0.0, -0.1, -0.2, 0.9]), high=torch.tensor([0.2, 0.1, 0.2, 1.0])
    )
    baseline = OctoWMBaseline(env, prior=PolicyPrior(ConstantPolicy(), normalizer=norm), horizon=8)
    out = baseline(_obs((3,)).to("cuda"))
    assert out[keys.PLAN].device.type == "cuda" and torch.isfinite(out[keys.PLAN_COST]).all()


def test_bench_planner_runs_on_cuda(tmp_path):
    out = tmp_path / "bench.json"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "bench_planner.py"), "--tiny", "--device"]
    cmd += ["cuda", "--repeats", "1", "--warmup", "0", "--episodes", "2", "--json", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert json.loads(out.read_text())["setup"]["device"] == "cuda"
