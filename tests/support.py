"""Helpers shared by tests (import as ``from tests.support import ...``)."""

from __future__ import annotations

import shutil
import socket
import time
from pathlib import Path
from typing import Any

import numpy as np

from rig import bus
from rig import messages as m


def wait_matched(pub: bus.StreamPublisher, timeout: float = 5.0) -> None:
    """Wait until the publisher sees a subscriber (Zenoh's matching status), not a sleep: a sample
    published before a new subscription has reached the publisher's session goes nowhere."""
    deadline = time.monotonic() + timeout
    while not pub._pub.matching_status.matching:
        if time.monotonic() > deadline:
            raise TimeoutError("no subscriber matched")
        time.sleep(0.002)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def minimal_raw_config(name: str = "test") -> dict:
    """The smallest valid rig config as a mapping, listening on a free loopback port."""
    return {
        "rig": {"name": name},
        "hosts": {"local": {"listen": [f"tcp/127.0.0.1:{free_port()}"]}},
        "safety": {
            "workspace": {"min": [0.2, -0.4, 0.0], "max": [0.8, 0.4, 0.6]},
            "max_force_n": 30,
            "max_torque_nm": 3,
            "max_speed_m_s": 0.2,
            "max_angular_speed_rad_s": 1.0,
        },
    }


def lab_example_with_certs(tmp: Path) -> Path:
    """``configs/lab_example.yaml`` copied into ``tmp`` with the certificates it names made next to it
    (``rig bus certs`` for its three hosts, each also valid for 127.0.0.1 so tests can listen there)."""
    from rig.config import repo_configs_dir
    from rig.tls import make_lab_certificates

    path = tmp / "lab.yaml"
    shutil.copy(repo_configs_dir() / "lab_example.yaml", path)
    make_lab_certificates(
        tmp / "certs",
        {
            "rt-pc": ["192.168.10.2", "127.0.0.1"],
            "camera-pc": ["192.168.10.3", "127.0.0.1"],
            "ws": ["192.168.10.4", "127.0.0.1"],
        },
    )
    return path


def frozen_tiny_model(**overrides: int) -> Any:
    """A ``tiny``-preset :class:`virdo.model.Virdo` after ``torch.manual_seed(0)``, in eval mode, parameters
    frozen (what a filter sees); ``overrides`` go to ``VirdoConfig.preset``."""
    import torch

    from virdo.model import Virdo, VirdoConfig

    torch.manual_seed(0)
    model = Virdo(VirdoConfig.preset("tiny", **overrides)).eval()
    for q in model.parameters():
        q.requires_grad_(False)
    return model


def box_cloud(rng: np.random.Generator, n: int, lift: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Points and outward normals on a 4 x 2 x 20 cm box in the wrist frame (z along the tool)."""
    half = np.array([0.02, 0.01, 0.10])
    p = rng.uniform(-half, half, size=(n, 3))
    axis = rng.integers(0, 3, n)
    sign = rng.choice([-1.0, 1.0], n)
    p[np.arange(n), axis] = sign * half[axis]
    nrm = np.zeros((n, 3))
    nrm[np.arange(n), axis] = sign
    p[:, 2] += 0.12
    p[:, 1] += lift * (p[:, 2] - 0.02) ** 2
    return p, nrm


def cloud_message(p: np.ndarray, n: np.ndarray) -> m.PointCloud2:
    return m.PointCloud2.from_arrays(m.Header.now("wrist"), p.astype(np.float32), normal=n.astype(np.float32))
