"""``make demo``: the whole flow on the default simulated rig, with the commands a user would type.

1. ``rig config check configs/sim.yaml``
2. ``rig collect --protocol spatula_table --object spatula_1 --episodes 3 --steps 8 --out recordings/demo``
   (the simulated devices start by themselves; the first run also records the spatula's nominal scan)
3. ``rig collect --protocol spatula_table --object spatula_5 --episodes 1 --steps 8 --out recordings/demo``
   (spatula_5 is held out in ``configs/sim.yaml``: training skips it, evaluation infers its object code)
4. ``rig info recordings/demo``
5. ``rig train recordings/demo --preset tiny --with-ablation --out runs/demo-<time>``
6. ``rig eval runs/demo-<time> recordings/demo``: prints the report's main tables and where the PNGs are

Each step prints what it did; the demo stops at the first failure with that command's error. A second run
records new sessions next to the first ones (nothing recorded is overwritten) and trains on all of them.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from rig.config import repo_configs_dir

RECORDINGS = Path("recordings/demo")
TRAIN_OBJECT = "spatula_1"
HELD_OUT_OBJECT = "spatula_5"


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
    for obj, episodes in ((TRAIN_OBJECT, "3"), (HELD_OUT_OBJECT, "1")):
        _run(
            "collect", "--protocol", "spatula_table", "--object", obj, "--episodes", episodes,
            "--steps", "8", "--out", str(RECORDINGS),
        )  # fmt: skip
    _run("info", str(RECORDINGS))
    _run("train", str(RECORDINGS), "--preset", "tiny", "--with-ablation", "--out", str(run_dir))
    _run("eval", str(run_dir), str(RECORDINGS), "--out", str(report))
    print(
        f"\ndemo: done in {time.monotonic() - t0:.0f} s. Recordings in {RECORDINGS}/, the trained model in "
        f"{run_dir}/ (checkpoint.pt, metrics.jsonl, loss_curves.png; the w/o-c_t ablation in "
        f"{run_dir}/wo_contact/), the evaluation in {report}/ (report.md, report.json, reconstruction.png, "
        "errors.png, contact_line.png)."
    )


if __name__ == "__main__":
    main()
