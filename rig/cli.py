"""The ``rig`` command line: a thin layer over functions that take configs.

Every command prints a clear one-line error (no traceback) for a :class:`~rig.errors.RigError` and exits
with status 2; ``RIG_DEBUG=1`` shows the traceback too.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Annotated

import typer

from protocols import PROTOCOLS
from rig import __version__
from rig.errors import RigError

app = typer.Typer(
    name="rig",
    help="Drive a robot rig (or the simulated one), record experiments to MCAP, train and evaluate VIRDO++.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
config_app = typer.Typer(help="Rig configuration files.", no_args_is_help=True)
bus_app = typer.Typer(help="The Zenoh bus: certificates for a lab network.", no_args_is_help=True)
sim_app = typer.Typer(help="The simulated rig.", no_args_is_help=True)
app.add_typer(config_app, name="config")
app.add_typer(bus_app, name="bus")
app.add_typer(sim_app, name="sim")

RigOption = Annotated[
    Path | None,
    typer.Option(
        "--rig", help="Rig config file (default: $RIG_CONFIG or configs/sim.yaml).", show_default=False
    ),
]
HostOption = Annotated[
    str | None,
    typer.Option(
        "--host",
        help="The rig host this machine is (default: $RIG_HOST): its certificate and listen: endpoints.",
        show_default=False,
    ),
]


def _version(value: bool) -> None:
    if value:
        typer.echo(f"rig {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version and exit.")
    ] = False,
) -> None:
    """rig: from a robot rig to a trained VIRDO++ model."""


@config_app.command("check")
def config_check(file: Annotated[Path, typer.Argument(help="The YAML rig config to validate.")]) -> None:
    """Validate a rig config and summarize it.

    Example: ``rig config check configs/lab_example.yaml``
    """
    from rig.config import describe, load_config

    cfg = load_config(file)
    typer.echo(describe(cfg))
    typer.echo(f"{file}: ok")


@app.command("up")
def up(
    rig: RigOption = None,
    host: Annotated[
        str | None, typer.Option("--host", help="Which host of the config this is (default: the first).")
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of the simulated world (sim devices only).")] = 0,
    stop_with_stdin: Annotated[
        bool,
        typer.Option(
            "--stop-with-stdin",
            help="Also stop when stdin reaches its end: a parent process holding the other end of a pipe "
            "takes these devices down with it, however it ends (rig collect starts its sim rig so).",
        ),
    ] = False,
) -> None:
    """Start the device nodes the rig config puts on this host, until Ctrl-C.

    Example: ``rig up`` (the simulated rig), ``rig up --rig configs/lab.yaml --host rt-pc``
    """
    import signal
    import threading

    from drivers.host import DeviceHost
    from rig.config import load_config

    cfg = load_config(rig)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    if stop_with_stdin:

        def watch_stdin() -> None:  # EOF: the parent closed its end, or died (the kernel closed it)
            try:
                while sys.stdin.buffer.read1(4096):
                    pass
            except (OSError, ValueError):
                pass
            stop.set()

        threading.Thread(target=watch_stdin, name="stdin-watch", daemon=True).start()
    command = "rig up " + " ".join(
        [*(["--rig", str(rig)] if rig else []), *(["--host", host] if host else []), "--seed", str(seed)]
    )
    with DeviceHost(cfg, host, seed=seed, command=command) as dh:
        for warning in dh.warnings:
            typer.echo(f"rig up: WARNING: {warning}", err=True)
        names = ", ".join(n.device for n in dh.nodes)
        endpoints = ", ".join(cfg.hosts[dh.host].listen)
        typer.echo(
            f"rig up: {cfg.rig.name}/{dh.host} serving {names} on {endpoints} (Ctrl-C to stop)", err=True
        )
        while not stop.wait(0.5):
            dead = [n for n in dh.nodes if n.error is not None]
            if dead:
                raise RigError(f"device {dead[0].device} failed: {dead[0].error}")
    typer.echo("rig up: stopped", err=True)


LiveParticles = Annotated[
    int, typer.Option("--live-particles", help="Live estimation: particles (the paper's 40).")
]
LiveEpochs = Annotated[
    int, typer.Option("--live-epochs", help="Live estimation: Refine epochs per step (the paper's 10).")
]
LiveResolution = Annotated[
    int, typer.Option("--live-resolution", help="Live estimation: marching-cubes samples per axis.")
]
LiveExact = Annotated[
    bool,
    typer.Option(
        "--live-exact",
        help="Live estimation: the exact Refine of rig eval (O from the network, every particle e epochs) "
        "instead of the fast one (O from a grid, 1 epoch for particles refined at the step before); "
        "~3.5x slower per step at the paper's sizes (bench/filter.py)",
    ),
]
FoxglovePort = Annotated[
    int | None,
    typer.Option(
        "--foxglove",
        help="Serve a Foxglove live view (WebSocket) on this port: the cloud, frames, wrench and estimates.",
        show_default=False,
    ),
]
FoxgloveHost = Annotated[
    str, typer.Option("--foxglove-host", help="The address the live view binds to (0.0.0.0: every one).")
]


@app.command("estimate")
def estimate_cmd(
    run: Annotated[Path, typer.Argument(help="A trained run folder (rig train).")],
    rig: RigOption = None,
    host: HostOption = None,
    recordings: Annotated[
        Path | None,
        typer.Option(
            "--recordings",
            help="A recordings folder with the object's nominal scan (for Refine's correspondence term).",
        ),
    ] = None,
    surface: Annotated[
        str, typer.Option(help="What the tool touches: table (a contact line is found) or wok.")
    ] = "table",
    live_particles: LiveParticles = 40,
    live_epochs: LiveEpochs = 10,
    live_resolution: LiveResolution = 48,
    live_exact: LiveExact = False,
    foxglove: FoxglovePort = None,
    foxglove_host: FoxgloveHost = "127.0.0.1",
    listen: Annotated[
        list[str] | None,
        typer.Option(
            "--listen",
            help="Also listen on this Zenoh endpoint (e.g. tcp/127.0.0.1:7460), for a rig collect on this "
            "machine started with --connect to it (two tools on one machine do not reach each other "
            "through the device host).",
        ),
    ] = None,
) -> None:
    """Estimate live the steps of a rig that another process drives (rig collect publishes them on
    rig/<rig>/steps); publish the estimates on rig/<rig>/estimate/... and, with --foxglove, to a live view.

    Example, on one machine: ``rig estimate RUN --listen tcp/127.0.0.1:7460 --foxglove 8765`` in one
    terminal, ``rig collect --protocol spatula_table --connect tcp/127.0.0.1:7460`` in another. On a lab
    network run it with ``--host`` of a host of its own (the collecting host dials it). Ctrl-C stops.
    """
    import signal
    import threading

    from rig.estimate import estimate
    from virdo.live import LiveConfig
    from virdo.refine import keep_freed_memory

    keep_freed_memory()  # this process runs Refine for as long as it follows the rig (virdo.refine)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    counts = estimate(
        run,
        rig=rig,
        host=host,
        foxglove=foxglove,
        foxglove_host=foxglove_host,
        recordings=recordings,
        surface=surface,
        live_config=LiveConfig(
            particles=live_particles, epochs=live_epochs, resolution=live_resolution, fast=not live_exact
        ),
        listen=listen,
        stop=stop,
        say=typer.echo,
    )
    typer.echo(
        f"estimate: {counts['steps']} step(s) of {counts['episodes']} episode(s), {counts['skipped']} skipped"
    )


@app.command("collect")
def collect_cmd(
    protocol: Annotated[
        str, typer.Option("--protocol", help=f"The protocol: {', '.join(sorted(PROTOCOLS))}.")
    ],
    rig: RigOption = None,
    object_id: Annotated[str | None, typer.Option("--object", help="Object id from the config.")] = None,
    episodes: Annotated[int | None, typer.Option(help="Episodes (default: the protocol's, e.g. 28).")] = None,
    steps: Annotated[
        int | None, typer.Option(help="Steps per episode (default: the protocol's, e.g. 24).")
    ] = None,
    seed: Annotated[
        int, typer.Option(help="Seed of the protocol's randomness (saved with the session).")
    ] = 0,
    out: Annotated[
        Path, typer.Option("--out", help="Recordings folder; each run makes a session in it.")
    ] = Path("recordings"),
    resume: Annotated[
        Path | None, typer.Option("--resume", help="Continue this session folder at its next episode.")
    ] = None,
    split: Annotated[
        str | None, typer.Option("--split", help="bike_chain: train (the grid) or test (random positions).")
    ] = None,
    params: Annotated[
        Path | None,
        typer.Option(
            "--params",
            help="YAML file of protocol parameters (the keys of protocols/<protocol>.yaml) overriding the "
            "protocol's defaults; --episodes, --steps and --split override the file.",
        ),
    ] = None,
    host: HostOption = None,
    live: Annotated[
        Path | None,
        typer.Option(
            "--live",
            help="A trained run folder (rig train): estimate every step while it is recorded (the particle "
            "filter), record the estimates in the episode and publish them on rig/<rig>/estimate/...",
        ),
    ] = None,
    live_particles: LiveParticles = 40,
    live_epochs: LiveEpochs = 10,
    live_resolution: LiveResolution = 48,
    live_exact: LiveExact = False,
    foxglove: FoxglovePort = None,
    foxglove_host: FoxgloveHost = "127.0.0.1",
    connect: Annotated[
        list[str] | None,
        typer.Option(
            "--connect",
            help="Also dial this Zenoh endpoint, e.g. a `rig estimate --listen` on this machine.",
        ),
    ] = None,
) -> None:
    """Run a protocol on the rig and record it (one MCAP file per episode).

    Example: ``rig collect --protocol spatula_table --episodes 2`` then ``rig train recordings/``;
    ``rig collect --protocol bike_chain --params chain.yaml`` with ``grid_n: 3`` in chain.yaml;
    ``rig collect --protocol spatula_table --live RUN --foxglove 8765`` estimates live (README: Live view).
    """
    from rig.collect import collect

    live_config = None
    if live is not None:
        from virdo.live import LiveConfig

        # no virdo.refine.keep_freed_memory() here: it is process-wide (one malloc arena for all threads)
        # and this process also records, so the allocator stays as it is; rig estimate makes it
        live_config = LiveConfig(
            particles=live_particles, epochs=live_epochs, resolution=live_resolution, fast=not live_exact
        )
    result = collect(
        protocol,
        rig=rig,
        object_id=object_id,
        episodes=episodes,
        steps=steps,
        seed=seed,
        out=out,
        resume=resume,
        split=split,
        params=params,
        host=host,
        live=live,
        live_config=live_config,
        foxglove=foxglove,
        foxglove_host=foxglove_host,
        connect=connect,
    )
    done = [e for e in result.episodes if not e["aborted"]]
    typer.echo(
        f"collect: {len(done)} episode(s) recorded in {result.session_dir}"
        + (f", {len(result.aborted)} aborted" if result.aborted else "")
    )


@app.command("train")
def train_cmd(
    data: Annotated[
        Path, typer.Argument(help="A recordings folder (one or more sessions), e.g. recordings/.")
    ],
    out: Annotated[
        Path | None, typer.Option("--out", help="Run folder (default: runs/<time>_<preset>).")
    ] = None,
    preset: Annotated[
        str,
        typer.Option(
            help="paper (the paper's sizes and schedule), cpu (converges on a 2-core CPU within its budget), "
            "tiny (tests), or auto: paper on CUDA, cpu otherwise."
        ),
    ] = "auto",
    config: Annotated[
        Path | None, typer.Option("--config", help="YAML overrides of any field, e.g. stage1: {epochs: 3}.")
    ] = None,
    resume: Annotated[Path | None, typer.Option("--resume", help="Continue this run folder exactly.")] = None,
    device: Annotated[str, typer.Option(help="cpu or cuda (cuda:N).")] = "cpu",
    with_ablation: Annotated[
        bool,
        typer.Option(
            "--with-ablation",
            help="Also train the w/o-c_t ablation (no contact latent) into RUN/wo_contact/ for rig eval.",
        ),
    ] = False,
    include_aborted: Annotated[
        bool,
        typer.Option(
            "--include-aborted",
            help="Also train on aborted episodes (stopped early; their steps up to the stop). "
            "Default: complete episodes only.",
        ),
    ] = False,
) -> None:
    """Train VIRDO++ on recorded sessions: stage 1 (object module), then stage 2 (dynamics).

    Only complete episodes are read (aborted ones with --include-aborted; unfinished ones never), and
    it says how many it skipped and why.

    Example: ``rig collect --protocol spatula_table`` then ``rig train recordings/``. Multi-GPU:
    ``torchrun --nproc_per_node=4 $(which rig) train recordings/ --device cuda --preset paper``
    """
    import time

    import yaml

    from virdo.dataset import DatasetOptions, build_training_data, read_split, write_split
    from virdo.evaluate import ABLATION_DIR
    from virdo.train import PRESETS, TrainConfig, describe_stage, train

    if preset == "auto":
        preset = "paper" if device.startswith("cuda") else "cpu"
        typer.echo(
            f"train: preset {preset} (auto: paper on CUDA, cpu otherwise; --preset paper to force)", err=True
        )
    if preset not in PRESETS:
        raise RigError(f"--preset {preset!r}: choose one of {', '.join(sorted(PRESETS))} or auto")
    overrides = {}
    if config is not None:
        if not config.is_file():
            raise RigError(f"--config {config}: no such file")
        overrides = yaml.safe_load(config.read_text()) or {}
        if not isinstance(overrides, dict):
            raise RigError(f"--config {config}: must be a YAML mapping of fields to override")
    try:
        cfg = TrainConfig.preset(preset, overrides)
    except ValueError as err:
        raise RigError(f"--config {config}: {err}") from err
    if resume is not None and not include_aborted:
        include_aborted = bool((read_split(resume) or {}).get("include_aborted", False))  # as the run began
    dataset, normalization = build_training_data(
        data, DatasetOptions(include_aborted=include_aborted), say=lambda msg: typer.echo(msg, err=True)
    )
    run_dir = resume or out or Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}_{preset}"
    if resume is None:
        write_split(run_dir, dataset, data, include_aborted=include_aborted)
    result = train(dataset, cfg, run_dir, device, resume=resume is not None, normalization=normalization)
    typer.echo(
        f"train: done, {result.global_step} steps; run folder {result.run_dir} "
        f"(checkpoint, metrics.jsonl, loss_curves.png)"
    )
    for stage, track in sorted(result.stages.items()):
        typer.echo(f"train: stage {stage} {describe_stage(track)}")
    ablation_dir = Path(run_dir) / ABLATION_DIR
    if with_ablation or (resume is not None and (ablation_dir / "checkpoint.pt").is_file()):
        typer.echo(
            "train: the w/o-c_t ablation (contact_dim 0), same data and schedule, "
            "on this run's object module",
            err=True,
        )
        abl_cfg = cfg.with_overrides({"model": {"contact_dim": 0}, "object_module_from": str(run_dir)})
        again = resume is not None and (ablation_dir / "checkpoint.pt").is_file()
        res = train(dataset, abl_cfg, ablation_dir, device, resume=again, normalization=normalization)
        typer.echo(f"train: ablation done, {res.global_step} steps; run folder {res.run_dir}")
        for stage, track in sorted(res.stages.items()):
            typer.echo(f"train: ablation stage {stage} {describe_stage(track)}")


@app.command("eval")
def eval_cmd(
    run: Annotated[Path, typer.Argument(help="The run folder of `rig train` (holds checkpoint.pt).")],
    data: Annotated[
        Path, typer.Argument(help="Recordings with the trajectories to evaluate, e.g. recordings/.")
    ],
    out: Annotated[Path | None, typer.Option("--out", help="Report folder (default: RUN/report).")] = None,
    particles: Annotated[int, typer.Option(help="Particles n of the filter.")] = 40,
    gamma: Annotated[float, typer.Option(help="Weight sharpness: w = exp(-gamma |f_hat - f|).")] = 0.7,
    epochs: Annotated[int, typer.Option(help="Refine epochs e per filter step.")] = 10,
    explore: Annotated[float, typer.Option(help="Exploration share beta of resampling.")] = 0.25,
    occlusion: Annotated[
        float, typer.Option(help="Hide the bottom fraction of the tool's height on test clouds (0: none).")
    ] = 0.15,
    prior_std: Annotated[
        float | None,
        typer.Option(
            help="Std of the particles' prior and propagation noise (default: that of the run's trained "
            "contact latents; the paper: 0.01)."
        ),
    ] = None,
    ablation: Annotated[
        Path | None,
        typer.Option("--ablation", help="The w/o-c_t run (default: RUN/wo_contact when it exists)."),
    ] = None,
    resolution: Annotated[
        int,
        typer.Option(
            help="Marching-cubes samples per axis over [-1, 1]^3 (256 as the original VIRDO code; "
            "a blade thinner than two grid steps would show holes)."
        ),
    ] = 256,
    max_trajectories: Annotated[
        int | None, typer.Option(help="Evaluate at most this many trajectories per object and split.")
    ] = None,
    train_trajectories: Annotated[
        int | None,
        typer.Option(help="Evaluate at most this many training trajectories per object (0: none)."),
    ] = None,
    validation: Annotated[
        bool,
        typer.Option(
            "--validation",
            help="Also evaluate the validation trajectories (report.json only, not in tables).",
        ),
    ] = False,
    object_code_steps: Annotated[
        int, typer.Option(help="Gradient steps to infer the object code of each unseen object.")
    ] = 500,
    device: Annotated[str, typer.Option(help="cpu or cuda (cuda:N).")] = "cpu",
    progress: Annotated[bool, typer.Option(help="Show the progress bar.")] = True,
) -> None:
    """Estimate and predict deformed geometry and wrench on recorded trajectories; report as the paper does.

    Writes RUN/report/report.md (the paper's tables with its numbers beside ours), report.json and PNGs.
    Example: ``rig train recordings/ --with-ablation --out runs/a`` then ``rig eval runs/a recordings/``
    """
    from virdo.evaluate import EvalConfig, evaluate, format_main_tables
    from virdo.refine import keep_freed_memory

    keep_freed_memory()  # this process runs Refine for minutes: keep freed activation buffers (virdo.refine)

    cfg = EvalConfig(
        particles=particles,
        gamma=gamma,
        epochs=epochs,
        explore=explore,
        occlusion=occlusion,
        prior_std=prior_std,
        resolution=resolution,
        max_trajectories=max_trajectories,
        train_trajectories=train_trajectories,
        include_validation=validation,
        object_code_steps=object_code_steps,
    )
    out_dir = out or run / "report"
    report = evaluate(
        run,
        data,
        out_dir,
        cfg,
        ablation=ablation,
        device=device,
        progress=progress,
        say=lambda msg: typer.echo(msg, err=True),
    )
    typer.echo(format_main_tables(report))
    typer.echo(f"\neval: report {out_dir / 'report.md'} (and report.json); figures:")
    for name in report["figures"]:
        typer.echo(f"  {out_dir / name}")


@app.command("info")
def info_cmd(
    path: Annotated[Path, typer.Argument(help="An episode .mcap, a session folder or a recordings folder.")],
    recover: Annotated[
        bool, typer.Option("--recover", help="Rewrite unfinished files as complete .recovered.mcap copies.")
    ] = False,
) -> None:
    """Summarize recordings: episodes, steps, channels, rates, duration, gaps, aborted episodes.

    Unfinished files (a crash, a SIGKILL) are read up to their last complete chunk. Example:
    ``rig info recordings/``
    """
    from rig.recording import episode_state, format_info, info
    from rig.recording import recover as recover_file

    typer.echo(format_info(info(path)))
    if recover:
        files = [path] if path.is_file() else sorted(path.rglob("episode_*.mcap"))
        for f in files:
            if ".recovered." not in f.name and episode_state(f) == "unfinished":
                res = recover_file(f)
                typer.echo(f"recovered {f}: {res.messages} messages -> {res.output}")


@app.command("devices")
def devices(
    rig: RigOption = None,
    timeout: Annotated[float, typer.Option(help="Seconds to wait for answers.")] = 1.0,
    host: HostOption = None,
) -> None:
    """List the devices of the rig that are alive on the bus.

    Example: ``rig up &`` then ``rig devices``
    """
    from rig import bus
    from rig.config import load_config

    cfg = load_config(rig)
    keys = bus.Keys(cfg.rig.name)
    session = bus.open_tool_session(cfg, host)
    try:
        alive = bus.alive_devices(session, keys, timeout_s=timeout)
    finally:
        session.close()
    configured = set(cfg.devices)
    if not alive:
        typer.echo(
            f"no device of rig {cfg.rig.name!r} is alive; start them with: rig up"
            + (f" --rig {rig}" if rig else "")
        )
        raise typer.Exit(1)
    for name in sorted(configured | set(alive)):
        dev = cfg.devices.get(name)
        what = f"{dev.kind} via {dev.backend}" if dev is not None else "not in this config"  # type: ignore[attr-defined]
        typer.echo(f"{name:10s} {'alive' if name in alive else 'DOWN':6s} {what}")


@bus_app.command("certs")
def bus_certs(
    out: Annotated[Path, typer.Option("--out", help="Folder for the CA and host certificates.")],
    host: Annotated[
        list[str],
        typer.Option("--host", help="NAME[:ADDRESS,...] of each rig host, e.g. rt-pc:192.168.10.2 (repeat)."),
    ],
    days: Annotated[int, typer.Option(help="Validity in days.")] = 365,
    ca_name: Annotated[str, typer.Option("--ca-name", help="Common name of the rig's CA.")] = "rig lab CA",
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace existing files.")] = False,
) -> None:
    """Make a certificate authority and one TLS certificate per host for a lab network.

    Example: ``rig bus certs --out certs --host rt-pc:192.168.10.2 --host ws:192.168.10.4``
    """
    from rig.tls import make_lab_certificates

    hosts: dict[str, list[str]] = {}
    for spec in host:
        name, _, addrs = spec.partition(":")
        if not name:
            raise RigError(f"--host {spec!r}: expected NAME or NAME:ADDRESS[,ADDRESS...]")
        hosts[name] = [a for a in addrs.split(",") if a]
    made = make_lab_certificates(out, hosts, days=days, ca_name=ca_name, overwrite=overwrite)
    for name, cert in made.items():
        typer.echo(f"{name}: {cert.certificate} {cert.private_key}")
    typer.echo(f"CA: {out / 'ca.pem'} (copy it to every host; keep ca.key offline)")


@sim_app.command("inspect")
def sim_inspect(
    out: Annotated[Path, typer.Option("--out", help="Folder for the PNGs.")] = Path("reports/sim_inspect"),
) -> None:
    """Plot each sim spatula's force-deflection curve and one deformed scan over its ground truth.

    Example: ``rig sim inspect --out reports/sim_inspect``
    """
    from drivers.sim.inspect import (
        curve_points,
        force_deflection_curves,
        format_curve_points,
        write_inspection,
    )

    curves = force_deflection_curves()
    paths = write_inspection(out, curves=curves)
    typer.echo("Blade deflection (mm) at a given normal force, pressing at 50 deg from vertical:")
    typer.echo(format_curve_points(curve_points(curves)))
    for p in paths:
        typer.echo(f"wrote {p}")


def main() -> None:
    """Entry point of the ``rig`` console script."""
    try:
        app()
    except RigError as err:
        if os.environ.get("RIG_DEBUG"):
            raise
        typer.echo(f"rig: error: {err}", err=True)
        sys.exit(2)
    except KeyboardInterrupt:
        typer.echo("rig: interrupted", err=True)
        sys.exit(130)


if __name__ == "__main__":
    main()
