import pytest
import torch

from pijepa_trl.world_model import FrameCausalPredictor, PredictorConfig


def make_predictor(*, window=3, depth=2, seed=0, scale=0.3, **kw):
    """A tiny predictor whose zero-initialised (adaLN-Zero) weights are randomised,
    so that every block really depends on context and actions."""
    torch.manual_seed(seed)
    cfg = PredictorConfig(
        num_tokens=3,
        token_dim=4,
        width=8,
        depth=depth,
        heads=2,
        window=window,
        action_hidden=8,
        **kw,
    )
    model = FrameCausalPredictor(config=cfg)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0, scale)
    return model


@pytest.fixture
def predictor():
    return make_predictor()


@pytest.fixture(autouse=True)
def _single_thread():
    """Tiny models gain nothing from intra-op threads, and on a busy 2-core machine
    OpenMP waits make each op ~40x slower; restored after each test."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
