"""bench/fidelity.py's regrasp option: its own dataset key, a sim arm config that validates, clear errors."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from rig.config import load_config

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def fidelity():
    spec = importlib.util.spec_from_file_location("bench_fidelity", REPO / "bench" / "fidelity.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench_fidelity"] = module  # its dataclasses look their module up
    sys.path.insert(0, str(REPO / "bench"))  # as when it runs as a script: bench/machine.py
    try:
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(REPO / "bench"))
    return module


def test_a_regrasp_dataset_has_a_key_of_its_own(fidelity) -> None:
    size = fidelity.SIZES["small"]
    plain = fidelity.dataset_key("small", size)
    assert fidelity.dataset_key("small", size, (0.0, 0.0)) == plain, "no regrasp: the key it always had"
    a, b = fidelity.dataset_key("small", size, (2.0, 1.0)), fidelity.dataset_key("small", size, (2.0, 0.5))
    assert len({plain, a, b}) == 3


def test_the_regrasp_config_is_a_valid_sim_rig(fidelity, tmp_path: Path) -> None:
    path = tmp_path / "rig.yaml"
    path.write_text(yaml.safe_dump(fidelity._rig_config(7447, (2.0, 1.0))))
    cfg = load_config(path)
    assert cfg.sim_regrasps and cfg.devices["arm"].regrasp_mm == 2.0 and cfg.devices["arm"].regrasp_deg == 1.0
    path.write_text(yaml.safe_dump(fidelity._rig_config(7447)))
    assert not load_config(path).sim_regrasps


@pytest.mark.parametrize("values", [["-1", "2"], ["11", "0"], ["1", "nan"]])
def test_a_bad_regrasp_range_is_refused_before_anything_runs(values: list[str]) -> None:
    res = subprocess.run(
        [sys.executable, str(REPO / "bench" / "fidelity.py"), "--regrasp", *values],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )
    assert res.returncode == 2, res.stdout + res.stderr
    assert "--regrasp needs MM in [0, 10] and DEG in [0, 5]" in res.stderr, res.stderr
