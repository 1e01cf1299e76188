"""The model hub, asked once and quickly: never minutes of retries against a network that is not there.

A scorer whose weights are named by hub name (``openai``, ``google/owlvit-base-patch32``) loads them
from the local cache when they are there and downloads them otherwise. Without a network the hub
libraries retry for a minute or more before giving up. So, before loading, a process asks once
(:func:`hub_reachable`: one TCP connection of at most :data:`HUB_PROBE_S`) and, when the hub cannot
be reached, goes offline for good (:func:`offline_unless_reachable` sets ``HF_HUB_OFFLINE=1``): what
is cached loads, what is not fails at once with the scorer's own hint. ``reflexnav demo`` asks the
same question to choose its perception.
"""

from __future__ import annotations

import logging
import os
import socket
from urllib.parse import urlparse

#: The longest the one connection attempt to the hub may take (s).
HUB_PROBE_S = 2.0
_TRUE = ("1", "true", "yes", "on")


def offline_env() -> bool:
    """Whether the environment already says no network (``HF_HUB_OFFLINE``, ``TRANSFORMERS_OFFLINE``)."""
    return any(os.environ.get(v, "").strip().lower() in _TRUE for v in ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE"))


def hub_reachable(timeout_s: float = HUB_PROBE_S) -> bool:
    """One TCP connection attempt to the Hugging Face hub (``HF_ENDPOINT``), at most ``timeout_s``."""
    url = urlparse(os.environ.get("HF_ENDPOINT", "https://huggingface.co"))
    host, port = url.hostname or "huggingface.co", url.port or (443 if url.scheme != "http" else 80)
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def offline_unless_reachable(log: logging.Logger) -> bool:
    """Go offline (``HF_HUB_OFFLINE=1`` in this process) when the hub cannot be reached; whether offline now.

    Call it before the hub libraries are imported (they read the variable once, at import).
    """
    if offline_env():
        return True
    if hub_reachable():
        return False
    os.environ["HF_HUB_OFFLINE"] = "1"
    log.warning(
        "the model hub cannot be reached: loading weights from the local cache only (HF_HUB_OFFLINE=1)",
        extra={"fields": {"hub": os.environ.get("HF_ENDPOINT", "https://huggingface.co"), "probe_s": HUB_PROBE_S}},
    )
    return True
