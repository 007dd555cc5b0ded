"""The rig command line: help, version, config check, devices, and clear errors for bad input."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import yaml

from rig import __version__
from rig.config import repo_configs_dir
from tests.support import lab_example_with_certs, minimal_raw_config


def rig(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "rig.cli", *args], capture_output=True, text=True, timeout=60, env=env
    )


def test_help_lists_the_commands() -> None:
    out = rig("--help")
    assert out.returncode == 0
    for cmd in ("config", "devices", "bus"):
        assert cmd in out.stdout


def test_version() -> None:
    out = rig("--version")
    assert out.returncode == 0 and out.stdout.strip() == f"rig {__version__}"


def test_config_check_ok(tmp_path: Path) -> None:
    out = rig("config", "check", str(lab_example_with_certs(tmp_path)))
    assert out.returncode == 0, out.stderr
    assert "device arm: arm via panda" in out.stdout and out.stdout.strip().endswith(": ok")
    assert "mutual TLS, arm commands only from rt-pc, ws" in out.stdout


def test_config_check_and_up_refuse_a_network_listener_without_tls(tmp_path: Path) -> None:
    """Any computer on the lab network could command the arm: refused before anything starts, with how
    to make certificates; `zenoh.insecure: true` is the explicit way out."""
    shipped = rig("config", "check", str(repo_configs_dir() / "lab_example.yaml"))
    assert shipped.returncode == 2 and "rig bus certs --out" in shipped.stderr, shipped.stderr
    raw = yaml.safe_load((repo_configs_dir() / "sim.yaml").read_text())
    raw["hosts"]["local"]["listen"] = ["tcp/0.0.0.0:7447"]  # every interface: the lab network too
    path = tmp_path / "open.yaml"
    path.write_text(yaml.safe_dump(raw))
    for args in (("config", "check", str(path)), ("up", "--rig", str(path))):
        out = rig(*args)
        assert out.returncode == 2, (args, out.stdout, out.stderr)
        assert "hosts.local.listen[0]: tcp/0.0.0.0:7447 listens on the network without TLS" in out.stderr
        assert (
            "rig bus certs --out certs --host local:0.0.0.0" in out.stderr and "zenoh.insecure" in out.stderr
        )
        assert "Traceback" not in out.stderr and "serving" not in out.stderr
    raw["zenoh"]["insecure"] = True
    path.write_text(yaml.safe_dump(raw))
    out = rig("config", "check", str(path))
    assert out.returncode == 0 and "zenoh.insecure: the network is trusted" in out.stdout, out.stderr


def test_config_check_error_is_one_clear_line(tmp_path: Path) -> None:
    raw = minimal_raw_config()
    raw["safety"]["max_force_n"] = -3
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(raw))
    out = rig("config", "check", str(path))
    assert out.returncode == 2
    assert (
        out.stderr.strip()
        == f"rig: error: {path}: safety.max_force_n: input should be greater than 0 (got -3)"
    )
    assert "Traceback" not in out.stderr


def test_devices_with_nothing_up_says_how_to_start(tmp_path: Path) -> None:
    path = tmp_path / "rig.yaml"
    path.write_text(yaml.safe_dump(minimal_raw_config()))
    out = rig("devices", "--rig", str(path), "--timeout", "0.3")
    assert out.returncode == 1
    assert "no device of rig 'test' is alive; start them with: rig up" in out.stdout
