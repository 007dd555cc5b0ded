"""Sim fidelity benchmark: does a model trained on this machine estimate and predict bending better than its
baselines on the same data?

Run: ``python bench/fidelity.py [--size small|standard|paper] [--seeds N] [--preset auto|cpu|paper|tiny]
[--device cpu|cuda] [--data-root DIR] [--runs DIR] [--regrasp MM DEG] [--collect-only]``

1. **Records** a fixed, seeded dataset on the simulated rig with ``rig collect`` (nominal scans first, as
   collect does by itself), once: the dataset lives under ``--data-root`` in a folder named by the hash of
   everything that decides its content (the size's objects, episodes, steps and seeds, the rig config, the
   protocol's defaults, the catalogue entries of the tools and the source of the simulator and the
   protocols). A second run with the same content reuses it; until it is complete it lives in a
   ``.partial`` folder, and a run started again continues it (tools already collected are kept; a tool
   whose collection failed is set aside and collected again).
2. **Trains** with ``rig train --with-ablation`` (VIRDO++ and the w/o-c_t ablation on the same object
   module), once per training seed.
3. **Evaluates** with ``rig eval`` (particle filter, w/o c_t, rigid body; 15 % occlusion on test
   trajectories and held-out objects; the metric definitions of :mod:`virdo.evaluate`).
4. **Prints** one table per object group, the training objects' test trajectories and the held-out objects,
   with VIRDO++, w/o c_t and rigid side by side (estimation and prediction Chamfer x1e3, contact line mm,
   wrench prediction force N and torque N*m) and the ratios rigid / VIRDO++ and w/o c_t / VIRDO++; per-object
   figures; the time of each phase; and the CPU model with its vector extensions. With ``--seeds 2`` each
   seed's tables and the spread between them. ``--targets`` checks issue 12's targets (standard size).

Sizes (the tools must bend: every one deflects at least 1 mm at 10 N, printed before collecting):

- ``small``: spatula_7 x 4 trajectories x 8 steps (2 train, 1 validation, 1 test), held-out spatula_9 x 1 x
  8, with 2-minute training stages: the CI regression guard (``tests/test_fidelity.py``, about 8 minutes);
- ``standard``: spatula_2, spatula_4, spatula_7, spatula_8 (3.8, 1.1, 25 and 22 mm at 10 N) x 10
  trajectories x 16 steps (9:1 train/test split, one of the nine held out for validation), held-out
  spatula_9 and spatula_10 (22 and 23 mm) x 3 x 16. spatula_3 (34 mm) is not used: its 0.45 mm steel blade
  is thinner than one step of the evaluation's 256^3 marching-cubes grid (0.78 mm at its scale) and about
  twice the scanner's noise, so neither its signed-distance labels nor a mesh resolve it;
- ``paper``: the paper's counts, 28 x 24 per training tool and 3 x 24 per held-out one (for a GPU or a long
  run).

``--regrasp MM DEG`` records the dataset on a sim arm that grips each tool again before every trajectory,
within +-MM along and +-DEG about each tool axis (the sim arm's ``regrasp_mm`` / ``regrasp_deg``; the
nominal scans keep the catalogue's grasp). In the plain sim, the wrist pose and the wrench all but fix
the bent shape, so the contact latent has little to add that the wrench does not say; a regrasp is a lab's
everyday source of what only the cloud shows (``docs/results/fidelity.md``, "A regrasping arm"). The
dataset gets a key (and folder name) of its own.
``--collect-only`` records (or finds) the dataset and stops.

``--json FILE`` writes everything printed as JSON as well.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import socket
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from machine import describe  # noqa: E402  (bench/machine.py)

from virdo.evaluate import METHOD_TITLES as TITLES  # noqa: E402
from virdo.evaluate import METHODS  # noqa: E402


@dataclass(frozen=True)
class Size:
    """One benchmark size: tools with their trajectory counts, steps per trajectory."""

    train: tuple[str, ...]
    held_out: tuple[str, ...]
    train_episodes: int
    held_out_episodes: int
    steps: int
    #: evaluate at most this many *training* trajectories per object (the test trajectories and the
    #: held-out objects' are always all evaluated)
    train_trajectories: int | None
    #: ``rig train --config`` overrides of the preset for this size (a smaller time budget for ``small``)
    train_overrides: tuple[tuple[str, Any], ...] = ()


SIZES: dict[str, Size] = {
    "small": Size(
        ("spatula_7",),
        ("spatula_9",),
        4,
        1,
        8,
        0,
        (("stage1", {"max_minutes": 2.0}), ("stage2", {"max_minutes": 2.0})),
    ),
    "standard": Size(
        ("spatula_2", "spatula_4", "spatula_7", "spatula_8"), ("spatula_9", "spatula_10"), 10, 3, 16, 1
    ),
    "paper": Size(
        ("spatula_2", "spatula_4", "spatula_7", "spatula_8"), ("spatula_9", "spatula_10"), 28, 3, 24, 3
    ),
}


#: issue 12's targets on the standard size (normalized units as the paper, 5600 points)
TARGETS = {
    "test estimation CD <= 1.0": lambda r: r["test"]["virdo"]["est"] <= 1.0,
    "test prediction CD <= 1.2": lambda r: r["test"]["virdo"]["pred"] <= 1.2,
    "test estimation CD <= 0.5 x rigid": lambda r: (
        r["test"]["virdo"]["est"] <= 0.5 * r["test"]["rigid"]["est"]
    ),
    "w/o c_t >= 1.15 x VIRDO++ (estimation)": lambda r: (
        r["test"]["wo_contact"]["est"] >= 1.15 * r["test"]["virdo"]["est"]
    ),
    "w/o c_t better than rigid (estimation)": lambda r: (
        r["test"]["wo_contact"]["est"] < r["test"]["rigid"]["est"]
    ),
    "contact line estimation <= 8 mm and below rigid": lambda r: (
        r["test"]["virdo"]["line_est"] <= 8.0
        and r["test"]["virdo"]["line_est"] < r["test"]["rigid"]["line_est"]
    ),
    "contact line prediction <= 9 mm and below rigid": lambda r: (
        r["test"]["virdo"]["line_pred"] <= 9.0
        and r["test"]["virdo"]["line_pred"] < r["test"]["rigid"]["line_pred"]
    ),
    "wrench prediction force <= 1.5 N": lambda r: r["test"]["virdo"]["force"] <= 1.5,
    "held-out objects estimation CD <= 1.6": lambda r: r["held_out"]["virdo"]["est"] <= 1.6,
}


# ------------------------------------------------------------------------------------------------------------
# Dataset: recorded with rig collect, cached by content
# ------------------------------------------------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _rig_config(port: int, regrasp: tuple[float, float] = (0.0, 0.0)) -> dict[str, Any]:
    """The default sim rig config, listening on ``port`` (so the benchmark never meets another sim rig),
    with the sim arm's regrasp range ``(mm, deg)`` when it is not zero."""
    raw = yaml.safe_load((REPO / "configs" / "sim.yaml").read_text())
    raw["hosts"] = {name: {**h, "listen": [f"tcp/127.0.0.1:{port}"]} for name, h in raw["hosts"].items()}
    if any(regrasp):
        arm = next(d for d in raw["devices"].values() if d.get("kind") == "arm")
        arm["regrasp_mm"], arm["regrasp_deg"] = float(regrasp[0]), float(regrasp[1])
    return raw


def _sources_hash() -> str:
    """Hash of the code that decides what the simulated rig records."""
    h = hashlib.sha256()
    for folder in ("drivers/sim", "drivers/arm", "drivers/ft", "drivers/scanner", "protocols"):
        for p in sorted((REPO / folder).rglob("*")):
            if p.suffix in (".py", ".yaml") and "__pycache__" not in p.parts:
                h.update(str(p.relative_to(REPO)).encode())
                h.update(p.read_bytes())
    for name in ("rig/processing.py", "rig/collect.py", "configs/sim.yaml"):
        h.update(name.encode())
        h.update((REPO / name).read_bytes())
    return h.hexdigest()


def _episode_seed(object_id: str) -> int:
    return int(hashlib.sha256(object_id.encode()).hexdigest()[:6], 16)


def dataset_key(size_name: str, size: Size, regrasp: tuple[float, float] = (0.0, 0.0)) -> str:
    from drivers.sim.catalogue import get_object

    spec = {
        "size": size_name,
        "layout": asdict(size),
        "tools": {o: repr(get_object(o)) for o in size.train + size.held_out},
        "sources": _sources_hash(),
        **({"regrasp": list(regrasp)} if any(regrasp) else {}),
    }
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:16]


def check_flexible(size: Size, say: Any = print) -> dict[str, float]:
    """Every tool of ``size`` must deflect at least 1 mm at 10 N; returns the deflections (mm)."""
    from drivers.sim.world import force_deflection_curve

    out = {}
    for o in size.train + size.held_out:
        d = force_deflection_curve(o, max_force_n=10.5).deflection_at(10.0) * 1e3
        out[o] = d
        if d < 1.0:
            raise SystemExit(f"fidelity: {o} deflects only {d:.2f} mm at 10 N; the benchmark needs >= 1 mm")
    say("tools (deflection at 10 N): " + ", ".join(f"{o} {d:.1f} mm" for o, d in out.items()))
    return out


class CommandFailed(RuntimeError):
    """A ``rig`` command of the benchmark exited with an error (its output is in the log)."""


def _rig(args: list[str], log: Path) -> None:
    cmd = [sys.executable, "-m", "rig.cli", *args]
    with open(log, "a") as fh:
        fh.write(f"\n$ rig {' '.join(args)}\n")
        fh.flush()
        res = subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT, cwd=REPO)
    if res.returncode != 0:
        tail = "\n".join(log.read_text().splitlines()[-15:])
        raise CommandFailed(f"`rig {' '.join(args)}` failed (status {res.returncode}); {log}:\n{tail}")


def _set_aside(recordings: Path, obj: str, attic: Path) -> list[Path]:
    """Move the sessions of ``obj`` (a collection of it that failed) out of the dataset, into ``attic``."""
    moved = []
    if not recordings.is_dir():
        return moved
    for session in sorted(recordings.iterdir()):
        if session.is_dir() and session.name.endswith(f"_{obj}"):
            attic.mkdir(parents=True, exist_ok=True)
            target = attic / session.name
            session.rename(target)
            moved.append(target)
    return moved


def _sessions(recordings: Path, obj: str, protocol: str) -> list[Path]:
    if not recordings.is_dir():
        return []
    return sorted(p for p in recordings.iterdir() if p.is_dir() and p.name.endswith(f"_{protocol}_{obj}"))


def _complete_episodes(session: Path) -> int:
    from rig.recording import COMPLETE, episode_state

    return sum(episode_state(ep) == COMPLETE for ep in session.glob("episode_*.mcap"))


def _collect_object(
    obj: str, episodes: int, size: Size, recordings: Path, cfg_path: Path, log: Path, partial: Path, say: Any
) -> None:
    """Collect ``episodes`` complete trajectories of ``obj`` (and its nominal scan) into ``recordings``.

    An episode the protocol aborted (e.g. a simulated scan that overran its timeout, or a wrench window
    left empty, on a loaded machine) stays in its session as aborted, and the session is resumed with more
    episodes until ``episodes`` of them are complete (each episode draws its own seeded randomness, so the
    extra ones are new trajectories). A failed nominal scan or a collect that stops with an error sets the
    tool's sessions aside into ``failed/`` (kept, not deleted) and starts it again. At most
    ``4 * episodes`` episodes or 4 restarts.
    """
    base = ["collect", "--rig", str(cfg_path), "--protocol", "spatula_table", "--object", obj,
            "--steps", str(size.steps), "--seed", str(_episode_seed(obj))]  # fmt: skip
    restarts = 0
    while True:
        nominal = _sessions(recordings, obj, "nominal_scan")
        contact = _sessions(recordings, obj, "spatula_table")
        fresh = not contact or not nominal or _complete_episodes(nominal[-1]) == 0 or len(contact) > 1
        try:
            if fresh:
                moved = _set_aside(recordings, obj, partial / "failed" / f"{obj}-{int(time.time())}")
                if moved:
                    names = ", ".join(p.name for p in moved)
                    say(f"dataset: set aside an unfinished collection of {obj}: {names}")
                say(f"dataset: rig collect --protocol spatula_table --object {obj} --episodes {episodes} "
                    f"--steps {size.steps}")  # fmt: skip
                _rig([*base, "--episodes", str(episodes), "--out", str(recordings)], log)
            else:
                session = contact[0]
                done = _complete_episodes(session)
                if done >= episodes:
                    return
                total = len(list(session.glob("episode_*.mcap"))) + episodes - done
                if total > 4 * episodes:
                    tried = total - episodes + done
                    raise SystemExit(
                        f"fidelity: {obj}: only {done} of {episodes} episodes complete after {tried} tries; "
                        f"see {log}"
                    )
                say(f"dataset: {obj}: {done} of {episodes} episodes complete; resuming {session.name} up to "
                    f"{total} episodes")  # fmt: skip
                _rig([*base, "--episodes", str(total), "--resume", str(session)], log)
        except CommandFailed as err:
            restarts += 1
            if restarts > 4:
                raise SystemExit(f"fidelity: {err}") from err
            say(f"dataset: collecting {obj} failed ({str(err).splitlines()[-1]}); trying again")
            if not fresh and contact and _complete_episodes(contact[0]) > 0:
                continue  # resume that session again
            _set_aside(recordings, obj, partial / "failed" / f"{obj}-{int(time.time())}")


def ensure_dataset(
    size_name: str, size: Size, root: Path, say: Any = print, regrasp: tuple[float, float] = (0.0, 0.0)
) -> tuple[Path, float]:
    """The recorded dataset of ``size`` under ``root`` (recorded now unless cached); ``(folder, seconds)``.

    Until it is complete the dataset lives in a ``.partial`` folder, and a benchmark started again
    continues it: tools already collected are kept (:func:`_collect_object` says how failures are handled).
    ``regrasp``: the sim arm's regrasp range (mm, deg) before each contact trajectory; 0 0 never regrasps.
    """
    key = dataset_key(size_name, size, regrasp)
    name = size_name if not any(regrasp) else f"{size_name}-regrasp{regrasp[0]:g}mm{regrasp[1]:g}deg"
    final = root / f"fidelity-{name}-{key}"
    if (final / "COMPLETE").is_file():
        say(f"dataset: reusing {final} (same content key)")
        return final, 0.0
    partial = root / f".fidelity-{name}-{key}.partial"
    partial.mkdir(parents=True, exist_ok=True)
    recordings = partial / "recordings"
    cfg_path = partial / "rig.yaml"
    cfg_path.write_text(yaml.safe_dump(_rig_config(_free_port(), regrasp), sort_keys=False))
    log = partial / "collect.log"
    t0 = time.monotonic()
    plan = [(o, size.train_episodes) for o in size.train] + [
        (o, size.held_out_episodes) for o in size.held_out
    ]
    for obj, episodes in plan:
        done = partial / f"collected_{obj}"
        if not done.is_file():
            _collect_object(obj, episodes, size, recordings, cfg_path, log, partial, say)
            done.write_text(f"{episodes} complete episodes x {size.steps} steps\n")
    seconds = time.monotonic() - t0
    (partial / "COMPLETE").write_text(json.dumps({"seconds": seconds, "size": asdict(size)}) + "\n")
    partial.rename(final)
    return final, seconds


def given_dataset(folder: Path, size: Size, say: Any = print) -> Path:
    """``--dataset``: a complete fidelity dataset recorded before, checked to hold ``size``'s layout."""
    done = folder / "COMPLETE"
    if not done.is_file():
        raise CommandFailed(
            f"--dataset {folder}: not a complete fidelity dataset (no COMPLETE file); pass a folder "
            "fidelity-<size>-<key> that an earlier run finished, or leave --dataset out to record one"
        )
    fields = ("train", "held_out", "train_episodes", "held_out_episodes", "steps")  # what was recorded
    recorded = json.loads(done.read_text()).get("size") or {}
    wanted = json.loads(json.dumps({k: asdict(size)[k] for k in fields}))
    got = {k: recorded.get(k) for k in fields}
    if got != wanted:
        raise CommandFailed(
            f"--dataset {folder}: recorded for another layout ({got}) than this size's ({wanted}); pass the "
            "--size it was recorded for"
        )
    say(f"dataset: {folder} as given (--dataset; its content key was not checked)")
    return folder


# ------------------------------------------------------------------------------------------------------------
# Training and evaluation
# ------------------------------------------------------------------------------------------------------------


def train_and_eval(
    data: Path,
    run: Path,
    preset: str,
    seed: int,
    device: str,
    size: Size,
    say: Any = print,
    reuse: bool = False,
) -> dict[str, Any]:
    """``rig train --with-ablation`` then ``rig eval`` of one seed. ``reuse``: take a run folder that was
    trained and evaluated before as it is; otherwise an existing one is renamed ``<run>.prev-<time>`` (kept)
    and the seed is trained afresh, so that the figures printed are those of the code as it is now."""
    recordings = data / "recordings"
    log = run.parent / f"{run.name}.log"
    if reuse and (run / "report" / "report.json").is_file():
        say(f"run: reusing {run} (--reuse-runs)")
        times = json.loads((run / "fidelity_times.json").read_text())
    else:
        if run.exists():
            old = run.with_name(f"{run.name}.prev-{time.strftime('%Y%m%d-%H%M%S')}")
            run.rename(old)
            if log.exists():
                log.rename(old.with_name(old.name + ".log"))
            say(f"run: the earlier {run.name} is kept as {old.name}")
        run.parent.mkdir(parents=True, exist_ok=True)
        cfg = run.parent / f"{run.name}.config.yaml"
        cfg.write_text(yaml.safe_dump({"seed": seed, "progress": False, **dict(size.train_overrides)}))
        times: dict[str, float] = {}
        say(f"train: rig train --preset {preset} --with-ablation (seed {seed}) -> {run}")
        t0 = time.monotonic()
        _rig(
            ["train", str(recordings), "--preset", preset, "--config", str(cfg), "--with-ablation",
             "--device", device, "--out", str(run)],
            log,
        )  # fmt: skip
        times["train"] = time.monotonic() - t0
        say(f"eval: rig eval {run}")
        t0 = time.monotonic()
        args = ["eval", str(run), str(recordings), "--no-progress", "--device", device]
        if size.train_trajectories is not None:
            args += ["--train-trajectories", str(size.train_trajectories)]
        _rig(args, log)
        times["eval"] = time.monotonic() - t0
        (run / "fidelity_times.json").write_text(json.dumps(times) + "\n")
    report = json.loads((run / "report" / "report.json").read_text())
    return {"report": report, "times": times, "stages": _stage_lines(log)}


def _stage_lines(log: Path) -> list[str]:
    if not log.is_file():
        return []
    return [ln.strip() for ln in log.read_text().splitlines() if ln.startswith("train: ") and "stage" in ln]


def summarize(report: dict[str, Any]) -> dict[str, Any]:
    """:func:`virdo.evaluate.comparison` of a report (``test``, ``held_out``, ``train``, ``objects``) plus the
    nominal CD of each object (``nominal``)."""
    from virdo.evaluate import comparison

    out = comparison(report)
    out["nominal"] = {o: v["nominal_chamfer_x1e3"] for o, v in report["objects"].items()}
    return out


def _fmt(v: float | None, digits: int = 3) -> str:
    return "-" if v is None or not np.isfinite(v) else f"{v:.{digits}f}"


def format_seed(seed: int, res: dict[str, Any]) -> str:
    from virdo.evaluate import format_comparison

    s = res["summary"]
    parts = [
        f"### seed {seed}",
        "Training objects, test trajectories (15 % occlusion):\n" + format_comparison(s["test"]),
        "Held-out objects (object code inferred, 15 % occlusion):\n" + format_comparison(s["held_out"]),
        "Per object (test / held-out trajectories), CD x1e3 VIRDO++ / w/o c_t / rigid; nominal CD:",
    ]
    for o, b in s["objects"].items():
        if "virdo" in b:
            parts.append(
                f"  {o:11s} {_fmt(b['virdo']['est'])} / {_fmt(b.get('wo_contact', {}).get('est'))} / "
                f"{_fmt(b['rigid']['est'])}; prediction {_fmt(b['virdo']['pred'])} / "
                f"{_fmt(b.get('wo_contact', {}).get('pred'))} / {_fmt(b['rigid']['pred'])}; nominal "
                f"{_fmt(s['nominal'].get(o))}"
            )
    parts += [f"  {line}" for line in res["stages"]]
    return "\n\n".join(parts[:3]) + "\n\n" + "\n".join(parts[3:])


def spread(results: list[dict[str, Any]]) -> str:
    """Mean and half range over seeds of the headline figures."""
    lines = ["| figure | " + " | ".join(f"seed {r['seed']}" for r in results) + " | mean | +- half range |"]
    lines.append("|" + "---|" * (len(results) + 3))
    for group in ("test", "held_out"):
        for m in METHODS:
            for key in ("est", "pred"):
                vals = [r["summary"][group].get(m, {}).get(key) for r in results]
                if any(v is None for v in vals):
                    continue
                arr = np.array(vals, dtype=float)
                lines.append(
                    f"| {group} {TITLES[m]} {key} CD | " + " | ".join(_fmt(v) for v in arr)
                    + f" | {_fmt(arr.mean())} | {_fmt((arr.max() - arr.min()) / 2)} |"
                )  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="standard", choices=sorted(SIZES))
    ap.add_argument("--seeds", type=int, default=1, help="training seeds (default 1)")
    ap.add_argument(
        "--preset", default="auto", help="training preset: auto (paper on CUDA, else cpu), cpu, ..."
    )
    ap.add_argument("--device", default="cpu", help="cpu or cuda")
    ap.add_argument("--data-root", type=Path, default=REPO / "recordings" / "bench")
    ap.add_argument("--runs", type=Path, default=REPO / "runs" / "fidelity")
    ap.add_argument("--targets", action="store_true", help="check issue 12's targets (standard size)")
    ap.add_argument("--json", type=Path, default=None, help="also write the results as JSON")
    ap.add_argument(
        "--reuse-runs", action="store_true", help="take seeds trained and evaluated before as they are"
    )
    ap.add_argument(
        "--dataset",
        type=Path,
        default=None,
        help="a dataset folder a fidelity run recorded before (fidelity-<size>-<key>) to use as it is, "
        "also when the recording code changed since (its layout must be the size's)",
    )
    ap.add_argument(
        "--regrasp",
        type=float,
        nargs=2,
        default=(0.0, 0.0),
        metavar=("MM", "DEG"),
        help="the sim arm grips each tool again before every trajectory, within +-MM along and +-DEG about "
        "each tool axis (default 0 0: never): data in which the wrench and the wrist pose alone do not "
        "fix where the tool is, as in a lab that regrasps",
    )
    ap.add_argument("--collect-only", action="store_true", help="record (or find) the dataset and stop")
    args = ap.parse_args(argv)
    regrasp = (float(args.regrasp[0]), float(args.regrasp[1]))
    if not (0 <= regrasp[0] <= 10 and 0 <= regrasp[1] <= 5):
        ap.error(f"--regrasp needs MM in [0, 10] and DEG in [0, 5] (the sim arm's range), got {args.regrasp}")
    size = SIZES[args.size]
    preset = args.preset if args.preset != "auto" else ("paper" if args.device.startswith("cuda") else "cpu")
    grasp_note = f", regrasp +-{regrasp[0]:g} mm +-{regrasp[1]:g} deg" if any(regrasp) else ""
    print(f"fidelity benchmark, size {args.size}{grasp_note}, preset {preset}, {args.seeds} seed(s)")
    print(describe(), flush=True)
    t_all = time.monotonic()
    deflection = check_flexible(size)
    if args.dataset is not None:
        data, t_collect = given_dataset(args.dataset, size), 0.0
    else:
        data, t_collect = ensure_dataset(args.size, size, args.data_root, regrasp=regrasp)
    if args.collect_only:
        print(f"dataset: {data} ({t_collect:.0f} s)")
        return 0
    results = []
    for seed in range(args.seeds):
        run = args.runs / f"{data.name}-{preset}-seed{seed}"
        res = train_and_eval(data, run, preset, seed, args.device, size, reuse=args.reuse_runs)
        res["seed"] = seed
        res["summary"] = summarize(res["report"])
        results.append(res)
        print("\n" + format_seed(seed, res), flush=True)
    print(f"\ntimes: collection {t_collect:.0f} s" + ("" if t_collect else " (cached)") + "; " + "; ".join(
        f"seed {r['seed']}: train {r['times'].get('train', 0):.0f} s, eval {r['times'].get('eval', 0):.0f} s"
        for r in results
    ) + f"; total {time.monotonic() - t_all:.0f} s")  # fmt: skip
    print(describe())
    if len(results) > 1:
        print("\nspread over seeds:\n" + spread(results))
    verdicts: dict[str, list[bool]] = {}
    if args.targets:
        print("\ntargets (issue 12), per seed:")
        for name, check in TARGETS.items():
            verdicts[name] = [bool(check(r["summary"])) for r in results]
            print(f"  {'met ' if all(verdicts[name]) else 'MISS'} {name}: " + ", ".join(
                "met" if v else "missed" for v in verdicts[name]))  # fmt: skip
    if args.json is not None:
        doc = {
            "size": args.size,
            "regrasp_mm_deg": list(regrasp),
            "preset": preset,
            "machine": describe(),
            "deflection_mm_at_10n": deflection,
            "dataset": str(data),
            "collection_seconds": t_collect,
            "seeds": [{k: r[k] for k in ("seed", "summary", "times", "stages")} for r in results],
            "targets": verdicts,
        }
        args.json.write_text(json.dumps(doc, indent=1, default=float) + "\n")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    try:
        raise SystemExit(main())
    except CommandFailed as err:
        raise SystemExit(f"fidelity: {err}") from err
