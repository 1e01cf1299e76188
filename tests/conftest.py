import contextlib
import os

import pytest

from tests.helpers import memory_pair, zenoh_peer_pair

# No test may reach a model hub.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")


@pytest.fixture(params=["memory", "zenoh"])
async def bus_pair(request):
    """Two connected buses: the in-memory fake, then real zenoh peers on loopback."""
    factory = memory_pair if request.param == "memory" else zenoh_peer_pair
    async with factory() as pair:
        yield pair


@pytest.fixture
def anyio_backend():
    return "asyncio"
