"""Shared fixtures: free loopback ports and zenoh endpoints for real sessions."""

from __future__ import annotations

import socket

import pytest


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port on 127.0.0.1 that is free now (TCP by default, UDP with SOCK_DGRAM)."""
    with socket.socket(socket.AF_INET, kind) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@pytest.fixture
def zenoh_endpoint() -> str:
    """A fresh ``tcp/127.0.0.1:PORT`` endpoint for one test's zenoh sessions."""
    return f"tcp/127.0.0.1:{free_port()}"
