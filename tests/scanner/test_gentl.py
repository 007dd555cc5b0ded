"""The GenTL scanner backend (PhoXi over harvesters) against the real GenTL simulator ``viky.cti``, plus
unit tests of the part conversion on synthetic buffers laid out as a real PhoXi sends them.

viky (shipped in the ``genicam`` wheel) offers three free-running devices, serials "0", "1", "2", whose
Range arrives as three 400x400 planes: A = column index, B = row index, C = 0 except a 20x20 "ball" that
moves one pixel down and right per frame (the game restarts when a device is opened).
"""

from __future__ import annotations

import importlib.util
import sys
import time
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest

from drivers.scanner.gentl import (
    ABC_INTERLEAVED,
    CONFIDENCE,
    GENTL_PATH_ENV,
    NORMAL,
    RANGE,
    ComponentLayout,
    GenTLScannerBackend,
    Part,
    RangeUnits,
    label_parts,
    parts_from_payload,
    parts_per_format,
    scan_from_parts,
)
from drivers.scanner.node import scan_to_cloud
from rig.errors import DeviceError, DeviceTimeoutError, MissingExtraError

H = W = 400


def viky_cti() -> Path:
    spec = importlib.util.find_spec("genicam")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("the genicam wheel is not installed: pip install 'rig[phoxi]'")
    path = Path(next(iter(spec.submodule_search_locations))) / "viky.cti"
    if not path.is_file():
        raise RuntimeError(f"{path} is missing from the genicam wheel")
    return path


@pytest.fixture
def backend():
    b = GenTLScannerBackend(viky_cti(), "0", timeout_s=2.0)
    b.connect()
    yield b
    b.close()


def ball_rows(xyz: np.ndarray) -> np.ndarray:
    z = np.nan_to_num(xyz[..., 2])
    return np.unique(np.nonzero(z)[0])


# --- against viky ----------------------------------------------------------------------------------------
def test_opens_by_serial_and_returns_organized_mm_scan(backend: GenTLScannerBackend) -> None:
    assert backend.device_info["serial_number"] == "0"
    assert backend.device_info["id_"] == "VikyTL_DEV_red"
    assert not backend.software_trigger, "viky has no trigger nodes: free-running"
    assert backend.components == ["Intensity", "Range"]
    before = time.time_ns()
    scan = backend.trigger(2.0)
    assert scan.xyz_mm.shape == (H, W, 3) and scan.xyz_mm.dtype == np.float32
    assert before <= scan.time_ns <= time.time_ns()
    assert scan.normals is None and scan.confidence is None, "viky has neither component"


def test_planes_are_assembled_in_place(backend: GenTLScannerBackend) -> None:
    xyz = backend.trigger(2.0).xyz_mm
    cols, rows = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    valid = ~np.isnan(xyz[..., 0])
    np.testing.assert_array_equal(xyz[..., 0][valid], cols[valid], "A plane -> x, by column")
    np.testing.assert_array_equal(xyz[..., 1][valid], rows[valid], "B plane -> y, by row")
    assert len(ball_rows(xyz)) == 20, "the ball's C values land on 20 rows"


def test_invalid_points_are_nan_exactly_where_raw_is_zero(backend: GenTLScannerBackend) -> None:
    xyz = backend.trigger(2.0).xyz_mm
    nan = np.isnan(xyz)
    assert (nan.any(axis=-1) == nan.all(axis=-1)).all(), "a point is NaN in all coordinates or none"
    assert np.argwhere(nan[..., 0]).tolist() == [[0, 0]], "only pixel (0, 0) has A = B = C = 0"
    assert np.nan_to_num(xyz[..., 2]).max() > 0, "points with C = 0 but A or B != 0 stay valid"


def test_conversion_matches_raw_viky_components() -> None:
    """The same buffer read raw with harvesters and converted by the backend's functions."""
    from harvesters.core import Harvester

    h = Harvester()
    h.add_file(str(viky_cti()))
    h.update()
    try:
        ia = h.create({"serial_number": "2"})
        nm = ia.remote_device.node_map
        nm.ComponentSelector.value = "Range"
        nm.ComponentEnable.value = True
        ia.start()
        with ia.fetch(timeout=3.0) as buf:
            raw = {
                c.data_format: np.array(c.data).reshape(c.height, c.width)
                for c in buf.payload.components
                if c.data_format.startswith("Coord3D_")
            }
            parts = parts_from_payload(buf.payload)
        ia.stop()
        ia.destroy()
    finally:
        h.reset()
    assert [p.data_format for p in parts] == ["RGBa8", "Coord3D_A32f", "Coord3D_B32f", "Coord3D_C32f"]
    layout = [ComponentLayout("Intensity", "RGBa8"), ComponentLayout(RANGE, "Coord3D_ABC32f_Planar", 3)]
    scan = scan_from_parts(label_parts(parts, layout), 1)
    a, b, c = raw["Coord3D_A32f"], raw["Coord3D_B32f"], raw["Coord3D_C32f"]
    invalid = (a == 0) & (b == 0) & (c == 0)
    expected = np.stack([a, b, c], axis=-1)
    expected[invalid] = np.nan
    np.testing.assert_array_equal(scan.xyz_mm, expected)
    assert parts[1].data.base is None or parts[1].data.flags.owndata, "parts own their data"


def test_each_trigger_returns_a_fresh_frame(backend: GenTLScannerBackend) -> None:
    first = ball_rows(backend.trigger(2.0).xyz_mm)[0]
    second = ball_rows(backend.trigger(2.0).xyz_mm)[0]
    assert first < second <= first + 2, "the next frame (one more if it arrived during the conversion)"
    time.sleep(0.5)  # the stimulus itself: ~10 frames (20 Hz) arrive; the acquirer keeps the oldest 3
    third = ball_rows(backend.trigger(2.0).xyz_mm)[0]
    assert third >= second + 4, f"frames delivered before the trigger are skipped ({second} -> {third})"


def test_open_by_id_and_ambiguous_model() -> None:
    with GenTLScannerBackend(viky_cti(), "VikyTL_DEV_green") as b:
        assert b.device_info["serial_number"] == "1"
        assert b.trigger(2.0).xyz_mm.shape == (H, W, 3)
    with pytest.raises(DeviceError, match="'Viky' matches 3 GenTL devices by model") as err:
        GenTLScannerBackend(viky_cti(), "Viky").connect()
    assert "'0'" in str(err.value) and "'2'" in str(err.value)


def test_two_backends_share_the_producer() -> None:
    with GenTLScannerBackend(viky_cti(), "0") as a, GenTLScannerBackend(viky_cti(), "1") as b:
        assert a.trigger(2.0).xyz_mm.shape == b.trigger(2.0).xyz_mm.shape == (H, W, 3)
    with GenTLScannerBackend(viky_cti(), "0") as again:  # everything was released
        assert again.trigger(2.0).xyz_mm.shape == (H, W, 3)


def test_lifecycle() -> None:
    b = GenTLScannerBackend(viky_cti(), "0")
    with pytest.raises(DeviceError, match="not connected"):
        b.trigger(1.0)
    b.connect()
    b.connect()
    assert b.connected and b.trigger(2.0).xyz_mm.shape == (H, W, 3)
    b.close()
    b.close()
    with pytest.raises(DeviceError, match="closed"):
        b.trigger(1.0)
    with pytest.raises(DeviceError, match="closed"):
        _ = b.node_map
    with pytest.raises(DeviceError, match="was closed"):
        b.connect()
    with GenTLScannerBackend(viky_cti(), "0") as reopened:  # close released the device
        assert reopened.trigger(2.0).xyz_mm.shape == (H, W, 3)


def test_wrong_serial_lists_the_serials_found() -> None:
    b = GenTLScannerBackend(viky_cti(), "PhoXi-1234")
    with pytest.raises(DeviceError, match="no GenTL device with serial number or ID 'PhoXi-1234'") as err:
        b.connect()
    msg = str(err.value)
    for serial in ("'0'", "'1'", "'2'"):
        assert f"serial {serial}" in msg
    assert not b.connected
    with GenTLScannerBackend(viky_cti(), "2") as ok:  # the failed connect released the producer
        assert ok.trigger(2.0).xyz_mm.shape == (H, W, 3)


def test_no_serial_opens_the_only_device_or_lists_them() -> None:
    with pytest.raises(DeviceError, match="3 GenTL devices") as err:
        GenTLScannerBackend(viky_cti(), None).connect()
    assert "VikyTL_DEV_blue" in str(err.value)


def test_missing_cti_names_the_file(tmp_path: Path) -> None:
    missing = tmp_path / "PhotoneoGenTL.cti"
    with pytest.raises(DeviceError, match=f"GenTL producer {missing} does not exist"):
        GenTLScannerBackend(missing, "0").connect()


def test_no_cti_and_no_env_var_says_what_to_set(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(GENTL_PATH_ENV, raising=False)
    with pytest.raises(DeviceError, match=f"no `cti:` and \\${GENTL_PATH_ENV} is not set"):
        GenTLScannerBackend(None, "0").connect()


def test_producer_from_env_var(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv(GENTL_PATH_ENV, str(tmp_path))
    with pytest.raises(DeviceError, match=r"no \.cti file in"):
        GenTLScannerBackend(None, "0").connect()
    monkeypatch.setenv(GENTL_PATH_ENV, f"{tmp_path}:{viky_cti().parent}")
    with GenTLScannerBackend(None, "1") as b:
        assert b.device_info["id_"] == "VikyTL_DEV_green"


def test_a_file_that_is_no_producer(tmp_path: Path) -> None:
    fake = tmp_path / "fake.cti"
    fake.write_text("not a shared library")
    with pytest.raises(DeviceError, match="cannot be loaded"):
        GenTLScannerBackend(fake, "0").connect()


def test_missing_harvesters_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "harvesters.core", None)  # import now raises ImportError
    with pytest.raises(MissingExtraError, match=r"pip install 'rig\[phoxi\]'"):
        GenTLScannerBackend(viky_cti(), "0").connect()


def test_silent_device_times_out_then_recovers(backend: GenTLScannerBackend) -> None:
    backend.node_map.AcquisitionStop.execute()  # the device stops sending frames; the host still waits
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeoutError, match=r"the scan took longer than 0\.2 s"):
        backend.trigger(0.2)
    assert 0.2 <= time.monotonic() - t0 < 60  # waited out the timeout; the upper bound only catches a hang
    backend.node_map.AcquisitionStart.execute()
    assert backend.trigger(2.0).xyz_mm.shape == (H, W, 3)


def test_bad_timeouts_are_refused(backend: GenTLScannerBackend) -> None:
    with pytest.raises(DeviceError, match="must be > 0"):
        backend.trigger(0.0)
    with pytest.raises(DeviceError, match="must be > 0"):
        GenTLScannerBackend(viky_cti(), "0", timeout_s=-1)


# --- conversion of PhoXi-style buffers (one interleaved Coord3D_ABC32f part) -------------------------------
def phoxi_range(h: int = 4, w: int = 5) -> np.ndarray:
    rng = np.random.default_rng(0)
    xyz = np.stack(
        [rng.uniform(-300, 300, (h, w)), rng.uniform(-200, 200, (h, w)), rng.uniform(900, 2100, (h, w))],
        axis=-1,
    ).astype(np.float32)
    xyz[0, 0] = 0.0  # no measurement: PhoXi sends 0, 0, 0
    xyz[1, 2] = 0.0
    xyz[2, 3] = [np.nan, 1.0, 1000.0]
    xyz[3, 4] = [1.0, np.inf, 1000.0]
    xyz[3, 0] = [12.0, -3.0, 0.0]  # z = 0 alone is a valid (if odd) point
    return xyz


INVALID = [(0, 0), (1, 2), (2, 3), (3, 4)]


def test_one_part_abc32f_with_zero_points() -> None:
    xyz = phoxi_range()
    part = Part(ABC_INTERLEAVED, 5, 4, xyz.reshape(-1).copy())  # harvesters gives a flat array
    scan = scan_from_parts(label_parts([part], [ComponentLayout(RANGE, ABC_INTERLEAVED)]), 42)
    assert scan.xyz_mm.shape == (4, 5, 3) and scan.xyz_mm.dtype == np.float32 and scan.time_ns == 42
    bad = np.zeros((4, 5), bool)
    for ij in INVALID:
        bad[ij] = True
    assert (np.isnan(scan.xyz_mm).all(axis=-1) == bad).all()
    assert not np.isnan(scan.xyz_mm[~bad]).any()
    np.testing.assert_array_equal(scan.xyz_mm[~bad], xyz[~bad])
    np.testing.assert_array_equal(scan.xyz_mm[3, 0], [12.0, -3.0, 0.0])


def test_normal_and_confidence_parts() -> None:
    xyz = phoxi_range()
    normals = np.zeros((4, 5, 3), np.float32)
    normals[..., 2] = -1.0
    normals[2, 0] = 0.0  # a valid point without a normal
    conf = np.arange(20, dtype=np.float32).reshape(4, 5) / 20
    parts = [
        Part("Mono16", 5, 4, np.zeros(20, np.uint16)),  # texture: enabled, skipped
        Part(ABC_INTERLEAVED, 5, 4, xyz.reshape(-1)),
        Part(ABC_INTERLEAVED, 5, 4, normals.reshape(-1)),
        Part("Confidence32f", 5, 4, conf.reshape(-1)),
    ]
    layout = [
        ComponentLayout("Intensity", "Mono16"),
        ComponentLayout(RANGE, ABC_INTERLEAVED),
        ComponentLayout(NORMAL, ABC_INTERLEAVED),
        ComponentLayout(CONFIDENCE, "Confidence32f"),
    ]
    scan = scan_from_parts(label_parts(parts, layout), 1)
    assert scan.normals is not None and scan.confidence is not None
    assert scan.normals.shape == (4, 5, 3) and scan.confidence.shape == (4, 5)
    for ij in [*INVALID, (2, 0)]:
        assert np.isnan(scan.normals[ij]).all()
    np.testing.assert_array_equal(scan.normals[1, 1], [0, 0, -1])
    np.testing.assert_array_equal(scan.confidence, conf)

    cloud = scan_to_cloud(scan, "scanner")  # what the node publishes: metres
    assert (cloud.height, cloud.width) == (4, 5) and not cloud.is_dense
    assert cloud.has_field("normal_x") and cloud.has_field("confidence")
    np.testing.assert_allclose(cloud.xyz(organized=True)[1, 1], xyz[1, 1] / 1000, rtol=1e-6)
    assert np.isnan(cloud.xyz(organized=True)[0, 0]).all()


def test_component_order_decides_range_versus_normal() -> None:
    xyz, normals = phoxi_range(), np.full((4, 5, 3), 0.5, np.float32)
    parts = [Part(ABC_INTERLEAVED, 5, 4, normals), Part(ABC_INTERLEAVED, 5, 4, xyz)]
    layout = [ComponentLayout(NORMAL, ABC_INTERLEAVED), ComponentLayout(RANGE, ABC_INTERLEAVED)]
    scan = scan_from_parts(label_parts(parts, layout), 1)
    np.testing.assert_array_equal(scan.xyz_mm[1, 1], xyz[1, 1])
    np.testing.assert_array_equal(scan.normals[1, 1], [0.5, 0.5, 0.5])


def test_unlabelled_parts_identified_by_format() -> None:
    xyz, normals = phoxi_range(), np.full((4, 5, 3), 0.5, np.float32)
    conf = np.ones((4, 5), np.float32)
    scan = scan_from_parts(
        [
            Part(ABC_INTERLEAVED, 5, 4, xyz),
            Part(ABC_INTERLEAVED, 5, 4, normals),
            Part("Confidence32f", 5, 4, conf),
        ],
        1,
    )
    np.testing.assert_array_equal(scan.xyz_mm[1, 1], xyz[1, 1])
    assert scan.normals is not None and scan.confidence is not None


def test_planes_in_any_order_are_assembled_by_name() -> None:
    xyz = phoxi_range()
    planes = [Part(f"Coord3D_{k}32f", 5, 4, xyz[..., i].reshape(-1)) for i, k in enumerate("ABC")]
    shuffled = [planes[2], planes[0], planes[1]]
    layout = [ComponentLayout(RANGE, "Coord3D_ABC32f_Planar", 3)]
    a = scan_from_parts(label_parts(shuffled, layout), 1).xyz_mm
    b = scan_from_parts([Part(ABC_INTERLEAVED, 5, 4, xyz)], 1).xyz_mm
    np.testing.assert_array_equal(a, b)


def test_padded_rows_are_cropped() -> None:
    xyz = phoxi_range()
    padded = np.concatenate([xyz.reshape(4, 15), np.full((4, 3), 7.0, np.float32)], axis=1)
    scan = scan_from_parts([Part(ABC_INTERLEAVED, 5, 4, padded.reshape(-1))], 1)
    np.testing.assert_array_equal(
        np.isnan(scan.xyz_mm), np.isnan(scan_from_parts([Part(ABC_INTERLEAVED, 5, 4, xyz)], 1).xyz_mm)
    )


def test_units_scale_offset_and_invalid_value() -> None:
    xyz = np.array([[[0.1, 0.2, 1.0], [0.3, 0.4, -1.0]]], np.float32)
    units = RangeUnits(to_mm=1000.0, scale=(1.0, 1.0, 2.0), offset=(0.0, 0.0, 0.5), invalid_value=-1.0)
    scan = scan_from_parts([Part(ABC_INTERLEAVED, 2, 1, xyz)], 1, units)
    np.testing.assert_allclose(scan.xyz_mm[0, 0], [100.0, 200.0, 2500.0], rtol=1e-6)
    assert np.isnan(scan.xyz_mm[0, 1]).all()


def test_malformed_frames_raise_clear_errors() -> None:
    xyz = phoxi_range()
    with pytest.raises(DeviceError, match="should send 2"):
        label_parts(
            [Part(ABC_INTERLEAVED, 5, 4, xyz)],
            [ComponentLayout("Intensity", "Mono8"), ComponentLayout(RANGE, ABC_INTERLEAVED)],
        )
    with pytest.raises(DeviceError, match="no Range data"):
        scan_from_parts([Part("Mono8", 5, 4, np.zeros(20, np.uint8), "Intensity")], 1)
    with pytest.raises(DeviceError, match="needs 60"):
        scan_from_parts([Part(ABC_INTERLEAVED, 5, 4, np.zeros(59, np.float32))], 1)
    with pytest.raises(DeviceError, match="must be one Coord3D_ABC32f part or the three planes"):
        scan_from_parts([Part("Coord3D_A32f", 5, 4, np.zeros(20, np.float32), RANGE)], 1)


def test_parts_per_format() -> None:
    assert parts_per_format("Coord3D_ABC32f_Planar") == 3
    assert parts_per_format("Coord3D_AC16_Planar") == 2
    assert parts_per_format("Coord3D_ABC32f") == 1
    assert parts_per_format("Confidence32f") == 1


# --- the PhoXi path viky cannot play: software trigger, interleaved Range + Normal + Confidence ----------
class FakeNode:
    """A GenICam node as genapi shows it: ``value``, ``symbolics`` for enumerations, access modes (RO=3,
    RW=4) enforced, and ``execute()`` for commands."""

    def __init__(self, value=None, symbolics=None, writable=True, on_execute=None, on_write=None):
        self._value, self.symbolics, self.writable = value, symbolics, writable
        self._on_execute, self._on_write = on_execute, on_write
        if symbolics is None:
            del self.symbolics

    def get_access_mode(self) -> int:
        return 4 if self.writable else 3

    @property
    def value(self):
        return self._value

    @value.setter
    def value(self, v) -> None:
        if not self.writable:
            raise RuntimeError("AccessException: node is not writable")
        if hasattr(self, "symbolics") and v not in self.symbolics:
            raise RuntimeError(f"InvalidArgumentException: {v!r} not in {self.symbolics}")
        if self._on_write is not None:
            self._on_write(v)
        self._value = v

    def execute(self) -> None:
        self._on_execute()


class FakePhoXi:
    """A PhoXi as harvesters presents it (per Photoneo's GenTL examples): components selected by
    ComponentSelector, sent in ComponentIDValue order, Range and Normal as one Coord3D_ABC32f part each,
    frames only on TriggerSoftware while acquiring."""

    #: name: (ComponentIDValue, pixel formats, enabled by default). The IDs are made up: the backend must
    #: read them, not assume an order (here Normal's ID is below Confidence's, unlike the selector order).
    COMPONENTS: ClassVar[dict[str, tuple[int, list[str], bool]]] = {
        "Intensity": (1, ["Mono16"], True),
        "Range": (2, ["Coord3D_ABC32f_Planar", "Coord3D_ABC32f"], True),
        "Confidence": (4, ["Confidence32f"], False),
        "Normal": (3, ["Coord3D_ABC32f"], False),
        "EventMap": (5, ["Mono16"], False),
    }

    def __init__(self, xyz: np.ndarray, normals: np.ndarray, conf: np.ndarray) -> None:
        self.xyz, self.normals, self.conf = xyz, normals, conf
        self.acquiring = False
        self.destroyed = False
        self.pending_triggers = 0
        self.triggers = 0
        self.queued = 0
        self.deaf = False
        self.enabled = {c: on for c, (_, _, on) in self.COMPONENTS.items()}
        self.pixel_format = {c: f[0] for c, (_, f, _) in self.COMPONENTS.items()}
        self.selected = "Intensity"
        locked = self._locked_while_acquiring
        self.nodes = {
            "ComponentSelector": FakeNode("Intensity", list(self.COMPONENTS), on_write=self._select),
            "TriggerSelector": FakeNode("FrameStart", ["FrameStart"], on_write=locked),
            "TriggerMode": FakeNode("Off", ["Off", "On"], on_write=locked),
            "TriggerSource": FakeNode("Line1", ["Software", "Line1"], on_write=locked),
            "TriggerSoftware": FakeNode(on_execute=self._trigger),
            "AcquisitionMode": FakeNode("Continuous", ["Continuous"]),
            "Scan3dOutputMode": FakeNode("ProjectedC", ["CalibratedABC_Grid", "ProjectedC"]),
            "Scan3dDistanceUnit": FakeNode("Millimeter", ["Millimeter"], writable=False),
        }

    # component-selected nodes
    def _select(self, comp: str) -> None:
        self.selected = comp

    def _locked_while_acquiring(self, _v) -> None:
        if self.acquiring:
            raise RuntimeError("AccessException: TLParamsLocked while acquiring")

    def has_node(self, name: str) -> bool:
        return name in self.nodes or name in ("ComponentEnable", "ComponentIDValue", "PixelFormat")

    def get_node(self, name: str) -> FakeNode:
        c = self.selected
        if name == "ComponentEnable":
            return FakeNode(self.enabled[c], on_write=lambda v: self.enabled.__setitem__(c, v))
        if name == "ComponentIDValue":
            return FakeNode(self.COMPONENTS[c][0], writable=False)
        if name == "PixelFormat":
            fmts = self.COMPONENTS[c][1]
            return FakeNode(
                self.pixel_format[c], fmts, on_write=lambda v: self.pixel_format.__setitem__(c, v)
            )
        return self.nodes[name]

    def __getattr__(self, name: str) -> FakeNode:
        if name.startswith("_") or name not in self.nodes:
            raise AttributeError(name)
        return self.nodes[name]

    def _trigger(self) -> None:
        if not self.acquiring:
            raise RuntimeError("TriggerSoftware while not acquiring")
        self.triggers += 1
        if not self.deaf:
            self.pending_triggers += 1

    # the ImageAcquirer side
    @property
    def remote_device(self):
        return type("RemoteDevice", (), {"node_map": self})()

    def start(self) -> None:
        self.acquiring = True

    def stop(self) -> None:
        self.acquiring = False

    def is_acquiring(self) -> bool:
        return self.acquiring

    def destroy(self) -> None:
        self.destroyed = True

    def try_fetch(self, *, timeout: float):
        if not (self.acquiring and self.pending_triggers):
            time.sleep(min(timeout, 0.01))  # a producer waits for the buffer event
            return None
        self.pending_triggers -= 1
        h, w = self.conf.shape
        data = {
            "Intensity": ("Mono16", np.zeros(h * w, np.uint16)),
            "Range": ("Coord3D_ABC32f", self.xyz.reshape(-1)),
            "Confidence": ("Confidence32f", self.conf.reshape(-1)),
            "Normal": ("Coord3D_ABC32f", self.normals.reshape(-1)),
            "EventMap": ("Mono16", np.zeros(h * w, np.uint16)),
        }
        comps = [
            type("Component", (), {"data_format": data[c][0], "width": w, "height": h, "data": data[c][1]})()
            for c in sorted(self.enabled, key=lambda c: self.COMPONENTS[c][0])
            if self.enabled[c]
        ]
        fake = self

        class Buffer:
            payload = type("Payload", (), {"components": comps})()

            def queue(self) -> None:
                fake.queued += 1

        return Buffer()


class FakeDeviceInfo:
    serial_number, id_, model, vendor = (
        "PhoXi-2019-03-040",
        "PhotoneoTL_DEV_PhoXi-2019-03-040",
        "PhoXi",
        "Photoneo",
    )

    @property
    def user_defined_name(self):
        raise RuntimeError("NotAvailableException")


@pytest.fixture
def phoxi(monkeypatch: pytest.MonkeyPatch) -> FakePhoXi:
    import harvesters.core

    xyz = phoxi_range()
    normals = np.zeros((4, 5, 3), np.float32)
    normals[..., 2] = -1.0
    device = FakePhoXi(xyz, normals, np.linspace(0, 1, 20, dtype=np.float32).reshape(4, 5))

    class FakeHarvester:
        resets = 0

        def __init__(self) -> None:
            self.device_info_list: list = []

        def add_file(self, path: str) -> None:
            self.path = path

        def update(self) -> None:
            self.device_info_list = [FakeDeviceInfo()]

        def create(self, info):
            assert isinstance(info, FakeDeviceInfo)
            return device

        def reset(self) -> None:
            FakeHarvester.resets += 1

    monkeypatch.setattr(harvesters.core, "Harvester", FakeHarvester)
    device.harvester_type = FakeHarvester
    return device


def test_phoxi_like_device_software_trigger(phoxi: FakePhoXi) -> None:
    b = GenTLScannerBackend(viky_cti(), "PhoXi-2019-03-040")  # any loadable .cti: the Harvester is fake
    b.connect()
    assert b.software_trigger and b.components == ["Range", "Normal", "Confidence"]
    assert (phoxi.nodes["TriggerMode"].value, phoxi.nodes["TriggerSource"].value) == ("On", "Software")
    assert phoxi.pixel_format["Range"] == ABC_INTERLEAVED, "Range switched from planar to interleaved"
    assert phoxi.nodes["Scan3dOutputMode"].value == "CalibratedABC_Grid"
    assert not phoxi.enabled["Intensity"] and not phoxi.enabled["EventMap"]
    before = time.time_ns()
    scan = b.trigger(1.0)
    assert phoxi.triggers == 1 and phoxi.queued == 1, "one TriggerSoftware, the buffer requeued"
    assert before <= scan.time_ns <= time.time_ns()
    for ij in INVALID:
        assert np.isnan(scan.xyz_mm[ij]).all() and np.isnan(scan.normals[ij]).all()
    np.testing.assert_array_equal(scan.xyz_mm[1, 1], phoxi.xyz[1, 1])
    np.testing.assert_array_equal(scan.normals[1, 1], [0, 0, -1])
    np.testing.assert_array_equal(scan.confidence, phoxi.conf)

    phoxi.deaf = True  # the trigger is sent, no frame comes back
    with pytest.raises(DeviceTimeoutError, match=r"longer than 0\.1 s"):
        b.trigger(0.1)
    phoxi.deaf = False
    assert b.trigger(1.0).xyz_mm.shape == (4, 5, 3) and phoxi.triggers == 3
    b.close()
    assert not phoxi.acquiring and phoxi.destroyed and phoxi.harvester_type.resets == 1


def test_phoxi_like_device_without_normals(phoxi: FakePhoXi) -> None:
    with GenTLScannerBackend(viky_cti(), "PhoXi", enable_normals=False, enable_confidence=False) as b:
        assert b.components == ["Range"]
        scan = b.trigger(1.0)
        assert scan.normals is None and scan.confidence is None
