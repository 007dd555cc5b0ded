"""Benchmark: how fast the arm host's own safety guard (drivers/arm/guard.py) stops a force violation.

The sim rig's device host runs in this process; a client presses the wrist down at ``--speed`` through an
obstacle 1 cm below its start (the F/T reading gets +60 N there, a limit of 20 N), ``--trips`` times. For
each trip it records when the violating F/T sample was taken (device time) and reached the host, when the
guard called stop, when the arm's motion loop ended, and how far the wrist went past the obstacle.
Printed: medians and maxima of

* guard latency: violating sample received on the host -> stop called (the guard's own delay);
* since sample: violating sample taken -> stop called (adds the sensor path; on the sim rig also the
  simulated box's lateness on a busy machine);
* motion stopped: stop called -> the backend's motion loop returned (the sim arm checks every 2 ms);
* overshoot: how far past the obstacle the wrist was when the motion ended (mm).

    python bench/guard.py                 # 10 trips at 0.02 m/s
    python bench/guard.py --trips 20 --speed 0.05
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.machine import describe  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--trips", type=int, default=10, help="force violations to provoke (default 10)")
    parser.add_argument("--speed", type=float, default=0.02, help="pressing speed, m/s (default 0.02)")
    args = parser.parse_args()

    from drivers.host import DeviceHost
    from rig import bus
    from rig.client import RigClient
    from rig.config import load_config, repo_configs_dir
    from tests.support import free_port

    print(describe())
    raw = yaml.safe_load((repo_configs_dir() / "sim.yaml").read_text())
    raw["hosts"]["local"]["listen"] = [f"tcp/127.0.0.1:{free_port()}"]
    raw["safety"]["max_force_n"] = 20.0
    with tempfile.TemporaryDirectory() as tmp:
        cfg_path = Path(tmp) / "sim.yaml"
        cfg_path.write_text(yaml.safe_dump(raw))
        cfg = load_config(cfg_path)
        with DeviceHost(cfg, seed=0) as host:
            arm = next(n for n in host.nodes if n.device == "arm")
            obstacle = {"z": -1.0}
            plain = host.world.wrench_at

            def wrench_at(t_ns: int) -> np.ndarray:
                w = plain(t_ns)
                if host.world.pose[2, 3] < obstacle["z"]:
                    w = w + np.array([0.0, 0.0, 60.0, 0.0, 0.0, 0.0])
                return w

            for server in host.sim_ft_servers.values():
                server.sensor.wrench_source = wrench_at
            ended: list[tuple[int, float]] = []
            plain_move = arm.arm.move_to

            def timed_move(*a, **k):
                res = plain_move(*a, **k)
                ended.append((time.time_ns(), float(res.reading.T_base_wrist[2, 3])))
                return res

            arm.arm.move_to = timed_move  # type: ignore[method-assign]
            session = bus.open_session(cfg)
            client = RigClient(session, cfg)
            watcher = bus.AliveWatcher(session, client.keys)
            watcher.wait_for(["arm", "ft"], 30)
            rows = []
            for _ in range(args.trips):
                start = client.pose()
                obstacle["z"] = float(start[2, 3]) - 0.01
                T = start.copy()
                T[2, 3] -= 0.04
                n_before = len(arm.guard.trips)
                ended.clear()
                reply = client.move_to(T, args.speed, 0.5, timeout_s=30.0)
                if len(arm.guard.trips) == n_before or not ended:
                    print(f"no trip: {reply.message}")
                    continue
                trip = arm.guard.trips[-1]
                stop_ns, z_end = ended[0]
                rows.append(
                    (
                        trip.latency_s * 1e3,
                        trip.since_sample_s * 1e3,
                        (stop_ns - trip.acted_ns) / 1e6,
                        (obstacle["z"] - z_end) * 1e3,
                    )
                )
                obstacle["z"] = -1.0
            watcher.close()
            client.close()
            session.close()
    a = np.array(rows)
    print(f"{len(rows)} force trips at {args.speed:g} m/s, limit 20 N, obstacle +60 N:")
    for i, name in enumerate(["guard latency", "since sample", "motion stopped"]):
        print(f"  {name:<15s} median {np.median(a[:, i]):7.2f} ms, max {a[:, i].max():7.2f} ms")
    print(f"  {'overshoot':<15s} median {np.median(a[:, 3]):7.2f} mm, max {a[:, 3].max():7.2f} mm")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
