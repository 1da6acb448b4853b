"""``JEPAWorldModelEnv``: the JEPA world model as a stateless TorchRL model-based env."""

from __future__ import annotations

import typing
from collections import deque
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase

from pijepa_trl import keys
from pijepa_trl.checks import check_finite
from pijepa_trl.world_model.compiled_rollout import CompiledPlanRollout
from pijepa_trl.world_model.predictor import FrameCausalPredictor, goal_cost

#: What ``reset`` does when the observation has no ``action_context``.
MISSING_ACTION_CONTEXT = ("error", "zeros")
#: How :meth:`JEPAWorldModelEnv.candidate_costs` scores a candidate: the latent distance to
#: the goal after its last step (the paper's eq. plan_cost), or the smallest over its steps.
PlanCost = Literal["terminal", "min"]
PLAN_COSTS: tuple[str, ...] = typing.get_args(PlanCost)


class JEPAWorldModelEnv(ModelBasedEnvBase):
    """The predictor P_psi as a torchrl env over latent states, with a goal.

    ``batch_size=[]`` and not batch-locked: every entry carries its own batch
    dims ``*B`` and the planners may expand candidates freely. The whole state
    lives in the TensorDict:

    * ``latent_context`` (*B, w, n, d): the last w frames' latent tokens (oldest first);
    * ``action_context`` (*B, w, A): the actions that LED TO those frames
      (``action_context[..., j, :]`` was taken at the frame before frame j; the
      first is unused by the predictor, it is kept for a fixed-size window);
    * ``goal_latent`` (*B, n, d): the encoded goal frame;
    * ``wm_cache`` (*B, depth, 2, heads, (w-1)*n, head_dim): the predictor's KV
      cache of the first w-1 context frames, written by ``reset``/``step``.

    ``step`` reads ``action`` (*B, A) (normalised local frame, in [-1, 1]),
    predicts the next frame from the last context frame and the cache (so it
    equals :meth:`FrameCausalPredictor.step` and, after ``reset``,
    :meth:`FrameCausalPredictor.predict` on the context), slides the windows,
    and gives ``reward = -(1/n) sum_i ||z_hat_i - z_g,i||^2`` (*B, 1): minus the
    paper's planning cost, so torchrl's planners run on it unchanged, and the
    reward of the last step is minus eq. plan_cost. ``done`` is always False.

    ``reset(obs)`` never invents a state: ``obs`` must hold ``latent_context``
    (*B, w, n, d) and ``goal_latent`` (*B, n, d), and ``action_context``
    (*B, w, A) unless the env was built with ``missing_action_context="zeros"``
    (then unknown past actions are zeros, i.e. mid-range normalised actions; a
    documented approximation, off by default).

    :meth:`candidate_costs` is the planners' fast path: the costs of (*B, N, H, A)
    candidates in one batched KV-cached rollout; ``plan_cost`` says which.

    Steps run in the caller's grad mode (a differentiable rollout is possible);
    for planning, freeze the predictor (``requires_grad_(False)``) or plan under
    ``torch.no_grad()``, since torchrl's planners do neither.

    Args:
        predictor: a trained :class:`FrameCausalPredictor` (its window is w).
        missing_action_context: "error" (default) or "zeros".
        device: device of the env (defaults to the predictor's).
        candidate_chunk: most candidates :meth:`candidate_costs` rolls out in one
            batch (None: all at once). On CPU, larger batches spill the caches:
            per candidate, 64 at a time was the fastest measured (1271 us for an
            8-step rollout, against 1404 us for 256 and 1492 us for 1024). On
            a GPU, pass None.
        fast_rollout: score candidates with the predictor's inference rollout
            (:meth:`FrameCausalPredictor.final_prediction`: ring-buffer KV cache,
            modulation of all steps at once; default) whenever no gradient is
            needed, in ``torch.inference_mode`` (less dispatch per op; the costs and
            latents it returns are ordinary tensors); False always runs the per-step
            autograd rollout (:meth:`FrameCausalPredictor.iter_rollout`). Costs agree
            within 1e-5 (relative) and plans within 1e-5 (tested).
        compile_rollout: run that inference rollout through ``torch.compile``'d graphs
            (:class:`~pijepa_trl.world_model.compiled_rollout.CompiledPlanRollout`), costs
            within 1e-5 relative of the eager rollout (tested). True (or 1): one-step
            graphs, about 1.5x faster on a CPU, the first call compiling for 12-22 s on 2
            cores (3-4 s once inductor's on-disk cache holds the graph). An int k > 1:
            k-step graphs (k = the plan's H: an MPPI stage 1.6-1.8x faster than eager,
            compiled in 1-2 minutes, about 11 s from the disk cache). False (default):
            eager.
        plan_cost: "terminal" (default): the paper's eq. plan_cost, the latent distance
            to the goal after the H-th action, where the open-loop protocol scores the
            plan. "min": the smallest distance over the H predicted frames, for
            control that succeeds when the robot *reaches* the goal at any step (the
            closed loop): replanning every step with the terminal cost asks for the
            goal H steps ahead, always, however close it already is.

    Example:
        >>> from pijepa_trl.world_model import PredictorConfig
        >>> cfg = PredictorConfig(num_tokens=2, token_dim=4, width=8, depth=1, heads=2, window=2, action_hidden=8)
        >>> env = JEPAWorldModelEnv(predictor=FrameCausalPredictor(config=cfg))
        >>> obs = TensorDict({"latent_context": torch.randn(5, 2, 2, 4), "action_context": torch.zeros(5, 2, 4),
        ...                   "goal_latent": torch.randn(5, 2, 4)}, [5])
        >>> td = env.reset(obs)
        >>> env.rollout(3, auto_reset=False, tensordict=td)["next", "reward"].shape
        torch.Size([5, 3, 1])
        >>> env.candidate_costs(td, torch.zeros(5, 7, 3, 4)).shape
        torch.Size([5, 7])
    """

    def __init__(
        self,
        *,
        predictor: FrameCausalPredictor,
        missing_action_context: str = "error",
        device: torch.device | str | None = None,
        candidate_chunk: int | None = 64,
        fast_rollout: bool = True,
        plan_cost: PlanCost = "terminal",
        compile_rollout: bool | int = False,
    ) -> None:
        if not isinstance(predictor, FrameCausalPredictor):
            raise TypeError(
                f"predictor: expected a FrameCausalPredictor, found {type(predictor).__name__}"
            )
        if missing_action_context not in MISSING_ACTION_CONTEXT:
            raise ValueError(
                f"missing_action_context: expected one of {MISSING_ACTION_CONTEXT}, found {missing_action_context!r}"
            )
        if device is None:
            device = next(predictor.parameters()).device
        super().__init__(predictor, device=device, batch_size=torch.Size([]))
        if candidate_chunk is not None and (
            not isinstance(candidate_chunk, int) or candidate_chunk < 1
        ):
            raise ValueError(
                f"candidate_chunk: expected None or a positive int, found {candidate_chunk!r}"
            )
        self.missing_action_context = missing_action_context
        self.candidate_chunk = candidate_chunk
        if not isinstance(fast_rollout, bool):
            raise TypeError(f"fast_rollout: expected a bool, found {fast_rollout!r}")
        self.fast_rollout = fast_rollout
        if not isinstance(compile_rollout, int) or compile_rollout < 0:
            raise TypeError(
                f"compile_rollout: expected a bool or a number of steps per graph >= 1, "
                f"found {compile_rollout!r}"
            )
        self.compile_rollout = compile_rollout
        self._compiled: CompiledPlanRollout | None = None
        if plan_cost not in PLAN_COSTS:
            raise ValueError(f"plan_cost: expected one of {PLAN_COSTS}, found {plan_cost!r}")
        self.plan_cost = plan_cost
        cfg = predictor.config
        w, n, d, A = cfg.window, cfg.num_tokens, cfg.token_dim, cfg.action_dim
        state = Composite(
            {
                keys.LATENT_CONTEXT: Unbounded((w, n, d)),
                keys.ACTION_CONTEXT: Unbounded((w, A)),
                keys.GOAL_LATENT: Unbounded((n, d)),
                keys.WM_CACHE: Unbounded(cfg.cache_shape),
            },
            device=self.device,
        )
        self.observation_spec = state
        self.state_spec = state.clone()
        self.action_spec = Bounded(-1.0, 1.0, (A,), device=self.device)
        self.reward_spec = Unbounded((1,), device=self.device)
        self.done_spec = Composite(
            {
                keys.DONE: Categorical(2, (1,), dtype=torch.bool, device=self.device),
                keys.TERMINATED: Categorical(2, (1,), dtype=torch.bool, device=self.device),
            },
            device=self.device,
        )

    @property
    def predictor(self) -> FrameCausalPredictor:
        """The wrapped predictor."""
        return self.world_model

    # ---------------------------------------------------------------- checks
    def _get(
        self, td: TensorDictBase, key: str, trailing: tuple[int, ...], layout: str
    ) -> torch.Tensor:
        if key not in td.keys():  # noqa: SIM118 (TensorDict.__contains__ is not key lookup)
            raise ValueError(
                f"expected {key!r} {layout} in the TensorDict, found keys {sorted(map(str, td.keys()))}"
            )
        x = td.get(key)
        batch = tuple(td.batch_size)
        if tuple(x.shape) != (*batch, *trailing):
            raise ValueError(
                f"{key}: expected shape {(*batch, *trailing)} {layout}, found {tuple(x.shape)}"
            )
        check_finite(x, key)
        return x

    # ---------------------------------------------------------------- env API
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        cfg = self.predictor.config
        w, n, d, A = cfg.window, cfg.num_tokens, cfg.token_dim, cfg.action_dim
        if tensordict is None or keys.LATENT_CONTEXT not in tensordict.keys():  # noqa: SIM118
            raise ValueError(
                "JEPAWorldModelEnv.reset: expected an observation TensorDict with "
                f"{keys.LATENT_CONTEXT!r} (*B, w={w}, n={n}, d={d}), {keys.GOAL_LATENT!r} (*B, n, d) "
                f"and {keys.ACTION_CONTEXT!r} (*B, w, A={A}); it never invents a state"
            )
        batch = tensordict.batch_size
        lc = self._get(tensordict, keys.LATENT_CONTEXT, (w, n, d), "(*B, w, n, d)").to(self.device)
        goal = self._get(tensordict, keys.GOAL_LATENT, (n, d), "(*B, n, d)").to(self.device)
        if keys.ACTION_CONTEXT in tensordict.keys():  # noqa: SIM118
            ac = self._get(tensordict, keys.ACTION_CONTEXT, (w, A), "(*B, w, A)").to(self.device)
        elif self.missing_action_context == "zeros":
            ac = lc.new_zeros(*batch, w, A)
        else:
            raise ValueError(
                f"JEPAWorldModelEnv.reset: expected {keys.ACTION_CONTEXT!r} (*B, w={w}, A={A}) (the actions that "
                "led to the context frames); pass it, or build the env with missing_action_context='zeros'"
            )
        flat_lc = lc.reshape(-1, w, n, d)  # (B, w, n, d)
        flat_ac = ac.reshape(-1, w, A)  # (B, w, A)
        # Frame j < w-1 was followed by action_context[j + 1]: those are the actions taken at the cached frames.
        cache = self.predictor.prefill(flat_lc, flat_ac[:, 1:])  # (B, depth, 2, h, (w-1)*n, Dh)
        return TensorDict(
            {
                keys.LATENT_CONTEXT: lc,
                keys.ACTION_CONTEXT: ac,
                keys.GOAL_LATENT: goal,
                keys.WM_CACHE: cache.reshape(*batch, *cache.shape[1:]),
                keys.DONE: torch.zeros(*batch, 1, dtype=torch.bool, device=self.device),
                keys.TERMINATED: torch.zeros(*batch, 1, dtype=torch.bool, device=self.device),
            },
            batch,
            device=self.device,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        cfg = self.predictor.config
        w, n, d, A = cfg.window, cfg.num_tokens, cfg.token_dim, cfg.action_dim
        batch = tensordict.batch_size
        action = self._get(tensordict, self.action_key, (A,), "(*B, A) normalised local action")
        lc = tensordict.get(keys.LATENT_CONTEXT)  # (*B, w, n, d)
        ac = tensordict.get(keys.ACTION_CONTEXT)  # (*B, w, A)
        goal = tensordict.get(keys.GOAL_LATENT)  # (*B, n, d)
        cache = self._get(
            tensordict, keys.WM_CACHE, cfg.cache_shape, "(*B, depth, 2, heads, (w-1)*n, Dh)"
        )
        pred, new_cache = self.predictor.step(
            lc.reshape(-1, w, n, d)[:, -1],
            action.reshape(-1, A),
            cache.reshape(-1, *cfg.cache_shape),
        )  # (B, n, d), (B, depth, 2, h, (w-1)*n, Dh)
        pred = pred.reshape(*batch, n, d)
        reward = (
            -(pred - goal).square().sum(-1).mean(-1, keepdim=True)
        )  # (*B, 1): -(1/n) sum_i ||.||^2
        done = torch.zeros(*batch, 1, dtype=torch.bool, device=pred.device)
        return TensorDict(
            {
                keys.LATENT_CONTEXT: torch.cat((lc[..., 1:, :, :], pred[..., None, :, :]), dim=-3),
                keys.ACTION_CONTEXT: torch.cat((ac[..., 1:, :], action[..., None, :]), dim=-2),
                keys.GOAL_LATENT: goal,
                keys.WM_CACHE: new_cache.reshape(*batch, *cfg.cache_shape),
                keys.REWARD: reward,
                keys.DONE: done,
                keys.TERMINATED: done.clone(),
            },
            batch,
            device=pred.device,
        )

    def _set_seed(self, seed: int | None) -> None:
        return None  # deterministic: nothing to seed

    # ---------------------------------------------------------------- planner fast path
    def _needs_grad(self, *tensors: torch.Tensor) -> bool:
        """Whether a rollout from these inputs would be differentiated (then the autograd path runs)."""
        return any(t.requires_grad for t in tensors) or any(
            p.requires_grad for p in self.predictor.parameters()
        )

    def final_latents(self, state: TensorDictBase, actions: torch.Tensor) -> torch.Tensor:
        """Predicted latents (*B, N, n, d) after the H actions of each candidate (*B, N, H, A)."""
        return self._rollout(state, actions)

    def step_costs(self, state: TensorDictBase, actions: torch.Tensor) -> torch.Tensor:
        """(*B, N, H): eq. plan_cost after each of the H actions of each candidate (*B, N, H, A),
        i.e. minus the rewards of ``env.rollout`` with the same actions."""
        n, d = self.predictor.config.num_tokens, self.predictor.config.token_dim
        goal = self._get(state, keys.GOAL_LATENT, (n, d), "(*B, n, d)")
        return self._rollout(state, actions, goal=goal.reshape(-1, n, d))

    def _rollout(
        self, state: TensorDictBase, actions: torch.Tensor, goal: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Final latents (*B, N, n, d), or with ``goal`` (B, n, d) the step costs (*B, N, H)."""
        cfg = self.predictor.config
        w, n, d, A = cfg.window, cfg.num_tokens, cfg.token_dim, cfg.action_dim
        batch = tuple(state.batch_size)
        if (
            actions.ndim != len(batch) + 3
            or tuple(actions.shape[: len(batch)]) != batch
            or actions.shape[-1] != A
        ):
            raise ValueError(
                f"actions: expected shape (*B, N, H, A) with *B={batch} and A={A}, found {tuple(actions.shape)}"
            )
        check_finite(actions, "actions")
        N, H = actions.shape[-3], actions.shape[-2]
        if H < 1 or N < 1:
            raise ValueError(
                f"actions: expected at least one candidate and one step, found shape {tuple(actions.shape)}"
            )
        lc = self._get(state, keys.LATENT_CONTEXT, (w, n, d), "(*B, w, n, d)")
        cache = self._get(
            state, keys.WM_CACHE, cfg.cache_shape, "(*B, depth, 2, heads, (w-1)*n, Dh)"
        )
        last = lc[..., -1, :, :].reshape(-1, n, d)  # (B, n, d) one per episode
        cache = cache.reshape(-1, *cfg.cache_shape)  # (B, depth, 2, h, (w-1)*n, Dh)
        actions = actions.reshape(-1, H, A)  # (B*N, H, A), candidate r of episode r // N
        rows = actions.shape[0] if self.candidate_chunk is None else self.candidate_chunk
        fast = self.fast_rollout and not (
            torch.is_grad_enabled() and self._needs_grad(actions, lc, cache)
        )
        # The eager inference rollout runs in inference mode: the same arithmetic, bit for bit,
        # with less dispatch per op (no version counters, no autograd keys): 7% of a rollout
        # of 36 candidates, 14% of one candidate's. torch.cat below, outside it, turns the
        # chunks back into ordinary tensors.
        with torch.inference_mode(fast and not self.compile_rollout):
            outs = self._rollout_chunks(last, cache, actions, goal, N, rows, fast)
        tail = (H,) if goal is not None else (n, d)
        return torch.cat(outs).reshape(*batch, N, *tail)

    def _rollout_chunks(self, last, cache, actions, goal, N: int, rows: int, fast: bool) -> list:
        """The rollout of each chunk of ``rows`` candidates: final latents or step costs."""
        outs = []
        for i in range(0, actions.shape[0], rows):  # chunks of candidates: same result, less memory
            part = slice(i, i + rows)
            episode = torch.arange(i, min(i + rows, actions.shape[0]), device=actions.device) // N
            # each chunk copies only its own rows of the episodes' context and cache
            z, c = last.index_select(0, episode), cache.index_select(0, episode)
            g = None if goal is None else goal.index_select(0, episode)
            if fast and self.compile_rollout:
                outs.append(self._compiled_rollout(z, actions[part], c, g))
            elif fast:  # the inference rollout: same result, ring-buffer KV cache
                if g is None:
                    outs.append(self.predictor.final_prediction(z, actions[part], c))
                else:
                    outs.append(self.predictor.plan_step_costs(z, actions[part], c, g))
            elif g is None:  # autograd through the rollout
                (z,) = deque(self.predictor.iter_rollout(z, actions[part], c), maxlen=1)
                outs.append(z)  # the last prediction (rows, n, d)
            else:
                steps = self.predictor.iter_rollout(z, actions[part], c)
                outs.append(torch.stack([goal_cost(p, g) for p in steps], 1))
        return outs

    def _compiled_rollout(self, *args) -> torch.Tensor:
        if self._compiled is None:  # built on first use: compiling costs seconds
            steps = int(self.compile_rollout)  # True: one-step graphs
            self._compiled = CompiledPlanRollout(self.predictor, steps_per_graph=steps)
        return self._compiled(*args)

    def candidate_costs(self, state: TensorDictBase, actions: torch.Tensor) -> torch.Tensor:
        """Eq. plan_cost (*B, N): ``(1/n) sum_i ||z_hat_{t+H,i} - z_g,i||^2`` for candidates (*B, N, H, A).

        ``state`` is a TensorDict written by :meth:`reset` (or a later step);
        ``actions`` are normalised local-frame actions. One batched KV-cached
        rollout; equal to minus the last reward of ``env.rollout`` with the same
        actions ("terminal"), or to minus the largest of its H rewards ("min").
        Runs in the caller's grad mode (planners call it under no_grad); the eager
        inference rollout itself runs in inference mode.
        """
        if self.plan_cost == "min":
            return self.step_costs(state, actions).min(-1).values  # (*B, N)
        n, d = self.predictor.config.num_tokens, self.predictor.config.token_dim
        goal = self._get(state, keys.GOAL_LATENT, (n, d), "(*B, n, d)")
        final = self.final_latents(state, actions)  # (*B, N, n, d)
        return goal_cost(final, goal.unsqueeze(-3))  # (*B, N)
