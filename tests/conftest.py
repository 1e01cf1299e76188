import os

import pytest

from tests.helpers import memory_pair, zenoh_peer_pair

# No test may reach a model hub.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")


@pytest.fixture(scope="module", autouse=True)
def _state_home(tmp_path_factory):
    """Each module's processes keep their state (the base's e-stop latch) in a folder of their own, never in ~."""
    mp = pytest.MonkeyPatch()
    mp.setenv("XDG_STATE_HOME", str(tmp_path_factory.mktemp("state")))
    yield
    mp.undo()


@pytest.fixture(autouse=True)
def _test_state_home(tmp_path, monkeypatch, _state_home):
    """And each test's its own: an e-stop one test leaves engaged never holds the next test's base."""
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))


@pytest.fixture(params=["memory", "zenoh"])
async def bus_pair(request):
    """Two connected buses: the in-memory fake, then real zenoh peers on loopback."""
    factory = memory_pair if request.param == "memory" else zenoh_peer_pair
    async with factory() as pair:
        yield pair


@pytest.fixture
def anyio_backend():
    return "asyncio"


@pytest.fixture(scope="module")
def torch_one_thread():
    """Model tests on one torch thread: steadier timings beside other work, and no oversubscription."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def tiny_clip(tmp_path_factory):
    """A tiny random open_clip model written to disk as a user's weights would be (services.clip.offline)."""
    from services.clip.offline import save_random_clip

    return save_random_clip(tmp_path_factory.mktemp("clip-tiny"), "tiny-clip", seed=0)


@pytest.fixture(scope="session")
def tiny_owlvit(tmp_path_factory):
    """A tiny random OWL-ViT saved as a model folder (services.detic.offline)."""
    from services.detic.offline import save_random_owlvit

    return save_random_owlvit(tmp_path_factory.mktemp("owlvit-tiny"), "tiny", seed=0)
