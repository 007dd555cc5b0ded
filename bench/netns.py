"""Two Linux network namespaces joined by a veth pair, for benchmarks that need a real link between hosts.

``TwoHosts()`` (root, iproute2) makes namespaces ``rig-a-<pid>`` and ``rig-b-<pid>`` with addresses
``10.77.<n>.1`` and ``10.77.<n>.2`` that exist only inside them, loopback up in both; ``close()`` deletes them
(and with them the veth pair). :func:`enter` moves the calling thread into a namespace (``setns``), so a
process can put its Zenoh session there: call it before the session (and its threads) exist.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import subprocess

CLONE_NEWNET = 0x40000000


def _ip(*args: str) -> None:
    done = subprocess.run(["ip", *args], capture_output=True, text=True)
    if done.returncode != 0:
        raise OSError(f"ip {' '.join(args)}: {done.stderr.strip()}")


def why_not() -> str | None:
    """Why namespaces cannot be made here (None: they can)."""
    if os.geteuid() != 0:
        return "needs root to create network namespaces"
    if shutil.which("ip") is None:
        return "needs the `ip` command (iproute2)"
    return None


class TwoHosts:
    def __init__(self) -> None:
        tag = os.getpid() % 100000
        self.a, self.b = f"rig-a-{tag}", f"rig-b-{tag}"
        net = 10 + os.getpid() % 200
        self.addr_a, self.addr_b = f"10.77.{net}.1", f"10.77.{net}.2"
        va, vb = f"rb{tag}a", f"rb{tag}b"
        #: The veth ends (``if_a`` in namespace ``a``): ``ip -n <a> link set <if_a> down`` cuts the link.
        self.if_a, self.if_b = va, vb
        try:
            for ns in (self.a, self.b):
                _ip("netns", "add", ns)
                _ip("-n", ns, "link", "set", "lo", "up")
            _ip("link", "add", va, "type", "veth", "peer", "name", vb)
            _ip("link", "set", va, "netns", self.a)
            _ip("link", "set", vb, "netns", self.b)
            _ip("-n", self.a, "addr", "add", f"{self.addr_a}/24", "dev", va)
            _ip("-n", self.b, "addr", "add", f"{self.addr_b}/24", "dev", vb)
            _ip("-n", self.a, "link", "set", va, "up")
            _ip("-n", self.b, "link", "set", vb, "up")
        except OSError:
            self.close()
            raise

    def close(self) -> None:
        for ns in (self.a, self.b):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def enter(name: str) -> None:
    """Move the calling thread into network namespace ``name`` (``/var/run/netns/<name>``)."""
    libc = ctypes.CDLL("libc.so.6", use_errno=True)
    fd = os.open(f"/var/run/netns/{name}", os.O_RDONLY)
    try:
        if libc.setns(fd, CLONE_NEWNET) != 0:
            err = ctypes.get_errno()
            raise OSError(err, f"setns into {name}: {os.strerror(err)}")
    finally:
        os.close(fd)
