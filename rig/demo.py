"""``make demo``: the whole flow on the default simulated rig, with the commands a user would type.

1. ``rig config check configs/sim.yaml``
2. ``rig collect --protocol spatula_table --object spatula_7 --episodes 5 --steps 8 --out recordings/demo``
   and the same for ``spatula_8``: two of the catalogue's flexible tools, which bend by centimetres at 10 N
   (the simulated devices start by themselves; the first run of each also records the tool's nominal scan).
   Of each tool's 5 trajectories training fits 3, validates on 1 and leaves 1 for the test
3. ``rig collect ... --object spatula_9 --episodes 1 ...``: a flexible tool held out in ``configs/sim.yaml``
   (training skips it, evaluation infers its object code)
4. ``rig info recordings/demo``
5. ``rig train recordings/demo --preset cpu --config configs/train_demo.yaml --with-ablation
   --out runs/demo-<time>``: VIRDO++ and the w/o-c_t ablation, each stage until its validation loss stops
   improving or its (demo-sized) time budget ends
6. ``rig eval runs/demo-<time> recordings/demo --max-trajectories 2``: prints first VIRDO++ against w/o c_t
   and the rigid body on the same steps, then the paper's real-robot figures as context, and where the PNGs
   are (the reconstruction seen from the side of the blade shows the bending)

Each step prints what it did; the demo stops at the first failure with that command's error. A second run
records new sessions next to the first ones (nothing recorded is overwritten) and trains on all of them.
Within 20 minutes on a 2-core machine.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from rig.config import repo_configs_dir

RECORDINGS = Path("recordings/demo")
TRAIN_OBJECTS = ("spatula_7", "spatula_8")
HELD_OUT_OBJECT = "spatula_9"


def _run(*args: str) -> None:
    cmd = ["rig", *args]
    print(f"\n$ {' '.join(cmd)}", flush=True)
    t0 = time.monotonic()
    res = subprocess.run([sys.executable, "-m", "rig.cli", *args])
    if res.returncode != 0:
        raise SystemExit(f"demo: `{' '.join(cmd)}` failed with status {res.returncode}")
    print(f"[{time.monotonic() - t0:.0f} s]", flush=True)


def main() -> None:
    t0 = time.monotonic()
    run_dir = Path("runs") / f"demo-{time.strftime('%Y%m%d-%H%M%S')}"
    report = run_dir / "report"
    _run("config", "check", str(repo_configs_dir() / "sim.yaml"))
    for obj, episodes in [(o, "5") for o in TRAIN_OBJECTS] + [(HELD_OUT_OBJECT, "1")]:
        _run(
            "collect", "--protocol", "spatula_table", "--object", obj, "--episodes", episodes,
            "--steps", "8", "--out", str(RECORDINGS),
        )  # fmt: skip
    _run("info", str(RECORDINGS))
    budget = repo_configs_dir() / "train_demo.yaml"
    _run(
        "train", str(RECORDINGS), "--preset", "cpu", "--config", str(budget), "--with-ablation",
        "--out", str(run_dir),
    )  # fmt: skip
    _run("eval", str(run_dir), str(RECORDINGS), "--out", str(report), "--max-trajectories", "2")
    print(
        f"\ndemo: done in {time.monotonic() - t0:.0f} s. Recordings in {RECORDINGS}/, the trained model in "
        f"{run_dir}/ (checkpoint.pt, metrics.jsonl, loss_curves.png; the w/o-c_t ablation in "
        f"{run_dir}/wo_contact/), the evaluation in {report}/ (report.md, report.json, reconstruction.png, "
        "errors.png, contact_line.png)."
    )


if __name__ == "__main__":
    main()
