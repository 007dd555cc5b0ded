"""Issue 14 item 6: a two-host rig across Linux network namespaces, with the link cut mid-episode.

Two namespaces joined by a veth pair, with addresses that exist only inside them: ``rt-pc`` runs
``rig up`` (every sim device), ``ws`` runs ``rig collect --host ws``. The test records the nominal scan,
then a spatula_table episode, takes the link down for 3 s after the episode's first step and brings it back,
and checks what the recording and the exit status say. Needs root and ``ip netns`` (CI runs as root);
elsewhere it skips and says why.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml

from rig.config import repo_configs_dir

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def two_hosts() -> Iterator[dict]:
    from bench.netns import TwoHosts, why_not

    why = why_not()
    if why is None:
        try:
            hosts = TwoHosts()
        except OSError as err:
            why = f"network namespaces cannot be made here: {err}"
    if why is not None:
        pytest.skip(why)
    try:
        yield {
            "rt": hosts.a,
            "ws": hosts.b,
            "rt_if": hosts.if_a,
            "addr": {hosts.a: hosts.addr_a, hosts.b: hosts.addr_b},
        }
    finally:
        hosts.close()


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], capture_output=True, text=True, check=True)


def _in(ns: str, *cmd: str) -> list[str]:
    return ["ip", "netns", "exec", ns, *cmd]


def _rig(ns: str, *args: str) -> list[str]:
    return _in(ns, sys.executable, "-m", "rig.cli", *args)


def test_a_link_cut_mid_episode_is_recorded_and_reported(two_hosts: dict, tmp_path: Path) -> None:
    rt, ws, addr = two_hosts["rt"], two_hosts["ws"], two_hosts["addr"]
    raw = yaml.safe_load((repo_configs_dir() / "sim.yaml").read_text())
    raw["hosts"] = {"rt-pc": {"listen": [f"tcp/{addr[rt]}:7447"]}, "ws": {"listen": [f"tcp/{addr[ws]}:7447"]}}
    for dev in raw["devices"].values():
        dev["host"] = "rt-pc"
    raw["zenoh"]["insecure"] = True  # plain TCP between the namespaces: this network exists only here
    raw["devices"]["scanner"]["timeout_s"] = 60.0
    cfg = tmp_path / "lab.yaml"
    cfg.write_text(yaml.safe_dump(raw))
    rec = tmp_path / "rec"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    up = subprocess.Popen(
        _rig(rt, "up", "--rig", str(cfg), "--host", "rt-pc"),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=ROOT,
        env=env,
    )
    try:
        assert up.stdout is not None
        said = []
        for line in up.stdout:
            said.append(line)
            if "serving" in line:
                break
        else:
            pytest.fail("rig up in the device host's namespace did not come up:\n" + "".join(said)[-3000:])
        threading.Thread(target=lambda: [None for _ in up.stdout], daemon=True).start()  # type: ignore[union-attr]
        nominal = subprocess.run(
            [
                *_rig(ws, "collect", "--rig", str(cfg), "--host", "ws", "--protocol", "nominal_scan"),
                "--object",
                "spatula_1",
                "--out",
                str(rec),
            ],
            capture_output=True,
            text=True,
            cwd=ROOT,
            env=env,
            timeout=600,
        )
        assert nominal.returncode == 0, nominal.stdout[-2000:] + nominal.stderr[-3000:]
        collect = subprocess.Popen(
            [
                *_rig(ws, "collect", "--rig", str(cfg), "--host", "ws", "--protocol", "spatula_table"),
                "--episodes",
                "1",
                "--steps",
                "4",
                "--out",
                str(rec),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            cwd=ROOT,
            env=env,
        )
        first_step = threading.Event()
        err_text: list[str] = []

        def watch() -> None:  # tqdm redraws with \r: read bytes, look for the end of step 0
            assert collect.stderr is not None
            buf = ""
            while chunk := collect.stderr.read1(4096):  # type: ignore[attr-defined]
                buf += chunk.decode(errors="replace")
                if re.search(r"ep 0 step [1-9]", buf):
                    first_step.set()
            err_text.append(buf)
            first_step.set()

        threading.Thread(target=watch, daemon=True).start()
        assert first_step.wait(600), "the episode never finished a step"
        _ip("-n", rt, "link", "set", two_hosts["rt_if"], "down")  # the cable is pulled
        time.sleep(3.0)  # the cut itself lasts 3 s (the scenario, not a wait for a result)
        _ip("-n", rt, "link", "set", two_hosts["rt_if"], "up")
        out, _ = collect.communicate(timeout=600)
        rc = collect.returncode
        stderr = "".join(err_text)
    finally:
        up.terminate()
        try:
            up.wait(30)
        except subprocess.TimeoutExpired:
            up.kill()
    from rig.recording import episode_state, format_info, info, read_episode

    (session,) = rec.glob("*_spatula_table_*")
    (episode,) = session.glob("episode_*.mcap")
    state = episode_state(episode)
    end = read_episode(episode).meta("episode_end") or {}
    report = format_info(info(rec))
    print(f"exit status {rc}; episode {state}: {end.get('reason', '')}\n{report}")
    # whatever the cut did, the file is closed, readable and says it; the exit status agrees with it
    assert state in ("complete", "aborted"), (state, stderr[-3000:])
    if state == "complete":
        assert rc == 0, stderr[-3000:]
        assert int(end.get("steps", 4)) == 4 or "4 steps" in report
    else:
        assert rc != 0 and end.get("reason"), (rc, end)
        assert "lost the link" in end["reason"] or "device" in end["reason"], end["reason"]
    assert out is not None
