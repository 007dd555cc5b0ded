"""A Foxglove live view: ``rig collect --foxglove PORT`` / ``rig estimate --foxglove PORT``.

A WebSocket server of the ``foxglove-sdk`` package (:func:`foxglove.start_server`, subprotocol
``foxglove.sdk.v1`` in 0.30.3), bound to 127.0.0.1 unless told otherwise; the Foxglove app connects with
"Open connection -> Foxglove WebSocket -> ws://127.0.0.1:PORT" and ``docs/foxglove_layout.json`` arranges
the panels.

The server sends the very messages the episode's MCAP file holds: each topic is a raw SDK channel with the
``ros2msg`` schema of its rig message type (:mod:`rig.cdr`) and ``cdr`` payloads, so the live view and a
replay of the file decode and draw the same bytes (the 3D panel: ``visualization_msgs/msg/Marker``,
``sensor_msgs/msg/PointCloud2``, ``tf2_msgs/msg/TFMessage``). The SDK is imported only here, and only when a
live view is asked for; the recorder writes MCAP itself (see :mod:`rig.recorder`).

Each view has its own SDK :class:`foxglove.Context`, so nothing is logged to the SDK's global context (nor
to any MCAP sink of it). Publishing never blocks: the SDK queues per client and drops the oldest message
for a slow one.
"""

from __future__ import annotations

import contextlib
import threading
import time
from typing import Any

from rig.cdr import encode, schema_of
from rig.errors import RigError


class LiveViewError(RigError):
    """The live view cannot start (the SDK is missing, the port is taken)."""


class LiveView:
    """A Foxglove WebSocket server that publishes rig messages by topic (module doc)."""

    def __init__(self, port: int, host: str = "127.0.0.1", name: str = "rig") -> None:
        try:
            import foxglove
        except ImportError as err:
            raise LiveViewError(
                "--foxglove needs the foxglove-sdk package (pip install 'foxglove-sdk==0.30.3'); "
                f"it did not import: {err}"
            ) from err
        self._fox = foxglove
        self._ctx = foxglove.Context()
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port, context=self._ctx)
        except Exception as err:
            raise LiveViewError(
                f"--foxglove {port}: cannot serve on {host}:{port} ({err}); give a free port"
            ) from err
        self.host = host
        self.port = int(self.server.port)
        self._channels: dict[str, Any] = {}
        self._lock = threading.Lock()
        self._closed = False

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def _channel(self, topic: str, msg_type: type) -> Any:
        with self._lock:
            ch = self._channels.get(topic)
            if ch is None:
                schema = schema_of(msg_type)
                ch = self._fox.Channel(
                    topic,
                    schema=self._fox.Schema(name=schema.name, encoding=schema.encoding, data=schema.data),
                    message_encoding=schema.message_encoding,
                    context=self._ctx,
                )
                self._channels[topic] = (ch, msg_type)
                return ch
            channel, known = ch
            if known is not msg_type:
                raise LiveViewError(
                    f"live view topic {topic} carries {known.__name__}, not {msg_type.__name__}"
                )
            return channel

    def advertise(self, topic: str, msg_type: type) -> None:
        """Announce a topic before its first message (so a client can subscribe to it early)."""
        self._channel(topic, msg_type)

    def publish(self, topic: str, msg: Any, log_time_ns: int | None = None) -> None:
        """Encode ``msg`` (a rig message) and send it to every subscribed client."""
        self.publish_bytes(topic, type(msg), encode(msg), log_time_ns)

    def publish_bytes(
        self, topic: str, msg_type: type, payload: bytes, log_time_ns: int | None = None
    ) -> None:
        """Send already-encoded CDR bytes of ``msg_type`` (e.g. a bus message as received)."""
        if self._closed:
            return
        self._channel(topic, msg_type).log(
            payload, log_time=time.time_ns() if log_time_ns is None else log_time_ns
        )

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for ch, _t in self._channels.values():
            with contextlib.suppress(Exception):  # the server is going away anyway
                ch.close()
        self.server.stop()

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


#: What the shipped layout shows (``docs/foxglove_layout.json``): live and in a replay of an episode file.
LAYOUT_FILE = "docs/foxglove_layout.json"


def foxglove_layout() -> str:
    """The Foxglove layout shipped as ``docs/foxglove_layout.json`` (JSON text), built with the SDK's layout
    types (``foxglove.layouts``) so that it is a layout the app reads: a 3D panel in the ``base`` frame with
    the clouds (the step's segmented cloud live, the scanner's cloud in a replay), the estimated (blue) and
    predicted (orange) surfaces, the contact line and the frames; plots of the measured against the
    predicted force and torque; a plot of the filter's latency and particle spread. ``tests/test_live.py``
    checks that the file is this text."""
    import foxglove.layouts as fl

    from rig.contract import (
        TOPIC_ESTIMATE_CONTACT_LINE,
        TOPIC_ESTIMATE_MEASURED_WRENCH,
        TOPIC_ESTIMATE_MESH,
        TOPIC_ESTIMATE_PREDICTED_MESH,
        TOPIC_ESTIMATE_PREDICTED_WRENCH,
        TOPIC_ESTIMATE_STATUS,
    )

    cloud = {"point_size": 3.0, "color_mode": "flat", "flat_color": "#c0c0c0ff", "decay_time": 0.0}
    scene = fl.ThreeDeePanel(
        title="Scene (base frame)",
        config=fl.ThreeDeeConfig(
            follow_tf="base",
            follow_mode="follow-pose",
            layers={"grid": fl.BaseRendererGridLayerSettings(frame_id="base", size=1.0, divisions=20)},
            topics={
                "/live/cloud": fl.BaseRendererPointCloudTopicSettings(visible=True, **cloud),
                "/scanner/cloud": fl.BaseRendererPointCloudTopicSettings(visible=True, **cloud),
                TOPIC_ESTIMATE_MESH: fl.BaseRendererRosMarkerTopicSettings(visible=True),
                TOPIC_ESTIMATE_PREDICTED_MESH: fl.BaseRendererRosMarkerTopicSettings(visible=True),
                TOPIC_ESTIMATE_CONTACT_LINE: fl.BaseRendererRosMarkerTopicSettings(visible=True),
            },
        ),
    )

    def wrench_plot(part: str, unit: str) -> fl.PlotPanel:
        paths = []
        for axis in "xyz":
            for topic, label in (
                (TOPIC_ESTIMATE_MEASURED_WRENCH, "measured"),
                (TOPIC_ESTIMATE_PREDICTED_WRENCH, "predicted"),
            ):
                paths.append(
                    fl.PlotSeries(
                        value=f"{topic}.wrench.{part}.{axis}", label=f"{part[0].upper()}{axis} {label}"
                    )
                )
        return fl.PlotPanel(
            title=f"{part} ({unit}): measured vs predicted",
            config=fl.PlotConfig(paths=paths, show_legend=True, x_axis_val="timestamp"),
        )

    status = fl.PlotPanel(
        title="filter: latency (s), particle spread",
        config=fl.PlotConfig(
            paths=[
                fl.PlotSeries(value=f"{TOPIC_ESTIMATE_STATUS}.latency_s", label="latency s"),
                fl.PlotSeries(value=f"{TOPIC_ESTIMATE_STATUS}.filter_s", label="filter s"),
                fl.PlotSeries(value=f"{TOPIC_ESTIMATE_STATUS}.spread", label="spread"),
                fl.PlotSeries(value=f"{TOPIC_ESTIMATE_STATUS}.skipped_steps", label="skipped steps"),
            ],
            show_legend=True,
            x_axis_val="timestamp",
        ),
    )
    plots = fl.SplitContainer(
        direction="column",
        items=[
            fl.SplitItem(content=wrench_plot("force", "N")),
            fl.SplitItem(content=wrench_plot("torque", "N*m")),
            fl.SplitItem(content=status),
        ],
    )
    layout = fl.Layout(
        content=fl.SplitContainer(
            direction="row",
            items=[fl.SplitItem(proportion=3, content=scene), fl.SplitItem(proportion=2, content=plots)],
        )
    )
    import json

    return json.dumps(json.loads(layout.to_json()), indent=2) + "\n"
