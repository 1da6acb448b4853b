"""The embedded encoders give the same latents to the bit with 1 and 2 torch threads.

The main job encodes its store with every core (nothing else runs then) and
trains with one thread per process: its results must not depend on that.
"""

import pytest
import torch
from tensordict import TensorDict

from pijepa_trl import keys
from pijepa_trl.encoders import load_encoder
from pijepa_trl.evaluation.stages import torch_threads


@pytest.mark.parametrize("name", ["navworld", "navworld_learned"])
def test_latents_do_not_depend_on_the_thread_count(name):
    encoder = load_encoder(name, None)
    g = torch.Generator().manual_seed(0)
    pixels = torch.randint(0, 256, (37, 64, 64, 3), dtype=torch.uint8, generator=g)
    before = torch.get_num_threads()
    latents = []
    for threads in (1, 2):
        with torch_threads(threads), torch.no_grad():
            assert torch.get_num_threads() == threads
            latents.append(encoder(TensorDict({keys.PIXELS: pixels}, [37]))[keys.LATENT])
    assert torch.get_num_threads() == before
    assert torch.equal(latents[0], latents[1])
