import pytest
import torch


@pytest.fixture(autouse=True)
def _single_thread():
    """Tiny models gain nothing from intra-op threads (see tests/world_model/conftest.py)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
