"""Shared test settings: one torch thread (tiny nets run faster and reproducibly on 2 cores)."""

import socket
from typing import Any

import pytest
import torch

torch.set_num_threads(1)


@pytest.fixture
def no_network(monkeypatch: pytest.MonkeyPatch) -> None:
    """Fail any connection that leaves the machine (loopback is allowed): nothing here may download."""
    real_connect = socket.socket.connect

    def guarded(self: socket.socket, address: Any) -> None:
        host = address[0] if isinstance(address, tuple) else str(address)
        loopback = isinstance(host, str) and (host.startswith("127.") or host in ("localhost", "::1"))
        if not loopback and self.family != socket.AF_UNIX:
            raise AssertionError(f"network access to {address!r} during a test")
        return real_connect(self, address)

    monkeypatch.setattr(socket.socket, "connect", guarded)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
