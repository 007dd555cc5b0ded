"""ATI Net F/T protocol pieces shared by the UDP and CAN clients and by the simulated box.

What is here:

* :class:`Calibration` and :func:`parse_calibration_xml`: the box's active calibration as read from
  ``GET /netftapi2.xml`` (tags ``cfgcpf``, ``cfgcpt``, the unit names ``scfgfu``, ``scfgtu`` and the unit
  codes ``cfgfu``, ``cfgtu``) with the factors that turn counts into newtons and newton-metres.
* The RDT (Raw Data Transfer) codec. Everything is big-endian (network order):

  - request, 8 bytes: ``uint16 0x1234, uint16 command, uint32 sample_count`` (0 = stream until stopped);
  - record, 36 bytes: ``uint32 rdt_sequence, uint32 ft_sequence, uint32 status, int32 Fx Fy Fz Tx Ty Tz``.
    A real-time stream sends one record per datagram; buffered mode (command 3) packs several records
    into one datagram, back to back.

* :func:`decode_status`: the 32-bit status word into named conditions.
* :class:`SequenceTracker`: lost, duplicated and reordered samples from ``rdt_sequence``.

``rdt_sequence`` numbers the records of one output stream; ``ft_sequence`` advances at the box's internal
sample rate and keeps running across stream requests. Whether a real box restarts ``rdt_sequence`` with each
new start request is not verified here, so the clients re-base their :class:`SequenceTracker` at every start
(either behaviour is then handled); the simulated box restarts it at 1.

Exception tree (every error the Net F/T code raises derives from :class:`NetFTError`)::

    NetFTError
     +-- CalibrationError        (also ValueError)      the calibration XML is unusable
     +-- NetFTProtocolError      (also ValueError)      a malformed request/record/frame
     +-- NetFTConnectionError    (also ConnectionError) HTTP/socket/CAN-bus failure talking to the box
     +-- NetFTStateError         (also RuntimeError)    wrong call order (not connected, closed, ...)
     +-- FTTimeoutError          (also TimeoutError)    no data before the deadline
     +-- FTStatusError                                   the box reported a non-zero status word
"""

from __future__ import annotations

import enum
import functools
import itertools
import math
import struct
import xml.etree.ElementTree as ET
from collections import deque
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

__all__ = [
    "FORCE_UNITS_TO_N",
    "FORCE_UNIT_CODES",
    "RDT_HEADER",
    "RDT_PORT",
    "RECORD_SIZE",
    "REQUEST_SIZE",
    "TORQUE_UNITS_TO_NM",
    "TORQUE_UNIT_CODES",
    "Calibration",
    "CalibrationError",
    "FTStatusError",
    "FTTimeoutError",
    "GapKind",
    "NetFTConnectionError",
    "NetFTError",
    "NetFTProtocolError",
    "NetFTStateError",
    "RdtCommand",
    "RdtRecord",
    "RdtRequest",
    "SequenceEvent",
    "SequenceStats",
    "SequenceTracker",
    "StatusBit",
    "StatusInfo",
    "decode_status",
    "force_unit_code",
    "force_unit_scale",
    "pack_record",
    "pack_request",
    "parse_calibration_xml",
    "status_severity",
    "torque_unit_code",
    "torque_unit_scale",
    "unpack_record",
    "unpack_records",
    "unpack_request",
]


# --------------------------------------------------------------------------------------------------------
# Errors


class NetFTError(Exception):
    """Root of every error raised by the Net F/T code."""


class CalibrationError(NetFTError, ValueError):
    """The calibration (``/netftapi2.xml`` or given values) is missing, malformed or out of range."""


class NetFTProtocolError(NetFTError, ValueError):
    """A request, record or CAN frame does not have the layout the protocol defines."""


class NetFTConnectionError(NetFTError, ConnectionError):
    """The box could not be reached (HTTP, UDP socket or CAN bus)."""


class NetFTStateError(NetFTError, RuntimeError):
    """A call made in the wrong state (before connect, after close, read while not streaming)."""


class FTTimeoutError(NetFTError, TimeoutError):
    """No sample arrived before the deadline."""


class FTStatusError(NetFTError):
    """The box reported a non-zero status word (raised only when the client is configured to raise).

    ``status`` is the raw word, ``info`` its decoding, ``samples`` what was read in the same call (nothing
    is lost by raising: the samples carrying the status are attached here).
    """

    def __init__(self, message: str, status: int, samples: object = None) -> None:
        super().__init__(message)
        self.status = status
        self.info = decode_status(status)
        self.samples = samples


# --------------------------------------------------------------------------------------------------------
# Units and calibration

#: Newtons per pound-force (exact by definition of the pound and standard gravity).
_LBF = 4.4482216152605
#: Standard gravity, m/s^2 (newtons per kilogram-force).
_G0 = 9.80665
_INCH = 0.0254
_FOOT = 0.3048

#: Force units the Net F/T reports (``scfgfu``), keyed by normalised spelling, to newtons per unit.
#: The Net F/T configuration page offers lbf, N, klbf, kN, kgf and gf.
FORCE_UNITS_TO_N: dict[str, float] = {
    "n": 1.0,
    "kn": 1000.0,
    "lbf": _LBF,
    "lb": _LBF,
    "klbf": 1000.0 * _LBF,
    "kgf": _G0,
    "gf": _G0 / 1000.0,
}

#: Torque units the Net F/T reports (``scfgtu``), normalised spelling -> newton-metres per unit.
#: The Net F/T offers lbf-in, lbf-ft, N-m, N-mm, kgf-cm and kN-m; the reversed spellings
#: (in-lbf, ft-lbf) and a few metric variants are accepted too.
TORQUE_UNITS_TO_NM: dict[str, float] = {
    "nm": 1.0,
    "nmm": 1e-3,
    "ncm": 1e-2,
    "knm": 1000.0,
    "lbfin": _LBF * _INCH,
    "inlbf": _LBF * _INCH,
    "lbin": _LBF * _INCH,
    "inlb": _LBF * _INCH,
    "lbfft": _LBF * _FOOT,
    "ftlbf": _LBF * _FOOT,
    "lbft": _LBF * _FOOT,
    "ftlb": _LBF * _FOOT,
    "kgfcm": _G0 * 0.01,
    "kgfm": _G0,
    "gfcm": _G0 * 1e-5,
}


#: The integer unit codes of the Net F/T's calibration (``cfgfu`` / ``cfgtu`` in ``/netftapi2.xml``, the
#: same numbering as the force/torque unit bytes of its TCP calibration record): code -> unit name. The box
#: reports each unit twice, as this code and as a name (``scfgfu`` / ``scfgtu``); the parser checks that
#: the two agree. Numbering as ATI's Net F/T documentation lists the units (1 = lbf ... 6), cross-checked
#: against the enumerations of an independent Net F/T client (netft-cpp: force lbf, N, klbf, kN, kgf as
#: 1..5; torque lbf-in, lbf-ft, N-m, N-mm, kgf-cm, kN-m as 1..6); ``6 = gf`` is from ATI's list only.
FORCE_UNIT_CODES: dict[int, str] = {1: "lbf", 2: "N", 3: "klbf", 4: "kN", 5: "kgf", 6: "gf"}
TORQUE_UNIT_CODES: dict[int, str] = {1: "lbf-in", 2: "lbf-ft", 3: "N-m", 4: "N-mm", 5: "kgf-cm", 6: "kN-m"}


def _normalise_unit(name: str) -> str:
    return "".join(ch for ch in name.strip().lower() if ch not in " -*.\u00b7/_")


def force_unit_code(unit: str) -> int | None:
    """The Net F/T's integer code of a force unit name (``"N"`` -> 2), None if the box has no such unit."""
    scale = force_unit_scale(unit)
    return next((c for c, n in FORCE_UNIT_CODES.items() if force_unit_scale(n) == scale), None)


def torque_unit_code(unit: str) -> int | None:
    """The Net F/T's integer code of a torque unit name (``"Nm"`` -> 3), None if the box has no such unit."""
    scale = torque_unit_scale(unit)
    return next((c for c, n in TORQUE_UNIT_CODES.items() if torque_unit_scale(n) == scale), None)


def force_unit_scale(unit: str) -> float:
    """Newtons per one ``unit`` (``"N"``, ``"lbf"``, ``"kN"``, ``"kgf"``, ...).

    Raises :class:`CalibrationError` for a unit this code does not know.
    """
    key = _normalise_unit(unit)
    if key not in FORCE_UNITS_TO_N:
        raise CalibrationError(
            f"unknown force unit {unit!r}; known: N, kN, lbf, klbf, kgf, gf "
            "(check scfgfu in /netftapi2.xml or the force_units setting)"
        )
    return FORCE_UNITS_TO_N[key]


def torque_unit_scale(unit: str) -> float:
    """Newton-metres per one ``unit`` (``"N-m"``, ``"N-mm"``, ``"lbf-in"``, ``"lbf-ft"``, ``"kgf-cm"``, ...).

    Raises :class:`CalibrationError` for a unit this code does not know.
    """
    key = _normalise_unit(unit)
    if key not in TORQUE_UNITS_TO_NM:
        raise CalibrationError(
            f"unknown torque unit {unit!r}; known: N-m, N-mm, N-cm, kN-m, lbf-in, lbf-ft, kgf-cm, kgf-m "
            "(check scfgtu in /netftapi2.xml or the torque_units setting)"
        )
    return TORQUE_UNITS_TO_NM[key]


@dataclass(frozen=True)
class Calibration:
    """Counts-per-unit scaling of one Net F/T configuration.

    ``counts_per_force`` counts per one ``force_units`` (e.g. 1000000 counts per N), ``counts_per_torque``
    counts per one ``torque_units``. Construction validates everything (positive finite counts, known units).
    """

    counts_per_force: float
    counts_per_torque: float
    force_units: str = "N"
    torque_units: str = "N-m"

    def __post_init__(self) -> None:
        for name in ("counts_per_force", "counts_per_torque"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise CalibrationError(f"{name} must be a finite number, got {value!r}")
            if value <= 0:
                raise CalibrationError(f"{name} must be > 0, got {value!r}")
        force_unit_scale(self.force_units)
        torque_unit_scale(self.torque_units)

    @classmethod
    def si(cls, counts_per_newton: float, counts_per_newton_metre: float) -> Calibration:
        """A calibration already in N and N*m."""
        return cls(float(counts_per_newton), float(counts_per_newton_metre), "N", "N-m")

    @property
    def force_scale(self) -> float:
        """Newtons per force unit."""
        return force_unit_scale(self.force_units)

    @property
    def torque_scale(self) -> float:
        """Newton-metres per torque unit."""
        return torque_unit_scale(self.torque_units)

    @functools.cached_property
    def counts_to_si(self) -> np.ndarray:
        """float64[6]: multiply raw counts (Fx Fy Fz Tx Ty Tz) by this to get N and N*m."""
        f = self.force_scale / self.counts_per_force
        t = self.torque_scale / self.counts_per_torque
        scale = np.array([f, f, f, t, t, t], dtype=np.float64)
        scale.setflags(write=False)
        return scale

    def to_si(self, counts: np.ndarray | tuple[int, ...] | list[int]) -> np.ndarray:
        """Raw counts (shape (6,) or (N, 6)) -> wrench in N, N*m (float64)."""
        return np.asarray(counts, dtype=np.float64) * self.counts_to_si

    def to_counts(self, wrench_si: np.ndarray) -> np.ndarray:
        """Wrench in N, N*m (shape (6,) or (N, 6)) -> counts as float64 (not rounded, not clipped)."""
        return np.asarray(wrench_si, dtype=np.float64) / self.counts_to_si


_MAX_XML_CHARS = 1_000_000


def parse_calibration_xml(text: str | bytes) -> Calibration:
    """The active calibration from the text of ``/netftapi2.xml``.

    Reads ``cfgcpf`` (counts per force unit), ``cfgcpt`` (counts per torque unit), the unit names
    ``scfgfu``/``scfgtu`` and the integer unit codes ``cfgfu``/``cfgtu`` (:data:`FORCE_UNIT_CODES`,
    :data:`TORQUE_UNIT_CODES`), wherever they sit in the document. A unit needs its name or its code; with
    both, they must name the same unit (a box whose two disagree is not trusted). A malformed document, a
    missing tag, an empty or non-numeric value, a non-positive count, an unknown unit or code, or a name and
    a code that disagree raise :class:`CalibrationError` naming the field.
    """
    if len(text) > _MAX_XML_CHARS:
        raise CalibrationError(f"/netftapi2.xml is {len(text)} long; refusing more than {_MAX_XML_CHARS}")
    try:
        root = ET.fromstring(text)
    except ET.ParseError as err:
        raise CalibrationError(f"/netftapi2.xml is not well-formed XML: {err}") from err
    fields: dict[str, str] = {}
    wanted = ("cfgcpf", "cfgcpt", "scfgfu", "scfgtu", "cfgfu", "cfgtu")
    for element in root.iter():
        tag = element.tag.rsplit("}", 1)[-1] if isinstance(element.tag, str) else ""
        if tag in wanted and tag not in fields:
            fields[tag] = (element.text or "").strip()

    def number(tag: str, meaning: str) -> float:
        if tag not in fields:
            raise CalibrationError(f"/netftapi2.xml has no <{tag}> ({meaning})")
        raw = fields[tag]
        try:
            value = float(raw)
        except ValueError as err:
            raise CalibrationError(f"<{tag}> ({meaning}) must be a number, got {raw!r}") from err
        if not math.isfinite(value) or value <= 0:
            raise CalibrationError(f"<{tag}> ({meaning}) must be a positive finite number, got {raw!r}")
        return value

    def unit(name_tag: str, code_tag: str, meaning: str, codes: dict[int, str], scale) -> str:
        name = fields.get(name_tag)
        code = fields.get(code_tag)
        if name is None and code is None:
            raise CalibrationError(
                f"/netftapi2.xml has no <{name_tag}> ({meaning}) and no <{code_tag}> (its code)"
            )
        if name is not None and not name:
            raise CalibrationError(f"<{name_tag}> ({meaning}) is empty")
        if name is not None:
            try:
                scale(name)
            except CalibrationError as err:
                raise CalibrationError(f"<{name_tag}> ({meaning}): {err}") from err
        if code is None:
            return name  # type: ignore[return-value]
        known = ", ".join(f"{c} = {n}" for c, n in codes.items())
        try:
            coded = codes[int(code)]
        except (ValueError, KeyError):
            raise CalibrationError(
                f"<{code_tag}> ({meaning} code) must be one of {known}, got {code!r}"
            ) from None
        if name is not None and scale(name) != scale(coded):
            raise CalibrationError(
                f"/netftapi2.xml disagrees with itself: <{code_tag}> {code} means {coded}, but <{name_tag}> "
                f"says {name!r}; check the box's active configuration (its web page) before trusting it"
            )
        return name if name is not None else coded

    cpf = number("cfgcpf", "counts per force unit")
    cpt = number("cfgcpt", "counts per torque unit")
    fu = unit("scfgfu", "cfgfu", "force unit", FORCE_UNIT_CODES, force_unit_scale)
    tu = unit("scfgtu", "cfgtu", "torque unit", TORQUE_UNIT_CODES, torque_unit_scale)
    return Calibration(cpf, cpt, fu, tu)


# --------------------------------------------------------------------------------------------------------
# RDT codec

RDT_PORT = 49152
RDT_HEADER = 0x1234
REQUEST_SIZE = 8
RECORD_SIZE = 36

_REQUEST = struct.Struct(">HHI")
_RECORD = struct.Struct(">IIIiiiiii")

#: numpy view of a run of records (zero-copy decode of a buffer of back-to-back records).
RECORD_DTYPE = np.dtype(
    [("rdt_sequence", ">u4"), ("ft_sequence", ">u4"), ("status", ">u4"), ("counts", ">i4", (6,))]
)


class RdtCommand(enum.IntEnum):
    """RDT request commands."""

    STOP = 0x0000
    START_REALTIME = 0x0002
    START_BUFFERED = 0x0003
    SET_SOFTWARE_BIAS = 0x0042


class RdtRequest(NamedTuple):
    command: int
    sample_count: int


class RdtRecord(NamedTuple):
    rdt_sequence: int
    ft_sequence: int
    status: int
    counts: tuple[int, int, int, int, int, int]


def pack_request(command: int, sample_count: int = 0) -> bytes:
    """The 8-byte RDT request. ``sample_count`` 0 streams until a stop request."""
    if not 0 <= int(command) <= 0xFFFF:
        raise NetFTProtocolError(f"RDT command must fit uint16, got {command!r}")
    if not 0 <= int(sample_count) <= 0xFFFFFFFF:
        raise NetFTProtocolError(f"sample_count must fit uint32 (0 = continuous), got {sample_count!r}")
    return _REQUEST.pack(RDT_HEADER, int(command), int(sample_count))


def unpack_request(data: bytes | bytearray | memoryview) -> RdtRequest:
    """Decode an RDT request; a wrong length or header raises :class:`NetFTProtocolError`."""
    if len(data) != REQUEST_SIZE:
        raise NetFTProtocolError(f"RDT request must be {REQUEST_SIZE} bytes, got {len(data)}")
    header, command, count = _REQUEST.unpack(data)
    if header != RDT_HEADER:
        raise NetFTProtocolError(f"RDT request header must be 0x{RDT_HEADER:04x}, got 0x{header:04x}")
    return RdtRequest(command, count)


def pack_record(
    rdt_sequence: int, ft_sequence: int, status: int, counts: tuple[int, ...] | list[int] | np.ndarray
) -> bytes:
    """One 36-byte RDT record. Sequences and status are taken modulo 2**32; counts must fit int32."""
    values = [int(c) for c in counts]
    if len(values) != 6:
        raise NetFTProtocolError(f"an RDT record carries 6 counts (Fx Fy Fz Tx Ty Tz), got {len(values)}")
    for v in values:
        if not -(2**31) <= v < 2**31:
            raise NetFTProtocolError(f"count {v} does not fit int32")
    return _RECORD.pack(rdt_sequence & 0xFFFFFFFF, ft_sequence & 0xFFFFFFFF, status & 0xFFFFFFFF, *values)


def unpack_record(data: bytes | bytearray | memoryview, offset: int = 0) -> RdtRecord:
    """Decode the record starting at ``offset``; too few bytes raise :class:`NetFTProtocolError`."""
    if len(data) - offset < RECORD_SIZE:
        raise NetFTProtocolError(f"an RDT record needs {RECORD_SIZE} bytes, got {len(data) - offset}")
    r, f, s, *counts = _RECORD.unpack_from(data, offset)
    return RdtRecord(r, f, s, tuple(counts))  # type: ignore[arg-type]


def unpack_records(data: bytes | bytearray | memoryview) -> list[RdtRecord]:
    """All records of a datagram (one in real-time mode, several in buffered mode).

    A length that is zero or not a multiple of 36 raises :class:`NetFTProtocolError`.
    """
    n = len(data)
    if n == 0 or n % RECORD_SIZE:
        raise NetFTProtocolError(f"an RDT datagram holds whole {RECORD_SIZE}-byte records, got {n} bytes")
    return [unpack_record(data, off) for off in range(0, n, RECORD_SIZE)]


# --------------------------------------------------------------------------------------------------------
# Status word


class StatusBit(enum.IntFlag):
    """Bits of the Net F/T 32-bit status word (the manual's "system status code" table).

    Bit 31 summarises: it is set whenever any other condition is present. Bits 16-30 are board/interface
    level conditions, bits 1-14 detailed hardware diagnostics. Bits 0 and 15 are not assigned in the table
    this list was taken from; they are reported as unknown if ever set. A word of exactly
    ``ERROR_SUMMARY | MONITOR_LATCHED`` means only a user threshold monitor tripped (a warning, not a fault).
    """

    HTTP_FAILURE = 1 << 1
    INTERNAL_TEMPERATURE = 1 << 2
    REFERENCE_VOLTAGE = 1 << 3
    SERIAL_LINK_DATA_UNAVAILABLE = 1 << 4
    ANALOG_SUPPLY_LOW = 1 << 5
    ANALOG_SUPPLY_HIGH = 1 << 6
    ANALOG_GROUND_OUT_OF_RANGE = 1 << 7
    GAGE_EXCITATION_LOW = 1 << 8
    GAGE_EXCITATION_HIGH = 1 << 9
    ANALOG_WATCHDOG = 1 << 10
    SERIAL_FLASH = 1 << 11
    SERIAL_EEPROM = 1 << 12
    STACK_CHECK = 1 << 13
    WATCHDOG = 1 << 14
    MONITOR_LATCHED = 1 << 16
    SATURATION = 1 << 17
    DEVICENET_FAILURE = 1 << 18
    ETHERNET_IP_FAILURE = 1 << 19
    RDT_FAILURE = 1 << 20
    CAN_FAILURE = 1 << 21
    NETWORK_FAILURE = 1 << 22
    CONFIG_INCOMPATIBLE = 1 << 23
    SETTINGS_INVALID = 1 << 24
    HALTED_CONFIG_ERRORS = 1 << 25
    PROGRAM_MEMORY = 1 << 26
    SERIAL_LINK = 1 << 27
    ANALOG_BOARD = 1 << 28
    DIGITAL_BOARD = 1 << 29
    CPU_RAM = 1 << 30
    ERROR_SUMMARY = 1 << 31


_STATUS_TEXT: dict[StatusBit, str] = {
    StatusBit.HTTP_FAILURE: "HTTP interface failure",
    StatusBit.INTERNAL_TEMPERATURE: "internal temperature out of range",
    StatusBit.REFERENCE_VOLTAGE: "reference voltage / power monitoring error",
    StatusBit.SERIAL_LINK_DATA_UNAVAILABLE: "no data on the serial link to the analog board",
    StatusBit.ANALOG_SUPPLY_LOW: "analog board supply voltage too low",
    StatusBit.ANALOG_SUPPLY_HIGH: "analog board supply voltage too high",
    StatusBit.ANALOG_GROUND_OUT_OF_RANGE: "artificial analog ground out of range",
    StatusBit.GAGE_EXCITATION_LOW: "strain gage excitation current too low (cable/transducer?)",
    StatusBit.GAGE_EXCITATION_HIGH: "strain gage excitation current too high (short?)",
    StatusBit.ANALOG_WATCHDOG: "analog board watchdog timeout",
    StatusBit.SERIAL_FLASH: "serial flash (SPI) failure",
    StatusBit.SERIAL_EEPROM: "serial EEPROM (I2C) failure",
    StatusBit.STACK_CHECK: "stack check error",
    StatusBit.WATCHDOG: "watchdog timeout",
    StatusBit.MONITOR_LATCHED: "a threshold monitor condition is latched",
    StatusBit.SATURATION: "transducer saturation or A/D error (readings invalid)",
    StatusBit.DEVICENET_FAILURE: "DeviceNet interface failure",
    StatusBit.ETHERNET_IP_FAILURE: "EtherNet/IP interface failure",
    StatusBit.RDT_FAILURE: "RDT interface failure",
    StatusBit.CAN_FAILURE: "CAN interface failure",
    StatusBit.NETWORK_FAILURE: "network communication failure",
    StatusBit.CONFIG_INCOMPATIBLE: "configuration incompatible with the calibration",
    StatusBit.SETTINGS_INVALID: "settings validation error",
    StatusBit.HALTED_CONFIG_ERRORS: "halted because of configuration errors",
    StatusBit.PROGRAM_MEMORY: "program memory verification error",
    StatusBit.SERIAL_LINK: "serial link communication error",
    StatusBit.ANALOG_BOARD: "analog board error",
    StatusBit.DIGITAL_BOARD: "digital board error",
    StatusBit.CPU_RAM: "CPU or RAM error",
    StatusBit.ERROR_SUMMARY: "error summary (some condition is present)",
}

_KNOWN_STATUS_MASK = functools.reduce(lambda a, b: a | int(b), StatusBit, 0)


class StatusInfo(NamedTuple):
    """A decoded status word.

    ``flags`` the names of the set known bits (low bit first), ``descriptions`` their meaning,
    ``unknown_bits`` the set bits this table does not name (raw), ``severity`` ``"ok"``, ``"warning"``
    (only a latched threshold monitor) or ``"error"``.
    """

    word: int
    flags: tuple[str, ...]
    descriptions: tuple[str, ...]
    unknown_bits: int
    severity: str

    @property
    def ok(self) -> bool:
        return self.word == 0

    def __str__(self) -> str:
        if self.word == 0:
            return "status 0x00000000 (ok)"
        parts = list(self.descriptions)
        if self.unknown_bits:
            parts.append(f"unknown bits 0x{self.unknown_bits:08x}")
        return f"status 0x{self.word:08x} ({self.severity}): " + "; ".join(parts)


def status_severity(word: int) -> str:
    """``"ok"`` for 0, ``"warning"`` when only a threshold monitor latched, else ``"error"``."""
    word &= 0xFFFFFFFF
    if word == 0:
        return "ok"
    if word == int(StatusBit.ERROR_SUMMARY | StatusBit.MONITOR_LATCHED):
        return "warning"
    return "error"


@functools.lru_cache(maxsize=256)
def decode_status(word: int) -> StatusInfo:
    """Decode a status word into named flags; bits not in :class:`StatusBit` end up in ``unknown_bits``."""
    word &= 0xFFFFFFFF
    names: list[str] = []
    texts: list[str] = []
    for bit in StatusBit:
        if word & bit:
            names.append(bit.name or f"BIT{int(bit).bit_length() - 1}")
            texts.append(_STATUS_TEXT[bit])
    return StatusInfo(word, tuple(names), tuple(texts), word & ~_KNOWN_STATUS_MASK, status_severity(word))


# --------------------------------------------------------------------------------------------------------
# Sequence tracking


class GapKind(enum.IntEnum):
    """How one sample's ``rdt_sequence`` relates to what came before (see :class:`SequenceTracker`)."""

    IN_ORDER = 0  #: exactly the next sequence number
    FIRST = 1  #: first sample of a stream (after start/restart): no history to compare with
    GAP = 2  #: newer than expected: ``lost_before`` samples are missing right before it
    DUPLICATE = 3  #: a sequence number already received
    REORDERED = 4  #: a sequence number counted missing earlier, arriving late (lost count decremented)
    RESET = 5  #: a jump back too far to be reordering: the box restarted its sequence (re-based)


class SequenceEvent(NamedTuple):
    """Per-sample gap information: ``kind`` and how many samples are missing right before this one."""

    kind: GapKind
    lost_before: int = 0


@dataclass(slots=True)
class SequenceStats:
    """Running totals. ``lost`` is net of late arrivals (a reordered sample is no longer lost)."""

    received: int = 0
    lost: int = 0
    duplicates: int = 0
    reordered: int = 0
    resets: int = 0
    streams: int = 0


_IN_ORDER = SequenceEvent(GapKind.IN_ORDER, 0)
_FIRST = SequenceEvent(GapKind.FIRST, 0)
_DUPLICATE = SequenceEvent(GapKind.DUPLICATE, 0)
_REORDERED = SequenceEvent(GapKind.REORDERED, 0)
_RESET = SequenceEvent(GapKind.RESET, 0)

_MOD = 1 << 32
_HALF = 1 << 31


class SequenceTracker:
    """Counts lost, duplicated and reordered samples from 32-bit ``rdt_sequence`` numbers.

    Sequence arithmetic is modulo 2**32 (``0xFFFFFFFF`` followed by ``0`` is in order). The tracker keeps the
    highest sequence seen and the set of numbers missing within the last ``window`` sequences:

    * next number -> ``IN_ORDER``; a jump ahead by ``d`` -> ``GAP`` with ``lost_before = d - 1``
      (those numbers are remembered as missing);
    * a number still in the missing set -> ``REORDERED`` (lost is decremented: it was only late);
    * the current highest or a number inside the window that is not missing -> ``DUPLICATE``;
    * a jump back by more than ``window`` (the box restarted its stream) -> ``RESET``, re-based there.

    A gap wider than ``max_remembered_gap`` is counted lost but its numbers are not remembered individually,
    so their late arrival would count as duplicates; missing numbers that fall out of the window are final.
    Call :meth:`new_stream` when a new stream is requested: the next sample is ``FIRST`` (no gap counted).
    """

    def __init__(self, window: int = 65536, max_remembered_gap: int = 65536) -> None:
        if window < 1 or window >= _HALF:
            raise ValueError(f"window must be in [1, 2**31), got {window}")
        if max_remembered_gap < 0:
            raise ValueError(f"max_remembered_gap must be >= 0, got {max_remembered_gap}")
        self.window = window
        self.max_remembered_gap = max_remembered_gap
        self.stats = SequenceStats()
        self._last: int | None = None
        self._missing: set[int] = set()
        # (sequence, ...) in the order they became missing, to expire them out of the window.
        self._missing_order: deque[int] = deque()

    @property
    def last(self) -> int | None:
        """The highest sequence number seen in the current stream (None before the first sample)."""
        return self._last

    @property
    def missing(self) -> frozenset[int]:
        """Sequence numbers currently counted as lost that could still arrive late."""
        return frozenset(self._missing)

    def new_stream(self) -> None:
        """Forget the current stream's position (the next sample is ``FIRST``); totals are kept."""
        self._last = None
        self._missing.clear()
        self._missing_order.clear()

    def _expire(self) -> None:
        last = self._last
        if last is None:
            return
        order = self._missing_order
        while order and ((last - order[0]) % _MOD) > self.window:
            seq = order.popleft()
            self._missing.discard(seq)

    def update(self, seq: int) -> SequenceEvent:
        """Account for one received sample; returns its gap information."""
        stats = self.stats
        stats.received += 1
        last = self._last
        if last is None:
            self._last = seq & 0xFFFFFFFF
            stats.streams += 1
            return _FIRST
        delta = (seq - last) % _MOD
        if delta == 1:
            self._last = seq
            if self._missing_order:
                self._expire()
            return _IN_ORDER
        if delta == 0:
            stats.duplicates += 1
            return _DUPLICATE
        if delta < _HALF:  # ahead: a gap of delta - 1
            gap = delta - 1
            stats.lost += gap
            if gap <= self.max_remembered_gap:
                start = last + 1
                for k in range(gap):
                    missing = (start + k) % _MOD
                    self._missing.add(missing)
                    self._missing_order.append(missing)
            self._last = seq & 0xFFFFFFFF
            self._expire()
            return SequenceEvent(GapKind.GAP, gap)
        back = _MOD - delta  # behind the highest by this much
        if back > self.window:
            stats.resets += 1
            self.new_stream()
            self._last = seq & 0xFFFFFFFF
            return _RESET
        if seq in self._missing:
            self._missing.discard(seq)
            stats.lost -= 1
            stats.reordered += 1
            return _REORDERED
        stats.duplicates += 1
        return _DUPLICATE

    def update_many(self, seqs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Account for a batch in arrival order; returns (kind uint8[N], lost_before int64[N]).

        The common case (the batch continues the stream without a gap) is handled without a Python loop.
        """
        n = int(seqs.shape[0])
        kinds = np.zeros(n, dtype=np.uint8)
        lost = np.zeros(n, dtype=np.int64)
        if n == 0:
            return kinds, lost
        values: list[int] = seqs.tolist()
        last = self._last
        if last is not None and (values[0] - last) % _MOD == 1:
            if n <= 64:
                contiguous = all((b - a) % _MOD == 1 for a, b in itertools.pairwise(values))
            else:
                contiguous = bool(np.all(np.diff(seqs.astype(np.int64)) % _MOD == 1))
            if contiguous:
                self._last = values[-1]
                self.stats.received += n
                if self._missing_order:
                    self._expire()
                return kinds, lost
        update = self.update
        for i, value in enumerate(values):
            ev = update(value)
            kinds[i] = ev.kind
            lost[i] = ev.lost_before
        return kinds, lost
