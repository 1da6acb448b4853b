"""``NavWorldEnv``: a batched TorchRL environment for closed-loop NavWorld navigation.

Each batch element holds a *task*: a world, a start pose, a goal pose (the
pose the expert reaches ``horizon`` steps later) and the instruction the
expert followed. Observations are the egocentric view, the goal view, the
instruction (a string per element), the pose and the goal pose. Actions are
world-model local actions ``(dx, dy, sin dpsi, cos dpsi)`` normalised to
[-1, 1] by the :class:`~pijepa_trl.normalization.BoundsNormalizer` given to
the constructor (the dataset's local-frame statistics); without one, the
robot's kinematic limits give the bounds (:func:`kinematic_action_normalizer`). An element succeeds
when it is within ``success_radius`` of the goal position and
``success_heading_deg`` of its heading; it is truncated after ``max_steps``.

Reward per step: the decrease of the distance to the goal (m), plus 1 on success.

With ``context_frames=w`` the env also keeps a frame history for world models:
``keys.PIXELS_CONTEXT`` (B, w, H, W, 3), the current frame last (at reset, the
expert's own frames before the start; frames before the episode repeat its
first frame) and ``keys.ACTION_CONTEXT`` (B, w, 4), the normalised local
actions that led to each context frame, from the motion actually realised
(after collisions and clipping; zeros before the episode).

Example:
    >>> from torchrl.envs.utils import check_env_specs
    >>> env = NavWorldEnv(batch_size=[2], config=NavWorldEnvConfig(resolution=32, world_pool=2))
    >>> check_env_specs(env, seed=0)
    >>> td = env.rollout(3, env.expert_policy())
    >>> td["next", "pixels"].shape
    torch.Size([2, 3, 32, 32, 3])
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import NonTensorStack, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

from pijepa_trl import keys
from pijepa_trl.geometry import poses_to_actions
from pijepa_trl.navworld.expert import ExpertConfig, feasible_segments, prefix_poses, sample_start
from pijepa_trl.navworld.generator import GeneratorConfig, plan_world, world_seed
from pijepa_trl.navworld.instructions import paraphrases
from pijepa_trl.navworld.renderer import Renderer, RendererConfig
from pijepa_trl.navworld.robot import METRES_PER_STEP, local_action, move, wrap
from pijepa_trl.navworld.world import World, WorldConfig, make_world
from pijepa_trl.normalization import BoundsNormalizer

#: Extra observation keys of this env.
STEP_COUNT = "step_count"  # (B, 1) int64 steps since reset
GOAL_DISTANCE = "goal_distance"  # (B, 1) float32 metres to the goal position
SUCCESS = "success"  # (B, 1) bool


@dataclass
class NavWorldEnvConfig:
    """Task distribution and success criteria of :class:`NavWorldEnv`."""

    resolution: int = 64
    """Image side in pixels."""
    fov_deg: float = 90.0
    """Camera horizontal field of view."""
    supersample: int = 1
    """Rays per pixel side of the renderer (:class:`RendererConfig`.supersample)."""
    horizon: int = 8
    """The goal is the expert's pose this many steps after the start."""
    max_steps: int = 16
    """Steps before truncation."""
    success_radius: float = 0.3
    """Success: within this distance (m) of the goal position..."""
    success_heading_deg: float = 20.0
    """...and this heading error (degrees)."""
    split: str = "val"
    """Worlds of this split (``"train"`` or ``"val"``, as the generator numbers them)."""
    dataset_seed: int = 0
    """Generator seed whose worlds are used (``world_seed(dataset_seed, split, i)``)."""
    world_pool: int = 16
    """Number of distinct worlds tasks are drawn from."""
    max_step_length: float = 0.5
    """Displacements longer than this (m) are shortened."""
    behaviours: tuple[str, ...] | None = None
    """Restrict tasks to these behaviours (None: all)."""
    context_frames: int = 0
    """If w > 0, also observe ``keys.PIXELS_CONTEXT`` (B, w, H, W, 3), the last w frames
    (current last; at reset the expert's frames before the start), and ``keys.ACTION_CONTEXT``
    (B, w, 4), the normalised local actions that led to them (zeros before the episode)."""

    def __post_init__(self) -> None:
        self.renderer_config()  # validates the camera
        if not 1 <= self.horizon <= ExpertConfig().segment_steps:
            raise ValueError(
                f"horizon: expected in [1, {ExpertConfig().segment_steps}], found {self.horizon}"
            )
        if self.max_steps < 1:
            raise ValueError(f"max_steps: expected >= 1, found {self.max_steps}")
        if self.success_radius <= 0 or self.success_heading_deg <= 0:
            raise ValueError(
                f"success_radius and success_heading_deg must be > 0, found "
                f"{self.success_radius} and {self.success_heading_deg}"
            )
        if self.split not in ("train", "val"):
            raise ValueError(f"split: expected 'train' or 'val', found {self.split!r}")
        if self.world_pool < 1:
            raise ValueError(f"world_pool: expected >= 1, found {self.world_pool}")
        if not 0 <= self.context_frames <= ExpertConfig().prefix_steps + 1:
            raise ValueError(
                f"context_frames: expected in [0, {ExpertConfig().prefix_steps + 1}], found {self.context_frames}"
            )
        if self.max_step_length <= 0:
            raise ValueError(f"max_step_length: expected > 0, found {self.max_step_length}")

    def renderer_config(self) -> RendererConfig:
        """The camera the env renders with."""
        return RendererConfig(
            resolution=self.resolution, fov_deg=self.fov_deg, supersample=self.supersample
        )


@dataclass
class _Task:
    world: World
    reference: np.ndarray  # (H+1, 3) expert poses, start to goal
    history: np.ndarray  # (w+1, 3) expert poses before and at the start (NaN where none)
    behaviour: str
    instruction: str


def expert_action_normalizer(
    *, episodes: int = 192, seed: int = 0, world: WorldConfig | None = None
) -> BoundsNormalizer:
    """Local-frame action statistics of expert trajectories (train worlds, nothing rendered).

    Equal to what ``fit_action_normalizer(store, frame="local")`` gives on a generated
    dataset up to sampling noise; handy when no dataset is at hand.
    """
    config = GeneratorConfig(episodes=max(episodes, 1), seed=seed, world=world or WorldConfig())
    per_world = config.episodes_per_world
    poses = []
    n = config.split_sizes()["train"] or 1
    for i in range(math.ceil(n / per_world)):
        w = make_world(world_seed(seed, "train", i), config.world)
        plans = plan_world(
            w,
            split="train",
            world_index=i,
            n_episodes=min(per_world, n - i * per_world),
            config=config,
        )
        poses += [torch.from_numpy(p.poses) for p in plans]
    actions = torch.cat([poses_to_actions(p, "local") for p in poses])  # (N, 4)
    return BoundsNormalizer.fit(actions.float(), action_space="local")


#: Longest forward step of the robot (m): the expert's nominal step plus 10%.
MAX_STEP = 1.1 * METRES_PER_STEP
#: Largest heading change per step (rad) of the expert's controllers.
MAX_TURN = 0.25


def kinematic_action_normalizer(
    *, max_step: float = MAX_STEP, max_turn: float = MAX_TURN
) -> BoundsNormalizer:
    """Local-frame action bounds from the robot's kinematic limits (no data needed).

    A unicycle step of at most ``max_step`` metres forward, turning by at most
    ``max_turn`` radians, moves ``dx`` in ``[0, max_step]``, ``dy`` within
    ``max_step * sin(max_turn / 2)`` (the arc's lateral offset), ``sin dpsi`` in
    ``[-sin max_turn, sin max_turn]`` and ``cos dpsi`` in ``[cos max_turn, 1]``.

    Example:
        >>> n = kinematic_action_normalizer()
        >>> [round(v, 3) for v in n.low.tolist()], [round(v, 3) for v in n.high.tolist()]
        ([0.0, -0.034, -0.247, 0.969], [0.275, 0.034, 0.247, 1.0])
    """
    if not max_step > 0 or not 0 < max_turn < math.pi:
        raise ValueError(
            f"expected max_step > 0 and 0 < max_turn < pi, found {max_step!r}, {max_turn!r}"
        )
    lateral = max_step * math.sin(max_turn / 2)
    low = [0.0, -lateral, -math.sin(max_turn), math.cos(max_turn)]
    high = [max_step, lateral, math.sin(max_turn), 1.0]
    return BoundsNormalizer(
        low=torch.tensor(low),
        high=torch.tensor(high),
        action_space="local",
        extra={"source": "kinematic limits", "max_step": max_step, "max_turn": max_turn},
    )


class NavWorldEnv(EnvBase):
    """Closed-loop NavWorld: reach the goal pose the expert reached following the instruction.

    Args:
        normalizer: local-frame action normaliser (4 dims) of the dataset (None: the
            robot's kinematic limits, :func:`kinematic_action_normalizer`; pass the
            world model's own statistics when a planner drives the env).
        batch_size: number of parallel tasks B (int or [B]).
        config: task options.
        device: torch device of the tensors.
        seed: seed of the task stream (``set_seed`` changes it).
    """

    def __init__(
        self,
        *,
        normalizer: BoundsNormalizer | None = None,
        batch_size: int | tuple[int] | list[int] | torch.Size = 1,
        config: NavWorldEnvConfig | None = None,
        device: str | torch.device = "cpu",
        seed: int = 0,
    ):
        if isinstance(batch_size, int):
            batch_size = (batch_size,)
        batch_size = torch.Size(batch_size)
        if normalizer is None:
            normalizer = kinematic_action_normalizer()
        if len(batch_size) != 1 or batch_size[0] < 1:
            raise ValueError(f"batch_size: expected [B] with B >= 1, found {list(batch_size)}")
        if (
            not isinstance(normalizer, BoundsNormalizer)
            or normalizer.dim != 4
            or normalizer.per_step
        ):
            raise ValueError(
                "normalizer: expected a BoundsNormalizer over (dx, dy, sin, cos) local actions "
                f"(4 dims, not per step), found {normalizer!r}"
            )
        super().__init__(device=device, batch_size=batch_size)
        self.config = config or NavWorldEnvConfig()
        self.normalizer = normalizer
        self.renderer = Renderer(config=self.config.renderer_config())
        self._expert_cfg = ExpertConfig(fov_deg=self.config.fov_deg)
        self._worlds: dict[int, World] = {}
        b, res = batch_size[0], self.config.resolution
        self._b = b
        self._tasks: list[_Task | None] = [None] * b
        self._pose = np.zeros((b, 3))
        self._steps = np.zeros(b, np.int64)
        self._pixels = np.zeros((b, res, res, 3), np.uint8)
        self._goal_pixels = np.zeros((b, res, res, 3), np.uint8)
        w = self.config.context_frames
        self._ctx_pixels = np.zeros((b, w, res, res, 3), np.uint8)
        self._ctx_actions = np.zeros((b, w, 4), np.float32)
        self._rng = np.random.default_rng(seed)
        self._make_specs(b, res)

    # ----------------------------------------------------------------- specs
    def _make_specs(self, b: int, res: int) -> None:
        img = Bounded(
            low=0, high=255, shape=(b, res, res, 3), dtype=torch.uint8, device=self.device
        )
        pose = Unbounded(shape=(b, 3), dtype=torch.float32, device=self.device)
        self.observation_spec = Composite(
            {
                keys.PIXELS: img,
                keys.GOAL_PIXELS: img.clone(),
                keys.INSTRUCTION: NonTensor(
                    shape=(b,), example_data="go forward", device=self.device
                ),
                keys.POSE: pose,
                keys.GOAL_POSE: pose.clone(),
                STEP_COUNT: Unbounded(shape=(b, 1), dtype=torch.int64, device=self.device),
                GOAL_DISTANCE: Unbounded(shape=(b, 1), dtype=torch.float32, device=self.device),
                SUCCESS: Categorical(2, shape=(b, 1), dtype=torch.bool, device=self.device),
            },
            shape=(b,),
        )
        w = self.config.context_frames
        if w:
            self.observation_spec[keys.PIXELS_CONTEXT] = Bounded(
                low=0, high=255, shape=(b, w, res, res, 3), dtype=torch.uint8, device=self.device
            )
            self.observation_spec[keys.ACTION_CONTEXT] = Bounded(
                low=-1.0, high=1.0, shape=(b, w, 4), dtype=torch.float32, device=self.device
            )
        self.action_spec = Bounded(
            low=-1.0, high=1.0, shape=(b, 4), dtype=torch.float32, device=self.device
        )
        self.reward_spec = Unbounded(shape=(b, 1), dtype=torch.float32, device=self.device)
        flag = Categorical(2, shape=(b, 1), dtype=torch.bool, device=self.device)
        self.done_spec = Composite(
            {keys.DONE: flag, keys.TERMINATED: flag.clone(), keys.TRUNCATED: flag.clone()},
            shape=(b,),
        )

    # ----------------------------------------------------------------- tasks
    def _world(self, index: int) -> World:
        seed = world_seed(self.config.dataset_seed, self.config.split, index)
        if seed not in self._worlds:
            self._worlds[seed] = make_world(seed)
        return self._worlds[seed]

    def _draw_task(self) -> _Task:
        cfg, h = self.config, self.config.horizon
        for _ in range(200):
            world = self._world(int(self._rng.integers(cfg.world_pool)))
            start = sample_start(world, self._rng, config=self._expert_cfg)
            if start is None:
                continue
            prefix = prefix_poses(world, start, rng=self._rng, config=self._expert_cfg)
            if prefix is None:
                continue
            segs = feasible_segments(world, start, rng=self._rng, config=self._expert_cfg)
            if cfg.behaviours is not None:
                segs = {k: v for k, v in segs.items() if k in cfg.behaviours}
            if not segs:
                continue
            names = sorted(segs)
            seg = segs[names[int(self._rng.integers(len(names)))]]
            t0 = int(self._rng.integers(0, len(seg.poses) - h))
            text = paraphrases(
                seg.behaviour, seg.landmark.name if seg.landmark else None, rng=self._rng, count=1
            )[0]
            full = np.concatenate((prefix[:-1], seg.poses))  # (P + S + 1, 3)
            now = t0 + len(prefix) - 1  # index of the start pose in ``full``
            w = cfg.context_frames
            history = np.full((w + 1, 3), np.nan)
            lo = max(now - w, 0)
            history[w + 1 - (now + 1 - lo) :] = full[lo : now + 1]
            return _Task(world, seg.poses[t0 : t0 + h + 1].copy(), history, seg.behaviour, text)
        raise RuntimeError(f"could not draw a NavWorld task with behaviours {cfg.behaviours}")

    @property
    def tasks(self) -> list[_Task | None]:
        """The current task of every batch element (world, reference poses, behaviour, instruction)."""
        return list(self._tasks)

    # ----------------------------------------------------------------- torchrl API
    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)

    def _goal_error(self) -> tuple[np.ndarray, np.ndarray]:
        goal = np.stack([t.reference[-1] for t in self._tasks])  # (B, 3)
        dist = np.hypot(*(goal[:, :2] - self._pose[:, :2]).T)
        head = np.abs(wrap(goal[:, 2] - self._pose[:, 2]))
        return dist, head

    def _observation(self) -> TensorDict:
        dist, head = self._goal_error()
        success = (dist <= self.config.success_radius) & (
            head <= math.radians(self.config.success_heading_deg)
        )
        goal = np.stack([t.reference[-1] for t in self._tasks])
        dev, b = self.device, self._b
        td = TensorDict(
            {
                keys.PIXELS: torch.from_numpy(self._pixels.copy()),
                keys.GOAL_PIXELS: torch.from_numpy(self._goal_pixels.copy()),
                keys.POSE: torch.from_numpy(self._pose).float(),
                keys.GOAL_POSE: torch.from_numpy(goal).float(),
                STEP_COUNT: torch.from_numpy(self._steps.copy())[:, None],
                GOAL_DISTANCE: torch.from_numpy(dist).float()[:, None],
                SUCCESS: torch.from_numpy(success)[:, None],
            },
            batch_size=[b],
        )
        td.set(keys.INSTRUCTION, NonTensorStack.from_list([t.instruction for t in self._tasks]))
        if self.config.context_frames:
            td.set(keys.PIXELS_CONTEXT, torch.from_numpy(self._ctx_pixels.copy()))
            td.set(keys.ACTION_CONTEXT, torch.from_numpy(self._ctx_actions.copy()))
        return td.to(dev)

    def _normalised_action(self, prev: np.ndarray, nxt: np.ndarray) -> np.ndarray:
        dx, dy, dpsi = local_action(prev, nxt)
        raw = torch.tensor([[dx, dy, math.sin(dpsi), math.cos(dpsi)]], dtype=torch.float32)
        return self.normalizer.normalize(raw).values[0].numpy()

    def _reset_context(self, i: int, task: _Task) -> None:
        w = self.config.context_frames
        if not w:
            return
        hist = task.history  # (w+1, 3), NaN rows before the episode
        known = ~np.isnan(hist[:, 0])
        frames = self.renderer.render(task.world, np.where(known[:, None], hist, hist[-1])[1:])
        first_known = int(np.argmax(known[1:]))
        # frames before the episode repeat its first frame
        frames[:first_known] = frames[first_known]
        self._ctx_pixels[i] = frames
        self._ctx_actions[i] = 0.0
        for j in range(w):
            if known[j] and known[j + 1]:
                self._ctx_actions[i, j] = self._normalised_action(hist[j], hist[j + 1])

    def _push_context(self, i: int, prev: np.ndarray, action: np.ndarray) -> None:
        if not self.config.context_frames:
            return
        self._ctx_pixels[i] = np.roll(self._ctx_pixels[i], -1, axis=0)
        self._ctx_pixels[i, -1] = self._pixels[i]
        self._ctx_actions[i] = np.roll(self._ctx_actions[i], -1, axis=0)
        self._ctx_actions[i, -1] = self._normalised_action(prev, self._pose[i])

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = np.ones(self._b, bool)
        if tensordict is not None and "_reset" in tensordict:
            mask = tensordict.get("_reset").reshape(self._b).cpu().numpy().astype(bool)
        for i in np.nonzero(mask)[0]:
            task = self._draw_task()
            self._tasks[i] = task
            self._pose[i] = task.reference[0]
            self._steps[i] = 0
            frames = self.renderer.render(
                task.world, np.stack((task.reference[0], task.reference[-1]))
            )
            self._pixels[i], self._goal_pixels[i] = frames[0], frames[1]
            self._reset_context(i, task)
        td = self._observation()
        flag = torch.zeros(self._b, 1, dtype=torch.bool, device=self.device)
        td.update({keys.DONE: flag, keys.TERMINATED: flag.clone(), keys.TRUNCATED: flag.clone()})
        return td

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(keys.ACTION).reshape(self._b, 4)
        raw = (
            self.normalizer.unnormalize(action.detach().float().cpu().clamp(-1, 1)).double().numpy()
        )
        before, _ = self._goal_error()
        for i in range(self._b):
            dx, dy = raw[i, 0], raw[i, 1]
            length = math.hypot(dx, dy)
            if length > self.config.max_step_length:
                dx, dy = (
                    dx * self.config.max_step_length / length,
                    dy * self.config.max_step_length / length,
                )
            dpsi = math.atan2(raw[i, 2], raw[i, 3])
            prev = self._pose[i].copy()
            self._pose[i], _ = move(self._tasks[i].world, self._pose[i], (dx, dy, dpsi))
            self._pixels[i] = self.renderer.render(self._tasks[i].world, self._pose[i])
            self._push_context(i, prev, raw[i])
        self._steps += 1
        td = self._observation()
        after = td.get(GOAL_DISTANCE).cpu().numpy()[:, 0]
        success = td.get(SUCCESS)
        truncated = torch.from_numpy(self._steps >= self.config.max_steps)[:, None].to(self.device)
        reward = torch.from_numpy(before - after).float()[:, None].to(self.device) + success.float()
        td.update(
            {
                keys.REWARD: reward,
                keys.TERMINATED: success.clone(),
                keys.TRUNCATED: truncated & ~success,
                keys.DONE: success | truncated,
            }
        )
        return td

    # ----------------------------------------------------------------- expert
    def expert_actions(
        self, *, horizon: int | None = None, normalized: bool = True
    ) -> torch.Tensor:
        """(B, horizon, 4) local actions taking each robot back onto its expert reference.

        The chunk heads for the reference pose one step after the current step
        count, then follows the reference to the goal and stays there.
        """
        horizon = horizon or self.config.horizon
        out = np.zeros((self._b, horizon, 4))
        for i, task in enumerate(self._tasks):
            if task is None:
                raise RuntimeError("expert_actions: call reset() first")
            ref, cur = task.reference, self._pose[i]
            for j in range(horizon):
                target = ref[min(int(self._steps[i]) + 1 + j, len(ref) - 1)]
                dx, dy, dpsi = local_action(cur, target)
                out[i, j] = (dx, dy, math.sin(dpsi), math.cos(dpsi))
                cur = target
        actions = torch.from_numpy(out).float()
        if normalized:
            actions = self.normalizer.normalize(actions).values
        return actions.to(self.device)

    def expert_policy(self) -> NavWorldExpertPolicy:
        """A TensorDictModule writing the expert's next normalised action to ``keys.ACTION``."""
        return NavWorldExpertPolicy(self)


class NavWorldExpertPolicy(TensorDictModuleBase):
    """Expert policy for a :class:`NavWorldEnv` (reads the env's tasks; for baselines and tests)."""

    def __init__(self, env: NavWorldEnv):
        super().__init__()
        self.env = env
        self.in_keys = [keys.POSE]
        self.out_keys = [keys.ACTION]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = self.env.expert_actions(horizon=1)[:, 0]  # (B, 4)
        tensordict.set(keys.ACTION, action.reshape(*tensordict.batch_size, 4))
        return tensordict
