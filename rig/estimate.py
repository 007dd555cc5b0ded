"""Where live estimates go, and ``rig estimate RUN``: the live filter for a rig that another process drives.

``rig collect --live RUN`` runs :class:`virdo.live.LiveEstimator` in the collecting process (see
:mod:`rig.collect`); its messages go, through one :class:`LiveOutputs`, to

- the episode's MCAP file, as derived channels (``Recorder.add_to_episode``: into the episode the step
  belongs to, never a later one);
- the bus, on ``rig/<rig>/estimate/<name>`` (topic ``/estimate/<name>``; :meth:`rig.bus.Keys.estimate`),
  so any process of the rig can show or use them; the recorder does not copy these keys (it writes the
  derived channels itself);
- a Foxglove live view (:class:`rig.liveview.LiveView`) with ``--foxglove PORT``, together with what the
  3D panel needs around them: the step's cloud (``/live/cloud``, wrist frame), the frames (``/tf``,
  ``/tf_static``) and the raw wrench (``/ft/wrench``, thinned to about 100 Hz).

``rig collect`` publishes every ``StepRecord`` on ``rig/<rig>/steps`` (:meth:`rig.bus.Keys.steps`).
``rig estimate RUN`` subscribes to it: each step goes to a :class:`~virdo.live.LiveEstimator` (a new
episode number or a step index that goes back starts a new episode, resetting the filter) whose messages go
to the bus and the live view; nothing is recorded (the collecting process records its own episode). The run
is checked against the first step (its object, normalization and action size) and a mismatch ends the
command with a clear error.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rig import bus
from rig import messages as m
from rig.config import RigConfig
from rig.errors import RigError

#: Live-view-only topics (not in the MCAP file, which has the full streams instead).
TOPIC_LIVE_CLOUD = "/live/cloud"
WRENCH_VIEW_PERIOD_NS = 10_000_000  # the raw wrench in the live view: at most one sample per 10 ms


class LiveOutputs:
    """The sink of a live estimator (``sink(episode, topic, msg, stamp_ns)``, :mod:`virdo.live`): the current
    recorder (set per session; ``None``: not recorded), the bus, the live view (``None``: none)."""

    def __init__(self, session: Any, keys: bus.Keys, view: Any | None = None) -> None:
        self.session = session
        self.keys = keys
        self.view = view
        self.recorder: Any | None = None
        self._pubs: dict[str, bus.StreamPublisher] = {}
        self._lock = threading.Lock()
        self.refused = 0  # messages of an episode that had already ended

    def _publisher(self, topic: str, msg_type: type) -> bus.StreamPublisher:
        with self._lock:
            pub = self._pubs.get(topic)
            if pub is None:
                pub = bus.StreamPublisher(self.session, self.keys.prefix + topic, msg_type)
                self._pubs[topic] = pub
            return pub

    def __call__(self, episode: int, topic: str, msg: Any, stamp_ns: int) -> None:
        recorder = self.recorder
        if recorder is not None and not recorder.add_to_episode(
            episode, topic, msg, publish_time_ns=stamp_ns
        ):
            self.refused += 1
        self._publisher(topic, type(msg)).publish(msg, stamp_ns)
        if self.view is not None:
            self.view.publish(topic, msg, stamp_ns)

    def show_step(self, rec: m.StepRecord, static_frames: list[m.TransformStamped]) -> None:
        """The live view's context of a step: its cloud and frames (nothing without a view)."""
        if self.view is None:
            return
        stamp = rec.header.stamp.to_ns()
        self.view.publish(TOPIC_LIVE_CLOUD, rec.cloud, stamp)
        self.view.publish("/tf", m.TFMessage([wrist_transform(rec)]), stamp)
        if static_frames:  # again with every step: a client that connects later gets them too
            self.view.publish("/tf_static", m.TFMessage(list(static_frames)), stamp)

    def close(self) -> None:
        with self._lock:
            for pub in self._pubs.values():
                pub.close()
            self._pubs.clear()


def wrist_transform(rec: m.StepRecord) -> m.TransformStamped:
    """``base`` -> ``wrist`` at a step's scan (what ``/tf`` records per step)."""
    return m.TransformStamped(
        m.Header(rec.header.stamp, "base"),
        "wrist",
        m.Transform(m.Vector3.from_array(rec.wrist_pose.position.to_array()), rec.wrist_pose.orientation),
    )


def forward_wrench(session: Any, cfg: RigConfig, view: Any) -> Any | None:
    """Subscribe to the rig's F/T stream and forward it, thinned, to the live view; the subscriber (undeclare
    it) or ``None`` when the rig has no F/T device."""
    ft = next((n for n, d in cfg.devices.items() if d.kind == "ft"), None)  # type: ignore[attr-defined]
    if ft is None:
        return None
    keys = bus.Keys(cfg.rig.name)
    last = [0]

    def on_sample(raw: bus.RawMessage) -> None:
        if raw.recv_time_ns - last[0] >= WRENCH_VIEW_PERIOD_NS:
            last[0] = raw.recv_time_ns
            view.publish_bytes(f"/{ft}/wrench", m.WrenchSample, raw.payload, raw.device_time_ns)

    return bus.subscribe(session, keys.stream(ft, "wrench"), on_sample)


def estimate(
    run_dir: Path,
    *,
    rig: Path | None = None,
    host: str | None = None,
    foxglove: int | None = None,
    foxglove_host: str = "127.0.0.1",
    recordings: Path | None = None,
    surface: str = "table",
    live_config: Any | None = None,
    max_steps: int | None = None,
    listen: list[str] | None = None,
    stop: threading.Event | None = None,
    say: Callable[[str], None] = print,
) -> dict[str, Any]:
    """``rig estimate``: estimate the steps another process publishes (module doc) until ``stop`` is set
    (SIGINT from the CLI) or ``max_steps`` steps were received. ``recordings``: a folder with the object's
    nominal scan for Refine's correspondence term (without one that term is left out). ``listen``: more
    endpoints to listen on, where a collect on this machine dials in (``rig collect --connect``: two tools
    on one machine do not reach each other through the device host). Returns counts."""
    from rig.config import load_config
    from rig.liveview import LiveView
    from rig.processing import Normalization
    from rig.recording import find_nominal
    from virdo.live import LiveConfig, LiveEstimator, LiveRun

    cfg = load_config(rig)
    keys = bus.Keys(cfg.rig.name)
    stop = stop or threading.Event()
    config = live_config or LiveConfig()
    if not Path(run_dir).exists():
        raise RigError(f"rig estimate {run_dir}: no such run folder; give a folder that `rig train` wrote")
    session = bus.open_tool_session(cfg, host, extra_listen=listen or ())
    view = LiveView(foxglove, foxglove_host) if foxglove is not None else None
    if view is not None:
        say(f"estimate: Foxglove live view on {view.url} (Foxglove: Open connection -> Foxglove WebSocket)")
    outputs = LiveOutputs(session, keys, view)
    cond = threading.Condition()
    inbox: list[m.StepRecord] = []
    received = [0]

    def on_step(raw: bus.RawMessage) -> None:
        try:
            rec = raw.decode(m.StepRecord)
        except RigError as err:
            say(f"estimate: a step on {raw.key} could not be decoded ({err}); ignored")
            return
        with cond:
            inbox.append(rec)
            received[0] += 1
            cond.notify_all()

    sub = bus.subscribe(session, keys.steps, on_step)
    wrench_sub = forward_wrench(session, cfg, view) if view is not None else None
    estimator: LiveEstimator | None = None
    episode: tuple[int, int] | None = None  # (episode, last step)
    episodes = 0
    skipped = 0
    say(f"estimate: waiting for the steps of rig {cfg.rig.name!r} on {keys.steps} (Ctrl-C to stop)")
    try:
        while not stop.is_set():
            with cond:
                if not inbox:
                    cond.wait(0.5)
                    if not inbox:
                        continue
                batch, inbox[:] = list(inbox), []
            for rec in batch:
                if estimator is None:
                    norm = Normalization(float(rec.norm_scale), rec.norm_offset)
                    nominal = find_nominal(recordings, rec.object_id) if recordings is not None else None
                    run = LiveRun.load(
                        run_dir,
                        rec.object_id,
                        normalization=norm,
                        nominal_episode=nominal,
                        action_dim=len(rec.action_executed) or None,
                        config=config,
                    )
                    # a process of its own: the filter may use every core (rig collect --live keeps one)
                    estimator = LiveEstimator(run, [outputs], surface=surface, say=say, torch_threads=None)
                    say(f"estimate: {rec.object_id} with the run {run_dir}")
                if episode is None or rec.episode != episode[0] or rec.step <= episode[1]:
                    if episode is not None:
                        skipped += estimator.finish_episode().skipped
                    estimator.start_episode(int(rec.episode), surface)
                    episodes += 1
                episode = (int(rec.episode), int(rec.step))
                outputs.show_step(rec, [])
                estimator.submit(rec)
            if max_steps is not None and received[0] >= max_steps:
                break
    finally:
        sub.undeclare()
        if wrench_sub is not None:
            wrench_sub.undeclare()
        if estimator is not None:
            if episode is not None:
                skipped += estimator.finish_episode().skipped
            estimator.close()
        outputs.close()
        if view is not None:
            view.close()
        session.close()
    return {"steps": received[0], "episodes": episodes, "skipped": skipped, "time": time.time()}
