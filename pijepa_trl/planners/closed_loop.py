"""Closed-loop control: encode, keep the latent context, plan every step.

:class:`ClosedLoopPlanner` turns any planner of this package (or any module
writing ``keys.ACTION`` and ``keys.PLAN`` from a latent-state TensorDict) into
the policy of a torchrl rollout or collector on a pixel env such as
:class:`pijepa_trl.navworld.NavWorldEnv`. At each step it

1. encodes ``keys.PIXELS`` with the frozen encoder into ``keys.LATENT``;
2. encodes ``keys.GOAL_PIXELS`` into ``keys.GOAL_LATENT`` when an episode starts
   (and reuses it afterwards);
3. updates the context window ``keys.LATENT_CONTEXT`` (*B, w, n, d) and
   ``keys.ACTION_CONTEXT`` (*B, w, A), where ``ACTION_CONTEXT[..., i, :]`` is the
   normalised local action that led to frame i. An episode starts from a
   physically consistent history: the first frame repeated w times with the
   "rest" action (no motion, normalised with the world model's normaliser);
4. calls the planner on a shallow copy holding ``keys.IS_INIT`` (*B, 1) (so that
   ``WarmStartPrior`` knows which rows start afresh); the planner's
   ``keys.ACTION`` and ``("planner", ...)`` diagnostics are copied back.

All state lives in the TensorDict, which torchrl carries from step to step
(root keys survive ``step_mdp``), so the module itself is stateless. An episode
start is recognised by ``step_count == 0`` (NavWorldEnv) when the env has a
step counter, else by ``keys.IS_INIT`` (add torchrl's ``InitTracker`` to the
env), else only by the absence of a context (the first call).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from pijepa_trl import keys
from pijepa_trl.normalization import BoundsNormalizer

#: The no-motion action (dx, dy, sin dpsi, cos dpsi) in physical units.
REST_ACTION = (0.0, 0.0, 0.0, 1.0)


class ClosedLoopPlanner(TensorDictModuleBase):
    """Policy for pixel envs: frozen encoder + latent context + a planner, replanning every step.

    Args:
        planner: e.g. ``PolicyPriorMPPIPlanner(jepa_env, prior=...)``, an
            ``OctoWMBaseline`` or ``OctoBaseline``; it reads the latent state
            written here and writes ``keys.ACTION`` (normalised local frame,
            which is NavWorldEnv's action space when both use the same normaliser).
        encoder: a TensorDictModule ``keys.PIXELS`` (..., H, W, 3) -> ``keys.LATENT`` (..., n, d).
        normalizer: the world model's local-frame normaliser (for the rest action).
        context: w, frames in ``keys.LATENT_CONTEXT`` (the world model's window).
        prepare: optional ``td -> td`` applied before the planner (e.g. a model
            env's ``reset``), its output is what the planner sees.
        step_count_key: the env's step counter, used to detect episode starts.
    """

    def __init__(
        self,
        *,
        planner: TensorDictModuleBase,
        encoder: TensorDictModuleBase,
        normalizer: BoundsNormalizer,
        context: int = 3,
        prepare: Callable[[TensorDictBase], TensorDictBase] | None = None,
        step_count_key="step_count",
    ) -> None:
        super().__init__()
        if not isinstance(context, int) or context < 1:
            raise ValueError(f"context: expected a positive int, found {context!r}")
        if not isinstance(normalizer, BoundsNormalizer) or normalizer.per_step:
            raise ValueError(
                "normalizer: expected the world model's local-frame BoundsNormalizer "
                f"(not per step), found {normalizer!r}"
            )
        self.planner = planner
        self.encoder = encoder
        self.context = context
        self.prepare = prepare
        self.step_count_key = step_count_key
        rest = normalizer.normalize(torch.tensor(REST_ACTION)).values
        self.register_buffer("rest_action", rest, persistent=False)  # (A,)
        self.in_keys = [keys.PIXELS, keys.GOAL_PIXELS]
        self.out_keys = [
            keys.ACTION,
            keys.LATENT,
            keys.GOAL_LATENT,
            keys.LATENT_CONTEXT,
            keys.ACTION_CONTEXT,
            keys.PLAN,
        ]

    def _encode(self, pixels: torch.Tensor, batch: torch.Size) -> torch.Tensor:
        out = self.encoder(TensorDict({keys.PIXELS: pixels}, batch))
        return out.get(keys.LATENT)  # (*B, n, d)

    def episode_start(self, td: TensorDictBase) -> torch.Tensor:
        """(*B,) bool: rows whose episode starts at this step."""
        batch = td.batch_size
        device = td.get(keys.PIXELS).device
        if td.get(keys.LATENT_CONTEXT, None) is None or td.get(keys.PLAN, None) is None:
            return torch.ones(batch, dtype=torch.bool, device=device)
        count = td.get(self.step_count_key, None)
        if count is not None:
            return (count.reshape(*batch, -1) == 0).any(-1)
        flag = td.get(keys.IS_INIT, None)
        if flag is not None:
            return flag.reshape(*batch, -1).any(-1)
        return torch.zeros(batch, dtype=torch.bool, device=device)

    @torch.no_grad()
    def forward(self, td: TensorDictBase) -> TensorDictBase:
        batch = td.batch_size
        start = self.episode_start(td)  # (*B,)
        latent = self._encode(td.get(keys.PIXELS), batch)  # (*B, n, d)
        goal = td.get(keys.GOAL_LATENT, None)
        if goal is None or bool(start.any()):
            fresh_goal = self._encode(td.get(keys.GOAL_PIXELS), batch)
            goal = (
                fresh_goal
                if goal is None
                else torch.where(start[..., None, None], fresh_goal, goal)
            )
        w = self.context
        fresh_ctx = latent.unsqueeze(-3).expand(*batch, w, *latent.shape[-2:])  # (*B, w, n, d)
        rest = self.rest_action.to(latent)
        fresh_act = rest.expand(*batch, w, rest.shape[-1])  # (*B, w, A)
        if bool(start.all()):
            ctx, act = fresh_ctx, fresh_act
        else:
            prev_ctx = td.get(keys.LATENT_CONTEXT)
            prev_act = td.get(keys.ACTION_CONTEXT)
            taken = td.get(keys.PLAN)[..., 0, :].reshape(*batch, 1, -1).to(latent)  # (*B, 1, A)
            ctx = torch.cat((prev_ctx[..., 1:, :, :], latent.unsqueeze(-3)), dim=-3)
            act = torch.cat((prev_act[..., 1:, :], taken), dim=-2)
            ctx = torch.where(start[..., None, None, None], fresh_ctx, ctx)
            act = torch.where(start[..., None, None], fresh_act, act)
        td.set(keys.LATENT, latent)
        td.set(keys.GOAL_LATENT, goal)
        td.set(keys.LATENT_CONTEXT, ctx.contiguous())
        td.set(keys.ACTION_CONTEXT, act.contiguous())
        plan_td = td.copy()  # shallow: the episode-start flag is for the planner only
        plan_td.set(keys.IS_INIT, start[..., None])
        if self.prepare is not None:
            plan_td = self.prepare(plan_td)
        out = self.planner(plan_td)
        if out is not td:
            td.set(keys.ACTION, out.get(keys.ACTION))
            td.set(keys.PLANNER, out.get(keys.PLANNER))
        return td
