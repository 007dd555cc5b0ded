"""Issue 14 item 2: a stuck reader on another host must not hold up the device host's streams to the others.

The stuck reader is a separate process (as a read-only host would be) whose subscriber callback never
returns, with a 4 KiB socket receive buffer so that its link fills within seconds. The device host publishes
a 1 kHz stream of 2 KB messages (about the byte rate of all of a rig's streams) for 8 s while a healthy
reader (the command host) receives it. With the rig's publisher (DROP) the healthy reader gets every
message without a stall; a BLOCK publisher, measured the same way in the same test, holds the healthy
reader up for Zenoh's 5 s ``wait_before_close``: the problem the issue saw.
"""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
import textwrap
import threading
import time

import pytest
import zenoh

from rig import bus
from rig import messages as m
from rig.config import RigConfig
from tests.support import free_port, minimal_raw_config

pytestmark = pytest.mark.slow

STUCK = textwrap.dedent(
    """
    import json, sys, threading, zenoh
    conf = json.loads(sys.argv[1])
    s = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
    never = threading.Event()
    sub = s.declare_subscriber(sys.argv[2], lambda sample: never.wait())
    print("ready", flush=True)
    sys.stdin.read()
    """
)


def run_case(block: bool) -> tuple[int, int, float]:
    """(published, received by the healthy reader, its largest inter-arrival gap s)."""
    from rig.config import parse_config

    port = free_port()
    raw = minimal_raw_config("iso")
    raw["hosts"]["local"]["listen"] = [f"tcp/127.0.0.1:{port}"]
    cfg: RigConfig = parse_config(raw)
    keys = bus.Keys(cfg.rig.name)
    device = bus.open_session(cfg, "local")
    stuck_conf = bus.session_config(cfg, None, connect=[f"tcp/127.0.0.1:{port}#so_rcvbuf=4096"])
    child = subprocess.Popen(
        [sys.executable, "-c", STUCK, json.dumps(stuck_conf), f"{keys.prefix}/**"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    healthy = bus.open_session(cfg, None, connect=[f"tcp/127.0.0.1:{port}"])
    arrivals: list[float] = []
    arrived = threading.Condition()

    def on_sample(_raw: bus.RawMessage) -> None:
        with arrived:
            arrivals.append(time.monotonic())
            arrived.notify_all()

    key = keys.stream("ft", "wrench")
    sub = bus.subscribe(healthy, key, on_sample)
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "ready"
        if block:
            pub = device.declare_publisher(
                key, reliability=zenoh.Reliability.RELIABLE, congestion_control=zenoh.CongestionControl.BLOCK
            )
            put = pub.put
        else:
            rig_pub = bus.StreamPublisher(device, key, m.WrenchSample)
            pub = rig_pub._pub
            put = rig_pub.publish_bytes
        matched = threading.Event()
        listener = pub.declare_matching_listener(lambda st: matched.set() if st.matching else None)
        deadline = time.monotonic() + 10
        while not pub.matching_status.matching and time.monotonic() < deadline:
            matched.wait(0.05)
        listener.undeclare()
        while not arrivals and time.monotonic() < deadline:  # until the healthy reader is in the route too
            put(b"\0" * 2000)
            time.sleep(0.01)
        warm = len(arrivals)
        payload = b"\1" * 2000
        t0 = time.monotonic()
        n = 0
        while time.monotonic() - t0 < 8.0:
            put(payload)
            n += 1
            delay = t0 + n / 1000.0 - time.monotonic()
            if delay > 0:
                time.sleep(delay)  # the publisher's own 1 kHz schedule, not a wait for the test's result
        with arrived:
            arrived.wait_for(lambda: len(arrivals) - warm >= n, timeout=10)
            got = arrivals[warm:]
        gaps = [b - a for a, b in itertools.pairwise(got)]
        return n, len(got), max(gaps) if gaps else float("inf")
    finally:
        sub.undeclare()
        child.kill()
        child.wait()
        healthy.close()
        device.close()


def test_a_stuck_reader_does_not_hold_up_the_other_hosts() -> None:
    sent, got, gap = run_case(block=False)
    sent_b, got_b, gap_b = run_case(block=True)
    print(f"rig publisher (DROP): {got}/{sent} to the healthy reader, largest gap {gap * 1e3:.1f} ms")
    print(f"BLOCK publisher: {got_b}/{sent_b}, largest gap {gap_b * 1e3:.1f} ms")
    assert gap_b > 4.0, "the BLOCK baseline reproduces the stall (Zenoh's 5 s wait_before_close)"
    assert got == sent, "the healthy reader lost nothing"
    assert gap < gap_b / 5, f"the rig's stream stalled {gap:.3f} s for the healthy reader"
