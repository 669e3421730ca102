"""A real Ray cluster for the slow tests: this machine only (loopback), 2 CPUs, no dashboard."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

TESTS = Path(__file__).resolve().parent


@contextlib.contextmanager
def local_ray_cluster(monkeypatch: pytest.MonkeyPatch) -> Iterator[Any]:
    """Start a 2-CPU Ray cluster on 127.0.0.1 whose workers import from this tree and this folder; stop it after.

    :param monkeypatch: sets the workers' PYTHONPATH and Ray's start-up timeouts (a busy machine starts slowly).
    :return: the ``ray`` module (skips the test without Ray).
    """
    ray = pytest.importorskip("ray", reason="needs Ray: pip install 'sb3_qmix[ray]'")
    path = [str(TESTS), str(TESTS.parent), os.environ.get("PYTHONPATH", "")]
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(p for p in path if p))
    monkeypatch.setenv("RAY_raylet_start_wait_time_s", "180")
    monkeypatch.setenv("RAY_agent_register_timeout_ms", "180000")
    ray.init(num_cpus=2, include_dashboard=False, _node_ip_address="127.0.0.1")
    try:
        yield ray
    finally:
        ray.shutdown()
