"""`rig collect` on the default simulated rig, read back with the mcap reader; crash safety; bad input.

These run the full stack (a `rig up` child with the sim devices, Zenoh on loopback, the recorder) and take
minutes on two cores: they are marked slow and run in CI with `make test`.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from rig import messages as m
from rig.collect import collect
from rig.config import repo_configs_dir
from rig.errors import ConfigError, RecordingError
from rig.recording import episode_state, iter_steps, read_episode
from tests.support import free_port

pytestmark = pytest.mark.slow


def sim_config(tmp: Path, **safety) -> Path:
    """The default sim config on a free port (so tests never meet another rig up)."""
    raw = yaml.safe_load((repo_configs_dir() / "sim.yaml").read_text())
    raw["hosts"]["local"]["listen"] = [f"tcp/127.0.0.1:{free_port()}"]
    raw["devices"]["scanner"]["timeout_s"] = 60.0  # a loaded test machine ray-casts slowly; not under test
    raw["safety"].update(safety)
    path = tmp / "sim.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


def quiet(*_a) -> None:
    return None


@pytest.fixture(scope="module")
def nominal_dir(tmp_path_factory) -> Path:
    """A recordings folder holding the nominal scan of spatula_1 (made once for the module)."""
    tmp = tmp_path_factory.mktemp("nominal")
    res = collect(
        "nominal_scan", rig=sim_config(tmp), object_id="spatula_1", out=tmp / "rec", progress=False, say=quiet
    )
    assert not res.aborted
    return tmp / "rec"


def with_nominal(nominal_dir: Path, tmp: Path) -> Path:
    out = tmp / "rec"
    shutil.copytree(nominal_dir, out)
    return out


def test_spatula_table_two_episodes_read_back(nominal_dir: Path, tmp_path: Path) -> None:
    out = with_nominal(nominal_dir, tmp_path)
    res = collect(
        "spatula_table", rig=sim_config(tmp_path), episodes=2, seed=7, out=out, progress=False, say=quiet
    )
    assert [e["steps"] for e in res.episodes] == [24, 24] and not res.aborted, res.episodes
    from protocols.spatula_table import SpatulaTable

    ranges = np.asarray(SpatulaTable.from_overrides({}).params.action_range)
    files = sorted(res.session_dir.glob("episode_*.mcap"))
    assert len(files) == 2
    for f in files:
        assert episode_state(f) == "complete"
        ep = read_episode(f)
        times, wrenches = [], []
        for rec, msg in ep.decoded(["/ft/wrench"]):
            times.append(rec.publish_time_ns)
            wrenches.append(msg.wrench.to_array())
        times, wrenches = np.array(times), np.array(wrenches)
        steps = list(iter_steps(f))
        assert [s.step for s in steps] == list(range(24))
        for s in steps:
            lo, hi = s.window_start.to_ns(), s.window_end.to_ns()
            inside = (times >= lo) & (times < hi)
            assert inside.sum() == s.wrench_samples >= 10
            np.testing.assert_allclose(s.wrench.to_array(), wrenches[inside].mean(axis=0), atol=1e-9)
            normalized = (s.cloud.valid_xyz() - s.norm_offset) * s.norm_scale
            assert len(normalized) > 50 and np.all(np.abs(normalized) <= 1.0)
            assert np.all(np.abs(s.action_commanded) <= ranges + 1e-12)
            assert s.action_executed.shape == (6,)
            assert s.in_contact, f"contact lost at step {s.step}"


def test_a_lost_link_aborts_the_step_and_names_the_host(
    nominal_dir: Path, tmp_path: Path, monkeypatch
) -> None:
    """Issue 14 item 4: the arm's host drops off the bus mid-episode (its liveliness token ends, as when the
    link is cut past Zenoh's lease): the command in flight ends at once, and the episode is aborted, closed
    and readable, with a reason that says the link to host 'local' (arm) was lost, not a command timeout."""
    from drivers.host import DeviceHost
    from rig.client import RigClient
    from rig.config import load_config
    from rig.errors import DeviceError

    out = with_nominal(nominal_dir, tmp_path)
    cfg_path = sim_config(tmp_path)
    plain = RigClient.move_to
    moves: list[float] = []
    with DeviceHost(load_config(cfg_path), seed=0) as dh:
        arm = next(n for n in dh.nodes if n.device == "arm")

        def cut_on_third_move(self, *a, **k):
            moves.append(time.monotonic())
            if len(moves) == 3:
                arm._token.undeclare()  # the arm's host leaves the bus
                arm._token = None
                assert self.link.event.wait(15), "collect never learned that the arm's liveliness ended"
            return plain(self, *a, **k)

        monkeypatch.setattr(RigClient, "move_to", cut_on_third_move)
        with pytest.raises(DeviceError, match=r"lost the link to host 'local' \(arm\)"):
            collect("spatula_table", rig=cfg_path, episodes=2, steps=3, out=out, progress=False, say=quiet)
    (f,) = sorted(out.glob("*spatula_table*/episode_*.mcap"))  # the run stopped after the first episode
    assert episode_state(f) == "aborted"
    end = read_episode(f).meta("episode_end")
    assert "lost the link to host 'local' (arm)" in end["reason"] and "no reply within" not in end["reason"]


def test_every_published_sequence_is_recorded_or_counted(
    nominal_dir: Path, tmp_path: Path, monkeypatch
) -> None:
    """The stop handshake: at the end of an episode collect asks every device node, over the bus, for its
    streams' last sequence numbers and the recorder writes until it has seen them. Every sequence number a
    device published from the episode's first message up to that stop is in the file, or counted lost (a
    gap, or the tail the handshake never saw), in episode_end and in `rig info`."""
    from drivers.host import DeviceHost
    from rig import bus
    from rig.config import load_config
    from rig.recording import format_info, info

    answered: dict[str, int] = {}
    plain = bus.StreamPublisher.last_sequence

    def spied(self) -> int:  # what the device nodes answer the handshake with (the devices run in-process)
        seq = plain.fget(self)  # type: ignore[attr-defined]
        answered[self.key] = seq
        return seq

    monkeypatch.setattr(bus.StreamPublisher, "last_sequence", property(spied))
    out = with_nominal(nominal_dir, tmp_path)
    cfg_path = sim_config(tmp_path)
    with DeviceHost(load_config(cfg_path), seed=0):
        res = collect("spatula_table", rig=cfg_path, episodes=1, steps=2, out=out, progress=False, say=quiet)
    (ep,) = res.episodes
    assert not ep["aborted"], ep
    assert answered, "collect asked the device nodes for their last sequence numbers"
    f = Path(ep["file"])
    end = read_episode(f).meta("episode_end")
    streams = json.loads(end["streams"])
    expected = json.loads(end["expected_last"])
    tail = json.loads(end["tail_missing"])
    assert expected == {f"/{k.split('/', 2)[2]}": v for k, v in answered.items()}
    assert {"/ft/wrench", "/arm/state", "/scanner/cloud", "/sim/truth"} <= set(expected)
    seqs: dict[str, set[int]] = {}
    for msg in read_episode(f).messages(list(expected)):
        seqs.setdefault(msg.topic, set()).add(msg.sequence)
    for topic, last in expected.items():
        first = streams[topic]["first_sequence"]
        absent = set(range(first, last + 1)) - seqs.get(topic, set())
        counted = streams[topic]["missing"] + tail.get(topic, 0)
        assert len(absent) <= counted, f"{topic}: {sorted(absent)[:10]} neither recorded nor counted lost"
        assert max(seqs[topic]) >= last or tail.get(topic), f"{topic}: tail not recorded and not counted"
    text = format_info(info(f))
    for topic, n in tail.items():
        assert f"{topic} {n}" in text
    assert ("lost at the stop" in text) == bool(tail)


def test_same_seed_same_actions(nominal_dir: Path, tmp_path: Path) -> None:
    out = with_nominal(nominal_dir, tmp_path)
    cfg = sim_config(tmp_path)
    a = collect("spatula_table", rig=cfg, episodes=1, steps=3, seed=3, out=out, progress=False, say=quiet)
    b = collect("spatula_table", rig=cfg, episodes=1, steps=3, seed=3, out=out, progress=False, say=quiet)
    acts = [
        [s.action_commanded.tolist() for s in iter_steps(r.session_dir / "episode_0000.mcap")] for r in (a, b)
    ]
    assert acts[0] == acts[1] and len(acts[0]) == 3


def test_a_regrasping_sim_arm_grips_each_episode_again(nominal_dir: Path, tmp_path: Path) -> None:
    """With regrasp on, each contact episode records the grasp the sim took (seeded by seed and episode);
    the nominal scan keeps the catalogue's grasp, so the rigid baseline stays the catalogue's tool."""
    out = with_nominal(nominal_dir, tmp_path)
    cfg = sim_config(tmp_path)
    raw = yaml.safe_load(cfg.read_text())
    raw["devices"]["arm"].update(regrasp_mm=2.0, regrasp_deg=1.0)
    cfg.write_text(yaml.safe_dump(raw))
    a = collect("spatula_table", rig=cfg, episodes=2, steps=1, seed=3, out=out, progress=False, say=quiet)
    b = collect("spatula_table", rig=cfg, episodes=1, steps=1, seed=3, out=out, progress=False, say=quiet)
    assert not a.aborted and not b.aborted, (a.episodes, b.episodes)

    def grasp(session: Path, episode: int) -> str:
        meta = read_episode(session / f"episode_{episode:04d}.mcap").meta("episode")
        assert meta is not None
        return meta["sim_grasp"]

    first, second = grasp(a.session_dir, 0), grasp(a.session_dir, 1)
    assert first.startswith("mounted spatula_1 in grasp ") and " mm, rpy [" in first, first
    assert first != second, "each episode is gripped again"
    assert grasp(b.session_dir, 0) == first, "the same seed and episode give the same grasp"
    nominal = next(out.glob("*nominal_scan*/episode_0000.mcap"))
    assert "sim_grasp" not in (read_episode(nominal).meta("episode") or {})


def test_force_limit_aborts_and_retracts(nominal_dir: Path, tmp_path: Path) -> None:
    out = with_nominal(nominal_dir, tmp_path)
    res = collect(
        "spatula_table",
        rig=sim_config(tmp_path, max_force_n=3.0, retract_m=0.05),
        episodes=1,
        steps=2,
        out=out,
        progress=False,
        say=quiet,
    )
    (ep,) = res.episodes
    assert ep["aborted"].startswith("safety: force") and "safety.max_force_n" in ep["aborted"]
    f = Path(ep["file"])
    assert episode_state(f) == "aborted"
    zs, forces = [], []
    for rec, msg in read_episode(f).decoded(["/arm/state", "/ft/wrench"]):
        if isinstance(msg, m.ArmState):
            zs.append((rec.publish_time_ns, msg.pose.position.z))
        else:
            forces.append((rec.publish_time_ns, np.linalg.norm(msg.wrench.to_array()[:3])))
    t_trip = next(t for t, fn in forces if fn > 3.0)
    z_trip = min(z for t, z in zs if abs(t - t_trip) < 50_000_000)
    assert zs[-1][1] >= z_trip + 0.04, "the arm retracted upward after the violation"


def test_a_refused_retract_stops_the_run(nominal_dir: Path, tmp_path: Path, monkeypatch) -> None:
    """After a violation the retract is refused: the episode is closed as aborted with both reasons and the
    run stops (no next episode, even with safety.on_violation: continue), raising RetractFailedError."""
    import threading as _threading

    from rig.client import RigClient
    from rig.errors import RetractFailedError

    real_move = RigClient.move_to

    def move_to(self, T, *args, **kwargs):
        if _threading.current_thread().name == "safety-retract":
            return m.CommandReply(code=m.CommandReply.REFUSED, message="refused by the test")
        return real_move(self, T, *args, **kwargs)

    monkeypatch.setattr(RigClient, "move_to", move_to)
    out = with_nominal(nominal_dir, tmp_path)
    with pytest.raises(RetractFailedError) as err:
        collect(
            "spatula_table",
            rig=sim_config(tmp_path, max_force_n=3.0, on_violation="continue"),
            episodes=2,
            steps=2,
            out=out,
            progress=False,
            say=quiet,
        )
    msg = str(err.value)
    assert "episode 0 aborted" in msg and "the run stops" in msg
    assert "force" in msg and "the retract of 0.05 m was refused or failed: refused by the test" in msg
    (session,) = out.glob("*_spatula_table_*")
    assert episode_state(session / "episode_0000.mcap") == "aborted"
    assert "refused by the test" in read_episode(session / "episode_0000.mcap").meta("episode_end")["reason"]
    assert not (session / "episode_0001.mcap").exists(), "no further episode after an unsafe stop"


def _cli(*args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "rig.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
        **kw,
    )


class _Output:
    """A ``_cli`` process's output, read as it comes by a thread: a test that reads it only at the end would
    leave the pipe to fill (64 KiB unread), and the child would block on its own prints."""

    def __init__(self, p: subprocess.Popen) -> None:
        self._lines: list[str] = []
        self._reader = threading.Thread(target=lambda: self._lines.extend(p.stdout), daemon=True)  # type: ignore[arg-type]
        self._reader.start()

    def text(self, timeout: float = 60) -> str:
        """Everything it printed (call once the process has ended)."""
        self._reader.join(timeout)
        return "".join(self._lines)


def _wait_file(path_glob: Path, pattern: str, timeout: float = 240) -> Path:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        found = sorted(path_glob.glob(pattern))
        if found:
            return found[-1]
        time.sleep(0.2)  # polling the file system: there is no event to await from another process
    raise TimeoutError(f"no {pattern} under {path_glob}")


def _wait_steps(f: Path, n: int, timeout: float = 240) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if sum(1 for _ in iter_steps(f)) >= n:
                return
        except RecordingError:
            pass
        time.sleep(0.2)
    raise TimeoutError(f"{f} never held {n} steps")


def test_sigint_finishes_the_step_and_closes_the_file(nominal_dir: Path, tmp_path: Path) -> None:
    out = with_nominal(nominal_dir, tmp_path)
    p = _cli(
        "collect",
        "--protocol",
        "spatula_table",
        "--rig",
        str(sim_config(tmp_path)),
        "--episodes",
        "3",
        "--steps",
        "6",
        "--out",
        str(out),
    )
    p_out = _Output(p)
    try:
        session = _wait_file(out, "*_spatula_table_*")
        f = _wait_file(session, "episode_0000.mcap")
        _wait_steps(f, 1)
        p.send_signal(signal.SIGINT)
        p.wait(timeout=120)
        output = p_out.text()
    finally:
        os.killpg(p.pid, signal.SIGKILL) if p.poll() is None else None
    assert "stopping after this step" in output
    assert episode_state(f) == "aborted"
    assert "interrupted" in read_episode(f).meta("episode_end").get("reason", "")
    assert not (session / "episode_0001.mcap").exists()


def test_sigkill_then_resume(nominal_dir: Path, tmp_path: Path) -> None:
    out = with_nominal(nominal_dir, tmp_path)
    cfg = sim_config(tmp_path)
    p = _cli(
        "collect",
        "--protocol",
        "spatula_table",
        "--rig",
        str(cfg),
        "--episodes",
        "3",
        "--steps",
        "2",
        "--out",
        str(out),
    )
    try:
        session = _wait_file(out, "*_spatula_table_*")
        second = _wait_file(session, "episode_0001.mcap")
        _wait_steps(second, 1)
    finally:
        os.killpg(p.pid, signal.SIGKILL)  # collect and its rig up child
        p.wait()
    first = session / "episode_0000.mcap"
    assert episode_state(first) == "complete" and len(list(iter_steps(first))) == 2
    assert episode_state(second) == "unfinished"
    assert len(list(iter_steps(second))) >= 1, "the partial episode is readable up to its last closed chunk"
    res = collect(
        "spatula_table", rig=cfg, episodes=3, steps=2, out=out, resume=session, progress=False, say=quiet
    )
    names = sorted(x.name for x in session.glob("episode_*"))
    assert "episode_0000.mcap" in names and any(".interrupted" in n for n in names), names
    assert [e["episode"] for e in res.episodes] == [1, 2]
    assert episode_state(session / "episode_0002.mcap") == "complete"


def _proc_gone(pid: int) -> bool:
    """Whether process ``pid`` has ended (a zombie waiting for its reaper counts as ended)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return True
    return state in ("Z", "X")


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            if ppid == pid:
                out.append(int(d.name))
    return out


def test_the_sim_rig_of_a_killed_collect_ends_with_it(nominal_dir: Path, tmp_path: Path) -> None:
    """kill -9 of `rig collect`: its `rig up` child (which watches a pipe from collect) ends too, so the
    next collect starts devices of its own instead of silently using the dead run's."""
    out = with_nominal(nominal_dir, tmp_path)
    cfg = sim_config(tmp_path)
    p = _cli("collect", "--protocol", "spatula_table", "--rig", str(cfg), "--episodes", "3", "--steps", "2",
             "--out", str(out))  # fmt: skip
    child = None
    try:
        session = _wait_file(out, "*_spatula_table_*")
        _wait_steps(_wait_file(session, "episode_0000.mcap"), 1)
        (child,) = _children(p.pid)
        os.kill(p.pid, signal.SIGKILL)  # the parent only: the child runs in a session of its own
        p.wait()
        deadline = time.monotonic() + 60  # generous: only a child that never ends fails this
        while not _proc_gone(child) and time.monotonic() < deadline:
            time.sleep(0.1)  # another process's end: polled, there is no event to await
        assert _proc_gone(child), f"rig up (pid {child}) outlived its collect (pid {p.pid})"
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
        if child is not None and not _proc_gone(child):
            os.kill(child, signal.SIGKILL)
    said: list[str] = []
    res = collect("spatula_table", rig=cfg, episodes=1, steps=1, out=out, progress=False, say=said.append)
    assert any("starting the simulated rig" in line for line in said), said
    assert not res.aborted


def test_a_second_collect_is_refused_before_anything_moves(nominal_dir: Path, tmp_path: Path) -> None:
    """Two `rig collect` processes on one rig: the second finds the first's devices, says whose they are,
    and is refused at the arm's claim with the first named; the first's episodes complete untouched."""
    out = with_nominal(nominal_dir, tmp_path)
    cfg = sim_config(tmp_path)
    first = _cli("collect", "--protocol", "spatula_table", "--rig", str(cfg), "--episodes", "2", "--steps",
                 "3", "--out", str(out))  # fmt: skip
    first_out = _Output(first)
    try:
        session = _wait_file(out, "*_spatula_table_*")
        _wait_steps(_wait_file(session, "episode_0000.mcap"), 1)
        other_out = tmp_path / "second"
        second = subprocess.run(
            [sys.executable, "-m", "rig.cli", "collect", "--protocol", "spatula_table", "--rig", str(cfg),
             "--episodes", "1", "--steps", "3", "--out", str(other_out)],
            capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        first.wait(timeout=600)
        output = first_out.text()
    finally:
        if first.poll() is None:
            os.killpg(first.pid, signal.SIGKILL)
    assert second.returncode == 2, second.stderr
    assert f"already commanded by rig collect (pid {first.pid} on host" in second.stderr, second.stderr
    assert "refused before anything moved" in second.stderr and "Traceback" not in second.stderr
    assert f"started by rig collect pid {first.pid}" in second.stdout, "it said whose the devices are"
    assert not other_out.exists() or not list(other_out.rglob("episode_*.mcap")), "it recorded nothing"
    assert first.returncode == 0, output
    for f in sorted(session.glob("episode_*.mcap")):
        assert episode_state(f) == "complete", f
        end = read_episode(f).meta("episode_end")
        assert "multiple_publishers" not in end["flags"] and "out_of_order" not in end["flags"], end["flags"]


def test_a_device_that_vanishes_mid_episode(nominal_dir: Path, tmp_path: Path) -> None:
    out = with_nominal(nominal_dir, tmp_path)
    cfg = sim_config(tmp_path)
    up = _cli("up", "--rig", str(cfg))
    try:
        assert "serving" in up.stdout.readline()
        p = _cli(
            "collect",
            "--protocol",
            "spatula_table",
            "--rig",
            str(cfg),
            "--episodes",
            "2",
            "--steps",
            "24",
            "--out",
            str(out),
        )
        p_out = _Output(p)
        try:
            session = _wait_file(out, "*_spatula_table_*")
            f = _wait_file(session, "episode_0000.mcap")
            _wait_steps(f, 1)
            os.killpg(up.pid, signal.SIGKILL)
            p.wait(timeout=120)
            output = p_out.text()
        finally:
            os.killpg(p.pid, signal.SIGKILL) if p.poll() is None else None
    finally:
        os.killpg(up.pid, signal.SIGKILL) if up.poll() is None else None
    assert p.returncode == 2
    assert "vanished" in output or "device" in output
    # devices it did not start: collect said whose they are
    assert "using the devices of rig 'sim' that are already running" in output, output
    assert f"rig up --rig {cfg} --seed 0 (pid {up.pid} on host" in output, output
    assert episode_state(f) == "aborted", "the episode file is closed and intact"
    assert len(list(iter_steps(f))) >= 1


@pytest.mark.parametrize(
    "args, message",
    [
        (["--protocol", "spatula_dance"], "unknown protocol 'spatula_dance'"),
        (["--protocol", "spatula_table", "--object", "spoon_9"], "unknown object 'spoon_9'"),
        (["--protocol", "spatula_table", "--split", "test"], "--split does not apply"),
    ],
)
def test_bad_arguments_are_clear(args: list[str], message: str, tmp_path: Path) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "rig.cli", "collect", *args, "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2 and message in out.stderr, out.stderr
    assert "Traceback" not in out.stderr


def test_resume_of_a_non_session(tmp_path: Path) -> None:
    (tmp_path / "junk").mkdir()
    with pytest.raises(RecordingError, match="not a session folder"):
        collect("spatula_table", rig=sim_config(tmp_path), resume=tmp_path / "junk", out=tmp_path, say=quiet)
    with pytest.raises(ConfigError, match="unknown protocol"):
        collect("nope", out=tmp_path, say=quiet)


def test_rig_train_on_a_recorded_session(nominal_dir: Path, tmp_path: Path) -> None:
    """`rig collect` then `rig train` with the small preset: the whole flow completes."""
    out = with_nominal(nominal_dir, tmp_path)
    res = collect(
        "spatula_table",
        rig=sim_config(tmp_path),
        episodes=3,
        steps=4,
        seed=1,
        out=out,
        progress=False,
        say=quiet,
    )
    assert not res.aborted
    overrides = tmp_path / "fast.yaml"
    overrides.write_text(
        yaml.safe_dump(
            {"stage1": {"epochs": 2, "passes_per_epoch": 5}, "stage2": {"epochs": 1}, "progress": False}
        )
    )
    run = tmp_path / "run"
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "rig.cli",
            "train",
            str(out),
            "--preset",
            "tiny",
            "--config",
            str(overrides),
            "--out",
            str(run),
        ],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "train: done" in done.stdout
    for name in ("checkpoint.pt", "metrics.jsonl", "loss_curves.png"):
        assert (run / name).is_file(), name
    from virdo.train import load_run

    model, ckpt = load_run(run, "cpu")
    assert not model.training
    assert ckpt["object_ids"] == ["spatula_1"] and "spatula_1" in ckpt["normalization"]
