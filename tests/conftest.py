import pytest
import torch


@pytest.fixture(autouse=True)
def _deterministic_threads():
    # Bitwise-reproducible CPU runs (the resume test compares parameters exactly) need a fixed thread count, and
    # for the small tensors of the tests one thread is faster than two and immune to other jobs on the machine.
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
