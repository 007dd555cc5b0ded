"""A device host: the nodes of the devices a rig config puts on one host, in one process (``rig up``).

Backends are looked up by name (STYLE: python-can's ``"module:Class"`` table) and imported only when a
config asks for them, so the simulated rig needs no device SDK and a missing SDK breaks only its backend.
On the simulated rig one :class:`~drivers.sim.host.SimWorldHost` feeds all three sim devices, and a
``sim`` node serves ``rig/<rig>/sim/mount`` and publishes ``rig/<rig>/sim/truth`` with each scan.

A host says who it is: every device it runs answers ``rig/<rig>/<device>/owner`` with a
:class:`~rig.messages.ProcessInfo` (host name, pid, command, start time, and who started it). It refuses to
start devices the rig already runs (their liveliness tokens are visible), or on an endpoint another device
host holds, naming that process.
"""

from __future__ import annotations

import importlib
import math
import os
import socket
import time
from collections.abc import Callable
from typing import Any, ClassVar

import zenoh

from drivers.base import Backend, DeviceNode
from rig import bus
from rig import messages as m
from rig.config import RigConfig
from rig.errors import BusError, DeviceError, MissingExtraError

#: Set by a process that starts a device host for itself (``rig collect`` and its sim rig): who that is.
STARTED_BY_ENV = "RIG_STARTED_BY"
STARTED_BY_PID_ENV = "RIG_STARTED_BY_PID"


def _int_env(name: str) -> int:
    try:
        return max(0, int(os.environ.get(name, "0")))
    except ValueError:
        return 0


#: (kind, backend) -> ("module:factory", extra that provides its SDK or None)
BACKENDS: dict[tuple[str, str], tuple[str, str | None]] = {
    ("arm", "sim"): ("drivers.host:_sim_arm", None),
    ("arm", "panda"): ("drivers.host:_panda_arm", "panda"),
    ("arm", "fr3"): ("drivers.host:_fr3_arm", "fr3"),
    ("ft", "sim"): ("drivers.host:_sim_ft", None),
    ("ft", "netft_udp"): ("drivers.host:_netft_udp", None),
    ("ft", "netft_can"): ("drivers.host:_netft_can", None),
    ("scanner", "sim"): ("drivers.host:_sim_scanner", None),
    ("scanner", "gentl"): ("drivers.host:_gentl_scanner", "phoxi"),
}


class SimNode(DeviceNode):
    """The simulated world's own node: mount a tool, and publish the ground truth of every scan."""

    KIND = "sim"
    STREAMS: ClassVar[dict[str, type]] = {"truth": m.SimTruth}
    COMMANDS: ClassVar[dict[str, type]] = {"mount": m.MountRequest}

    class _NoDevice(Backend):
        def _connect(self) -> None:
            return None

        def _close(self) -> None:
            return None

    def __init__(self, session: zenoh.Session, keys: bus.Keys, world: Any) -> None:
        super().__init__(session, keys, "sim", SimNode._NoDevice())
        self.world = world

    def _handlers(self) -> dict:
        return {"mount": self._on_mount}

    def _on_mount(self, req: m.MountRequest) -> m.CommandReply:
        from drivers.sim.spatula import SimContactError
        from drivers.sim.surfaces import Table, Wok

        surfaces = {"table": Table, "wok": Wok}
        if req.surface not in surfaces:
            return bus.reply(req.request_id, "REFUSED", f"surface must be one of {sorted(surfaces)}")
        try:
            self.world.mount(req.object_id, surfaces[req.surface](), grasp=req.grasp)
        except (DeviceError, SimContactError) as err:
            return bus.reply(req.request_id, "REFUSED", str(err))
        how = ""
        if self.world.grasp >= 0:
            spec = self.world.world.spec
            t_mm = ", ".join(f"{1e3 * v:.2f}" for v in spec.tool_translation)
            rpy_deg = ", ".join(f"{math.degrees(v):.2f}" for v in spec.tool_rpy)
            how = f" in grasp {self.world.grasp} (tool at [{t_mm}] mm, rpy [{rpy_deg}] deg, sensor frame)"
        return bus.reply(req.request_id, "OK", f"mounted {req.object_id}{how} over the {req.surface}")

    def publish_truth(self, scan_sequence: int, truth: Any, stamp_ns: int) -> None:
        surface = m.PointCloud2.from_arrays(
            m.Header.now("wrist", stamp_ns),
            truth.points_wrist.astype("f4"),
            normal=truth.normals_wrist.astype("f4"),
        )
        line = (
            []
            if truth.contact_line_base is None
            else [m.Point.from_array(p) for p in truth.contact_line_base]
        )
        msg = m.SimTruth(
            m.Header.now("wrist", stamp_ns),
            truth.object_id,
            surface,
            [m.Point.from_array(p) for p in truth.contact_points_base],
            line,
            truth.contact_kind,
            m.Wrench.from_array(truth.wrench),
            float(truth.max_deflection),
            scan_sequence,
            m.Pose.from_matrix(truth.T_base_wrist),
        )
        self.publishers["truth"].publish(msg, stamp_ns)


class DeviceHost:
    """Builds and runs the nodes of one host of a rig. Use as a context manager or call start/close."""

    def __init__(
        self,
        cfg: RigConfig,
        host: str | None = None,
        *,
        seed: int = 0,
        listen: list[str] | None = None,
        command: str | None = None,
    ) -> None:
        self.cfg = cfg
        self.host = host or next(iter(cfg.hosts))
        if self.host not in cfg.hosts:
            raise DeviceError(f"host {self.host!r} is not in {cfg.source}; hosts: {', '.join(cfg.hosts)}")
        self.seed = seed
        self.keys = bus.Keys(cfg.rig.name)
        self.devices = {n: d for n, d in cfg.devices.items() if d.host == self.host}
        if not self.devices:
            raise DeviceError(f"no device of {cfg.source} runs on host {self.host!r}")
        self._listen = listen
        #: Who serves these devices, as ``rig/<rig>/<device>/owner`` answers (``started_by`` from the
        #: environment: ``RIG_STARTED_BY``/``RIG_STARTED_BY_PID``, set by ``rig collect`` for its sim rig).
        self.info = m.ProcessInfo(
            hostname=socket.gethostname(),
            pid=os.getpid(),
            command=command or f"device host {cfg.rig.name}/{self.host}",
            rig_host=self.host,
            started=m.Time.from_ns(time.time_ns()),
            started_by=os.environ.get(STARTED_BY_ENV, ""),
            started_by_pid=_int_env(STARTED_BY_PID_ENV),
        )
        self._owner_queryables: list[zenoh.Queryable] = []
        self.session: zenoh.Session | None = None
        self.nodes: list[DeviceNode] = []
        self.world: Any = None
        self._closers: list[Callable[[], None]] = []
        #: What ``rig up`` must tell the operator (e.g. an arm whose limits cannot be enforced here).
        self.warnings: list[str] = []
        #: The simulated Net F/T boxes of sim F/T devices, by device name (tests inject faults through them).
        self.sim_ft_servers: dict[str, Any] = {}

    def __enter__(self) -> DeviceHost:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> None:
        """Open the session, refuse to start devices the rig already runs elsewhere (naming who runs them),
        then build and start the nodes."""
        try:
            self.session = bus.open_session(self.cfg, self.host, listen=self._listen)
        except BusError as err:
            if "in use" not in str(err):
                raise
            holder = self._who_listens()
            if holder is None:
                raise
            raise DeviceError(
                f"cannot serve {self.cfg.rig.name}/{self.host}: its endpoint is in use by {holder}; stop "
                "that first (or use its devices: `rig collect` uses devices that are already running)"
            ) from err
        try:
            names = set(self.devices) | ({"sim"} if self._has_sim() else set())
            running = names & set(bus.alive_devices(self.session, self.keys, timeout_s=1.0))
            if running:
                owners = bus.device_owners(self.session, self.keys, timeout_s=2.0)
                who = bus.describe_owners({d: i for d, i in owners.items() if d in running})
                raise DeviceError(
                    f"device(s) {', '.join(sorted(running))} of rig {self.cfg.rig.name!r} already run"
                    + (f" ({who})" if who else "")
                    + "; one rig runs one set of devices: stop those first"
                )
            if self._has_sim():
                self._make_world()
            sim_node = SimNode(self.session, self.keys, self.world) if self.world is not None else None
            for name, dev in self.devices.items():
                self.nodes.append(self._make_node(name, dev, sim_node))
            if sim_node is not None:
                self.nodes.append(sim_node)
            self._guard_arms()
            for node in self.nodes:
                self._owner_queryables.append(
                    bus.serve_owner(self.session, self.keys, node.device, self.info)
                )
            for node in self.nodes:
                node.start()
        except BaseException:
            self.close()
            raise

    def _guard_arms(self) -> None:
        """Give every arm node here its host's own safety guard, fed by this host's F/T node in-process
        (drivers/arm/guard.py). An arm without an F/T node on this host gets a guard that refuses every
        move, and :attr:`warnings` says why (``rig up`` prints it)."""
        from drivers.arm.guard import ArmGuard
        from drivers.arm.node import ArmNode
        from drivers.ft.node import FTNode

        fts = [n for n in self.nodes if isinstance(n, FTNode)]
        for arm in (n for n in self.nodes if isinstance(n, ArmNode)):
            guard = ArmGuard(
                self.cfg.safety, ft_local=bool(fts), check_speed=arm.arm.measured_speed_is_physical
            )
            arm.attach_guard(guard)
            arm.auto_recover = self.cfg.auto_recover
            for ft in fts:
                ft.batch_listeners.append(guard.on_wrench_batch)
            if not fts:
                self.warnings.append(
                    f"the arm {arm.device!r} runs on host {self.host!r} but no F/T sensor does: the force "
                    "limit cannot be enforced where the arm is, so its node refuses every move. Put the ft "
                    f"device on host {self.host!r} (docs/lab_network.md)."
                )

    def _has_sim(self) -> bool:
        return any(d.backend == "sim" for d in self.devices.values())  # type: ignore[attr-defined]

    def _who_listens(self) -> str | None:
        """Who serves the devices behind this host's endpoints, when they are taken (or None)."""
        endpoints = self._listen or list(self.cfg.hosts[self.host].listen)
        try:
            probe = bus.open_session(self.cfg, None, connect=endpoints)
        except BusError:
            return None
        try:
            owners = bus.device_owners(probe, self.keys, timeout_s=2.0)
        finally:
            probe.close()
        return bus.describe_owners(owners) or None

    def _make_world(self) -> None:
        from drivers.sim.host import SimWorldHost

        arm = next((d for d in self.cfg.devices.values() if d.kind == "arm"), None)  # type: ignore[attr-defined]
        sim_arm = arm if arm is not None and arm.backend == "sim" else None  # type: ignore[attr-defined]
        first = next(
            (o.sim_model for o in self.cfg.objects.values() if o.kind == "spatula" and o.sim_model), None
        )
        self.world = SimWorldHost(
            self.cfg.frames.sensor_to_wrist.matrix(),
            sim_arm.home.matrix() if sim_arm is not None else None,  # type: ignore[attr-defined]
            seed=self.seed,
            object_id=first or "spatula_1",
            regrasp_mm=sim_arm.regrasp_mm if sim_arm is not None else 0.0,  # type: ignore[attr-defined]
            regrasp_deg=sim_arm.regrasp_deg if sim_arm is not None else 0.0,  # type: ignore[attr-defined]
        )

    def _make_node(self, name: str, dev: Any, sim_node: SimNode | None) -> DeviceNode:
        key = (dev.kind, dev.backend)
        if key not in BACKENDS:
            raise DeviceError(
                f"device {name!r}: the {dev.backend!r} {dev.kind} backend is not available in rig "
                f"(available: {', '.join(f'{k}/{b}' for k, b in sorted(BACKENDS))})"
            )
        target, extra = BACKENDS[key]
        module, _, attr = target.partition(":")
        try:
            factory = getattr(importlib.import_module(module), attr)
        except ImportError as err:
            if extra is None:
                raise
            raise MissingExtraError(dev.backend, err.name or module, extra) from err
        return factory(self, name, dev, sim_node)

    def close(self) -> None:
        for node in reversed(self.nodes):
            node.close()
        self.nodes.clear()
        for q in self._owner_queryables:
            q.undeclare()
        self._owner_queryables.clear()
        for closer in reversed(self._closers):
            closer()
        self._closers.clear()
        if self.session is not None:
            self.session.close()
            self.session = None


# --- factories: (host, device name, device config, sim node) -> node -----------------------------------
def _sim_arm(h: DeviceHost, name: str, dev: Any, sim: SimNode | None) -> DeviceNode:
    from drivers.arm.node import ArmNode
    from drivers.arm.sim import SimArmBackend

    backend = SimArmBackend(
        h.world, stiffness=dev.impedance_translational, clock_error_ppm=dev.clock_error_ppm
    )
    return ArmNode(h.session, h.keys, name, backend, h.cfg.safety, dev.state_rate_hz)


def _sim_ft(h: DeviceHost, name: str, dev: Any, sim: SimNode | None) -> DeviceNode:
    """The sim F/T: a simulated Net F/T box on loopback, read through the real RDT/UDP client."""
    from drivers.ft.backends import NetFTUdpBackend
    from drivers.ft.node import FTNode
    from drivers.sim.netft_server import SimNetFTServer

    server = SimNetFTServer(
        h.world.wrench_at,
        host="127.0.0.1",
        rdt_port=dev.rdt_port,
        http_port=dev.http_port,
        rate_hz=dev.rate_hz,
        noise_std=(dev.noise_force_n, dev.noise_torque_nm),
        drift_per_s=(dev.drift_force_n_per_s, dev.drift_force_n_per_s * 0.05),
        seed=h.seed,
    )
    h._closers.append(server.close)
    h.sim_ft_servers[name] = server
    backend = NetFTUdpBackend("127.0.0.1", server.rdt_port, server.http_port)
    return FTNode(h.session, h.keys, name, backend, rate_hz=dev.rate_hz)


def _netft_udp(h: DeviceHost, name: str, dev: Any, sim: SimNode | None) -> DeviceNode:
    from drivers.ft.backends import NetFTUdpBackend
    from drivers.ft.node import FTNode

    return FTNode(
        h.session, h.keys, name, NetFTUdpBackend(dev.ip, dev.rdt_port, dev.http_port), rate_hz=dev.rate_hz
    )


def _netft_can(h: DeviceHost, name: str, dev: Any, sim: SimNode | None) -> DeviceNode:
    from drivers.ft.backends import NetFTCanBackend
    from drivers.ft.node import FTNode

    backend = NetFTCanBackend(
        dev.channel,
        dev.interface,
        dev.base_id,
        dev.counts_per_force,
        dev.counts_per_torque,
        dev.rate_hz,
        dev.bitrate,
    )
    return FTNode(h.session, h.keys, name, backend)


def _sim_scanner(h: DeviceHost, name: str, dev: Any, sim: SimNode | None) -> DeviceNode:
    from drivers.scanner.node import ScannerNode
    from drivers.scanner.sim import SimScannerBackend

    backend = SimScannerBackend(
        h.world, h.cfg.frames.camera_to_base.matrix(), dev.width, dev.height, dev.noise_mm, seed=h.seed
    )

    def on_scan(seq: int, scan: Any) -> None:
        if sim is not None and backend.last_truth is not None:
            sim.publish_truth(seq, backend.last_truth, scan.time_ns)

    return ScannerNode(h.session, h.keys, name, backend, on_scan=on_scan)


def _gentl_scanner(h: DeviceHost, name: str, dev: Any, sim: SimNode | None) -> DeviceNode:
    """A GenICam 3-D scanner (Photoneo PhoXi) through a GenTL producer with harvesters."""
    from drivers.scanner.gentl import GenTLScannerBackend
    from drivers.scanner.node import ScannerNode

    return ScannerNode(h.session, h.keys, name, GenTLScannerBackend(dev.cti, dev.serial, dev.timeout_s))


def _panda_arm(h: DeviceHost, name: str, dev: Any, sim: SimNode | None) -> DeviceNode:
    """A Franka Emika Panda through panda-python (libfranka 0.9)."""
    from drivers.arm.node import ArmNode
    from drivers.arm.panda import PandaBackend

    backend = PandaBackend(
        dev.ip,
        collision_force_n=dev.collision_force_n,
        collision_torque_nm=dev.collision_torque_nm,
        impedance_translational=dev.impedance_translational,
        impedance_rotational=dev.impedance_rotational,
    )
    return ArmNode(h.session, h.keys, name, backend, h.cfg.safety, dev.state_rate_hz)


def _fr3_arm(h: DeviceHost, name: str, dev: Any, sim: SimNode | None) -> DeviceNode:
    """A Franka Research 3 through franky (libfranka 0.21)."""
    from drivers.arm.franky_backend import FrankyBackend
    from drivers.arm.node import ArmNode

    backend = FrankyBackend(dev.ip, relative_dynamics_factor=dev.relative_dynamics_factor)
    return ArmNode(h.session, h.keys, name, backend, h.cfg.safety, dev.state_rate_hz)
