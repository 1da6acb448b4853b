import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs
from torchrl.modules import CEMPlanner, MPPIPlanner, ValueOperator
from torchrl.objectives.value import TDLambdaEstimator

from pijepa_trl import keys
from pijepa_trl.world_model import JEPAWorldModelEnv
from tests.world_model.conftest import make_predictor

BATCHES = [(), (3,), (2, 3)]


def _obs(batch, w=3, n=3, d=4, seed=0, with_actions=True):
    g = torch.Generator().manual_seed(seed)
    td = TensorDict(
        {
            keys.LATENT_CONTEXT: torch.randn(*batch, w, n, d, generator=g),
            keys.GOAL_LATENT: torch.randn(*batch, n, d, generator=g),
        },
        batch,
    )
    if with_actions:
        td[keys.ACTION_CONTEXT] = torch.rand(*batch, w, 4, generator=g) * 2 - 1
    return td


def _rollout_rewards(env, state, actions):
    """Rewards (*B, N, H) of ``env.rollout`` from ``state`` expanded to the N candidates (*B, N, H, A)."""
    N, H = actions.shape[-3:-1]
    expanded = state.unsqueeze(-1).expand(*state.batch_size, N).clone()
    step = iter(range(H))
    out = env.rollout(
        H,
        lambda tensordict: tensordict.set(keys.ACTION, actions[..., next(step), :]),
        auto_reset=False,
        tensordict=expanded,
    )
    return out["next", keys.REWARD][..., 0]


@pytest.fixture
def env():
    return JEPAWorldModelEnv(predictor=make_predictor(window=3, depth=2))


@pytest.mark.parametrize("batch", BATCHES)
def test_check_env_specs(env, batch):
    check_env_specs(env, tensordict=env.reset(_obs(batch)))


@pytest.mark.parametrize("batch", BATCHES)
def test_rollout_with_a_policy(env, batch):
    td = env.reset(_obs(batch))

    def policy(tensordict):
        return tensordict.set(keys.ACTION, torch.full((*tensordict.batch_size, 4), 0.3))

    out = env.rollout(4, policy, auto_reset=False, tensordict=td)
    assert out.batch_size == (*batch, 4)
    assert out["next", keys.REWARD].shape == (*batch, 4, 1)
    assert (out["next", keys.REWARD] <= 0).all()


@pytest.mark.parametrize("batch", BATCHES)
def test_step_equals_predictor_called_directly(env, batch):
    obs = _obs(batch)
    td = env.reset(obs)
    action = torch.rand(*batch, 4) * 2 - 1
    nxt = env.step(td.set(keys.ACTION, action))["next"]
    pred = env.predictor
    acts = torch.cat((obs[keys.ACTION_CONTEXT][..., 1:, :], action[..., None, :]), dim=-2)
    direct = pred.predict(obs[keys.LATENT_CONTEXT], acts)
    torch.testing.assert_close(
        nxt[keys.LATENT_CONTEXT][..., -1, :, :], direct, rtol=1e-5, atol=1e-5
    )
    torch.testing.assert_close(
        nxt[keys.LATENT_CONTEXT][..., :-1, :, :], obs[keys.LATENT_CONTEXT][..., 1:, :, :]
    )
    torch.testing.assert_close(nxt[keys.ACTION_CONTEXT][..., -1, :], action)
    cost = (direct - obs[keys.GOAL_LATENT]).square().sum(-1).mean(-1, keepdim=True)
    torch.testing.assert_close(nxt[keys.REWARD], -cost)


@pytest.mark.parametrize("batch", BATCHES)
def test_candidate_costs_equal_env_rollout_and_predictor_rollout(env, batch):
    obs = _obs(batch)
    state = env.reset(obs)
    N, H = 5, 4
    actions = torch.rand(*batch, N, H, 4) * 2 - 1
    costs = env.candidate_costs(state, actions)
    assert costs.shape == (*batch, N)
    rewards = _rollout_rewards(env, state, actions)  # env.rollout with the same actions
    torch.testing.assert_close(costs, -rewards[..., -1], rtol=1e-5, atol=1e-5)
    # and the predictor's own rollout from the context
    lc = obs[keys.LATENT_CONTEXT].unsqueeze(-4).expand(*batch, N, 3, 3, 4)
    past = obs[keys.ACTION_CONTEXT][..., 1:, :].unsqueeze(-3).expand(*batch, N, 2, 4)
    final = env.predictor.rollout(lc, actions, past_actions=past)[..., -1, :, :]
    goal = obs[keys.GOAL_LATENT].unsqueeze(-3)
    torch.testing.assert_close(
        costs, (final - goal).square().sum(-1).mean(-1), rtol=1e-5, atol=1e-5
    )


@pytest.mark.parametrize("batch", [(), (2, 3)])
@pytest.mark.parametrize("fast", [True, False])
def test_min_plan_cost_is_the_best_step_of_the_env_rollout(batch, fast):
    """plan_cost="min": minus the largest reward of the rollout; "terminal": the last one."""
    predictor = make_predictor(window=3, depth=2)
    env = JEPAWorldModelEnv(predictor=predictor, plan_cost="min", fast_rollout=fast)
    state = env.reset(_obs(batch))
    N, H = 5, 4
    actions = torch.rand(*batch, N, H, 4, generator=torch.Generator().manual_seed(3)) * 2 - 1
    rewards = _rollout_rewards(env, state, actions)  # (*B, N, H)
    torch.testing.assert_close(env.step_costs(state, actions), -rewards, rtol=1e-5, atol=1e-5)
    got = env.candidate_costs(state, actions)
    torch.testing.assert_close(got, -rewards.max(-1).values, rtol=1e-5, atol=1e-5)
    terminal = JEPAWorldModelEnv(predictor=predictor).candidate_costs(state, actions)
    torch.testing.assert_close(terminal, -rewards[..., -1], rtol=1e-5, atol=1e-5)
    assert bool((got <= terminal + 1e-6).all())


@pytest.mark.parametrize("plan_cost", ["terminal", "min"])
def test_inference_rollout_gives_ordinary_tensors_bit_for_bit(plan_cost, monkeypatch):
    """The eager fast path runs in inference mode; what it returns is an ordinary tensor
    (callers may write into it), equal bit for bit to the same rollout under no_grad alone."""
    import contextlib

    import pijepa_trl.world_model.env as env_module

    env = JEPAWorldModelEnv(predictor=make_predictor(window=3, depth=2), plan_cost=plan_cost)
    state = env.reset(_obs((2,)))
    actions = torch.rand(2, 5, 4, 4, generator=torch.Generator().manual_seed(2)) * 2 - 1
    with torch.no_grad():
        costs = env.candidate_costs(state, actions)
        latents = env.final_latents(state, actions)
    for out in (costs, latents):
        assert not out.is_inference()
        out.add_(0.0)  # in place, outside inference mode: allowed on an ordinary tensor
    monkeypatch.setattr(
        env_module.torch, "inference_mode", lambda mode=True: contextlib.nullcontext()
    )
    with torch.no_grad():
        assert torch.equal(env.candidate_costs(state, actions), costs)
        assert torch.equal(env.final_latents(state, actions), latents)


def test_bad_plan_cost():
    with pytest.raises(ValueError, match="plan_cost: expected one of"):
        JEPAWorldModelEnv(predictor=make_predictor(window=3, depth=2), plan_cost="sum")


@pytest.mark.parametrize("chunk", [1, 4, 7, None])
def test_candidate_costs_do_not_depend_on_the_chunk_size(chunk):
    predictor = make_predictor(window=3, depth=2)
    whole = JEPAWorldModelEnv(predictor=predictor, candidate_chunk=None)
    chunked = JEPAWorldModelEnv(predictor=predictor, candidate_chunk=chunk)
    state = whole.reset(_obs((2, 3)))
    actions = torch.rand(2, 3, 5, 4, 4, generator=torch.Generator().manual_seed(1)) * 2 - 1
    torch.testing.assert_close(
        chunked.candidate_costs(state, actions), whole.candidate_costs(state, actions)
    )


@pytest.mark.parametrize("chunk", [0, -3, 2.5])
def test_bad_candidate_chunk(chunk):
    with pytest.raises(ValueError, match="candidate_chunk"):
        JEPAWorldModelEnv(predictor=make_predictor(window=3, depth=2), candidate_chunk=chunk)


@pytest.mark.parametrize("batch", [(), (2,)])
def test_torchrl_planners_run_unchanged(env, batch):
    td = env.reset(_obs(batch))
    torch.manual_seed(0)
    cem = CEMPlanner(env, planning_horizon=3, optim_steps=2, num_candidates=6, top_k=2)
    assert cem(td.clone())[keys.ACTION].shape == (*batch, 4)
    value = ValueOperator(lambda z: torch.zeros(*z.shape[:-2], 1), in_keys=[keys.GOAL_LATENT])
    adv = TDLambdaEstimator(gamma=0.99, lmbda=0.95, value_network=value)
    mppi = MPPIPlanner(
        env, adv, temperature=1.0, planning_horizon=3, optim_steps=2, num_candidates=6, top_k=2
    )
    action = mppi(td.clone())[keys.ACTION]
    assert action.shape == (*batch, 4) and torch.isfinite(action).all()
    out = env.rollout(2, cem, auto_reset=False, tensordict=td)
    assert out.batch_size == (*batch, 2)


def test_bad_inputs(env):
    with pytest.raises(ValueError, match="never invents a state"):
        env.reset()
    with pytest.raises(ValueError, match=r"latent_context: expected shape \(2, 3, 3, 4\)"):
        obs = _obs((2,))
        obs[keys.LATENT_CONTEXT] = torch.randn(2, 3, 5, 4)
        env.reset(obs)
    with pytest.raises(ValueError, match="action_context"):
        env.reset(_obs((2,), with_actions=False))
    zeros_env = JEPAWorldModelEnv(predictor=env.predictor, missing_action_context="zeros")
    assert (zeros_env.reset(_obs((2,), with_actions=False))[keys.ACTION_CONTEXT] == 0).all()
    td = env.reset(_obs((2,)))
    with pytest.raises(ValueError, match="NaN"):
        env.step(td.set(keys.ACTION, torch.full((2, 4), float("nan"))))
    with pytest.raises(ValueError, match="NaN"):
        env.candidate_costs(td, torch.full((2, 3, 2, 4), float("nan")))
    with pytest.raises(ValueError, match=r"\(\*B, N, H, A\)"):
        env.candidate_costs(td, torch.zeros(3, 2, 4))
