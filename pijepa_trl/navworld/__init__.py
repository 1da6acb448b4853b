"""NavWorld: the embedded navigation benchmark (worlds, renderer, expert, generator, TorchRL env)."""

from pijepa_trl.navworld.checker import follows_instruction
from pijepa_trl.navworld.env import (
    NavWorldEnv,
    NavWorldEnvConfig,
    NavWorldExpertPolicy,
    expert_action_normalizer,
)
from pijepa_trl.navworld.expert import ExpertConfig, Segment, feasible_segments, run_behaviour
from pijepa_trl.navworld.generator import (
    DEFAULT_EPISODES,
    GeneratorConfig,
    check_generated,
    generate_dataset,
    generator_config_of,
    world_seed,
)
from pijepa_trl.navworld.instructions import BEHAVIOURS, paraphrases, parse_instruction
from pijepa_trl.navworld.landmarks import COLOURS, SHAPES, Landmark
from pijepa_trl.navworld.renderer import (
    SUPPORTED_RESOLUTIONS,
    Renderer,
    RendererConfig,
    renderer_of,
)
from pijepa_trl.navworld.robot import METRES_PER_STEP, ROBOT_RADIUS, move, unicycle_step
from pijepa_trl.navworld.world import World, WorldConfig, make_world, world_of

__all__ = [
    "BEHAVIOURS",
    "COLOURS",
    "DEFAULT_EPISODES",
    "METRES_PER_STEP",
    "ROBOT_RADIUS",
    "SHAPES",
    "SUPPORTED_RESOLUTIONS",
    "ExpertConfig",
    "GeneratorConfig",
    "Landmark",
    "NavWorldEnv",
    "NavWorldEnvConfig",
    "NavWorldExpertPolicy",
    "Renderer",
    "RendererConfig",
    "Segment",
    "World",
    "WorldConfig",
    "expert_action_normalizer",
    "feasible_segments",
    "follows_instruction",
    "check_generated",
    "generate_dataset",
    "generator_config_of",
    "make_world",
    "renderer_of",
    "world_of",
    "move",
    "paraphrases",
    "parse_instruction",
    "run_behaviour",
    "unicycle_step",
    "world_seed",
]
