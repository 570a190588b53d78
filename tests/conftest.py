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


DEVICE_VAR = "OGPO_TEST_DEVICE"
"""The device the `device`-marked tests run on: cpu here; `OGPO_TEST_DEVICE=cuda pytest -m device` on a GPU."""


def pytest_configure(config):
    config.addinivalue_line("markers", f"device: device-sensitive; runs on ${DEVICE_VAR} (default cpu)")


@pytest.fixture
def device() -> str:
    import os

    name = os.environ.get(DEVICE_VAR, "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        pytest.fail(f"{DEVICE_VAR}={name} but torch sees no CUDA device")
    return name
