"""Protocol parameters: YAML defaults, a --params FILE over them, command-line options over both; every bad
value a clear error naming the file and the parameter."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from protocols import PROTOCOLS, get_protocol
from protocols.base import read_params_file
from rig.errors import ConfigError


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "params.yaml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("name", sorted(PROTOCOLS))
def test_every_protocols_defaults_validate(name: str) -> None:
    cls = get_protocol(name)
    assert cls.from_overrides({}).params.episodes >= 1


def test_a_params_file_overrides_the_defaults(tmp_path: Path) -> None:
    cls = get_protocol("bike_chain")
    f = write(tmp_path, "grid_n: 2\ntest_positions: 3\nbox_size: [0.05, 0.05, 0.05]\nspeed_m_s: 1\n")
    p = cls.from_overrides(read_params_file(f, cls.Params, cls.name)).params
    assert (p.grid_n, p.test_positions, p.box_size, p.speed_m_s) == (2, 3, (0.05, 0.05, 0.05), 1.0)
    assert p.split == "train" and p.voxel_m == 0.003, "the rest stays the protocol's default"
    assert read_params_file(write(tmp_path, "# nothing\n"), cls.Params, cls.name) == {}


@pytest.mark.parametrize(
    "text, message",
    [
        ("stepz: 3\n", "unknown spatula_table parameter(s) ['stepz'] (did you mean 'steps'?)"),
        ("- 3\n", "must be a YAML mapping of spatula_table parameters"),
        ("steps: [3\n", "not valid YAML"),
        ("steps: many\n", "steps: input should be a valid integer (got 'many')"),
        ("steps: 2.5\n", "steps: input should be a valid integer (got 2.5)"),
        ("steps: true\n", "steps: input should be a valid integer (got True)"),
        ("start_box_center: [0.3, 0.1]\n", "start_box_center: too few values (got [0.3, 0.1])"),
        ("start_box_center: [0.3, x, 0.1]\n", "start_box_center[1]: input should be a valid number"),
        ("contact_min_n: 20\n", "need 0 < contact_min_n < press_force_n < contact_max_n"),
        ("steps: 0\n", "episodes and steps must be at least 1"),
    ],
)
def test_a_bad_params_file_is_a_clear_error(tmp_path: Path, text: str, message: str) -> None:
    cls = get_protocol("spatula_table")
    f = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        cls.from_overrides(read_params_file(f, cls.Params, cls.name), source=f"--params {f}")
    assert message in str(info.value) and str(f) in str(info.value), str(info.value)
    with pytest.raises(ConfigError, match="no such file"):
        read_params_file(tmp_path / "nope.yaml", cls.Params, cls.name)


def _rig(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "rig.cli", *args], capture_output=True, text=True, timeout=120
    )


def test_rig_collect_params_errors_before_anything_runs(tmp_path: Path) -> None:
    f = write(tmp_path, "steps: many\n")
    out = _rig("collect", "--protocol", "wok", "--params", str(f), "--out", str(tmp_path / "rec"))
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
    assert f"wok (--params {f}): steps: input should be a valid integer (got 'many')" in out.stderr
    assert not (tmp_path / "rec").exists(), "nothing was started or recorded"
    out = _rig("collect", "--help")
    assert "--params" in out.stdout and "bike_chain" in out.stdout


def test_the_protocol_yamls_advertise_only_what_rig_collect_has() -> None:
    import re

    help_text = _rig("collect", "--help").stdout
    import protocols

    for path in sorted(Path(protocols.__file__).parent.glob("*.yaml")):
        text = path.read_text()
        for named in re.findall(r"--protocol (\w+)", text):
            assert named == path.stem, f"{path.name} tells the user to run --protocol {named}"
        for flag in set(re.findall(r"(--[a-z][a-z-]+)", text)):
            assert flag in help_text, f"{path.name} advertises {flag}, which rig collect does not have"
