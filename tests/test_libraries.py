"""The model libraries' logs go through one handler, and a download without a terminal logs its progress."""

from __future__ import annotations

import importlib
import logging

import pytest

from common.libraries import download_progress, route_library_logs

pytestmark = pytest.mark.models


def test_hub_records_are_printed_once_through_the_service_handler(caplog):
    importlib.import_module("huggingface_hub.utils.logging")  # its import adds a stderr handler of its own

    hub = logging.getLogger("huggingface_hub")
    if not hub.handlers:  # removed already by a model load earlier in this process: put the library's back
        hub.addHandler(logging.StreamHandler())
    # That handler printed every hub retry twice: once itself, once through ours by propagation.
    route_library_logs()
    assert hub.handlers == [] and hub.propagate
    with caplog.at_level(logging.INFO):
        logging.getLogger("huggingface_hub.utils._http").warning("HTTP Error 503 thrown while requesting HEAD")
        logging.getLogger("open_clip.factory").info("Parsing model identifier")  # chatter below WARNING: dropped
    assert [r.getMessage() for r in caplog.records] == ["HTTP Error 503 thrown while requesting HEAD"]


def test_a_download_without_a_terminal_logs_percent_and_megabytes(caplog):
    tqdm_module = importlib.import_module("huggingface_hub.utils.tqdm")
    original = tqdm_module.tqdm
    with caplog.at_level(logging.INFO, logger="reflexnav.download"):
        with download_progress(interval_s=0.0, force=True):
            bar = tqdm_module.tqdm(total=1_200_000_000, desc="open_clip_pytorch_model.bin", disable=True)
            for _ in range(4):
                bar.update(300_000_000)
            bar.close()
    assert tqdm_module.tqdm is original  # restored on the way out
    lines = [r for r in caplog.records if r.name == "reflexnav.download"]
    progress = [r.fields for r in lines if r.getMessage() == "downloading"]
    assert [p["percent"] for p in progress] == [25.0, 50.0, 75.0, 100.0]
    assert progress[0]["mb"] == 300.0 and progress[0]["of_mb"] == 1200.0
    assert lines[-1].getMessage() == "downloaded" and lines[-1].fields["file"] == "open_clip_pytorch_model.bin"
