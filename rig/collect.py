"""``rig collect``: run a protocol on the rig and record it, one MCAP file per episode.

The flow for one call (see :func:`collect`):

1. load the rig config and the protocol (YAML defaults, then ``--episodes``/``--steps``);
2. reach the devices over Zenoh; on the simulated rig start them in a ``rig up`` child process when they
   are not alive yet (it stops with collect, however collect ends), and stop them at the end; devices that
   already run are used, and collect says whose they are; then claim the rig's commanding role at the arm
   node (one commander per rig: a second collect is refused here, naming the first, before anything moves);
3. for a contact protocol, find the object's newest complete nominal scan in the output folder (with
   ``--resume``: the one the session named), or run ``nominal_scan`` first (and say so): its normalization
   is used for every step, and its content hash is recorded with the session and every episode, so
   training uses exactly that scan;
4. make a new session folder (or continue one with ``--resume``), write ``session.yaml``, and record each
   episode while the protocol runs, with the safety monitor always on.

Each episode ``i`` draws its randomness from ``numpy.random.default_rng([seed, i])``: the same seed gives
the same actions, and a resumed session continues exactly as an uninterrupted one would.
SIGINT finishes the current step, closes the episode file cleanly (marked interrupted) and exits.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from protocols import get_protocol
from protocols.base import EpisodeContext, Protocol
from rig import __version__, bus
from rig import messages as m
from rig.client import RigClient, SafetyMonitor, link_lost_reason
from rig.config import RigConfig, load_config
from rig.contract import session_protocol
from rig.errors import (
    BusTimeoutError,
    ConfigError,
    DeviceError,
    LinkLostError,
    RecordingError,
    RetractFailedError,
    RigError,
    SafetyError,
)
from rig.estimate import wrist_transform
from rig.recording import find_nominal, nominal_scans


class Interrupted(RigError):
    """The operator asked to stop (SIGINT); the current step was finished and the file closed."""


@dataclass
class CollectResult:
    session_dir: Path
    episodes: list[dict] = field(default_factory=list)
    nominal_session: Path | None = None

    @property
    def aborted(self) -> list[dict]:
        return [e for e in self.episodes if e.get("aborted")]


# --- devices ---------------------------------------------------------------------------------------
@contextlib.contextmanager
def reach_devices(
    cfg: RigConfig, session, seed: int, say=print, host: str | None = None
) -> Iterator[bus.AliveWatcher]:
    """Wait for every configured device's liveliness token; on the sim rig start ``rig up`` if needed
    (only where this process runs on the sim world's host: ``host`` None, or the config's ``sim_host``).

    Devices that are already running are used, and collect says whose they are (which process, started by
    whom). A ``rig up`` child it starts watches a pipe from this process (``--stop-with-stdin``) and runs in
    its own session: it stops when collect closes the pipe or dies however it dies (the kernel closes the
    pipe), and a Ctrl-C at the terminal reaches collect (which finishes its step) but not the devices.
    """
    from drivers.host import STARTED_BY_ENV, STARTED_BY_PID_ENV

    keys = bus.Keys(cfg.rig.name)
    watcher = bus.AliveWatcher(session, keys)
    wanted = set(cfg.devices) | ({"sim"} if cfg.is_simulated else set())
    child: subprocess.Popen | None = None
    try:
        try:
            watcher.wait_for(wanted, 1.0)
            say(f"collect: {_whose(session, keys, cfg)}")
        except BusTimeoutError:
            elsewhere = host is not None and cfg.sim_host is not None and host != cfg.sim_host
            if not cfg.is_simulated or elsewhere:
                try:
                    watcher.wait_for(wanted, 10.0)  # raises with the missing devices named
                except BusTimeoutError as err:
                    if not elsewhere:
                        raise
                    raise BusTimeoutError(
                        f"{err}; the simulated devices run on host {cfg.sim_host!r}: start them there "
                        f"(`rig up --host {cfg.sim_host}`)"
                    ) from err
                say(f"collect: {_whose(session, keys, cfg)}")
            else:
                devices = ", ".join(sorted(cfg.devices))
                say(f"collect: starting the simulated rig ({devices}) in a child process")
                cmd = [sys.executable, "-m", "rig.cli", "up", "--seed", str(seed), "--stop-with-stdin"]
                if cfg.source is not None:
                    cmd += ["--rig", str(cfg.source)]
                env = dict(os.environ)
                env[STARTED_BY_ENV] = f"rig collect pid {os.getpid()} on {socket.gethostname()}"
                env[STARTED_BY_PID_ENV] = str(os.getpid())
                child = subprocess.Popen(cmd, stdin=subprocess.PIPE, start_new_session=True, env=env)
                deadline = time.monotonic() + 60.0
                while True:
                    try:
                        watcher.wait_for(wanted, 0.25)
                        break
                    except BusTimeoutError as err:
                        if child.poll() is not None:
                            raise DeviceError(
                                f"the simulated rig (rig up) exited with status {child.returncode}; "
                                "see its error above"
                            ) from err
                        if time.monotonic() > deadline:
                            raise DeviceError(f"the simulated rig did not come up: {err}") from err
        yield watcher
    finally:
        watcher.close()
        if child is not None:
            if child.stdin is not None:
                with contextlib.suppress(OSError):
                    child.stdin.close()  # the child stops at the end of its stdin
            child.send_signal(signal.SIGTERM)
            try:
                child.wait(timeout=20)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait()


def _whose(session, keys: bus.Keys, cfg: RigConfig) -> str:
    """Whose the running devices are: the processes that serve them, and a warning for an orphan (a sim
    rig whose starting collect is gone: it is still seeded by that run)."""
    owners = bus.device_owners(session, keys, timeout_s=2.0)
    if not owners:
        return f"using the devices of rig {cfg.rig.name!r} that are already running (they did not say whose)"
    text = (
        f"using the devices of rig {cfg.rig.name!r} that are already running: {bus.describe_owners(owners)}"
    )
    here = socket.gethostname()
    for info in {(i.hostname, i.pid, i.started_by_pid): i for i in owners.values()}.values():
        if info.started_by_pid and info.hostname == here and not _pid_alive(info.started_by_pid):
            text += (
                f"; NOTE: pid {info.pid} was started by {info.started_by}, which is gone: an orphan of an "
                f"earlier run, seeded by it; stop it (kill {info.pid}) to get fresh devices"
            )
    return text


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextlib.contextmanager
def command_rig(cfg: RigConfig, session, description: str) -> Iterator[str]:
    """Hold the commanding role of the rig for the ``with`` block: declare this process's commander token,
    then claim the role at the arm node. Another process holding it is a :class:`DeviceError` naming it,
    raised before anything moves. The role ends with the token (the block's end, or this process's end)."""
    keys = bus.Keys(cfg.rig.name)
    arm = next((n for n, d in cfg.devices.items() if d.kind == "arm"), None)  # type: ignore[attr-defined]
    if arm is None:
        yield ""
        return
    token_key = keys.commander(uuid.uuid4().hex)
    token = session.liveliness().declare_token(token_key)
    try:
        try:
            reply = bus.call(
                session,
                keys.command(arm, bus.CLAIM_COMMAND),
                m.ClaimRequest(holder=description, token=token_key),
                10.0,
            )
        except BusTimeoutError as err:
            raise DeviceError(
                f"the {arm} node did not answer the claim ({keys.command(arm, bus.CLAIM_COMMAND)}) in 10 s: "
                "an older rig up without claims (update it, so that one process commands the rig), or a "
                "node too busy to answer; nothing was moved"
            ) from err
        if not reply.ok:
            raise DeviceError(f"refused before anything moved: {reply.message}")
        yield token_key
    finally:
        token.undeclare()


# --- nominal scans --------------------------------------------------------------------------------
def nominal_reference(nominal_episode: Path, out_dir: Path) -> dict[str, str]:
    """What a contact session records about the nominal scan that normalizes it: ``{"sha256": ..., "episode":
    ...}`` (:func:`rig.recording.nominal_sha256`; the path relative to ``out_dir`` where it is inside)."""
    from rig.recording import nominal_sha256

    try:
        rel = str(nominal_episode.resolve().relative_to(out_dir.resolve()))
    except ValueError:
        rel = str(nominal_episode)
    return {"sha256": nominal_sha256(nominal_episode), "episode": rel}


def _resumed_nominal(session_dir: Path, object_id: str) -> Path | None:
    """The nominal scan a resumed contact session was normalized by (``extra.nominal.sha256`` of its
    session.yaml), looked up among the scans next to it; ``None`` for a session that recorded none."""
    from rig.contract import SESSION_NOMINAL, session_extra
    from rig.recording import nominal_sha256

    info = yaml.safe_load((session_dir / "session.yaml").read_text()) or {}
    ref = session_extra(info).get(SESSION_NOMINAL)
    if not isinstance(ref, dict) or not ref.get("sha256"):
        return None
    for ep in reversed(nominal_scans(session_dir.parent, object_id)):
        if nominal_sha256(ep) == ref["sha256"]:
            return ep
    raise RecordingError(
        f"--resume {session_dir}: its steps were normalized by the nominal scan {ref.get('episode')} "
        f"(sha256 {str(ref['sha256'])[:12]}...), which is not a complete nominal_scan episode in "
        f"{session_dir.parent}/; put that session back next to it (a new scan would normalize the new "
        "episodes differently)"
    )


def load_normalization(nominal_episode: Path):
    """The normalization recorded with a nominal scan episode."""
    from rig.processing import Normalization
    from rig.recording import read_episode

    meta = read_episode(nominal_episode).meta("normalization")
    if meta is None:
        raise RecordingError(f"{nominal_episode}: no 'normalization' metadata; re-run nominal_scan")
    return Normalization(float(meta["scale"]), np.array([float(v) for v in meta["offset"].split(",")]))


# --- the run --------------------------------------------------------------------------------------
def default_object(cfg: RigConfig, protocol: Protocol) -> str:
    kind = getattr(protocol, "object_kind", "spatula")
    for name, obj in cfg.objects.items():
        if obj.kind == kind and obj.split == "train":
            return name
    raise ConfigError(f"{cfg.source}: no {kind} object under objects: to run {protocol.name} with")


def collect(
    protocol_name: str,
    *,
    rig: Path | None = None,
    object_id: str | None = None,
    episodes: int | None = None,
    steps: int | None = None,
    seed: int = 0,
    out: Path = Path("recordings"),
    resume: Path | None = None,
    split: str | None = None,
    params: Path | None = None,
    host: str | None = None,
    progress: bool = True,
    say=print,
    live: Path | None = None,
    live_config: Any = None,
    foxglove: int | None = None,
    foxglove_host: str = "127.0.0.1",
    connect: list[str] | None = None,
) -> CollectResult:
    """Run ``protocol_name`` and record it. Raises a :class:`RigError` with a clear message on bad input.

    ``host``: the rig host this runs on (``--host``; default ``$RIG_HOST``), whose certificate and
    ``listen:`` endpoints the session uses (:func:`rig.bus.open_tool_session`).

    Protocol parameters: ``protocols/<name>.yaml``'s defaults, then the ``params`` YAML file (``--params``,
    the same keys), then ``episodes``/``steps``/``split``; the result is recorded in session.yaml.

    ``live``: a trained run folder (``--live RUN``): every step is estimated while it is recorded
    (:mod:`virdo.live`; ``live_config`` a :class:`virdo.live.LiveConfig`), the estimates recorded as derived
    channels of the episode and published on ``rig/<rig>/estimate/...`` (:mod:`rig.estimate`). The run is
    checked against the collection (its objects, the nominal scan's normalization, the action size) before
    anything moves. ``foxglove``: serve a Foxglove live view on that port (``foxglove_host``, 127.0.0.1).
    ``connect``: more endpoints to dial (``--connect``), e.g. a ``rig estimate --listen`` on this machine."""
    from protocols.base import read_params_file

    cfg = load_config(rig)
    bus.tool_host(cfg, host)  # an unknown --host is a clear error before anything starts
    cls = get_protocol(protocol_name)
    flags = {k: v for k, v in {"episodes": episodes, "steps": steps, "split": split}.items() if v is not None}
    known = {f.name for f in dataclasses.fields(cls.Params)}
    for name in [k for k in flags if k not in known]:
        if name == "split" or (flags[name] is not None and name != "episodes"):
            raise ConfigError(f"--{name} does not apply to the {cls.name} protocol")
    overrides = {**(read_params_file(params, cls.Params, cls.name) if params is not None else {}), **flags}
    source = f"--params {params}" if params is not None else ""
    protocol: Protocol = cls.from_overrides(overrides, source=source)
    object_id = object_id or default_object(cfg, protocol)
    cfg.object(object_id)  # an unknown object is a clear error before anything moves
    if resume is not None:
        session_dir, start_index = _check_resume(resume, protocol, object_id)
        out = session_dir.parent
    n_episodes = protocol.params.episodes
    live_run = _live_run(live, live_config, protocol, object_id, out, session_dir if resume else None)

    session = bus.open_tool_session(cfg, host, extra_connect=connect or ())
    keys = bus.Keys(cfg.rig.name)
    live_parts: list[Any] = []  # closed in reverse order at the end
    try:
        view = None
        if foxglove is not None:
            from rig.liveview import LiveView

            view = LiveView(foxglove, foxglove_host)
            live_parts.append(view)
            say(
                f"collect: Foxglove live view on {view.url} (Foxglove: Open connection -> Foxglove WebSocket)"
            )
        from rig.estimate import LiveOutputs, forward_wrench

        outputs = LiveOutputs(session, keys, view)
        live_parts.append(outputs)
        steps_pub = bus.StreamPublisher(session, keys.steps, m.StepRecord)
        live_parts.append(steps_pub)
        if view is not None:
            wrench_sub = forward_wrench(session, cfg, view)
            if wrench_sub is not None:
                live_parts.append(_Undeclare(wrench_sub))
        estimator = None
        if live_run is not None:
            from virdo.live import LiveEstimator

            estimator = LiveEstimator(live_run, [outputs], surface=protocol.surface, say=say)
            live_parts.append(estimator)
            say(
                f"collect: live estimation of {object_id} with the run {live} "
                f"({live_run.filter_config.particles} particles, {live_run.filter_config.refine.epochs} "
                "refine epochs per step)"
            )
    except BaseException:
        _close_all(live_parts)
        session.close()
        raise
    stop = threading.Event()
    previous = signal.getsignal(signal.SIGINT)
    if threading.current_thread() is threading.main_thread():
        signal.signal(
            signal.SIGINT, lambda *_: (stop.set(), say("collect: stopping after this step (Ctrl-C)"))
        )
    try:
        with (
            reach_devices(cfg, session, seed, say, bus.tool_host(cfg, host)) as watcher,
            command_rig(cfg, session, _description(protocol_name, object_id)),
        ):
            client = RigClient(session, cfg)
            monitor = SafetyMonitor(client)
            run = _Run(
                cfg, client, monitor, watcher, seed, out, stop, progress, say, estimator, outputs, steps_pub
            )
            try:
                normalization = None
                nominal_session = None
                nominal_ref = None
                if protocol.needs_contact:
                    nominal = _resumed_nominal(session_dir, object_id) if resume is not None else None
                    nominal = nominal or find_nominal(out, object_id)
                    if nominal is None:
                        say(
                            f"collect: no complete nominal scan of {object_id} in {out}/: "
                            "running nominal_scan first"
                        )
                        nominal_protocol = get_protocol("nominal_scan").from_overrides({})
                        scanned = _run_session(run, nominal_protocol, object_id, None, 0, 1)
                        nominal_session = scanned.session_dir
                        if scanned.aborted:
                            why, kept = scanned.aborted[0]["aborted"], scanned.aborted[0]["file"]
                            raise RecordingError(
                                f"the nominal scan of {object_id} was aborted ({why}); its file {kept} is "
                                "kept; nothing else was recorded"
                            )
                        nominal = nominal_session / "episode_0000.mcap"
                    normalization = load_normalization(nominal)
                    nominal_ref = nominal_reference(nominal, out)
                if resume is None:
                    session_dir, start_index = None, 0
                result = _run_session(
                    run, protocol, object_id, session_dir, start_index, n_episodes, normalization, nominal_ref
                )
                result.nominal_session = nominal_session
            finally:
                client.close()
    finally:
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, previous)
        _close_all(live_parts)
        session.close()
    return result


class _Undeclare:
    def __init__(self, sub: Any) -> None:
        self.sub = sub

    def close(self) -> None:
        self.sub.undeclare()


def _close_all(parts: list[Any]) -> None:
    for part in reversed(parts):
        with contextlib.suppress(Exception):
            part.close()


def _live_run(
    live: Path | None,
    live_config: Any,
    protocol: Protocol,
    object_id: str,
    out: Path,
    resumed: Path | None,
) -> Any:
    """The ``--live`` run checked against this collection (:meth:`virdo.live.LiveRun.load`), before anything
    starts; ``None`` without ``--live``."""
    if live is None:
        return None
    if not protocol.needs_contact:
        raise ConfigError(
            f"--live estimates contact protocols (spatula_table, wok), not {protocol.name}: the filter needs "
            "the object's nominal scan"
        )
    from virdo.live import LiveRun

    nominal = _resumed_nominal(resumed, object_id) if resumed is not None else None
    nominal = nominal or find_nominal(out, object_id)
    action_range = getattr(protocol.params, "action_range", None)
    run = LiveRun.load(  # the run itself first: its errors say most about a wrong RUN
        live,
        object_id,
        normalization=load_normalization(nominal) if nominal is not None else None,
        nominal_episode=nominal,
        action_dim=len(action_range) if action_range is not None else None,
        config=live_config,
    )
    if nominal is None:
        raise ConfigError(
            f"--live {live}: no complete nominal scan of {object_id} in {out}/, so the steps' normalization "
            "is not known yet; collect into the recordings folder the run was trained from (--out), which "
            "holds the scan its training used"
        )
    return run


def _description(protocol: str, object_id: str) -> str:
    started = time.strftime("%Y-%m-%d %H:%M:%S")
    return (
        f"rig collect (pid {os.getpid()} on host {socket.gethostname()}, --protocol {protocol} --object "
        f"{object_id}, since {started})"
    )


def _check_resume(resume: Path, protocol: Protocol, object_id: str) -> tuple[Path, int]:
    from rig.recording import next_episode_index

    meta = resume / "session.yaml"
    if not meta.is_file():
        raise RecordingError(
            f"--resume {resume}: not a session folder (no session.yaml); "
            "give a folder that rig collect made, e.g. recordings/<session>"
        )
    info = yaml.safe_load(meta.read_text()) or {}
    if session_protocol(info) != protocol.name or info.get("object") != object_id:
        raise RecordingError(
            f"--resume {resume}: that session ran {session_protocol(info)} on {info.get('object')}, "
            f"not {protocol.name} on {object_id}"
        )
    return resume, next_episode_index(resume)


@dataclass(frozen=True)
class _Run:
    """What every session of one ``collect`` call shares."""

    cfg: RigConfig
    client: RigClient
    monitor: SafetyMonitor
    watcher: bus.AliveWatcher
    seed: int
    out: Path
    stop: threading.Event
    progress: bool
    say: Callable[[str], None]
    live: Any = None  # virdo.live.LiveEstimator with --live
    outputs: Any = None  # rig.estimate.LiveOutputs: where estimates go (and the live view's context)
    steps_pub: Any = None  # every StepRecord on rig/<rig>/steps (for rig estimate)


def _run_session(
    run: _Run,
    protocol: Protocol,
    object_id: str,
    session_dir: Path | None,
    start_index: int,
    n_episodes: int,
    normalization=None,
    nominal_ref: dict[str, str] | None = None,
) -> CollectResult:
    """Record episodes ``start_index .. n_episodes - 1`` of ``protocol`` into a (new) session folder.
    ``nominal_ref`` (:func:`nominal_reference`) names the nominal scan behind ``normalization``: it goes
    into session.yaml (``extra.nominal``) and every episode's metadata (``nominal_sha256``,
    ``nominal_episode``)."""
    from rig.contract import (
        EPISODE_NOMINAL_EPISODE,
        EPISODE_NOMINAL_SHA256,
        EPISODE_SIM_GRASP,
        EPISODE_SPLIT,
        EPISODE_SURFACE,
        META_LIVE,
        SESSION_NOMINAL,
    )

    cfg, client, monitor, watcher = run.cfg, run.client, run.monitor, run.watcher
    seed, out, stop, progress, say = run.seed, run.out, run.stop, run.progress, run.say
    from rig.processing import Normalization, ProcessingError, normalization_from_nominal
    from rig.recorder import (
        TOPIC_NOMINAL,
        Recorder,
        new_session_dir,
        static_frames_from_config,
        write_session_yaml,
    )

    if session_dir is None:
        session_dir = new_session_dir(out, protocol.name, object_id)
        write_session_yaml(
            session_dir,
            rig_config=cfg,
            protocol=protocol.name,
            parameters=protocol.params_dict(),
            seed=seed,
            object_id=object_id,
            extra={
                "software_version": __version__,
                "rig_config_file": str(cfg.source),
                **({SESSION_NOMINAL: dict(nominal_ref)} if nominal_ref else {}),
            },
        )
    episode_meta: dict[str, str] = {}
    if nominal_ref:
        episode_meta |= {
            EPISODE_NOMINAL_SHA256: nominal_ref["sha256"],
            EPISODE_NOMINAL_EPISODE: nominal_ref["episode"],
        }
    if isinstance(getattr(protocol.params, "split", None), str):  # the protocol's own split (bike_chain)
        episode_meta[EPISODE_SPLIT] = protocol.params.split
    if protocol.needs_contact:  # the surface the tool touches: rig eval scores the contact line on it
        episode_meta[EPISODE_SURFACE] = protocol.surface
    result = CollectResult(session_dir)
    if cfg.is_simulated:
        client.mount(object_id, protocol.surface)
    keys = bus.Keys(cfg.rig.name)
    static_frames = static_frames_from_config(cfg)
    recorder = Recorder(client.session, keys, session_dir, static_frames=static_frames)
    if run.outputs is not None:
        run.outputs.recorder = recorder
    total = (n_episodes - start_index) * protocol_steps(protocol)
    bar = _progress(total, protocol.name, object_id, progress)
    vanished: list[str] = []
    previous_cb = watcher._on_change

    def on_change(device: str, alive: bool) -> None:
        if not alive:
            vanished.append(device)
            client.link.set(link_lost_reason(cfg, vanished))  # a command waiting on that host stops now
        if previous_cb:
            previous_cb(device, alive)

    watcher._on_change = on_change
    T_base_camera = cfg.frames.camera_to_base.matrix()
    rates = _Rates()
    if normalization is None:
        normalization = protocol.normalization() if hasattr(protocol, "normalization") else None

    def sink(record: m.StepRecord) -> None:
        recorder.add_step(record)
        recorder.add_frames([wrist_transform(record)])
        if run.steps_pub is not None:
            run.steps_pub.publish(record, record.header.stamp.to_ns())
        if run.outputs is not None:
            run.outputs.show_step(record, static_frames)
        if run.live is not None:
            run.live.submit(record)  # never blocks: a step still waiting is replaced (and counted)

    try:
        for episode in range(start_index, n_episodes):
            monitor.clear()
            rng = np.random.default_rng([seed, episode])
            grasp_meta: dict[str, str] = {}
            if cfg.is_simulated and cfg.sim_regrasps and protocol.needs_contact:
                # grip the tool again, differently for each (seed, episode); the arm is clear of the surface
                # here (every protocol lifts the tool at the end of an episode)
                draw = zlib.crc32(f"{seed}:{episode}".encode()) & 0x7FFFFFFF
                grasp_meta[EPISODE_SIM_GRASP] = client.mount(object_id, protocol.surface, grasp=draw)
            recorder.start_episode(
                episode,
                {
                    "protocol": protocol.name,
                    "object": object_id,
                    "episode": episode,
                    "seed": seed,
                    **episode_meta,
                    **grasp_meta,
                },
            )
            if run.live is not None:
                run.live.start_episode(episode, protocol.surface)
            norm = normalization if normalization is not None else Normalization(1.0, np.zeros(3))

            def step_done(step: int, note: str, _episode: int = episode) -> None:
                bar.update(1)
                live_note = f" | live skipped {run.live.skipped}" if run.live is not None else ""
                bar.set_postfix_str(f"ep {_episode} step {step} {note} | {rates(recorder.live())}{live_note}")
                if vanished:
                    raise LinkLostError(link_lost_reason(cfg, vanished))
                doubled = recorder.live().multiple_publishers
                if doubled:
                    raise DeviceError(
                        f"a second publisher on {', '.join(doubled)}: another process publishes this rig's "
                        "streams (another rig's devices on the same keys?), so the episode would mix them"
                    )
                if stop.is_set():
                    raise Interrupted("interrupted by SIGINT")

            ctx = EpisodeContext(
                client, monitor, rng, object_id, episode, sink, norm, T_base_camera, step_done
            )
            aborted = None
            unsafe = False
            try:
                protocol.run_episode(ctx)
                monitor.check()  # a violation after the protocol's last check still aborts the episode
                if protocol.name == "nominal_scan":
                    pts, normals = protocol.merged()
                    computed = normalization_from_nominal(pts)
                    cloud = m.PointCloud2.from_arrays(
                        m.Header.now("wrist"), pts.astype(np.float32), normal=normals.astype(np.float32)
                    )
                    recorder.add_message(TOPIC_NOMINAL, cloud)
                    recorder.add_metadata(
                        "normalization",
                        {
                            "scale": repr(float(computed.scale)),
                            "offset": ",".join(repr(float(v)) for v in computed.offset),
                            "frame": "wrist",
                            "points": str(len(pts)),
                        },
                    )
            except RetractFailedError as err:
                aborted, unsafe = f"safety: {err}", True
            except SafetyError as err:
                aborted = f"safety: {err}"
            except Interrupted as err:
                aborted = str(err)
            except (DeviceError, BusTimeoutError) as err:
                aborted = f"device: {err}"
            except ProcessingError as err:
                aborted = f"processing: {err}"
            live_stats = None
            if run.live is not None:  # the last step's estimate goes into this episode's file
                live_stats = run.live.finish_episode()
                recorder.add_metadata(META_LIVE, live_stats.metadata(run.live.run.run_dir))
            # the stop handshake: every stream's last sequence number, from its device node over the bus;
            # the recorder writes until it has seen each (or counts the shortfall as lost)
            try:
                expected = bus.last_sequences(client.session, keys, timeout_s=2.0)
            except Exception as err:  # the episode still closes; its tail is then not accounted for
                expected = {}
                say(f"collect: episode {episode}: the stop handshake failed ({err}); closing without it")
            stats = recorder.end_episode(
                expected, status="aborted" if aborted else "complete", reason=aborted or "", timeout_s=5.0
            )
            entry = {
                "episode": episode,
                "file": str(stats.path),
                "steps": stats.steps,
                "aborted": aborted,
                "wrench_gaps": stats.wrench_gaps,
                "flags": list(stats.flags),
                "expected_last": dict(stats.expected_last),
                "tail_missing": dict(stats.tail_missing),
            }
            if live_stats is not None:
                entry["live_estimated_steps"] = live_stats.processed
                entry["live_skipped_steps"] = live_stats.skipped
                entry["live_failed_steps"] = live_stats.failed
            result.episodes.append(entry)
            say(
                f"collect: episode {episode}: {stats.steps} steps -> {stats.path}"
                + (f" (ABORTED: {aborted})" if aborted else "")
                + (f" [flags: {', '.join(stats.flags)}]" if stats.flags else "")
                + (
                    f" [live: {live_stats.processed} estimated, {live_stats.skipped} skipped"
                    + (f", {live_stats.failed} failed" if live_stats.failed else "")
                    + "]"
                    if live_stats is not None
                    else ""
                )
            )
            if unsafe:
                raise RetractFailedError(
                    f"episode {episode} aborted ({aborted}); the run stops because the arm could not be made "
                    "safe after the violation"
                )
            if aborted and aborted.startswith("safety") and cfg.safety.on_violation == "exit":
                raise SafetyError(f"episode {episode} aborted ({aborted}); safety.on_violation is 'exit'")
            if aborted and not aborted.startswith(("safety", "processing")):
                if stop.is_set():
                    break
                raise DeviceError(f"episode {episode} aborted: {aborted}; its file is closed and readable")
    finally:
        bar.close()
        recorder.close()
        watcher._on_change = previous_cb
    return result


class _Rates:
    """Stream rates and drops for the progress bar, from successive recorder snapshots, e.g.
    ``wrench 1000 Hz 0 lost | state 998 Hz 0 lost | cloud 0.5 Hz 0 lost``."""

    def __init__(self) -> None:
        self._last = None

    def __call__(self, live) -> str:
        prev, self._last = self._last, live
        parts = []
        for topic, (n, lost) in sorted(live.streams.items()):
            rate = ""
            if prev is not None and prev.episode == live.episode and topic in prev.streams:
                dt = live.time_s - prev.time_s
                if dt > 0:
                    rate = f" {(n - prev.streams[topic][0]) / dt:.4g} Hz"
            parts.append(f"{topic.rsplit('/', 1)[-1]}{rate} {lost} lost")
        return " | ".join(parts) + (f" | backlog {live.backlog}" if live.backlog > 1000 else "")


def protocol_steps(protocol: Protocol) -> int:
    """Steps per episode of a protocol (for the progress bar)."""
    steps = getattr(protocol, "steps", None)
    if isinstance(steps, int):
        return steps
    if hasattr(protocol.params, "steps"):
        return int(protocol.params.steps)
    return len(protocol.view_poses())  # type: ignore[attr-defined]


def _progress(total: int, protocol: str, object_id: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(
        total=total,
        desc=f"{protocol} {object_id}",
        unit="step",
        disable=not enabled,
        file=sys.stderr,
        dynamic_ncols=True,
        mininterval=0.5,
    )
