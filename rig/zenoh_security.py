"""Zenoh configuration fragments for a lab network: mutual TLS and access control for the arm's commands.

The bus module merges these dicts into a session's Zenoh config before ``zenoh.Config.from_json5``. They
are plain data, built from arguments only; :func:`validate_tls_files` is the one function here that reads
files, so the bus can stop on a bad certificate with the file and the config field at fault instead of
opening a session that silently never connects.

**TLS** (:func:`tls_fragment`): every host presents its certificate from the rig CA both when it accepts
(``listen_*``) and when it dials (``connect_*``), requires the other side's (``enable_mtls``), and checks that
the certificate of a host it dials names the address it dialled (``verify_name_on_connect``). Only the
``tls`` link protocol is enabled, so a plain ``tcp/`` endpoint can neither be listened on nor dialled.
A host without a certificate from the rig's CA cannot open a link at all.

**Access control** (:func:`acl_fragment`): Zenoh identifies the remote side of each link by the common name
of its certificate and filters the messages crossing that link: ``ingress`` rules on what arrives from a
remote host, ``egress`` rules on what is sent to it. The session that serves the arm's queryables (the
arm's host) must enforce the rules, on ingress: a command from a host that is not a command host is dropped
there, before any queryable sees it. The same fragment is meant for every host of the rig, which adds an
egress check (commands are never routed to a non-command host) and protects the other hosts' devices from
hosts that are not part of the rig at all. The exact rules are in :func:`acl_fragment`'s docstring and in
``docs/lab_network.md``.
"""

from __future__ import annotations

import datetime as _dt
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh
from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from rig.errors import ConfigError
from rig.tls import CertificateError, load_certificate, load_private_key

__all__ = [
    "ALL_MESSAGES",
    "TlsConfigError",
    "TlsIdentity",
    "acl_fragment",
    "merge_fragments",
    "tls_endpoint",
    "tls_fragment",
    "validate_tls_files",
]

# Every message kind Zenoh 1.x access control filters (zenoh 1.10.2, `AclMessage`).
ALL_MESSAGES: tuple[str, ...] = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
)
# Messages a host sends about what it owns (its streams, queryables, tokens) and messages anyone may send.
_OWNED_MESSAGES = ("put", "delete", "declare_queryable", "liveliness_token")
_SHARED_MESSAGES = ("declare_subscriber", "reply", "liveliness_query", "declare_liveliness_subscriber")
# What a host that is not a command host may never send into a protected device's key space.
_PROTECTED_INGRESS_DENY = ("put", "delete", "query", "reply", "declare_queryable")


class TlsConfigError(CertificateError):
    """A TLS file named by the config is missing, unreadable, malformed, expired or not from the rig CA.

    ``field`` is the config field that names the file, ``path`` the file.
    """

    def __init__(self, field: str, path: Path, problem: str) -> None:
        self.field = field
        self.path = Path(path)
        super().__init__(f"{field}: {path}: {problem}")


@dataclass(frozen=True)
class TlsIdentity:
    """What :func:`validate_tls_files` found: the host's bus identity and its certificate's reach."""

    common_name: str
    dns_names: tuple[str, ...]
    ip_addresses: tuple[str, ...]
    not_valid_after: _dt.datetime
    ca_common_name: str


def _abs(path: Path | str) -> str:
    return os.path.abspath(os.fspath(path))


def tls_endpoint(endpoint: str) -> str:
    """The TLS form of a Zenoh endpoint: ``tcp/192.168.1.10:7447`` -> ``tls/192.168.1.10:7447``.

    A ``tls/`` endpoint is returned unchanged; any other protocol is an error (TLS runs over TCP only).
    Dial hosts by a name or address their certificate lists (see ``rig/tls.py``).
    """
    proto, sep, address = endpoint.partition("/")
    if not sep or not address:
        raise ConfigError(
            f"endpoint {endpoint!r} is not of the form <protocol>/<host>:<port>, e.g. tcp/10.0.0.2:7447"
        )
    if proto == "tls":
        return endpoint
    if proto != "tcp":
        raise ConfigError(f"endpoint {endpoint!r}: only tcp/ endpoints can be turned into tls/ endpoints")
    return f"tls/{address}"


def tls_fragment(
    root_ca: Path,
    certificate: Path,
    private_key: Path,
    mtls: bool = True,
    *,
    verify_name_on_connect: bool = True,
    tls_only: bool = True,
) -> dict[str, Any]:
    """Zenoh config fragment for TLS links with this host's certificate (paths made absolute).

    Sets ``transport.link.tls``: ``root_ca_certificate`` (the rig CA: the only issuer accepted from the
    other side), ``listen_certificate``/``listen_private_key`` (presented when this host accepts a link),
    ``connect_certificate``/``connect_private_key`` (presented when it dials, for mutual TLS),
    ``enable_mtls`` (demand the other side's certificate) and ``verify_name_on_connect`` (the certificate of
    a host this one dials must name the dialled host or address). With ``tls_only`` (default) it also sets
    ``transport.link.protocols: ["tls"]``, so no plain TCP link can be opened or accepted. All the
    session's endpoints must then be ``tls/host:port`` (:func:`tls_endpoint`), and its listen endpoints
    must be given explicitly: Zenoh's default peer listener ``tcp/[::]:0`` is refused too.

    ``mtls=False`` accepts hosts that dial in without a certificate; those links carry no identity, so
    :func:`acl_fragment`'s rules drop everything on them. Keep the default.
    """
    tls: dict[str, Any] = {
        "root_ca_certificate": _abs(root_ca),
        "listen_certificate": _abs(certificate),
        "listen_private_key": _abs(private_key),
        "connect_certificate": _abs(certificate),
        "connect_private_key": _abs(private_key),
        "enable_mtls": bool(mtls),
        "verify_name_on_connect": bool(verify_name_on_connect),
    }
    link: dict[str, Any] = {"tls": tls}
    if tls_only:
        link["protocols"] = ["tls"]
    return {"transport": {"link": link}}


def _check_chunk(value: str, what: str) -> None:
    if not isinstance(value, str) or not value or any(c in value for c in "/*$?#@") or value != value.strip():
        raise ConfigError(
            f"{what} {value!r} cannot be one chunk of a key expression: use a plain name without "
            "'/', '*', '$', '?', '#', '@' or surrounding spaces"
        )


def _check_hosts(hosts: Sequence[str], what: str) -> list[str]:
    if isinstance(hosts, str):
        raise ConfigError(f"{what} must be a list of host names, not one string ({hosts!r})")
    out: list[str] = []
    for h in hosts:
        if not isinstance(h, str) or not h or h != h.strip():
            raise ConfigError(f"{what}: {h!r} is not a host name (the common name of the host's certificate)")
        if h not in out:
            out.append(h)
    return out


def acl_fragment(
    rig_name: str,
    command_hosts: Sequence[str],
    all_hosts: Sequence[str],
    *,
    host_devices: Mapping[str, Sequence[str]] | None = None,
    protected_devices: Sequence[str] = ("arm",),
    open_queries: Sequence[str] = (),
) -> dict[str, Any]:
    """Zenoh ``access_control`` fragment: only ``command_hosts`` may command the rig's arm.

    Hosts are identified by the common name of their TLS certificate (mutual TLS, :func:`tls_fragment`).
    ``command_hosts`` must be a subset of ``all_hosts`` and must include the host that runs the arm's node
    (its queryables, streams and liveliness token come from there). Give the same fragment to every host.
    The default permission is **deny**; then, for the remote side of each link:

    - **command hosts**: without ``host_devices``, every message is allowed, in both directions, on every
      key (``**``). With ``host_devices``:
      - allowed both ways on every key: ``query``, ``reply``, ``declare_subscriber``, ``liveliness_query``,
        ``declare_liveliness_subscriber`` (they may command, query and read everything); *to* them on every
        key: ``put``, ``delete``, ``declare_queryable``, ``liveliness_token``;
      - allowed *from* them: ``put``, ``delete``, ``declare_queryable`` and ``liveliness_token`` only on
        the keys of their own devices (``rig/<rig>/<device>/**``, ``rig/<rig>/alive/<device>``) and on the
        commanding process's keys: its token ``rig/<rig>/commander/**``, the steps ``rig/<rig>/steps`` and
        the live estimates ``rig/<rig>/estimate/**``;
      - denied *from* them: ``reply`` on the keys of a device ``host_devices`` gives another host; *to*
        them: ``query`` on those keys. So a command host that is not the sim world's host can neither
        publish ``rig/<rig>/sim/truth`` nor answer ``rig/<rig>/sim/mount``, yet it queries both.
    - **other hosts of the rig** (``all_hosts`` minus ``command_hosts``):
      - allowed both ways on every key: ``declare_subscriber`` (they may subscribe to everything),
        ``reply``, ``liveliness_query``, ``declare_liveliness_subscriber``;
      - allowed *to* them (egress) on every key: ``put``, ``delete``, ``query``, ``declare_queryable``,
        ``liveliness_token`` (what the enforcing host itself sends them: its streams, queries to their
        queryables, its declarations);
      - allowed *from* them (ingress): ``put``, ``delete``, ``declare_queryable`` and ``liveliness_token``:
        on every key when ``host_devices`` is None, otherwise only on ``rig/<rig>/<device>/**`` and
        ``rig/<rig>/alive/<device>`` for the devices that ``host_devices`` assigns to that host, plus
        ``put``/``delete`` on the live estimates ``rig/<rig>/estimate/**`` (``rig estimate``); ``query``
        only on ``open_queries``: a query from them on any other key expression is dropped on arrival;
      - denied (a deny beats any allow) *from* them on ``rig/<rig>/<device>/**`` for every device in
        ``protected_devices``: ``put``, ``delete``, ``query``, ``reply``, ``declare_queryable``, and the
        token ``rig/<rig>/alive/<device>``; *to* them: ``query`` on those keys, so a command is never
        routed to a fake command queryable on a non-command host.
    - **anyone else** (a certificate from the rig CA whose name is in neither list): no rule applies, so
      every message is dropped both ways.

    Zenoh matches a rule only when the message's key expression is *included* in one of the rule's
    (verified with zenoh 1.10.2): a deny on ``rig/r/arm/**`` does not catch a query or put on ``rig/**``.
    That is why queries from non-command hosts, and with ``host_devices`` publications, queryables and
    tokens from every host, are allow-lists. Without ``host_devices``, a *wildcard* put from a non-command
    host (``rig/**``, ``rig/r/*/move``) still reaches subscribers on the arm's keys; queries never do.
    ``open_queries`` are key expressions other hosts may query (e.g. a recorder's status); they must not
    intersect a protected device's keys.
    Keys under ``@`` (Zenoh's admin space, zenoh-ext advanced publishers) match no rule: denied.
    """
    _check_chunk(rig_name, "rig name")
    commanders = _check_hosts(command_hosts, "command_hosts")
    everyone = _check_hosts(all_hosts, "all_hosts")
    if not commanders:
        raise ConfigError("command_hosts is empty: list at least the host that runs the arm's node")
    strangers = [h for h in commanders if h not in everyone]
    if strangers:
        raise ConfigError(
            f"command_hosts {strangers} are not in all_hosts {everyone}: add them to the rig's hosts"
        )
    if isinstance(protected_devices, str):
        raise ConfigError(
            f"protected_devices must be a list of device names, not one string ({protected_devices!r})"
        )
    devices = list(dict.fromkeys(protected_devices))
    for dev in devices:
        _check_chunk(dev, "protected device")
    observers = [h for h in everyone if h not in commanders]
    own: dict[str, list[str]] | None = None
    if host_devices is not None:
        own = {}
        for host, devs in host_devices.items():
            if host not in everyone:
                raise ConfigError(f"host_devices: host {host!r} is not in all_hosts {everyone}")
            if isinstance(devs, str):
                raise ConfigError(f"host_devices[{host!r}] must be a list of device names, not one string")
            for dev in devs:
                _check_chunk(dev, f"host_devices[{host!r}] device")
                if dev in devices and host not in commanders:
                    raise ConfigError(
                        f"host_devices: device {dev!r} is protected but runs on {host!r}, which is not in "
                        f"command_hosts {commanders}: add {host!r} to command_hosts"
                    )
            if devs:
                own[host] = list(dict.fromkeys(devs))
    if isinstance(open_queries, str):
        raise ConfigError(
            f"open_queries must be a list of key expressions, not one string ({open_queries!r})"
        )
    protected = [f"rig/{rig_name}/{dev}/**" for dev in devices]
    estimates = [f"rig/{rig_name}/estimate/**"]  # rig.bus.Keys.all_estimates
    tokens = [f"rig/{rig_name}/alive/{dev}" for dev in devices]
    queries: list[str] = []
    for key in open_queries:
        try:
            ke = zenoh.KeyExpr(key)
        except zenoh.ZError as err:
            raise ConfigError(f"open_queries: {key!r} is not a valid key expression: {err}") from err
        hit = [pk for pk in protected if ke.intersects(zenoh.KeyExpr(pk))]
        if hit:
            raise ConfigError(
                f"open_queries: {key!r} intersects {hit}: queries on a protected device's keys are for "
                "command hosts only"
            )
        queries.append(str(ke))

    p = f"rig-{rig_name}"

    def rule(rid: str, permission: str, flows: list[str], messages: Sequence[str], keys: list[str]) -> dict:
        return {
            "id": f"{p}-{rid}",
            "permission": permission,
            "flows": flows,
            "messages": list(messages),
            "key_exprs": keys,
        }

    both = ["ingress", "egress"]
    if own is None:
        rules = [rule("command-hosts-all", "allow", both, ALL_MESSAGES, ["**"])]
    else:  # every host writes only its own devices' keys; command hosts also the commanding process's
        commanding = [f"rig/{rig_name}/commander/**", f"rig/{rig_name}/steps", *estimates]
        rules = [
            rule("command-hosts-any", "allow", both, ("query", *_SHARED_MESSAGES), ["**"]),
            rule("command-hosts-to", "allow", ["egress"], _OWNED_MESSAGES, ["**"]),
            rule("command-hosts-commanding", "allow", ["ingress"], _OWNED_MESSAGES, commanding),
        ]
    subjects: list[dict[str, Any]] = [{"id": f"{p}-command-hosts", "cert_common_names": commanders}]
    policies: list[dict[str, Any]] = [
        {"id": f"{p}-command-hosts", "rules": [r["id"] for r in rules], "subjects": [f"{p}-command-hosts"]}
    ]
    if own is not None:
        for host in commanders:
            mine = own.get(host, [])
            others = [d for h, devs in own.items() if h != host for d in devs if d not in mine]
            host_rules = []
            if mine:
                keys = [f"rig/{rig_name}/{d}/**" for d in mine] + [f"rig/{rig_name}/alive/{d}" for d in mine]
                host_rules.append(rule(f"host-{host}-publish", "allow", ["ingress"], _OWNED_MESSAGES, keys))
            if others:  # it answers for no other host's device, and is asked for none
                keys = [f"rig/{rig_name}/{d}/**" for d in dict.fromkeys(others)]
                host_rules.append(rule(f"host-{host}-others-from", "deny", ["ingress"], ["reply"], keys))
                host_rules.append(rule(f"host-{host}-others-to", "deny", ["egress"], ["query"], keys))
            if host_rules:
                rules += host_rules
                subjects.append({"id": f"{p}-host-{host}", "cert_common_names": [host]})
                policies.append(
                    {
                        "id": f"{p}-host-{host}",
                        "rules": [r["id"] for r in host_rules],
                        "subjects": [f"{p}-host-{host}"],
                    }
                )
    if observers:
        common = [
            rule("hosts-shared", "allow", both, _SHARED_MESSAGES, ["**"]),
            rule("hosts-to", "allow", ["egress"], (*_OWNED_MESSAGES, "query"), ["**"]),
            rule("hosts-protected-from", "deny", ["ingress"], _PROTECTED_INGRESS_DENY, protected),
            rule("hosts-protected-tokens", "deny", ["ingress"], ["liveliness_token"], tokens),
            rule("hosts-protected-to", "deny", ["egress"], ["query"], protected),
        ]
        if own is None:
            common.append(rule("hosts-publish", "allow", ["ingress"], _OWNED_MESSAGES, ["**"]))
        else:  # live estimates (rig estimate on a workstation) are advisory: any host of the rig may publish
            common.append(rule("hosts-estimates", "allow", ["ingress"], ["put", "delete"], estimates))
        if queries:
            common.append(rule("hosts-open-queries", "allow", ["ingress"], ["query"], queries))
        rules += common
        subjects.append({"id": f"{p}-hosts", "cert_common_names": observers})
        policies.append({"id": f"{p}-hosts", "rules": [r["id"] for r in common], "subjects": [f"{p}-hosts"]})
        for host, devs in (own or {}).items():
            if host not in observers:
                continue
            keys = [f"rig/{rig_name}/{d}/**" for d in devs] + [f"rig/{rig_name}/alive/{d}" for d in devs]
            rules.append(rule(f"host-{host}-publish", "allow", ["ingress"], _OWNED_MESSAGES, keys))
            subjects.append({"id": f"{p}-host-{host}", "cert_common_names": [host]})
            policies.append(
                {
                    "id": f"{p}-host-{host}",
                    "rules": [f"{p}-host-{host}-publish"],
                    "subjects": [f"{p}-host-{host}"],
                }
            )
    return {
        "access_control": {
            "enabled": True,
            "default_permission": "deny",
            "rules": rules,
            "subjects": subjects,
            "policies": policies,
        }
    }


def merge_fragments(base: Mapping[str, Any], *fragments: Mapping[str, Any]) -> dict[str, Any]:
    """Deep-merge config fragments into a copy of ``base``: dicts merge key by key, anything else replaces.

    ``merge_fragments(session_cfg, tls_fragment(...), acl_fragment(...))``; lists (endpoints, rules) are
    replaced, not concatenated.
    """

    def merge(a: Any, b: Any) -> Any:
        if isinstance(a, Mapping) and isinstance(b, Mapping):
            out = {k: _copy(v) for k, v in a.items()}
            for k, v in b.items():
                out[k] = merge(out[k], v) if k in out else _copy(v)
            return out
        return _copy(b)

    result: Any = _copy(base)
    for frag in fragments:
        result = merge(result, frag)
    return result


def _copy(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {k: _copy(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_copy(v) for v in value]
    return value


_DEFAULT_FIELDS = {
    "root_ca": "transport.link.tls.root_ca_certificate",
    "certificate": "transport.link.tls.listen_certificate",
    "private_key": "transport.link.tls.listen_private_key",
}


def _public_der(key: Any) -> bytes:
    return key.public_bytes(serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)


def validate_tls_files(
    root_ca: Path,
    certificate: Path,
    private_key: Path,
    *,
    fields: Mapping[str, str] | None = None,
    now: _dt.datetime | None = None,
) -> TlsIdentity:
    """Check a host's TLS files before Zenoh uses them; raise :class:`TlsConfigError` naming file and field.

    Checks: each file exists and is readable; ``root_ca`` is a PEM CA certificate; ``certificate`` is a PEM
    certificate signed by that CA, currently valid, usable for both TLS server and client authentication,
    with a common name; ``private_key`` is an unencrypted PEM key that belongs to ``certificate``.
    ``fields`` maps ``root_ca``/``certificate``/``private_key`` to the names of the config fields they came
    from (default: the Zenoh config keys), e.g. ``{"certificate": "hosts.arm-pc.tls.certificate"}``.
    Returns the certificate's identity (its common name is the host's name in the access-control rules).
    """
    names = dict(_DEFAULT_FIELDS)
    if fields:
        unknown = set(fields) - set(names)
        if unknown:
            raise ValueError(f"fields: unknown keys {sorted(unknown)}; use root_ca, certificate, private_key")
        names.update(fields)
    now = now or _dt.datetime.now(_dt.UTC)

    def load_cert(kind: str, path: Path, what: str) -> x509.Certificate:
        try:
            return load_certificate(path, what)
        except CertificateError as err:
            raise TlsConfigError(names[kind], path, str(err).replace(f"{what} file {path} ", "")) from err

    ca = load_cert("root_ca", root_ca, "CA certificate")
    try:
        bc = ca.extensions.get_extension_for_class(x509.BasicConstraints).value
        is_ca = bc.ca
    except x509.ExtensionNotFound:
        is_ca = False
    if not is_ca:
        raise TlsConfigError(
            names["root_ca"],
            root_ca,
            "is not a CA certificate (no basicConstraints CA:TRUE): give the rig's ca.pem",
        )
    cert = load_cert("certificate", certificate, "certificate")
    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature) as err:
        raise TlsConfigError(
            names["certificate"],
            certificate,
            f"is not signed by the CA in {root_ca} ({cert.issuer.rfc4514_string()} issued it): issue it with "
            "`rig bus certs` from the rig's CA folder",
        ) from err
    if now < cert.not_valid_before_utc:
        raise TlsConfigError(
            names["certificate"],
            certificate,
            f"is not valid before {cert.not_valid_before_utc:%Y-%m-%d %H:%M} UTC: check this host's clock",
        )
    if now > cert.not_valid_after_utc:
        raise TlsConfigError(
            names["certificate"],
            certificate,
            f"expired on {cert.not_valid_after_utc:%Y-%m-%d}: re-issue it with `rig bus certs --overwrite`",
        )
    try:
        eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    except x509.ExtensionNotFound:
        eku = None
    if eku is not None:
        missing = [
            label
            for oid, label in (
                (ExtendedKeyUsageOID.SERVER_AUTH, "serverAuth"),
                (ExtendedKeyUsageOID.CLIENT_AUTH, "clientAuth"),
            )
            if oid not in eku
        ]
        if missing:
            raise TlsConfigError(
                names["certificate"],
                certificate,
                f"lacks the extended key usage {', '.join(missing)}: a Zenoh peer both accepts "
                "and dials with it; issue it with `rig bus certs`",
            )
    cns = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    if not cns:
        raise TlsConfigError(
            names["certificate"], certificate, "has no common name: access control identifies hosts by it"
        )
    try:
        key = load_private_key(private_key, "private key")
    except CertificateError as err:
        raise TlsConfigError(
            names["private_key"], private_key, str(err).replace(f"private key file {private_key} ", "")
        ) from err
    if _public_der(key.public_key()) != _public_der(cert.public_key()):
        raise TlsConfigError(
            names["private_key"],
            private_key,
            f"does not belong to the certificate {certificate}: give the .key file issued with it",
        )
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        dns = tuple(san.get_values_for_type(x509.DNSName))
        ips = tuple(str(ip) for ip in san.get_values_for_type(x509.IPAddress))
    except x509.ExtensionNotFound:
        dns, ips = (), ()
    ca_cn = ca.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return TlsIdentity(
        common_name=str(cns[0].value),
        dns_names=dns,
        ip_addresses=ips,
        not_valid_after=cert.not_valid_after_utc,
        ca_common_name=str(ca_cn[0].value) if ca_cn else ca.subject.rfc4514_string(),
    )
