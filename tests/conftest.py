import os

import pytest
import torch


@pytest.fixture(autouse=True)
def _threads():
    # CI has 2 cores; more threads only oversubscribe (INCOM_TEST_THREADS=1 on a shared, loaded machine).
    torch.set_num_threads(int(os.environ.get("INCOM_TEST_THREADS", "2")))
    yield
