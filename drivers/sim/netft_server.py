"""A simulated ATI Net F/T box that speaks the real protocol on loopback: RDT over UDP and HTTP calibration.

:class:`SimNetFTServer` serves

* ``GET /netftapi2.xml``: the calibration as the box documents it: counts per unit (``cfgcpf``,
  ``cfgcpt``), each unit both as its integer code (``cfgfu``, ``cfgtu``) and as its name (``scfgfu``,
  ``scfgtu``), the active configuration and calibration (``setcfgsel``, ``cfgcalsel``), the product name
  (``prodname``, which pynetft requires), the RDT rate and buffer size (``comrdtrate``, ``comrdtbsiz``);
  any other path answers 404;
* RDT on UDP: start real-time streaming (command 2) or buffered streaming (3; ``buffer_size`` records per
  datagram), continuous (``sample_count`` 0) or for ``sample_count`` records, stop (0) and software bias
  (0x42). Records go to the address the start request came from. Each start begins a new output stream whose
  ``rdt_sequence`` starts at 1; ``ft_sequence`` follows the box's internal clock (it advances at ``rate_hz``
  and keeps running between streams).

The readings come from ``wrench_source(device_time_ns)``: the true wrench [Fx Fy Fz (N), Tx Ty Tz (N*m)] in
the sensor frame at a device time, where device time is the ``time.monotonic_ns()`` instant at which the
record is scheduled (CLOCK_MONOTONIC is system-wide, so a world in another process can use it too). The
sensor adds a constant zero offset (``offset_std``), a slow deterministic drift (``drift_per_s``: each axis
a sinusoid with period 10-30 min whose peak rate is at most the given value) and white noise (``noise_std``);
all three come from ``seed``, so biasing matters and runs repeat. The software bias subtracts the reading at
that moment (drift, offset and that sample's noise included) from every later reading, like the box.

Pacing: record ``k`` of a stream is due at ``t_start + k / rate_hz`` on the monotonic clock. A datagram
goes out when its last record is due (the record itself in real-time mode, the ``buffer_size``-th in
buffered mode): the thread sleeps until then (waking for requests at least every 50 ms) and, when it wakes
late, sends everything that is due back to back, so the average rate does not drift.

Fault injection (:class:`NetFTFaults`, attribute ``faults``, may be changed while serving) drops every k-th
record or given sequences, duplicates or reorders given sequences, sets a status word, serves a malformed or
replaced calibration document; :meth:`SimNetFTServer.go_silent` makes the box silent (deaf and mute) for a
while, after which it has forgotten the stream, as a power-cycled box would; :meth:`send_garbage` sends a
datagram that is not whole records.

Also a command-line program, used by ``bench/ft.py`` to serve from another process::

    python -m drivers.sim.netft_server --rate 7000 --seconds 12
"""

from __future__ import annotations

import argparse
import http.server
import json
import math
import select
import signal
import socket
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from xml.sax.saxutils import escape

import numpy as np

from drivers.ft.netft import (
    FORCE_UNIT_CODES,
    RDT_HEADER,
    REQUEST_SIZE,
    TORQUE_UNIT_CODES,
    Calibration,
    RdtCommand,
    StatusBit,
    force_unit_code,
    pack_record,
    torque_unit_code,
)

__all__ = ["NetFTFaults", "SimFTSensor", "SimNetFTServer", "WrenchSource", "calibration_xml", "main"]

WrenchSource = Callable[[int], np.ndarray]

_SATURATED = int(StatusBit.ERROR_SUMMARY | StatusBit.SATURATION)
_INT32_MAX = 2**31 - 1
_INT32_MIN = -(2**31)


def _pair(name: str, value: float | Sequence[float]) -> tuple[float, float]:
    if isinstance(value, int | float):
        pair = (float(value), float(value))
    else:
        values = tuple(float(v) for v in value)
        if len(values) != 2:
            raise ValueError(f"{name} must be (force N, torque N*m), got {value!r}")
        pair = (values[0], values[1])
    if any(not math.isfinite(v) or v < 0 for v in pair):
        raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
    return pair


def _axes(pair: tuple[float, float]) -> np.ndarray:
    return np.array([pair[0]] * 3 + [pair[1]] * 3, dtype=np.float64)


class SimFTSensor:
    """The transducer model shared by the simulated RDT and CAN boxes: truth + offset + drift + noise - bias.

    ``saturation_si`` (per-axis |limit| in N and N*m, or None) saturates readings like a transducer at the
    end of its range; the counts are clipped to int32 in any case. ``saturated`` in the result tells whether
    either happened (the boxes then set the saturation status bits).
    """

    def __init__(
        self,
        wrench_source: WrenchSource,
        calibration: Calibration,
        *,
        noise_std: float | Sequence[float] = (0.02, 0.0005),
        drift_per_s: float | Sequence[float] = (0.002, 0.00005),
        offset_std: float | Sequence[float] = (1.0, 0.02),
        saturation_si: Sequence[float] | None = None,
        seed: int = 0,
        epoch_ns: int | None = None,
    ) -> None:
        if not callable(wrench_source):
            raise TypeError("wrench_source must be a callable: device time ns -> wrench float[6] (N, N*m)")
        self.wrench_source = wrench_source
        self.calibration = calibration
        self.noise_std = _axes(_pair("noise_std", noise_std))
        drift = _axes(_pair("drift_per_s", drift_per_s))
        offset = _axes(_pair("offset_std", offset_std))
        self.epoch_ns = time.monotonic_ns() if epoch_ns is None else int(epoch_ns)
        rng = np.random.default_rng(seed)
        self.offset = rng.standard_normal(6) * offset
        periods = rng.uniform(600.0, 1800.0, 6)
        self._omega = 2.0 * math.pi / periods
        # peak rate A*omega = drift (times a per-axis factor in [0.5, 1]) -> A = rate / omega
        self._drift_amp = drift * rng.uniform(0.5, 1.0, 6) / self._omega
        self._drift_phase = rng.uniform(0.0, 2.0 * math.pi, 6)
        self._noise_rng = np.random.default_rng(rng.integers(0, 2**63))
        self._noise_block = np.empty((0, 6))
        self._noise_i = 0
        if saturation_si is not None:
            limits = np.asarray(saturation_si, dtype=np.float64)
            if limits.shape != (6,) or not np.all(limits > 0):
                raise ValueError(f"saturation_si must be 6 positive limits (N, N*m), got {saturation_si!r}")
            self.saturation_si: np.ndarray | None = limits
        else:
            self.saturation_si = None
        self._bias = np.zeros(6)
        self._last_unbiased: np.ndarray | None = None
        self._lock = threading.Lock()

    def drift(self, device_time_ns: int) -> np.ndarray:
        """The sensor's zero offset plus drift at a device time (N, N*m)."""
        t = (device_time_ns - self.epoch_ns) * 1e-9
        wave = np.sin(self._omega * t + self._drift_phase) - np.sin(self._drift_phase)
        return self.offset + self._drift_amp * wave

    def _noise(self) -> np.ndarray:
        if self._noise_i >= self._noise_block.shape[0]:
            self._noise_block = self._noise_rng.standard_normal((4096, 6)) * self.noise_std
            self._noise_i = 0
        row = self._noise_block[self._noise_i]
        self._noise_i += 1
        return row

    def truth(self, device_time_ns: int) -> np.ndarray:
        wrench = np.asarray(self.wrench_source(int(device_time_ns)), dtype=np.float64)
        if wrench.shape != (6,) or not np.all(np.isfinite(wrench)):
            raise ValueError(f"wrench_source must return 6 finite values (N, N*m), got {wrench!r}")
        return wrench

    def reading_si(self, device_time_ns: int) -> tuple[np.ndarray, bool]:
        """One reading as the box would report it after its bias (N, N*m), and whether it saturated."""
        raw = self.truth(device_time_ns) + self.drift(device_time_ns) + self._noise()
        saturated = False
        if self.saturation_si is not None:
            clipped = np.clip(raw, -self.saturation_si, self.saturation_si)
            saturated = bool(np.any(clipped != raw))
            raw = clipped
        with self._lock:
            self._last_unbiased = raw
            return raw - self._bias, saturated

    def counts(self, device_time_ns: int) -> tuple[list[int], bool]:
        """One reading in counts (int32, rounded) and whether it saturated (range or int32)."""
        value, saturated = self.reading_si(device_time_ns)
        counts = np.rint(self.calibration.to_counts(value))
        clipped = np.clip(counts, _INT32_MIN, _INT32_MAX)
        if np.any(clipped != counts):
            saturated = True
        return [int(c) for c in clipped], saturated

    def bias(self, device_time_ns: int | None = None) -> None:
        """Software bias: later readings have the current (last produced) reading subtracted."""
        with self._lock:
            last = self._last_unbiased
        if last is None:
            now = time.monotonic_ns() if device_time_ns is None else device_time_ns
            self.reading_si(now)
            with self._lock:
                last = self._last_unbiased
        with self._lock:
            self._bias = np.array(last, copy=True)

    def clear_bias(self) -> None:
        with self._lock:
            self._bias = np.zeros(6)


def calibration_xml(
    calibration: Calibration,
    *,
    product: str = "rig simulated Net F/T",
    serial: str = "SIM-0001",
    rate_hz: float = 7000.0,
    buffer_size: int = 40,
) -> str:
    """The ``/netftapi2.xml`` document the simulated box serves: the tags clients read (ATI's own demo
    reads ``setcfgsel``, ``cfgcalsel``, ``cfgcpf``, ``cfgcpt``, ``comrdtrate``; pynetft ``prodname``,
    ``cfgcpf``, ``cfgcpt``, ``scfgfu``, ``scfgtu``; rig's client the counts, names and codes), with each unit
    as its integer code and its name, as the box reports them.

    Raises ``ValueError`` for a unit the box cannot report (no Net F/T unit code).
    """

    def num(v: float) -> str:
        return str(int(v)) if float(v).is_integer() else repr(float(v))

    fu = force_unit_code(calibration.force_units)
    tu = torque_unit_code(calibration.torque_units)
    if fu is None:
        raise ValueError(
            f"a Net F/T reports force in {', '.join(FORCE_UNIT_CODES.values())}, "
            f"not {calibration.force_units!r}"
        )
    if tu is None:
        raise ValueError(
            f"a Net F/T reports torque in {', '.join(TORQUE_UNIT_CODES.values())}, "
            f"not {calibration.torque_units!r}"
        )

    return (
        '<?xml version="1.0" encoding="utf-8"?>\n'
        "<netft>\n"
        f"<prodname>{escape(product)}</prodname>\n"
        f"<setserial>{escape(serial)}</setserial>\n"
        "<setcfgsel>0</setcfgsel>\n"
        "<cfgnam>rig sim</cfgnam>\n"
        "<cfgcalsel>0</cfgcalsel>\n"
        f"<cfgfu>{fu}</cfgfu>\n"
        f"<cfgtu>{tu}</cfgtu>\n"
        f"<cfgcpf>{num(calibration.counts_per_force)}</cfgcpf>\n"
        f"<cfgcpt>{num(calibration.counts_per_torque)}</cfgcpt>\n"
        f"<scfgfu>{escape(calibration.force_units)}</scfgfu>\n"
        f"<scfgtu>{escape(calibration.torque_units)}</scfgtu>\n"
        f"<comrdtrate>{num(rate_hz)}</comrdtrate>\n"
        f"<comrdtbsiz>{int(buffer_size)}</comrdtbsiz>\n"
        "</netft>\n"
    )


@dataclass
class NetFTFaults:
    """Faults the simulated box injects; change the fields at any time (the server reads them per record).

    ``drop_every`` k > 0 drops records whose ``rdt_sequence`` is a multiple of k; ``drop``, ``duplicate``
    and ``reorder`` are sets of ``rdt_sequence`` numbers to drop, send twice, or send after their successor;
    ``status`` is OR-ed into every record's status word; ``malformed_xml`` serves a truncated calibration
    document; ``xml_body`` (when not None) is served instead of the calibration document; ``send_jitter_s``
    delays each datagram by a random 0..``send_jitter_s`` s after it is due (seeded by the server's ``seed``).
    """

    drop_every: int = 0
    drop: set[int] = field(default_factory=set)
    duplicate: set[int] = field(default_factory=set)
    reorder: set[int] = field(default_factory=set)
    status: int = 0
    malformed_xml: bool = False
    xml_body: str | None = None
    #: Network/scheduling jitter: each datagram goes out a uniform random 0..``send_jitter_s`` seconds after
    #: it is due (its records keep their true instants), so arrival times scatter as on a busy network.
    send_jitter_s: float = 0.0


@dataclass
class _Stream:
    destination: tuple[str, int]
    command: int
    start_ns: int
    ft_base: int
    remaining: int | None  # records still to produce, None = continuous
    produced: int = 0  # records produced so far (sent or dropped); next rdt_sequence is produced + 1
    held: bytes | None = None  # a record held back for reordering


class SimNetFTServer:
    """A simulated Net F/T box on ``host`` (loopback by default), serving until :meth:`close`.

    Args:
        wrench_source: device time ns -> true wrench float[6] (N, N*m) in the sensor frame.
        host: address to bind (both servers).
        rdt_port, http_port: 0 picks free ports (see :attr:`rdt_port`, :attr:`http_port`).
        rate_hz: records per second while streaming (the box's RDT output rate, up to 7000).
        counts_per_force, counts_per_torque: the calibration's counts per ``force_units``/``torque_units``.
        force_units, torque_units: units the box reports in (``scfgfu``/``scfgtu``).
        noise_std, drift_per_s, offset_std: (force N, torque N*m) sensor imperfections, see
            :class:`SimFTSensor`.
        saturation_si: per-axis range limits (N, N*m) or None.
        seed: seeds offset, drift and noise.
        buffer_size: records per datagram in buffered mode.
        faults: initial :class:`NetFTFaults`.
        clock_error_ppm: how far the box's own sample clock runs from its nominal rate (parts per million;
            +100 is a crystal 100 ppm slow: records are ``(1 + 100e-6) / rate_hz`` apart on the host's clock,
            while ``ft_sequence`` still counts one per record), to test device-clock recovery.
    """

    def __init__(
        self,
        wrench_source: WrenchSource,
        host: str = "127.0.0.1",
        rdt_port: int = 0,
        http_port: int = 0,
        rate_hz: float = 7000.0,
        counts_per_force: float = 1_000_000,
        counts_per_torque: float = 1_000_000,
        *,
        force_units: str = "N",
        torque_units: str = "Nm",
        noise_std: float | Sequence[float] = (0.02, 0.0005),
        drift_per_s: float | Sequence[float] = (0.002, 0.00005),
        offset_std: float | Sequence[float] = (1.0, 0.02),
        saturation_si: Sequence[float] | None = None,
        seed: int = 0,
        buffer_size: int = 40,
        faults: NetFTFaults | None = None,
        clock_error_ppm: float = 0.0,
    ) -> None:
        if not (math.isfinite(rate_hz) and 0 < rate_hz <= 100_000):
            raise ValueError(f"rate_hz must be in (0, 100000], got {rate_hz}")
        if not 1 <= buffer_size <= 1800:
            raise ValueError(f"buffer_size must be 1..1800 records (one datagram), got {buffer_size}")
        self.calibration = Calibration(counts_per_force, counts_per_torque, force_units, torque_units)
        calibration_xml(self.calibration)  # a unit the real box cannot report is refused here
        self.rate_hz = float(rate_hz)
        self.buffer_size = int(buffer_size)
        self.faults = faults if faults is not None else NetFTFaults()
        self.sensor = SimFTSensor(
            wrench_source,
            self.calibration,
            noise_std=noise_std,
            drift_per_s=drift_per_s,
            offset_std=offset_std,
            saturation_si=saturation_si,
            seed=seed,
        )
        if not (math.isfinite(clock_error_ppm) and abs(clock_error_ppm) <= 10_000):
            raise ValueError(f"clock_error_ppm must be within +-10000, got {clock_error_ppm}")
        self.clock_error_ppm = float(clock_error_ppm)
        self._period_ns = 1e9 / self.rate_hz * (1.0 + self.clock_error_ppm * 1e-6)
        self._jitter_rng = np.random.default_rng([seed, 0x6A17])
        self._jitter_ns = 0  # the extra delay of the datagram now pending (NetFTFaults.send_jitter_s)
        self._stop = threading.Event()
        self._close_lock = threading.Lock()
        self._closed = False
        self._cond = threading.Condition()
        self._stream: _Stream | None = None
        self._silent_until_ns = 0
        self._forget_after_silence = False
        self._last_ft: int | None = None
        # Observable counters.
        self.command_counts: Counter[int] = Counter()
        self.bad_requests = 0
        self.records_produced = 0
        self.records_sent = 0
        self.packets_sent = 0
        self.records_dropped = 0
        self.streams_started = 0
        self.late_wakeups = 0
        #: rdt_sequence of the first record produced after the latest bias request (in its stream).
        self.bias_rdt_sequence: int | None = None
        self.error: BaseException | None = None

        self._udp = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_DGRAM)
        self._udp.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 * 1024 * 1024)
        try:
            self._udp.bind((host, rdt_port))
        except OSError as err:
            self._udp.close()
            raise OSError(f"sim Net F/T cannot bind UDP {host}:{rdt_port}: {err}") from err
        self._udp.setblocking(False)
        self._http = self._make_http_server(host, http_port)
        self.host = host
        self._rdt_thread = threading.Thread(target=self._rdt_main, name="sim-netft-rdt", daemon=True)
        self._http_thread = threading.Thread(
            target=self._http.serve_forever,
            kwargs={"poll_interval": 0.05},
            name="sim-netft-http",
            daemon=True,
        )
        self._rdt_thread.start()
        self._http_thread.start()

    # ------------------------------------------------------------------------------------------ properties

    @property
    def rdt_port(self) -> int:
        return int(self._udp.getsockname()[1])

    @property
    def http_port(self) -> int:
        return int(self._http.server_address[1])

    @property
    def streaming(self) -> bool:
        return self._stream is not None

    @property
    def destination(self) -> tuple[str, int] | None:
        stream = self._stream
        return None if stream is None else stream.destination

    def calibration_document(self) -> str:
        return calibration_xml(self.calibration, rate_hz=self.rate_hz, buffer_size=self.buffer_size)

    # ------------------------------------------------------------------------------------------ lifecycle

    def __enter__(self) -> SimNetFTServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop both servers and join their threads. Idempotent."""
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
        self._stop.set()
        self._rdt_thread.join(timeout=5.0)
        self._http.shutdown()
        self._http.server_close()
        self._http_thread.join(timeout=5.0)
        self._udp.close()
        with self._cond:
            self._cond.notify_all()

    # ------------------------------------------------------------------------------------------ faults

    def go_silent(self, duration_s: float, *, forget_stream: bool = True) -> None:
        """Send nothing, ignore requests for ``duration_s``; then (``forget_stream``) the stream is gone."""
        if not duration_s > 0:
            raise ValueError(f"duration_s must be > 0, got {duration_s}")
        with self._cond:
            self._forget_after_silence = forget_stream
            self._silent_until_ns = time.monotonic_ns() + int(duration_s * 1e9)

    @property
    def silent(self) -> bool:
        return time.monotonic_ns() < self._silent_until_ns

    def send_garbage(self, payload: bytes = b"\x00" * 10) -> None:
        """Send one datagram that is not whole RDT records to the current stream's destination."""
        stream = self._stream
        if stream is None:
            raise RuntimeError("no stream: a client must request streaming before garbage can be sent to it")
        self._udp.sendto(payload, stream.destination)

    def wait_for_command(self, command: int, count: int = 1, timeout: float = 5.0) -> bool:
        """Block until ``command`` has been received ``count`` times in all (True) or ``timeout`` (False)."""
        with self._cond:
            return self._cond.wait_for(lambda: self.command_counts[command] >= count, timeout)

    def wait_for_records(self, count: int, timeout: float = 5.0) -> bool:
        """Block until ``count`` records have been produced in all (True) or ``timeout`` (False)."""
        with self._cond:
            return self._cond.wait_for(lambda: self.records_produced >= count, timeout)

    # ------------------------------------------------------------------------------------------ HTTP

    def _make_http_server(self, host: str, port: int) -> http.server.ThreadingHTTPServer:
        server = self

        class Handler(http.server.BaseHTTPRequestHandler):
            server_version = "SimNetFT/1.0"

            def do_GET(self) -> None:
                if server.silent:
                    self.close_connection = True
                    return
                path = self.path.split("?", 1)[0]
                if path != "/netftapi2.xml":
                    body = f"404: no such page {path}\n".encode()
                    self.send_response(404)
                    self.send_header("Content-Type", "text/plain")
                    self.send_header("Content-Length", str(len(body)))
                    self.end_headers()
                    self.wfile.write(body)
                    return
                faults = server.faults
                if faults.xml_body is not None:
                    text = faults.xml_body
                else:
                    text = server.calibration_document()
                    if faults.malformed_xml:
                        text = text[: len(text) // 2]
                body = text.encode("utf-8")
                self.send_response(200)
                self.send_header("Content-Type", "text/xml")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, format: str, *args: object) -> None:  # keep test output quiet
                return

        class Server(http.server.ThreadingHTTPServer):
            daemon_threads = True
            address_family = socket.AF_INET6 if ":" in host else socket.AF_INET

        try:
            return Server((host, port), Handler)
        except OSError as err:
            self._udp.close()
            raise OSError(f"sim Net F/T cannot bind HTTP {host}:{port}: {err}") from err

    # ------------------------------------------------------------------------------------------ RDT

    def _rdt_main(self) -> None:
        try:
            self._rdt_loop()
        except BaseException as err:  # surfaced through .error; the test or CLI reports it
            self.error = err
            raise

    def _rdt_loop(self) -> None:
        sock = self._udp
        while not self._stop.is_set():
            now = time.monotonic_ns()
            if now < self._silent_until_ns:
                self._drain_requests(ignore=True)
                wait = min((self._silent_until_ns - now) * 1e-9, 0.05)
                select.select([sock], [], [], wait)
                continue
            if self._silent_until_ns:
                with self._cond:
                    self._silent_until_ns = 0
                    if self._forget_after_silence:
                        self._stream = None
            self._drain_requests(ignore=False)
            stream = self._stream
            if stream is None:
                select.select([sock], [], [], 0.05)
                continue
            # the next datagram goes out when its last record is due: sleep until then (a buffered
            # datagram of 40 records at 7 kHz is 5.7 ms away; waking for its first record would spin)
            due = self._next_send_due(stream)
            now = time.monotonic_ns()
            if due > now:
                select.select([sock], [], [], min((due - now) * 1e-9, 0.05))
                continue
            if now - due > 2 * self._period_ns:
                self.late_wakeups += 1
            self._produce_due(stream, now)

    def _drain_requests(self, *, ignore: bool) -> None:
        sock = self._udp
        while True:
            try:
                data, address = sock.recvfrom(2048)
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionError:
                continue  # ICMP report about a destination that went away
            if ignore:
                continue
            if len(data) != REQUEST_SIZE:
                self.bad_requests += 1
                continue
            header, command, sample_count = (
                int.from_bytes(data[0:2], "big"),
                int.from_bytes(data[2:4], "big"),
                int.from_bytes(data[4:8], "big"),
            )
            if header != RDT_HEADER:
                self.bad_requests += 1
                continue
            self._handle(command, sample_count, address)

    def _handle(self, command: int, sample_count: int, address: tuple[str, int]) -> None:
        if command in (RdtCommand.START_REALTIME, RdtCommand.START_BUFFERED):
            current = self._stream
            if (
                current is not None
                and current.destination == (address[0], address[1])
                and current.command == command
                and sample_count == 0
                and current.remaining is None
            ):
                # a repeated start from the client already streaming (a retry): keep the stream and its
                # sequence numbers rather than restarting them, so a retry never looks like duplicates
                with self._cond:
                    self.command_counts[command] += 1
                    self._cond.notify_all()
                return
            now = time.monotonic_ns()
            ft_base = round((now - self.sensor.epoch_ns) / self._period_ns)
            if self._last_ft is not None:
                ft_base = max(ft_base, self._last_ft + 1)
            self._stream = _Stream(
                destination=(address[0], address[1]),
                command=command,
                start_ns=now,
                ft_base=ft_base,
                remaining=sample_count if sample_count > 0 else None,
            )
            self.streams_started += 1
        elif command == RdtCommand.STOP:
            self._flush_held()
            self._stream = None
        elif command == RdtCommand.SET_SOFTWARE_BIAS:
            self.sensor.bias()
            stream = self._stream
            self.bias_rdt_sequence = None if stream is None else stream.produced + 1
        else:
            self.bad_requests += 1
        with self._cond:
            self.command_counts[command] += 1
            self._cond.notify_all()

    def _flush_held(self) -> None:
        stream = self._stream
        if stream is not None and stream.held is not None:
            self._sendto(stream.held, stream.destination, 1)
            stream.held = None

    def _sendto(self, data: bytes, destination: tuple[str, int], records: int) -> None:
        try:
            self._udp.sendto(data, destination)
        except BlockingIOError:
            self.records_dropped += records  # send buffer full: lost, as on a congested network
            return
        except OSError:
            self.records_dropped += records  # e.g. the client went away (ICMP unreachable)
            return
        self.packets_sent += 1
        self.records_sent += records

    def _next_send_due(self, stream: _Stream) -> int:
        """Monotonic ns at which the next datagram of ``stream`` is due: when its last record is."""
        per_packet = self.buffer_size if stream.command == RdtCommand.START_BUFFERED else 1
        n = per_packet if stream.remaining is None else max(1, min(per_packet, stream.remaining))
        return stream.start_ns + int((stream.produced + n - 1) * self._period_ns) + self._jitter_ns

    def rdt_cpu_s(self) -> float | None:
        """CPU seconds the RDT thread (the streaming loop) has used, or None where the platform cannot
        tell (``time.pthread_getcpuclockid`` is Unix only)."""
        ident = self._rdt_thread.ident
        if ident is None or not hasattr(time, "pthread_getcpuclockid"):
            return None
        try:
            return time.clock_gettime(time.pthread_getcpuclockid(ident))
        except OSError:
            return None  # the thread has ended

    def _produce_due(self, stream: _Stream, now: int) -> None:
        """Produce every record due by ``now`` (at most about 1000 per call, to keep serving requests).

        Real-time mode: one record per datagram, sent when it is due. Buffered mode: ``buffer_size`` records
        per datagram, sent when the last of them is due (each record still carries its own instant's reading).
        """
        per_packet = self.buffer_size if stream.command == RdtCommand.START_BUFFERED else 1
        produced_now = 0
        while produced_now < 1000:
            n = per_packet if stream.remaining is None else min(per_packet, stream.remaining)
            if n <= 0:
                break
            last_due = stream.start_ns + int((stream.produced + n - 1) * self._period_ns)
            if last_due + self._jitter_ns > now:
                break
            jitter = self.faults.send_jitter_s
            self._jitter_ns = int(self._jitter_rng.uniform(0.0, jitter) * 1e9) if jitter > 0 else 0
            out: list[bytes] = []
            for _ in range(n):
                out.extend(self._make_record(stream))
            produced_now += n
            if stream.remaining is not None:
                stream.remaining -= n
            if out:
                self._emit(out, stream, per_packet)
        with self._cond:
            self.records_produced += produced_now
            self._cond.notify_all()
        if stream.remaining is not None and stream.remaining <= 0:
            self._flush_held()
            self._stream = None

    def _make_record(self, stream: _Stream) -> list[bytes]:
        """The next record of ``stream`` with the faults applied: what to send now (0, 1 or 2 records)."""
        faults = self.faults
        due = stream.start_ns + int(stream.produced * self._period_ns)
        seq = (stream.produced + 1) & 0xFFFFFFFF
        ft = (stream.ft_base + stream.produced) & 0xFFFFFFFF
        stream.produced += 1
        self._last_ft = ft
        counts, saturated = self.sensor.counts(due)
        status = faults.status | (_SATURATED if saturated else 0)
        if (faults.drop_every > 0 and seq % faults.drop_every == 0) or seq in faults.drop:
            self.records_dropped += 1
            return []
        record = pack_record(seq, ft, status, counts)
        copies = [record, record] if seq in faults.duplicate else [record]
        if seq in faults.reorder and stream.held is None:
            stream.held = copies.pop()
        elif stream.held is not None:
            copies.append(stream.held)
            stream.held = None
        return copies

    def _emit(self, records: list[bytes], stream: _Stream, per_packet: int) -> None:
        for i in range(0, len(records), per_packet):
            chunk = records[i : i + per_packet]
            self._sendto(b"".join(chunk), stream.destination, len(chunk))


# ----------------------------------------------------------------------------------------------- CLI


def demo_wrench_source(device_time_ns: int) -> np.ndarray:
    """A deterministic wrench for the stand-alone server: a 0.35 kg tool 8 cm out, pressed 0-6 N at 0.5 Hz."""
    t = device_time_ns * 1e-9
    press = 3.0 * (1.0 - math.cos(2.0 * math.pi * 0.5 * t))
    weight = 0.35 * 9.80665
    fz = -weight + press
    return np.array([0.1 * math.sin(t), 0.05, fz, 0.08 * press, -0.08 * weight * 0.2, 0.0])


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m drivers.sim.netft_server",
        description="Serve a simulated ATI Net F/T (RDT over UDP + /netftapi2.xml) until stdin closes, "
        "SIGTERM/SIGINT, or --seconds. Prints one JSON line with the ports when ready and one with "
        "counters at exit.",
    )
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--rdt-port", type=int, default=0)
    parser.add_argument("--http-port", type=int, default=0)
    parser.add_argument("--rate", type=float, default=7000.0, help="records per second")
    parser.add_argument("--seconds", type=float, default=None, help="stop after this long")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--noise", type=float, nargs=2, default=(0.02, 0.0005), metavar=("FORCE", "TORQUE"))
    parser.add_argument("--no-stdin", action="store_true", help="do not stop when stdin closes")
    args = parser.parse_args(argv)

    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    signal.signal(signal.SIGINT, lambda *_: done.set())
    if not args.no_stdin:

        def watch_stdin() -> None:
            try:
                while sys.stdin.read(4096):
                    pass
            except (OSError, ValueError):
                pass
            done.set()

        threading.Thread(target=watch_stdin, daemon=True).start()
    cpu0 = time.process_time()
    wall0 = time.monotonic()
    with SimNetFTServer(
        demo_wrench_source,
        host=args.host,
        rdt_port=args.rdt_port,
        http_port=args.http_port,
        rate_hz=args.rate,
        noise_std=tuple(args.noise),
        seed=args.seed,
    ) as server:
        print(json.dumps({"rdt_port": server.rdt_port, "http_port": server.http_port, "host": args.host}))
        sys.stdout.flush()
        done.wait(timeout=args.seconds)
        wall = time.monotonic() - wall0
        stats = {
            "records_produced": server.records_produced,
            "records_sent": server.records_sent,
            "records_dropped": server.records_dropped,
            "packets_sent": server.packets_sent,
            "late_wakeups": server.late_wakeups,
            "streams_started": server.streams_started,
            "cpu_s": time.process_time() - cpu0,
            "wall_s": wall,
            "error": repr(server.error) if server.error else None,
        }
    print(json.dumps(stats))
    sys.stdout.flush()
    return 0 if stats["error"] is None else 1


if __name__ == "__main__":
    raise SystemExit(main())
