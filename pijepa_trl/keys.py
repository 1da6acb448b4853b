"""Every TensorDict key name used by pijepa_trl, in one place.

Algorithms take their keys from here (or from a ``keys`` argument defaulting
to these), never from string literals in their bodies.
"""

# Observations
PIXELS = "pixels"  # (..., H, W, 3) uint8
GOAL_PIXELS = "goal_pixels"  # (..., H, W, 3) uint8
LATENT = "latent"  # (..., n, d) frozen-encoder tokens of the current frame
LATENT_CONTEXT = "latent_context"  # (..., w, n, d) the last w frames' tokens
GOAL_LATENT = "goal_latent"  # (..., n, d)
INSTRUCTION = "instruction"  # str (NonTensorData) or list of str
INSTRUCTION_TOKENS = "instruction_tokens"  # (..., L, d_text) text-encoder tokens
INSTRUCTION_MASK = "instruction_mask"  # (..., L) bool, True where a token is real
POSE = "pose"  # (..., 3) x, y (metres), yaw (radians)
GOAL_POSE = "goal_pose"  # (..., 3)

# Actions
ACTION = "action"  # (..., 4) world-model (local) frame, normalised to [-1, 1]
ACTION_CONTEXT = "action_context"  # (..., w, 4) actions that led to the context frames

# Environment bookkeeping (torchrl conventions)
REWARD = "reward"
DONE = "done"
TERMINATED = "terminated"
TRUNCATED = "truncated"
NEXT = "next"

# Policy outputs, under ("policy", ...)
POLICY = "policy"
ACTION_CHUNKS = (POLICY, "action_chunks")  # (..., N_pi, H, 4) policy start frame
ACTION_CHUNK_MEAN = (POLICY, "action_chunk_mean")  # (..., H, 4)

# Planner diagnostics, under ("planner", ...)
PLANNER = "planner"
PLAN = (PLANNER, "plan")  # (..., H, A) the selected action sequence
PLAN_MEAN = (PLANNER, "mean")  # (..., H, A) final sampling mean
PLAN_STD = (PLANNER, "std")  # (..., H, A) final sampling std
PLAN_COSTS = (PLANNER, "costs")  # (..., J, N) cost of every candidate
PLAN_COST = (PLANNER, "cost")  # (...,) cost of the selected plan
PRIOR_MEAN = (PLANNER, "prior_mean")  # (..., H, A) initial sampling mean (from the prior)
PRIOR_STD = (PLANNER, "prior_std")  # (..., H, A) initial sampling std, after clamping
PLAN_EXPLORED = (PLANNER, "explored")  # (...,) bool: the plan drew exploring candidates

# torchrl's InitTracker flag: True on the first step of an episode
IS_INIT = "is_init"

# Policy training batches, under ("policy", ...)
# (..., H, 4) normalised start-frame chunk (the diffusion target)
POLICY_TARGET = (POLICY, "target_chunk")
HISTORY_MASK = (POLICY, "history_mask")  # (..., w) bool, False for padded history frames

# World-model env state: the predictor's KV cache of the context frames before the last
WM_CACHE = "wm_cache"  # (..., depth, 2, heads, (w-1)*n, head_dim)

# NavWorld env: the last w egocentric frames (the current one last)
PIXELS_CONTEXT = "pixels_context"  # (..., w, H, W, 3) uint8
