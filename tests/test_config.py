"""Rig configs: the shipped ones validate; each mistake gives one clear error naming file and field."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from rig.config import default_config_path, describe, load_config, parse_config, repo_configs_dir
from rig.errors import ConfigError
from tests.support import lab_example_with_certs, minimal_raw_config


def write(tmp_path: Path, raw: dict, name: str = "rig.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(raw))
    return path


@pytest.mark.parametrize("name", ["sim.yaml", "lab_example.yaml"])
def test_shipped_configs_validate(name: str, tmp_path: Path) -> None:
    path = lab_example_with_certs(tmp_path) if name == "lab_example.yaml" else repo_configs_dir() / name
    cfg = load_config(path)
    assert cfg.safety.max_force_n > 0
    assert set(cfg.devices) == {"arm", "ft", "scanner"}


def test_lab_example_is_secure_by_default(tmp_path: Path) -> None:
    """Mutual TLS and access control on the arm's commands; without its certificates the shipped file is
    refused with the `rig bus certs` command that makes them."""
    with pytest.raises(ConfigError) as err:
        load_config(repo_configs_dir() / "lab_example.yaml")
    assert "zenoh.tls.root_ca" in str(err.value) and "does not exist" in str(err.value)
    assert (
        "rig bus certs --out configs/certs --host rt-pc:192.168.10.2 --host camera-pc:192.168.10.3 "
        "--host ws:192.168.10.4`" in str(err.value)
    )
    cfg = load_config(lab_example_with_certs(tmp_path))
    assert cfg.zenoh.tls is not None and not cfg.zenoh.insecure
    assert cfg.zenoh.access_control is not None and cfg.zenoh.access_control.enabled
    assert set(cfg.zenoh.access_control.command_hosts) == {"rt-pc", "ws"}
    assert all(ep.startswith("tls/") for h in cfg.hosts.values() for ep in h.listen)


@pytest.mark.parametrize(
    "endpoint, loopback",
    [
        ("tcp/127.0.0.1:7447", True),
        ("tcp/127.3.2.1:7447", True),
        ("tcp/localhost:7447", True),
        ("tcp/[::1]:7447", True),
        ("unixsock-stream//tmp/rig.sock", True),
        ("tcp/192.168.10.2:7447", False),
        ("tcp/0.0.0.0:7447", False),
        ("tcp/[::]:7447", False),
        ("udp/10.0.0.5:7447", False),
        ("tcp/rt-pc.lab:7447", False),
        ("tcp/192.168.10.2:7447#iface=eth0", False),
    ],
)
def test_network_endpoints_without_tls_are_refused(tmp_path: Path, endpoint: str, loopback: bool) -> None:
    raw = minimal_raw_config()
    raw["hosts"] = {"rt-pc": {"listen": [endpoint]}, "ws": {"listen": ["tcp/127.0.0.1:7448"]}}
    if loopback:
        load_config(write(tmp_path, raw))
        return
    msg = check_error(
        tmp_path,
        raw,
        "hosts.rt-pc.listen[0]",
        "listens on the network without TLS",
        "any computer there could join the bus and command the arm",
        "rig bus certs --out certs --host rt-pc:",
        "--host ws:127.0.0.1",
        "zenoh.insecure: true",
    )
    assert "docs/lab_network.md" in msg
    raw["zenoh"] = {"insecure": True}
    cfg = load_config(write(tmp_path, raw))  # the operator said the network is trusted
    assert "zenoh.insecure" in describe(cfg)


def test_tls_needs_tls_endpoints_and_tls_endpoints_need_tls(tmp_path: Path) -> None:
    path = lab_example_with_certs(tmp_path)
    raw = yaml.safe_load(path.read_text())
    raw["hosts"]["ws"]["listen"] = ["tcp/127.0.0.1:7447"]
    path.write_text(yaml.safe_dump(raw))
    with pytest.raises(
        ConfigError, match=r"hosts\.ws\.listen\[0\]: tcp/127\.0\.0\.1:7447: with zenoh\.tls every"
    ):
        load_config(path)
    raw = minimal_raw_config()
    raw["hosts"]["local"]["listen"] = ["tls/127.0.0.1:7447"]
    check_error(
        tmp_path, raw, "hosts.local.listen[0]: tls/127.0.0.1:7447 needs certificates", "rig bus certs"
    )
    raw = yaml.safe_load((repo_configs_dir() / "lab_example.yaml").read_text())
    raw["zenoh"]["insecure"] = True
    (tmp_path / "both.yaml").write_text(yaml.safe_dump(raw))
    with pytest.raises(ConfigError, match="insecure: true accepts a network without TLS or without access"):
        load_config(tmp_path / "both.yaml")


def test_default_is_the_sim_rig(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("RIG_CONFIG", raising=False)
    cfg = load_config()
    assert default_config_path().name == "sim.yaml"
    assert cfg.is_simulated and cfg.rig.name == "sim"
    assert not cfg.zenoh.multicast_scouting
    assert all(ep.startswith("tcp/127.0.0.1:") for ep in cfg.hosts["local"].listen)


def test_lab_example_describes_the_paper_rig(tmp_path: Path) -> None:
    cfg = load_config(lab_example_with_certs(tmp_path))
    assert cfg.devices["arm"].backend == "panda"
    assert cfg.devices["ft"].backend == "netft_udp" and cfg.devices["ft"].rdt_port == 49152
    assert cfg.devices["scanner"].backend == "gentl"
    assert sum(o.split == "train" for o in cfg.objects.values()) == 4
    T = cfg.frames.camera_to_base.matrix()
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)


def test_every_lab_example_field_is_commented() -> None:
    """Each key has a comment inline, or one above it (a comment may cover a run of sibling keys)."""
    lines = (repo_configs_dir() / "lab_example.yaml").read_text().splitlines()
    brief = {"spatula_2", "spatula_3", "spatula_4", "spatula_5", "spatula_6"}  # same fields as spatula_1
    for i, line in enumerate(lines):
        stripped = line.strip()
        section = stripped.endswith(":")  # a section header: its children carry the comments
        if (
            not stripped
            or stripped.startswith("#")
            or ":" not in stripped
            or section
            or stripped.split(":")[0] in brief
        ):
            continue
        indent = len(line) - len(line.lstrip())
        j = i
        ok = "#" in line
        while not ok and j > 0:
            j -= 1
            prev = lines[j]
            if prev.strip().startswith("#"):
                ok = True
            elif not prev.strip() or len(prev) - len(prev.lstrip()) != indent:
                break
        if not ok:
            pytest.fail(f"lab_example.yaml line {i + 1} has no comment: {line!r}")


def check_error(tmp_path: Path, raw: dict, *needles: str) -> str:
    path = write(tmp_path, raw)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: "), msg
    for needle in needles:
        assert needle in msg, msg
    assert "\n" not in msg, "one error, one line"
    return msg


def test_typo_key_suggests_the_right_one(tmp_path: Path) -> None:
    raw = minimal_raw_config()
    raw["safety"]["max_forse_n"] = raw["safety"].pop("max_force_n")
    msg = check_error(tmp_path, raw, "safety.max_forse_n", "unknown key", "did you mean 'max_force_n'")
    assert "max_force_n" in msg


def test_typo_key_in_a_device(tmp_path: Path) -> None:
    raw = minimal_raw_config()
    raw["devices"] = {"ft": {"kind": "ft", "backend": "netft_udp", "ip": "10.0.0.2", "rat_hz": 100}}
    check_error(tmp_path, raw, "devices.ft.rat_hz", "unknown key", "did you mean 'rate_hz'")


def test_wrong_type(tmp_path: Path) -> None:
    raw = minimal_raw_config()
    raw["safety"]["max_speed_m_s"] = "fast"
    check_error(tmp_path, raw, "safety.max_speed_m_s", "valid number", "'fast'")


def test_out_of_range(tmp_path: Path) -> None:
    raw = minimal_raw_config()
    raw["devices"] = {"ft": {"kind": "ft", "backend": "netft_udp", "ip": "10.0.0.2", "rdt_port": 70000}}
    check_error(tmp_path, raw, "devices.ft.rdt_port", "less than or equal to 65535", "70000")


def test_workspace_box_must_be_ordered(tmp_path: Path) -> None:
    raw = minimal_raw_config()
    raw["safety"]["workspace"]["min"][2] = 0.9
    check_error(tmp_path, raw, "safety.workspace", "min.z (0.9) must be below max.z (0.6)")


def test_missing_referenced_file(tmp_path: Path) -> None:
    raw = minimal_raw_config()
    raw["devices"] = {
        "scanner": {"kind": "scanner", "backend": "gentl", "serial": "X", "cti": "nope/phoxi.cti"}
    }
    check_error(tmp_path, raw, "devices.scanner.cti", "does not exist", str(tmp_path / "nope/phoxi.cti"))


def test_missing_tls_file(tmp_path: Path) -> None:
    raw = minimal_raw_config()
    (tmp_path / "ca.pem").write_text("x")
    raw["zenoh"] = {
        "tls": {"root_ca": "ca.pem", "certificate": "host.pem", "private_key": "host.key"},
        "access_control": {"command_hosts": ["local"]},
    }
    check_error(
        tmp_path, raw, "zenoh.tls.certificate", "does not exist", "Make the certificates with `rig bus certs"
    )


def test_tls_without_access_control_needs_insecure(tmp_path: Path) -> None:
    """Issue 14 item 5: a command certificate without the rules lets any host with a rig certificate
    command the arm; the config must say zenoh.insecure: true to accept that."""
    raw = minimal_raw_config()
    for name in ("ca.pem", "host.pem", "host.key"):
        (tmp_path / name).write_text("x")
    raw["zenoh"] = {"tls": {"root_ca": "ca.pem", "certificate": "host.pem", "private_key": "host.key"}}
    check_error(tmp_path, raw, "zenoh", "without zenoh.access_control", "zenoh.insecure: true")
    raw["zenoh"]["access_control"] = {"enabled": False, "command_hosts": ["local"]}
    check_error(tmp_path, raw, "zenoh", "without zenoh.access_control")
    raw["zenoh"]["insecure"] = True
    raw["hosts"]["local"]["listen"] = ["tls/127.0.0.1:17999"]
    assert load_config(write(tmp_path, raw)).zenoh.insecure
    raw["zenoh"]["access_control"]["enabled"] = True
    check_error(tmp_path, raw, "zenoh", "insecure: true accepts", "remove it")


def test_referenced_file_relative_to_the_config(tmp_path: Path) -> None:
    raw = minimal_raw_config()
    (tmp_path / "phoxi.cti").write_text("")
    raw["devices"] = {"scanner": {"kind": "scanner", "backend": "gentl", "serial": "X", "cti": "phoxi.cti"}}
    cfg = load_config(write(tmp_path, raw))
    assert cfg.devices["scanner"].cti == tmp_path / "phoxi.cti"


def test_missing_required_field(tmp_path: Path) -> None:
    raw = minimal_raw_config()
    del raw["safety"]["max_torque_nm"]
    check_error(tmp_path, raw, "safety.max_torque_nm", "required")


def test_unknown_backend_and_kind(tmp_path: Path) -> None:
    raw = minimal_raw_config()
    raw["devices"] = {"arm": {"kind": "arm", "backend": "ur5"}}
    check_error(tmp_path, raw, "devices.arm.backend", "'fr3', 'panda', 'sim'", "'ur5'")
    raw["devices"] = {"arm": {"kind": "gripper", "backend": "sim"}}
    check_error(tmp_path, raw, "devices.arm.kind", "'gripper'")


def test_device_on_unknown_host(tmp_path: Path) -> None:
    raw = minimal_raw_config()
    raw["devices"] = {"arm": {"kind": "arm", "backend": "sim", "host": "rt-pc"}}
    check_error(tmp_path, raw, "devices.arm.host", "'rt-pc'", "not under hosts")


def test_unknown_sim_model(tmp_path: Path) -> None:
    raw = minimal_raw_config()
    raw["objects"] = {"spoon": {"kind": "spatula", "sim_model": "spoon_9"}}
    check_error(tmp_path, raw, "objects.spoon.sim_model", "unknown sim model 'spoon_9'", "spatula_1")


def test_access_control_needs_tls(tmp_path: Path) -> None:
    raw = minimal_raw_config()
    raw["zenoh"] = {"access_control": {"command_hosts": ["local"]}}
    check_error(tmp_path, raw, "zenoh", "configure zenoh.tls")


def test_bad_endpoint_and_bad_name(tmp_path: Path) -> None:
    raw = minimal_raw_config()
    raw["hosts"]["local"]["listen"] = ["127.0.0.1:7447"]
    check_error(tmp_path, raw, "hosts.local.listen[0]", "'127.0.0.1:7447'")
    raw = minimal_raw_config()
    raw["rig"]["name"] = "My Rig"
    check_error(tmp_path, raw, "rig.name", "'My Rig'")


def test_yaml_syntax_error_names_the_line(tmp_path: Path) -> None:
    path = tmp_path / "broken.yaml"
    path.write_text("rig:\n  name: x\nhosts: [unclosed\n")
    with pytest.raises(ConfigError, match=r"broken\.yaml: line \d+, column \d+: not valid YAML"):
        load_config(path)


def test_not_a_file_and_not_a_mapping(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(tmp_path / "missing.yaml")
    path = tmp_path / "list.yaml"
    path.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="must be a YAML mapping"):
        load_config(path)


def test_transform_rotation_forms() -> None:
    raw = minimal_raw_config()
    raw["frames"] = {"camera_to_base": {"translation": [1, 2, 3], "quaternion": [0, 0, 0.7071068, 0.7071068]}}
    T = parse_config(raw).frames.camera_to_base.matrix()
    np.testing.assert_allclose(T[:3, 0], [0, 1, 0], atol=1e-6)
    raw["frames"]["camera_to_base"]["rpy"] = [0, 0, 1]
    with pytest.raises(ConfigError, match="either rpy or quaternion"):
        parse_config(raw, "x.yaml")


def test_sim_models_come_from_the_registered_sim_catalogues(tmp_path: Path, monkeypatch) -> None:
    import drivers.sim
    import rig.config as rc
    from drivers.sim.host import CHAIN_ID

    assert drivers.sim.CHAIN_MODEL == CHAIN_ID
    assert set(drivers.sim.object_models()) <= set(rc.sim_models()), "the sim backend's entry point"
    assert "spatula_1" in rc.sim_models() and "bike_chain" in rc.sim_models()
    monkeypatch.setattr(rc, "_SIM_CATALOGUES", dict(rc._SIM_CATALOGUES))
    rc.register_sim_catalogue("kitchen", lambda: ["spoon_9"])
    raw = minimal_raw_config()
    raw["objects"] = {"spoon": {"kind": "spatula", "sim_model": "spoon_9"}}
    assert load_config(write(tmp_path, raw)).objects["spoon"].sim_model == "spoon_9"


def test_no_registered_sim_catalogue_is_a_clear_error(tmp_path: Path, monkeypatch) -> None:
    import rig.config as rc

    monkeypatch.setattr(rc, "_SIM_CATALOGUES", {})
    monkeypatch.setattr(rc, "_discovered", False)
    monkeypatch.setattr(rc, "entry_points", lambda group: [])
    raw = minimal_raw_config()
    assert load_config(write(tmp_path, raw)).objects == {}, "no sim_model named: nothing to look up"
    raw["objects"] = {"spoon": {"kind": "spatula", "sim_model": "spatula_1"}}
    check_error(tmp_path, raw, "objects.spoon.sim_model", "no simulated backend registered", "make setup")


def test_a_broken_sim_catalogue_plugin_is_a_clear_error(tmp_path: Path, monkeypatch) -> None:
    import rig.config as rc

    class Broken:
        name, value = "broken", "nowhere:models"

        def load(self):
            raise ImportError("No module named 'nowhere'")

    monkeypatch.setattr(rc, "_SIM_CATALOGUES", {})
    monkeypatch.setattr(rc, "_discovered", False)
    monkeypatch.setattr(rc, "entry_points", lambda group: [Broken()])
    raw = minimal_raw_config()
    raw["objects"] = {"spoon": {"kind": "spatula", "sim_model": "spatula_1"}}
    check_error(tmp_path, raw, "objects.spoon.sim_model", "'broken' (nowhere:models) could not be loaded")


def test_step_tilt_and_recovery_limits_are_validated(tmp_path: Path) -> None:
    raw = minimal_raw_config()
    cfg = load_config(write(tmp_path, raw))
    assert (cfg.safety.max_step_m, cfg.safety.max_tilt_rad, cfg.safety.auto_recover) == (0.4, 1.4, None)
    for field, value, needle in [
        ("max_step_m", 0, "safety.max_step_m: input should be greater than 0"),
        ("max_step_m", 2.0, "safety.max_step_m: input should be less than or equal to 1"),
        ("max_tilt_rad", -0.1, "safety.max_tilt_rad: input should be greater than 0"),
        ("max_tilt_rad", 4.0, "safety.max_tilt_rad: input should be less than or equal to 3.14159"),
        ("auto_recover", "maybe", "safety.auto_recover"),
    ]:
        bad = minimal_raw_config()
        bad["safety"][field] = value
        check_error(tmp_path, bad, needle)
    bad = minimal_raw_config()
    bad["safety"].update(max_step_m=0.04, retract_m=0.05)
    check_error(
        tmp_path, bad, "retract_m (0.05 m) is longer than max_step_m (0.04 m)", "would refuse the retract"
    )
    shipped = load_config(repo_configs_dir() / "sim.yaml")
    assert shipped.auto_recover and shipped.safety.max_step_m == 0.4
    lab = load_config(lab_example_with_certs(tmp_path))
    assert lab.safety.auto_recover is False and not lab.auto_recover and lab.safety.max_step_m == 0.35
