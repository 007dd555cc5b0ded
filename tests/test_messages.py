"""Every message type round-trips through its encoding, and its bytes decode with an independent CDR
implementation (mcap_ros2, what Foxglove-compatible tooling uses) against the schema text we publish."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from mcap_ros2._dynamic import generate_dynamic

from rig import messages as m
from rig.cdr import decode, encode, resolve, schema_of, schema_version_in
from rig.errors import MessageError, SchemaVersionError


def _cloud(organized: bool = True) -> m.PointCloud2:
    rng = np.random.default_rng(0)
    shape = (4, 5, 3) if organized else (7, 3)
    xyz = rng.normal(size=shape).astype(np.float32)
    xyz[0, 0] = np.nan
    normal = rng.normal(size=shape).astype(np.float32)
    conf = rng.random(size=shape[:-1]).astype(np.float32)
    return m.PointCloud2.from_arrays(m.Header.now("camera"), xyz, normal=normal, confidence=conf)


def samples() -> list:
    pose = m.Pose.from_matrix(np.array([[0, -1, 0, 0.5], [1, 0, 0, 0.1], [0, 0, 1, 0.3], [0, 0, 0, 1.0]]))
    return [
        m.WrenchSample(
            m.Header.now("ft_sensor"), m.Wrench.from_array([1, -2, 3.5, 0.1, -0.2, 0.3]), 7, 9, 0, 2
        ),
        m.ArmState(
            m.Header.now("base"),
            pose,
            np.arange(7.0),
            -np.arange(7.0),
            m.Wrench.from_array(np.ones(6)),
            m.ArmState.MOVING,
            "",
        ),
        m.ArmState(m.Header.now("base"), error="reflex: cartesian_reflex", mode=m.ArmState.ERROR),
        _cloud(True),
        _cloud(False),
        m.MoveRequest(3, pose, m.MoveRequest.RELATIVE, 0.05, 0.2, 4.0),
        m.StopRequest(4, "operator"),
        m.BiasRequest(5),
        m.TriggerRequest(6, 2.5),
        m.MountRequest(8, "spatula_5", "wok"),
        m.MountRequest(9, "spatula_7", "table", 2_000_000_000),
        m.CommandReply(6, m.CommandReply.REFUSED, "outside workspace: z=-0.1 < 0.0", pose, 42, m.Time(1, 2)),
        m.StepRecord(
            m.Header.now("wrist"),
            "spatula_1",
            2,
            13,
            pose,
            np.arange(6.0) * 0.01,
            np.arange(6.0) * 0.009,
            m.Wrench.from_array(np.arange(6.0)),
            350,
            m.Time(10, 0),
            m.Time(10, 50_000_000),
            _cloud(False),
            99,
            4.2,
            np.array([0.0, 0.0, 0.1]),
            True,
            "gap",
        ),
        m.SimTruth(
            m.Header.now("wrist"),
            "spatula_3",
            _cloud(False),
            [m.Point(1, 2, 0), m.Point(2, 2, 0)],
            [m.Point(1, 2, 0), m.Point(2, 2, 0)],
            "line",
            m.Wrench.from_array(np.ones(6)),
            0.004,
            12,
            pose,
        ),
        m.TFMessage([m.TransformStamped(m.Header.now("base"), "camera", m.Transform.from_matrix(np.eye(4)))]),
        m.Marker(
            m.Header.now("base"),
            "estimate",
            1,
            m.Marker.TRIANGLE_LIST,
            m.Marker.ADD,
            pose,
            m.Vector3(1, 1, 1),
            m.ColorRGBA(0.25, 0.5, 1.0, 0.75),
            m.Duration(0, 0),
            False,
            [m.Point(0, 0, 0), m.Point(1, 0, 0), m.Point(0, 1, 0)],
            [m.ColorRGBA(1, 0, 0, 1)],
            "mesh",
        ),
        m.WrenchStamped(m.Header.now("ft_sensor"), m.Wrench.from_array(np.arange(6.0))),
        m.EstimateStatus(
            m.Header.now("base"), 2, 7, 0.4, 0.3, 0.01, np.array([0.01, 0.02]), 12.5, 0.03, 40, 1, True, True
        ),
    ]


def _same(a, b) -> bool:
    if dataclasses.is_dataclass(a):
        return type(a) is type(b) and all(
            _same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a)
        )
    if isinstance(a, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, np.ndarray):
        return np.array_equal(np.asarray(a, dtype=float), np.asarray(b, dtype=float), equal_nan=True)
    return a == b


def test_every_message_type_has_a_sample() -> None:
    assert {type(s) for s in samples()} == set(m.ALL_MESSAGES)


@pytest.mark.parametrize("msg", samples(), ids=lambda s: type(s).__name__)
def test_round_trip(msg) -> None:
    data = encode(msg)
    back = decode(type(msg), data)
    assert _same(msg, back)
    assert encode(back) == data


@pytest.mark.parametrize("msg", samples(), ids=lambda s: type(s).__name__)
def test_independent_decoder_agrees(msg) -> None:
    schema = schema_of(type(msg))
    decoder = generate_dynamic(schema.name, schema.text)[schema.name]
    theirs = decoder(encode(msg))

    def check(ours, other) -> None:
        if dataclasses.is_dataclass(ours):
            for f in dataclasses.fields(ours):
                check(getattr(ours, f.name), getattr(other, f.name))
        elif isinstance(ours, list):
            assert len(ours) == len(other)
            for x, y in zip(ours, other, strict=True):
                check(x, y)
        elif isinstance(ours, np.ndarray):
            np.testing.assert_array_equal(np.asarray(ours, dtype=float), np.asarray(other, dtype=float))
        elif isinstance(ours, bytes):
            assert bytes(other) == ours
        else:
            assert other == ours

    check(msg, theirs)


def test_rig_schemas_carry_a_version_and_standard_ones_do_not() -> None:
    for t in m.ALL_MESSAGES:
        s = schema_of(t)
        if s.name.startswith("rig_msgs/"):
            # every rig schema starts at 1; MountRequest is at 2 since it gained ``grasp``
            assert schema_version_in(s.text) == s.version == (2 if t is m.MountRequest else 1)
        else:
            assert s.version is None and schema_version_in(s.text) is None


def test_cloud_channels_and_nan() -> None:
    cloud = _cloud(True)
    assert (cloud.height, cloud.width) == (4, 5)
    names = [f.name for f in cloud.fields]
    assert names == ["x", "y", "z", "normal_x", "normal_y", "normal_z", "confidence"]
    assert cloud.point_step == 28 and cloud.row_step == 28 * 5
    assert np.isnan(cloud.xyz(organized=True)[0, 0]).all()
    assert cloud.valid_xyz().shape == (19, 3)
    assert cloud.field_array("confidence").shape == (4, 5)
    with pytest.raises(MessageError, match="no field 'intensity'"):
        cloud.field_array("intensity")


def test_pose_matrix_round_trip() -> None:
    R = m.rpy_to_matrix(0.3, -0.2, 1.1)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [0.1, 0.2, 0.3]
    np.testing.assert_allclose(m.Pose.from_matrix(T).to_matrix(), T, atol=1e-12)
    np.testing.assert_allclose(m.Transform.from_matrix(T).to_matrix(), T, atol=1e-12)


def test_truncated_and_foreign_bytes_are_clear_errors() -> None:
    data = encode(samples()[0])
    with pytest.raises(MessageError, match="truncated"):
        decode(m.WrenchSample, data[:-5])
    with pytest.raises(MessageError, match="encapsulation"):
        decode(m.WrenchSample, b"\x00\x00\x00\x00" + data[4:])
    with pytest.raises(MessageError, match="no CDR header"):
        decode(m.WrenchSample, b"\x00")


def test_wrong_field_value_is_a_clear_error() -> None:
    bad = m.ArmState(q=np.zeros(6))
    with pytest.raises(MessageError, match=r"ArmState\.q: expected 7 values, got 6"):
        encode(bad)
    with pytest.raises(MessageError, match=r"WrenchSample\.rdt_sequence"):
        encode(m.WrenchSample(rdt_sequence=-1))


def test_resolve_checks_recorded_versions() -> None:
    s = schema_of(m.WrenchSample)
    assert resolve(s.name, s.text) is m.WrenchSample
    with pytest.raises(SchemaVersionError, match="schema version 2"):
        resolve(s.name, s.text.replace("SCHEMA_VERSION=1", "SCHEMA_VERSION=2"))
    with pytest.raises(SchemaVersionError, match="unknown message schema"):
        resolve("rig_msgs/msg/Nope")


def test_every_message_in_mcap_reads_back_with_the_ros2_decoder(tmp_path) -> None:
    """What Foxglove does: read schema + channel from MCAP and decode the CDR with the ros2msg text."""
    from mcap.reader import make_reader
    from mcap.writer import Writer
    from mcap_ros2.decoder import DecoderFactory

    path = tmp_path / "all.mcap"
    msgs = samples()
    with path.open("wb") as f:
        w = Writer(f)
        w.start(profile="ros2")
        for i, msg in enumerate(msgs):
            s = schema_of(type(msg))
            sid = w.register_schema(s.name, s.encoding, s.data)
            cid = w.register_channel(f"/t{i}", s.message_encoding, sid)
            w.add_message(cid, log_time=i, publish_time=i, data=encode(msg), sequence=i)
        w.finish()
    with path.open("rb") as f:
        decoded = list(make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    assert len(decoded) == len(msgs)
    for (schema, _channel, _message, ros_msg), ours in zip(decoded, msgs, strict=True):
        assert schema.name == schema_of(type(ours)).name
        assert ros_msg is not None
