"""Lab-network security on loopback: certificates (rig/tls.py), mutual TLS and access control
(rig/zenoh_security.py).

Every Zenoh session here is a peer on 127.0.0.1 with multicast scouting and gossip off and explicit
endpoints, using throw-away certificates made in tmp_path. Negative checks wait a bounded time for
something that must not happen, and each follows a positive check in the same setup.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import socket
import stat
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from rig.tls import CertificateError, make_ca, make_host_cert, make_lab_certificates, parse_host_spec
from rig.zenoh_security import (
    ALL_MESSAGES,
    TlsConfigError,
    acl_fragment,
    merge_fragments,
    tls_endpoint,
    tls_fragment,
    validate_tls_files,
)

RIG = "lab"
LOOPBACK = ["127.0.0.1", "localhost"]
NEGATIVE_WAIT_S = 1.0  # how long we wait for something that must not happen
POSITIVE_WAIT_S = 5.0  # upper bound for something that must happen (usually milliseconds)


# ---------------------------------------------------------------------------------------------- helpers


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def base_config(listen: list[str] | None = None, connect: list[str] | None = None) -> dict[str, Any]:
    return {
        "mode": "peer",
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "listen": {"endpoints": listen or []},
        "connect": {"endpoints": connect or []},
    }


def to_config(cfg: dict[str, Any]) -> zenoh.Config:
    return zenoh.Config.from_json5(json.dumps(cfg))


class Sessions:
    """Opens sessions and closes every one of them (and their declarations) at teardown."""

    def __init__(self) -> None:
        self.sessions: list[zenoh.Session] = []
        self.keep: list[Any] = []  # declarations stay alive until teardown

    def open(self, cfg: dict[str, Any]) -> zenoh.Session:
        s = zenoh.open(to_config(cfg))
        self.sessions.append(s)
        return s

    def hold(self, obj: Any) -> Any:
        self.keep.append(obj)
        return obj

    def close(self) -> None:
        for obj in reversed(self.keep):
            obj.undeclare()
        for s in reversed(self.sessions):
            s.close()


@pytest.fixture
def zs() -> Iterator[Sessions]:
    zenoh.init_log_from_env_or("error")
    sessions = Sessions()
    try:
        yield sessions
    finally:
        sessions.close()


@pytest.fixture(scope="module")
def rig_certs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("rig-certs")
    return make_lab_certificates(
        out,
        {name: LOOPBACK for name in ("arm-host", "ws", "viewer", "stranger")},
        days=2,
        ca_name="test rig CA",
    )


@pytest.fixture(scope="module")
def other_certs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A second, unrelated CA with a host certificate that is otherwise perfectly valid."""
    return make_lab_certificates(tmp_path_factory.mktemp("other-certs"), {"intruder": LOOPBACK}, days=2)


def tls_for(host: Any, ca: Path | None = None) -> dict[str, Any]:
    return tls_fragment(ca or host.ca_certificate, host.certificate, host.private_key)


def wait_alive(session: zenoh.Session, key: str, zs: Sessions) -> threading.Event:
    """Event set when ``session`` sees liveliness token ``key`` (history included)."""
    seen = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT and str(sample.key_expr) == key:
            seen.set()

    zs.hold(session.liveliness().declare_subscriber(key, on_sample, history=True))
    return seen


# ---------------------------------------------------------------------------------------------- rig/tls.py


def test_lab_certificates_layout_modes_and_extensions(tmp_path: Path) -> None:
    out = tmp_path / "certs"
    made = make_lab_certificates(out, {"arm-pc": ["192.168.1.10", "arm-pc.lab"], "ws": []}, days=30)
    assert set(made) == {"arm-pc", "ws"}
    assert stat.S_IMODE(os.stat(out / "ca.key").st_mode) == 0o600
    assert stat.S_IMODE(os.stat(made["arm-pc"].private_key).st_mode) == 0o600
    assert stat.S_IMODE(os.stat(made["arm-pc"].certificate).st_mode) == 0o644
    assert made["arm-pc"].hostnames == ("arm-pc", "arm-pc.lab")
    assert made["arm-pc"].ip_addresses == ("192.168.1.10",)
    assert made["ws"].hostnames == ("ws",) and made["ws"].ip_addresses == ()

    ca = x509.load_pem_x509_certificate((out / "ca.pem").read_bytes())
    cert = x509.load_pem_x509_certificate(made["arm-pc"].certificate.read_bytes())
    cert.verify_directly_issued_by(ca)
    assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "arm-pc"
    eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert ExtendedKeyUsageOID.SERVER_AUTH in eku and ExtendedKeyUsageOID.CLIENT_AUTH in eku
    assert cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca is False
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca is True
    lifetime = cert.not_valid_after_utc - cert.not_valid_before_utc
    assert dt.timedelta(days=30) <= lifetime <= dt.timedelta(days=30, minutes=11)


def test_lab_certificates_reuse_the_ca_and_refuse_to_overwrite(tmp_path: Path) -> None:
    first = make_lab_certificates(tmp_path, {"arm-pc": ["10.0.0.2"]})
    ca_before = (tmp_path / "ca.pem").read_bytes()
    second = make_lab_certificates(tmp_path, {"scanner-pc": ["10.0.0.3"]})
    assert (tmp_path / "ca.pem").read_bytes() == ca_before  # a host added later joins the same CA
    validate_tls_files(
        tmp_path / "ca.pem", second["scanner-pc"].certificate, second["scanner-pc"].private_key
    )
    cert_before = first["arm-pc"].certificate.read_bytes()
    with pytest.raises(CertificateError, match=r"arm-pc\.pem.*already exist.*overwrite"):
        make_lab_certificates(tmp_path, {"new-pc": [], "arm-pc": ["10.0.0.2"]})
    assert not (tmp_path / "new-pc.pem").exists()  # refused before writing anything
    assert first["arm-pc"].certificate.read_bytes() == cert_before
    make_lab_certificates(tmp_path, {"arm-pc": ["10.0.0.2"]}, overwrite=True)
    assert first["arm-pc"].certificate.read_bytes() != cert_before
    with pytest.raises(CertificateError, match="already exist"):
        make_ca("again", tmp_path, 10)


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda d: make_lab_certificates(d, {}), "no hosts given"),
        (lambda d: make_lab_certificates(d, {"bad/name": []}), "not a valid name"),
        (lambda d: make_lab_certificates(d, {"arm": "10.0.0.1"}), "list of strings"),
        (lambda d: make_lab_certificates(d, {"arm": ["not_a-host!"]}), "not a valid DNS name"),
        (lambda d: make_lab_certificates(d, {"arm": []}, days=0), "days=0 is out of range"),
        (lambda d: make_ca("", d, 10), "CA name '' is invalid"),
        (lambda d: make_host_cert(d / "nope.pem", d / "nope.key", "arm", d, [], [], 10), "does not exist"),
        (lambda d: make_host_cert(d / "x", d / "y", "arm_1", d, [], ["1.2.3"], 10), "not a valid address"),
        (lambda d: make_host_cert(d / "x", d / "y", "arm_1", d, [], [], 10), "no DNS name or IP address"),
    ],
)
def test_certificate_requests_with_bad_input_fail_clearly(tmp_path: Path, call: Any, message: str) -> None:
    with pytest.raises(CertificateError, match=message):
        call(tmp_path)


def test_host_cert_cannot_outlive_its_ca_or_use_a_foreign_key(tmp_path: Path) -> None:
    ca, ca_key = make_ca("short CA", tmp_path / "a", 5)
    with pytest.raises(CertificateError, match="outlive the CA"):
        make_host_cert(ca, ca_key, "arm", tmp_path / "a", [], [], 30)
    _, other_key = make_ca("other CA", tmp_path / "b", 5)
    with pytest.raises(CertificateError, match="does not belong to CA certificate"):
        make_host_cert(ca, other_key, "arm", tmp_path / "a", [], [], 1)


def test_parse_host_spec() -> None:
    assert parse_host_spec("arm-pc") == ("arm-pc", [])
    assert parse_host_spec("arm-pc:192.168.1.10,arm-pc.lab") == ("arm-pc", ["192.168.1.10", "arm-pc.lab"])
    assert parse_host_spec("ws:fe80::1") == ("ws", ["fe80::1"])
    with pytest.raises(CertificateError, match="without empty addresses"):
        parse_host_spec("ws:10.0.0.1,")
    with pytest.raises(CertificateError, match="not a valid name"):
        parse_host_spec(":10.0.0.1")


# ---------------------------------------------------------------------------------------------- validation


def test_validate_tls_files_accepts_a_good_set(rig_certs: dict[str, Any]) -> None:
    h = rig_certs["arm-host"]
    ident = validate_tls_files(h.ca_certificate, h.certificate, h.private_key)
    assert ident.common_name == "arm-host"
    assert ident.ca_common_name == "test rig CA"
    assert "127.0.0.1" in ident.ip_addresses and "localhost" in ident.dns_names


def test_validate_tls_files_names_file_and_field(
    tmp_path: Path, rig_certs: dict[str, Any], other_certs: dict[str, Any]
) -> None:
    h, o = rig_certs["arm-host"], other_certs["intruder"]
    fields = {"root_ca": "bus.tls.ca", "certificate": "hosts.arm.cert", "private_key": "hosts.arm.key"}
    garbage = tmp_path / "garbage.pem"
    garbage.write_text("not a certificate\n")
    ca, cert, key = h.ca_certificate, h.certificate, h.private_key
    # (root_ca, certificate, private_key), the field at fault, a phrase of the message
    cases = [
        ((tmp_path / "missing.pem", cert, key), "root_ca", "does not exist"),
        ((tmp_path, cert, key), "root_ca", "cannot be read"),
        ((garbage, cert, key), "root_ca", "is not a PEM certificate"),
        ((cert, cert, key), "root_ca", "is not a CA certificate"),
        ((ca, o.certificate, o.private_key), "certificate", "is not signed by the CA"),
        ((ca, garbage, key), "certificate", "is not a PEM certificate"),
        ((ca, cert, tmp_path / "nokey"), "private_key", "does not exist"),
        ((ca, cert, garbage), "private_key", "not an unencrypted PEM private key"),
        ((ca, cert, rig_certs["ws"].private_key), "private_key", "does not belong"),
    ]
    for files, kind, problem in cases:
        with pytest.raises(TlsConfigError, match=problem) as info:
            validate_tls_files(*files, fields=fields)
        bad_file = files[("root_ca", "certificate", "private_key").index(kind)]
        assert info.value.field == fields[kind] and info.value.path == bad_file
        assert str(info.value).startswith(f"{fields[kind]}: {bad_file}: ")
    later = dt.datetime.now(dt.UTC) + dt.timedelta(days=3)
    with pytest.raises(TlsConfigError, match="expired on") as info:
        validate_tls_files(ca, cert, key, now=later)
    assert info.value.field == "transport.link.tls.listen_certificate"  # default field names: Zenoh's keys
    with pytest.raises(ValueError, match="unknown keys"):
        validate_tls_files(ca, cert, key, fields={"cert": "x"})


# ---------------------------------------------------------------------------------------------- fragments


def test_tls_fragment_and_endpoints(tmp_path: Path) -> None:
    frag = tls_fragment(Path("ca.pem"), Path("h.pem"), Path("h.key"))
    tls = frag["transport"]["link"]["tls"]
    assert tls["root_ca_certificate"] == os.path.abspath("ca.pem")
    assert tls["listen_certificate"] == tls["connect_certificate"] == os.path.abspath("h.pem")
    assert tls["listen_private_key"] == tls["connect_private_key"] == os.path.abspath("h.key")
    assert tls["enable_mtls"] is True and tls["verify_name_on_connect"] is True
    assert frag["transport"]["link"]["protocols"] == ["tls"]
    assert (
        "protocols" not in tls_fragment(Path("a"), Path("b"), Path("c"), tls_only=False)["transport"]["link"]
    )
    assert tls_endpoint("tcp/192.168.1.10:7447") == "tls/192.168.1.10:7447"
    assert tls_endpoint("tls/[::]:7447") == "tls/[::]:7447"
    with pytest.raises(ValueError, match="only tcp/"):
        tls_endpoint("udp/10.0.0.1:7447")
    with pytest.raises(ValueError, match="not of the form"):
        tls_endpoint("10.0.0.1:7447")
    merged = merge_fragments(base_config(listen=["tls/127.0.0.1:1"]), frag, {"transport": {"link": {"x": 1}}})
    assert merged["transport"]["link"]["tls"] == tls and merged["transport"]["link"]["x"] == 1
    assert merged["listen"]["endpoints"] == ["tls/127.0.0.1:1"]
    assert "transport" not in base_config()  # inputs untouched


def test_acl_fragment_shape_and_zenoh_accepts_it() -> None:
    frag = acl_fragment(
        RIG, ["arm-host", "ws"], ["arm-host", "ws", "viewer", "scanner-pc"],
        host_devices={"scanner-pc": ["scanner"], "arm-host": ["arm", "ft"]},
        open_queries=[f"rig/{RIG}/recorder/status"],
    )  # fmt: skip
    acl = frag["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    # With host_devices a command host writes only its own devices' keys and the commanding process's.
    assert "rig-lab-command-hosts-all" not in rules
    assert set(rules["rig-lab-command-hosts-any"]["messages"]) | set(
        rules["rig-lab-command-hosts-to"]["messages"]
    ) == set(ALL_MESSAGES)
    assert rules["rig-lab-command-hosts-commanding"]["key_exprs"] == [
        "rig/lab/commander/**",
        "rig/lab/steps",
        "rig/lab/estimate/**",
    ]
    assert rules["rig-lab-host-arm-host-publish"]["key_exprs"] == [
        "rig/lab/arm/**",
        "rig/lab/ft/**",
        "rig/lab/alive/arm",
        "rig/lab/alive/ft",
    ]
    assert rules["rig-lab-host-ws-others-from"]["key_exprs"] == [
        "rig/lab/scanner/**",
        "rig/lab/arm/**",
        "rig/lab/ft/**",
    ]
    assert rules["rig-lab-host-ws-others-from"]["messages"] == ["reply"]
    assert rules["rig-lab-host-ws-others-to"]["messages"] == ["query"]
    assert "rig-lab-host-ws-publish" not in rules  # ws runs no device
    assert rules["rig-lab-hosts-protected-from"]["key_exprs"] == ["rig/lab/arm/**"]
    assert rules["rig-lab-host-scanner-pc-publish"]["key_exprs"] == [
        "rig/lab/scanner/**",
        "rig/lab/alive/scanner",
    ]
    assert "rig-lab-hosts-publish" not in rules  # with host_devices, publishing is per host
    assert rules["rig-lab-hosts-estimates"]["key_exprs"] == ["rig/lab/estimate/**"]  # rig estimate
    assert rules["rig-lab-hosts-estimates"]["messages"] == ["put", "delete"]
    subjects = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    assert subjects == {
        "rig-lab-command-hosts": ["arm-host", "ws"],
        "rig-lab-host-arm-host": ["arm-host"],
        "rig-lab-host-ws": ["ws"],
        "rig-lab-hosts": ["viewer", "scanner-pc"],
        "rig-lab-host-scanner-pc": ["scanner-pc"],
    }
    assert acl_fragment(RIG, ["a"], ["a"])["access_control"]["rules"][0]["messages"] == list(ALL_MESSAGES)
    for policy in acl["policies"]:
        assert set(policy["rules"]) <= set(rules) and set(policy["subjects"]) <= set(subjects)
    # Zenoh validates access control when a session opens: it must accept every variant we build.
    for variant in (frag, acl_fragment(RIG, ["a"], ["a"]), acl_fragment(RIG, ["a"], ["a", "b"])):
        s = zenoh.open(to_config(merge_fragments(base_config(listen=["tcp/127.0.0.1:0"]), variant)))
        s.close()


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"command_hosts": []}, "command_hosts is empty"),
        ({"command_hosts": ["ghost"]}, r"\['ghost'\] are not in all_hosts"),
        ({"command_hosts": "arm-host"}, "not one string"),
        ({"rig_name": "a/b"}, "cannot be one chunk"),
        ({"rig_name": "*"}, "cannot be one chunk"),
        ({"open_queries": [f"rig/{RIG}/arm/move"]}, "intersects"),
        ({"open_queries": ["rig/**"]}, "intersects"),
        ({"open_queries": ["a//b"]}, "not a valid key expression"),
        ({"host_devices": {"viewer": ["arm"]}}, "protected but runs on 'viewer'"),
        ({"host_devices": {"ghost": ["cam"]}}, "'ghost' is not in all_hosts"),
        ({"protected_devices": ["arm/x"]}, "cannot be one chunk"),
    ],
)
def test_acl_fragment_rejects_bad_input(kwargs: dict[str, Any], message: str) -> None:
    args: dict[str, Any] = {
        "rig_name": RIG,
        "command_hosts": ["arm-host"],
        "all_hosts": ["arm-host", "viewer"],
    }
    args.update(kwargs)
    with pytest.raises(ValueError, match=message):
        acl_fragment(**args)


# ---------------------------------------------------------------------------------------------- mutual TLS


def test_two_rig_peers_exchange_over_mutual_tls(zs: Sessions, rig_certs: dict[str, Any]) -> None:
    arm, ws = rig_certs["arm-host"], rig_certs["ws"]
    port = free_port()
    a = zs.open(merge_fragments(base_config(listen=[f"tls/127.0.0.1:{port}"]), tls_for(arm)))
    got: list[bytes] = []
    arrived = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        got.append(sample.payload.to_bytes())
        arrived.set()

    zs.hold(a.declare_subscriber(f"rig/{RIG}/ws/hello", on_sample))
    ready = wait_alive(a, f"rig/{RIG}/alive/ws", zs)
    # Dial by name: verify_name_on_connect checks the arm's certificate lists "localhost".
    b = zs.open(merge_fragments(base_config(connect=[f"tls/localhost:{port}"]), tls_for(ws)))
    zs.hold(b.liveliness().declare_token(f"rig/{RIG}/alive/ws"))
    assert ready.wait(POSITIVE_WAIT_S)
    b.put(f"rig/{RIG}/ws/hello", b"over mTLS")
    assert arrived.wait(POSITIVE_WAIT_S)
    assert got == [b"over mTLS"]
    # The link is TLS and each side knows the other by its certificate's common name.
    (link,) = list(a.info.links())
    assert link.src.startswith("tls/") and link.auth_identifier == "ws"
    (back,) = list(b.info.links())
    assert back.auth_identifier == "arm-host"


def _intruders(rig: dict[str, Any], other: dict[str, Any]) -> dict[str, dict[str, Any]]:
    ca = rig["arm-host"].ca_certificate
    intruder = other["intruder"]
    # A TLS client that trusts the rig CA but presents no certificate of its own.
    no_cert = {"transport": {"link": {"tls": {"root_ca_certificate": str(ca), "enable_mtls": False}}}}
    return {
        "cert from another CA": tls_for(intruder),
        "cert from another CA, trusting the rig CA": tls_for(intruder, ca=ca),
        "no client certificate": no_cert,
        "plain tcp": {},
    }


@pytest.mark.parametrize(
    "kind",
    [
        "cert from another CA",
        "cert from another CA, trusting the rig CA",
        "no client certificate",
        "plain tcp",
    ],
)
def test_session_without_a_rig_certificate_cannot_open(
    zs: Sessions, rig_certs: dict[str, Any], other_certs: dict[str, Any], kind: str
) -> None:
    port = free_port()
    zs.open(merge_fragments(base_config(listen=[f"tls/127.0.0.1:{port}"]), tls_for(rig_certs["arm-host"])))
    # Positive control: a rig host opens the same endpoint, failing outright if it cannot connect.
    good = base_config(connect=[f"tls/127.0.0.1:{port}"])
    good["connect"].update({"exit_on_failure": True, "timeout_ms": int(POSITIVE_WAIT_S * 1000)})
    zs.open(merge_fragments(good, tls_for(rig_certs["ws"])))

    proto = "tcp" if kind == "plain tcp" else "tls"
    bad = base_config(connect=[f"{proto}/127.0.0.1:{port}"])
    bad["connect"].update({"exit_on_failure": True, "timeout_ms": 500})
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zs.open(merge_fragments(bad, _intruders(rig_certs, other_certs)[kind]))


def test_rig_peer_refuses_to_dial_an_impostor(
    zs: Sessions, rig_certs: dict[str, Any], other_certs: dict[str, Any]
) -> None:
    port = free_port()
    zs.open(merge_fragments(base_config(listen=[f"tls/127.0.0.1:{port}"]), tls_for(other_certs["intruder"])))
    cfg = base_config(connect=[f"tls/127.0.0.1:{port}"])
    cfg["connect"].update({"exit_on_failure": True, "timeout_ms": 500})
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zs.open(merge_fragments(cfg, tls_for(rig_certs["arm-host"])))


def test_intruder_publishes_nothing_and_sees_no_liveliness(
    zs: Sessions, rig_certs: dict[str, Any], other_certs: dict[str, Any]
) -> None:
    port = free_port()
    a = zs.open(
        merge_fragments(base_config(listen=[f"tls/127.0.0.1:{port}"]), tls_for(rig_certs["arm-host"]))
    )
    zs.hold(a.liveliness().declare_token(f"rig/{RIG}/alive/arm"))
    received: list[str] = []
    ws_msg, intruder_msg = threading.Event(), threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        received.append(str(sample.key_expr))
        (ws_msg if str(sample.key_expr).endswith("/ws/stream") else intruder_msg).set()

    zs.hold(a.declare_subscriber(f"rig/{RIG}/**", on_sample))

    # Positive control: a rig peer sees the arm's token and its publication arrives.
    ws = zs.open(merge_fragments(base_config(connect=[f"tls/127.0.0.1:{port}"]), tls_for(rig_certs["ws"])))
    assert wait_alive(ws, f"rig/{RIG}/alive/arm", zs).wait(POSITIVE_WAIT_S)
    ws.put(f"rig/{RIG}/ws/stream", b"1")
    assert ws_msg.wait(POSITIVE_WAIT_S)

    # The intruder's session opens (peers retry in the background by default) but gets no link.
    bad = zs.open(
        merge_fragments(base_config(connect=[f"tls/127.0.0.1:{port}"]), tls_for(other_certs["intruder"]))
    )
    token_seen = wait_alive(bad, f"rig/{RIG}/alive/arm", zs)
    deadline = time.monotonic() + NEGATIVE_WAIT_S
    while time.monotonic() < deadline and not intruder_msg.is_set():
        bad.put(f"rig/{RIG}/arm/move", b"go")
        intruder_msg.wait(0.1)
    assert not intruder_msg.is_set() and received == [f"rig/{RIG}/ws/stream"]
    assert not token_seen.is_set()
    assert [r for r in bad.liveliness().get(f"rig/{RIG}/alive/**", timeout=0.3)] == []
    assert list(bad.info.peers_zid()) == []
    assert len(list(a.info.peers_zid())) == 1


# ------------------------------------------------------------------------------------------- access control


def test_acl_only_command_hosts_reach_the_arm(zs: Sessions, rig_certs: dict[str, Any]) -> None:
    """arm-host and ws are command hosts, viewer is a rig host, stranger has a rig cert but is not listed.

    Full mesh, every session enforcing the same ACL: viewer listens and arm-host dials it (so towards the
    viewer the arm host is the TLS client), ws and stranger dial both.
    """
    acl = acl_fragment(
        RIG,
        ["arm-host", "ws"],
        ["arm-host", "ws", "viewer"],
        host_devices={"viewer": ["cam"], "arm-host": ["arm"]},
    )
    p_arm, p_viewer = free_port(), free_port()
    dial_both = [f"tls/127.0.0.1:{p_arm}", f"tls/127.0.0.1:{p_viewer}"]

    def cfg(name: str, listen: list[str], connect: list[str]) -> dict[str, Any]:
        return merge_fragments(base_config(listen, connect), tls_for(rig_certs[name]), acl)

    viewer = zs.open(cfg("viewer", [f"tls/127.0.0.1:{p_viewer}"], []))
    arm = zs.open(cfg("arm-host", [f"tls/127.0.0.1:{p_arm}"], [f"tls/127.0.0.1:{p_viewer}"]))
    ws = zs.open(cfg("ws", [], dial_both))
    stranger = zs.open(cfg("stranger", [], dial_both))
    calls: list[str] = []  # the arm's command handler
    arm_invoked = threading.Event()
    fake_calls: list[str] = []  # a fake command queryable on the viewer

    def serve(
        session: zenoh.Session, key: str, log: list[str], answer: bytes, invoked: threading.Event
    ) -> None:
        def handler(query: zenoh.Query) -> None:
            log.append(str(query.key_expr))
            invoked.set()
            query.reply(key, answer)

        zs.hold(session.declare_queryable(key, handler))

    serve(arm, f"rig/{RIG}/arm/move", calls, b"moved", arm_invoked)
    serve(arm, f"rig/{RIG}/arm/stop", calls, b"stopped", arm_invoked)
    serve(viewer, f"rig/{RIG}/arm/move", fake_calls, b"FAKE", threading.Event())

    arm_got: list[str] = []
    marker = threading.Event()  # the viewer's own, allowed stream reached the arm

    def on_arm_sample(sample: zenoh.Sample) -> None:
        arm_got.append(str(sample.key_expr))
        if str(sample.key_expr) == f"rig/{RIG}/cam/image":
            marker.set()

    zs.hold(arm.declare_subscriber(f"rig/{RIG}/**", on_arm_sample))
    viewer_state: list[bytes] = []
    state_arrived = threading.Event()
    stranger_state: list[bytes] = []

    def on_viewer_state(sample: zenoh.Sample) -> None:
        viewer_state.append(sample.payload.to_bytes())  # also gets the viewer's own local spoof puts
        if sample.payload.to_bytes() == b"pose":
            state_arrived.set()

    zs.hold(viewer.declare_subscriber(f"rig/{RIG}/arm/state", on_viewer_state))
    zs.hold(stranger.declare_subscriber(f"rig/{RIG}/arm/state", lambda s: stranger_state.append(b"!")))

    # Liveliness as seen by ws, in arrival order (one subscriber: samples arrive in order per link).
    ws_alive: list[str] = []
    cam_on_ws, arm_on_ws = threading.Event(), threading.Event()

    ws_events = {f"rig/{RIG}/alive/cam": cam_on_ws, f"rig/{RIG}/alive/arm": arm_on_ws}

    def on_ws_alive(sample: zenoh.Sample) -> None:
        ws_alive.append(str(sample.key_expr))
        if str(sample.key_expr) in ws_events:
            ws_events[str(sample.key_expr)].set()

    zs.hold(ws.liveliness().declare_subscriber(f"rig/{RIG}/alive/**", on_ws_alive, history=True))
    cam_on_arm = wait_alive(arm, f"rig/{RIG}/alive/cam", zs)
    arm_on_viewer = wait_alive(viewer, f"rig/{RIG}/alive/arm", zs)
    # The viewer claims the arm's token before the arm has declared it, then declares its own.
    zs.hold(viewer.liveliness().declare_token(f"rig/{RIG}/alive/arm"))
    zs.hold(viewer.liveliness().declare_token(f"rig/{RIG}/alive/cam"))
    assert cam_on_ws.wait(POSITIVE_WAIT_S) and cam_on_arm.wait(POSITIVE_WAIT_S)
    assert ws_alive == [f"rig/{RIG}/alive/cam"]  # the fake arm token, sent first on that link, was dropped
    zs.hold(arm.liveliness().declare_token(f"rig/{RIG}/alive/arm"))
    assert arm_on_ws.wait(POSITIVE_WAIT_S) and arm_on_viewer.wait(POSITIVE_WAIT_S)
    # Zenoh knows each remote side by its certificate's common name: that is what the rules match.
    assert sorted(link.auth_identifier for link in arm.info.links()) == ["stranger", "viewer", "ws"]

    # Positive: a command host's command is served by the arm, never by the fake queryable.
    replies = [
        r.ok.payload.to_bytes() for r in ws.get(f"rig/{RIG}/arm/move", timeout=POSITIVE_WAIT_S) if r.ok
    ]
    assert replies == [b"moved"] and calls == [f"rig/{RIG}/arm/move"] and fake_calls == []
    calls.clear()
    arm_invoked.clear()

    # Commands as puts from the viewer (also on wildcard keys) and the stranger, then the viewer's own
    # stream on the same link: once that has arrived, the earlier puts would have too.
    for key in (f"rig/{RIG}/arm/move", "rig/**", f"rig/{RIG}/*/move", f"rig/{RIG}/arm/state"):
        viewer.put(key, b"spoof")
    stranger.put(f"rig/{RIG}/arm/move", b"spoof")
    viewer.put(f"rig/{RIG}/cam/image", b"img")
    arm.put(f"rig/{RIG}/arm/state", b"pose")
    assert marker.wait(POSITIVE_WAIT_S)
    assert state_arrived.wait(POSITIVE_WAIT_S) and viewer_state.count(b"pose") == 1  # it may subscribe

    # Negative: the same command query from the viewer and the stranger, plus wildcard queries that a
    # deny rule on the arm's keys alone would let through. Zenoh ends a query the arm host drops at once
    # (no replies, no timeout), so afterwards we still give a late handler call NEGATIVE_WAIT_S to show up.
    pending = {
        "viewer arm/move": viewer.get(f"rig/{RIG}/arm/move", timeout=NEGATIVE_WAIT_S),
        "viewer rig/**": viewer.get("rig/**", timeout=NEGATIVE_WAIT_S),
        "viewer */stop": viewer.get(f"rig/{RIG}/*/stop", timeout=NEGATIVE_WAIT_S),
        "stranger arm/move": stranger.get(f"rig/{RIG}/arm/move", timeout=NEGATIVE_WAIT_S),
    }
    answers = {name: [r.ok.payload.to_bytes() for r in h if r.ok] for name, h in pending.items()}
    # The viewer's own local fake queryable may answer the viewer; nothing else may.
    assert answers == {
        "viewer arm/move": [b"FAKE"],
        "viewer rig/**": [b"FAKE"],
        "viewer */stop": [],
        "stranger arm/move": [],
    }
    assert not arm_invoked.wait(NEGATIVE_WAIT_S) and calls == []
    assert sorted(arm_got) == [f"rig/{RIG}/arm/state", f"rig/{RIG}/cam/image"]  # own put, viewer's stream
    assert stranger_state == []
    assert ws_alive == [f"rig/{RIG}/alive/cam", f"rig/{RIG}/alive/arm"]


def test_arm_host_alone_enforces_on_ingress(zs: Sessions, rig_certs: dict[str, Any]) -> None:
    """Only the arm host runs the ACL; the viewer (a rig host, not a command host) runs none at all.

    The viewer knows the arm's queryable and sends its query (its querier matches), yet the arm's command
    handler never runs: the arm host drops the query on arrival. A command host's query is served.
    """
    acl = acl_fragment(RIG, ["arm-host", "ws"], ["arm-host", "ws", "viewer"])
    port = free_port()
    arm = zs.open(
        merge_fragments(base_config([f"tls/127.0.0.1:{port}"]), tls_for(rig_certs["arm-host"]), acl)
    )
    calls: list[str] = []

    invoked = threading.Event()

    def move(query: zenoh.Query) -> None:
        calls.append(str(query.key_expr))
        invoked.set()
        query.reply(f"rig/{RIG}/arm/move", b"moved")

    zs.hold(arm.declare_queryable(f"rig/{RIG}/arm/move", move))
    zs.hold(arm.liveliness().declare_token(f"rig/{RIG}/alive/arm"))
    ws = zs.open(merge_fragments(base_config(connect=[f"tls/127.0.0.1:{port}"]), tls_for(rig_certs["ws"])))
    viewer = zs.open(
        merge_fragments(base_config(connect=[f"tls/127.0.0.1:{port}"]), tls_for(rig_certs["viewer"]))
    )
    assert wait_alive(ws, f"rig/{RIG}/alive/arm", zs).wait(POSITIVE_WAIT_S)
    assert wait_alive(viewer, f"rig/{RIG}/alive/arm", zs).wait(POSITIVE_WAIT_S)

    replies = [
        r.ok.payload.to_bytes() for r in ws.get(f"rig/{RIG}/arm/move", timeout=POSITIVE_WAIT_S) if r.ok
    ]
    assert replies == [b"moved"] and calls == [f"rig/{RIG}/arm/move"]
    calls.clear()
    invoked.clear()

    querier = zs.hold(viewer.declare_querier(f"rig/{RIG}/arm/move", timeout=NEGATIVE_WAIT_S))
    assert querier.matching_status.matching  # the viewer does route its command to the arm host
    for key in (f"rig/{RIG}/arm/move", "rig/**"):
        assert [r for r in viewer.get(key, timeout=NEGATIVE_WAIT_S) if r.ok] == []
    assert [r for r in querier.get() if r.ok] == []
    assert not invoked.wait(NEGATIVE_WAIT_S) and calls == []


def test_rig_config_with_tls_and_acl_builds_a_checked_session_config(tmp_path) -> None:
    """The lab path end to end through rig.config and rig.bus: per-host certificate files next to the CA,
    validated before Zenoh sees them, and the arm's host required in command_hosts."""
    import yaml as _yaml

    from rig import bus as _bus
    from rig.config import load_config
    from rig.errors import ConfigError as _ConfigError
    from rig.tls import make_lab_certificates
    from tests.support import minimal_raw_config

    certs = tmp_path / "certs"
    make_lab_certificates(certs, {"rt-pc": ["127.0.0.1"], "ws": ["127.0.0.1"]})
    raw = minimal_raw_config("lab")
    raw["hosts"] = {"rt-pc": {"listen": ["tls/127.0.0.1:17447"]}, "ws": {"listen": ["tls/127.0.0.1:17448"]}}
    raw["devices"] = {"arm": {"kind": "arm", "backend": "sim", "host": "rt-pc"}}
    raw["zenoh"] = {"tls": {"root_ca": "certs/ca.pem"}, "access_control": {"command_hosts": ["ws"]}}
    path = tmp_path / "lab.yaml"
    path.write_text(_yaml.safe_dump(raw))
    with pytest.raises(_ConfigError, match="must include 'rt-pc', the host of the arm"):
        load_config(path)
    raw["zenoh"]["access_control"]["command_hosts"] = ["rt-pc", "ws"]
    path.write_text(_yaml.safe_dump(raw))
    cfg = load_config(path)
    conf = _bus.session_config(cfg, "rt-pc")
    tls = conf["transport"]["link"]["tls"]
    assert tls["listen_certificate"].endswith("rt-pc.pem") and tls["enable_mtls"] is True
    assert conf["access_control"]["enabled"] is True
    with pytest.raises(_bus.BusError, match="pass --host or set RIG_HOST"):
        _bus.session_config(cfg, None)
    (certs / "ws.key").write_text("not a key")
    with pytest.raises(_ConfigError, match=r"zenoh\.tls\.private_key"):
        _bus.session_config(cfg, "ws")


def test_only_the_sim_world_host_may_write_sim_keys(tmp_path) -> None:
    """Issue 14 item 5: the `sim` pseudo-device (rig/<rig>/sim/**: mount, truth) is allowed to the host that
    runs the sim world only, so a read-only host can neither answer sim/mount nor publish sim/truth; and sim
    devices split across hosts (two worlds) are refused by the config."""
    import yaml as _yaml

    from rig import bus as _bus
    from rig.config import load_config
    from rig.errors import ConfigError as _ConfigError
    from rig.tls import make_lab_certificates
    from tests.support import minimal_raw_config

    make_lab_certificates(tmp_path / "certs", {h: ["127.0.0.1"] for h in ("rt-pc", "ws", "viewer")})
    raw = minimal_raw_config("lab")
    raw["hosts"] = {
        h: {"listen": [f"tls/127.0.0.1:{17450 + i}"]} for i, h in enumerate(("rt-pc", "ws", "viewer"))
    }
    raw["devices"] = {
        "arm": {"kind": "arm", "backend": "sim", "host": "rt-pc"},
        "ft": {"kind": "ft", "backend": "sim", "host": "rt-pc"},
        "scanner": {"kind": "scanner", "backend": "sim", "host": "rt-pc"},
    }
    raw["zenoh"] = {"tls": {"root_ca": "certs/ca.pem"}, "access_control": {"command_hosts": ["rt-pc", "ws"]}}
    path = tmp_path / "lab.yaml"
    path.write_text(_yaml.safe_dump(raw))
    cfg = load_config(path)
    assert cfg.sim_host == "rt-pc"
    acl = _bus.session_config(cfg, "viewer")["access_control"]
    rules = {r["id"]: r for r in acl["rules"]}
    viewer_policies = [
        p
        for p in acl["policies"]
        if any("viewer" in s["cert_common_names"] for s in acl["subjects"] if s["id"] in p["subjects"])
    ]
    viewer_allows = [
        rules[r]
        for p in viewer_policies
        for r in p["rules"]
        if rules[r]["permission"] == "allow" and "ingress" in rules[r]["flows"]
    ]
    written = {
        k
        for r in viewer_allows
        if {"put", "declare_queryable", "liveliness_token"} & set(r["messages"])
        for k in r["key_exprs"]
    }
    assert not any("sim" in k or k == "**" for k in written), written
    raw["devices"]["scanner"]["host"] = "viewer"
    path.write_text(_yaml.safe_dump(raw))
    with pytest.raises(
        _ConfigError, match=r"sim devices are split across hosts.*simulated world is one process"
    ):
        load_config(path)


@pytest.mark.slow
def test_a_command_host_that_is_not_the_sim_host_cannot_write_sim_keys(tmp_path, zs: Sessions) -> None:
    """The sim rig on rt-pc (the sim world's host) and the workstation ws, both command hosts, TLS and the
    rules from rig/bus.py. ws runs the collect path (claim the arm, mount a tool on sim/mount, move, scan,
    read sim/truth) and then tries to write the sim world's keys: publish sim/truth (also on wildcard keys),
    serve sim/mount, declare a liveliness token under sim/**. A tool on rt-pc (the recorder of a collect
    run there, say) sees none of it: its query on sim/mount is answered by the sim world alone."""
    import yaml as _yaml

    from drivers.host import DeviceHost
    from rig import bus as _bus
    from rig import messages as m
    from rig.client import RigClient
    from rig.collect import command_rig
    from rig.config import load_config, repo_configs_dir
    from rig.tls import make_lab_certificates

    make_lab_certificates(tmp_path / "certs", {h: ["127.0.0.1"] for h in ("rt-pc", "ws")})
    raw = _yaml.safe_load((repo_configs_dir() / "sim.yaml").read_text())
    raw["rig"]["name"] = RIG
    raw["hosts"] = {h: {"listen": [f"tls/127.0.0.1:{free_port()}"]} for h in ("rt-pc", "ws")}
    for dev in raw["devices"].values():
        dev["host"] = "rt-pc"
    raw["zenoh"]["tls"] = {"root_ca": "certs/ca.pem"}
    raw["zenoh"]["access_control"] = {"command_hosts": ["rt-pc", "ws"]}
    path = tmp_path / "lab.yaml"
    path.write_text(_yaml.safe_dump(raw))
    cfg = load_config(path)
    assert cfg.sim_host == "rt-pc"
    keys = _bus.Keys(RIG)
    truth_key, mount_key = keys.stream("sim", "truth"), keys.command("sim", "mount")

    with DeviceHost(cfg, "rt-pc", seed=0):
        ws = zs.open(_bus.tool_session_config(cfg, "ws"))
        tool = zs.open(_bus.tool_session_config(cfg, "rt-pc"))  # a tool on the sim world's host
        seen: list[tuple[str, bytes]] = []  # what reaches the rt-pc tool under sim/** and on the steps
        marker = threading.Event()

        def on_sample(sample: zenoh.Sample) -> None:
            seen.append((str(sample.key_expr), sample.payload.to_bytes()))
            if str(sample.key_expr) == keys.steps:
                marker.set()

        zs.hold(tool.declare_subscriber(f"rig/{RIG}/sim/**", on_sample))
        zs.hold(tool.declare_subscriber(keys.steps, on_sample))
        tokens: list[str] = []
        commander_seen = threading.Event()

        def on_token(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                tokens.append(str(sample.key_expr))
                if str(sample.key_expr).startswith(f"rig/{RIG}/commander/"):
                    commander_seen.set()

        zs.hold(tool.liveliness().declare_subscriber(f"rig/{RIG}/sim/**", on_token, history=True))
        zs.hold(tool.liveliness().declare_subscriber(keys.all_commanders, on_token, history=True))
        ws_truths: list[int] = []
        truth_on_ws = threading.Event()

        def on_truth(sample: zenoh.Sample) -> None:
            ws_truths.append(_bus.raw_message(sample).sequence)
            truth_on_ws.set()

        zs.hold(ws.declare_subscriber(truth_key, on_truth))

        # The collect path from ws: it commands the arm and queries the sim world's queryables.
        client = RigClient(ws, cfg)
        try:
            watcher = _bus.AliveWatcher(ws, keys)
            watcher.wait_for(["arm", "ft", "scanner", "sim"], POSITIVE_WAIT_S * 6)
            watcher.close()
            with command_rig(cfg, ws, "acl test"):
                assert commander_seen.wait(POSITIVE_WAIT_S)  # ws's commander token reached rt-pc
                client.mount("spatula_1")
                target = client.pose()
                target[2, 3] += 0.01
                moved = client.move_to(target, 0.05, 0.5, 30.0)
                assert moved.ok, moved.message
                assert abs(client.pose()[2, 3] - target[2, 3]) < 0.002
                client.scan(timeout_s=60.0)
                assert truth_on_ws.wait(POSITIVE_WAIT_S * 6) and ws_truths  # ws reads sim/truth
        finally:
            client.close()

        # ws now tries to write the sim world's keys, then sends a marker on the same links.
        fake_calls: list[str] = []
        fake_invoked = threading.Event()

        def fake(query: zenoh.Query) -> None:
            fake_calls.append(str(query.key_expr))
            fake_invoked.set()
            query.reply(mount_key, b"FAKE")

        for key in (mount_key, f"rig/{RIG}/sim/**", "rig/**"):
            zs.hold(ws.declare_queryable(key, fake))
        zs.hold(ws.liveliness().declare_token(f"rig/{RIG}/sim/forged"))
        for key in (truth_key, f"rig/{RIG}/*/truth", "rig/**"):
            ws.put(key, b"forged")
        commander_seen.clear()
        zs.hold(ws.liveliness().declare_token(keys.commander("marker")))
        ws.put(keys.steps, b"marker")
        assert marker.wait(POSITIVE_WAIT_S) and commander_seen.wait(POSITIVE_WAIT_S)

        assert [k for k, payload in seen if payload == b"forged"] == []
        assert not [t for t in tokens if t.startswith(f"rig/{RIG}/sim/")], tokens
        request = m.MountRequest(object_id="spatula_1", surface="table")
        for key in (mount_key, f"rig/{RIG}/sim/**"):
            replies = [
                r.ok.payload.to_bytes()
                for r in tool.get(key, payload=m.encode(request), timeout=POSITIVE_WAIT_S * 6)
                if r.ok
            ]
            assert b"FAKE" not in replies and replies, (key, replies)
        mounted = _bus.call(tool, mount_key, request, POSITIVE_WAIT_S * 6)
        assert mounted.ok, mounted.message  # the sim world's own answer
        assert not fake_invoked.wait(NEGATIVE_WAIT_S) and fake_calls == []
