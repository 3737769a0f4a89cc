"""The `robocal` command: one entry point, a subcommand per job."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from robocal import __version__

app = typer.Typer(
    name="robocal",
    help="Marker-less calibration between an AR headset and a mobile robot from depth data.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"robocal {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                          help="Print the version and exit.")] = False,
) -> None:
    pass


@app.command()
def synth(
    out: Annotated[Path, typer.Option(help="New dataset directory to write.")],
    frames: Annotated[int, typer.Option(min=1, help="Number of frames to render.")] = 200,
    seed: Annotated[int, typer.Option(help="Random seed: the same seed, identical files.")] = 0,
    robot: Annotated[str, typer.Option(help="Built-in robot profile name or a profile JSON path.")]
    = "husky_iiwa",
    sensor: Annotated[str, typer.Option(help="hl2_longthrow, hl2_ahat or hl1_longthrow.")]
    = "hl2_longthrow",
    workers: Annotated[int, typer.Option(min=1, help="Parallel rendering processes.")] = 1,
    frames_per_sequence: Annotated[int, typer.Option(min=1, help="Frames per room/session.")]
    = 10,
    robot_absent: Annotated[float | None, typer.Option(
        min=0.0, max=1.0, help="Share of sequences without the robot (1: a negatives set) "
                               "(default 0.12).")] = None,
    distractors: Annotated[tuple[int, int] | None, typer.Option(
        help="Other robots per room, min max (default 0 3).")] = None,
    boxes: Annotated[tuple[int, int] | None, typer.Option(
        help="Cabinets, crates and pillars per room, min max (default 2 8).")] = None,
    look_away: Annotated[float | None, typer.Option(
        min=0.0, max=1.0, help="Share of frames aimed away from the robot (default 0.06).")]
    = None,
    decoys: Annotated[float, typer.Option(
        min=0.0, max=1.0, help="Share of robot-free sequences with a look-alike (a robot-sized "
                               "cabinet, a Husky alone) where the robot would be.")] = 0.0,
) -> None:
    """Render synthetic headset depth frames of the robot in randomised rooms."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    from robocal.model.synth import SynthConfig, generate

    over: dict = {"frames_per_sequence": frames_per_sequence, "p_decoy": decoys}
    if robot_absent is not None:
        over["p_robot_absent"] = robot_absent
    if look_away is not None:
        over["p_look_away"] = look_away
    for name, key, value in (("--distractors", "n_distractors", distractors),
                             ("--boxes", "n_boxes", boxes)):
        if value is not None:
            if not 0 <= value[0] <= value[1]:
                raise typer.BadParameter(f"{name} needs 0 <= min <= max, got {value}")
            over[key] = tuple(value)
    cfg = SynthConfig(**over)
    with Progress("[progress.description]{task.description}", BarColumn(),
                  MofNCompleteColumn(), "{task.fields[rate]}", TimeRemainingColumn()) as bar:
        task = bar.add_task("rendering", total=frames, rate="")

        def advance(n: int) -> None:
            bar.advance(task, n)
            t = bar.tasks[task]
            if t.elapsed:
                bar.update(task, rate=f"{t.completed / t.elapsed:.1f} frames/s")

        try:
            summary = generate(out, frames, seed, robot=robot, sensor=sensor, workers=workers,
                               cfg=cfg, progress=advance)
        except (FileExistsError, ValueError) as e:
            raise typer.BadParameter(str(e)) from e
    typer.echo(f"{summary['frames']} frames in {summary['seconds']:.1f} s "
               f"({summary['frames_per_s']:.1f} frames/s, {workers} workers) -> {out}")
    typer.echo(json.dumps(dataset_stats(out)))


@app.command()
def train(
    data: Annotated[Path, typer.Option(help="Training dataset directory.")],
    out: Annotated[Path, typer.Option(help="Run directory: checkpoints, metrics, loss curve.")],
    config: Annotated[str, typer.Option(help="paper (the seed paper's schedule) or cpu.")]
    = "cpu",
    resume: Annotated[bool, typer.Option(help="Go on from OUT/last.pt.")] = False,
    device: Annotated[str, typer.Option(help="auto, cpu or cuda.")] = "auto",
    val: Annotated[Path | None, typer.Option(help="Validation dataset (best.pt by its loss).")]
    = None,
    heading: Annotated[str | None, typer.Option(help="Override the heading head: bins/direct.")]
    = None,
    iterations: Annotated[int | None, typer.Option(help="Override the schedule's length.")]
    = None,
    threads: Annotated[int | None, typer.Option(help="Torch threads (default: all cores).")]
    = None,
    max_minutes: Annotated[float | None, typer.Option(help="Stop (and checkpoint) after this.")]
    = None,
    init: Annotated[Path | None, typer.Option(help="Fine-tune: start from these weights.")]
    = None,
    lr: Annotated[float | None, typer.Option(help="Override the learning rate.")] = None,
    time_budget: Annotated[float | None, typer.Option(help="Override the schedule's minutes.")]
    = None,
) -> None:
    """Train the detector on a dataset (Ctrl-C checkpoints; --resume goes on)."""
    from robocal.model.train import train as run_train

    model_over = {"heading": heading} if heading else None
    train_over = {k: v for k, v in {"iterations": iterations, "threads": threads, "lr": lr,
                                    "time_budget_min": time_budget}.items() if v is not None}
    try:
        res = run_train(data, config, out, resume=resume, device=device, val_dir=val,
                        max_minutes=max_minutes, model_overrides=model_over,
                        train_overrides=train_over or None, init_from=init)
    except (FileExistsError, ValueError) as e:
        raise typer.BadParameter(str(e)) from e
    typer.echo(f"stopped ({res.stopped}) at iteration {res.iteration}; last: {res.last}"
               + (f", best: {res.best} (val {res.best_val:.4f})" if res.best else ""))


@app.command("eval")
def eval_(
    data: Annotated[Path, typer.Option(help="Labelled dataset directory.")],
    checkpoint: Annotated[Path | None, typer.Option(help="Default: the shipped weights.")]
    = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the metrics here.")]
    = None,
    device: Annotated[str, typer.Option(help="auto, cpu or cuda.")] = "auto",
    min_points: Annotated[int, typer.Option(help="Robots with fewer points are 'hard'.")] = 100,
    limit: Annotated[int | None, typer.Option(help="Only the first N frames.")] = None,
    threads: Annotated[int | None, typer.Option(help="Torch threads (default: all cores).")]
    = None,
) -> None:
    """Score the detector: AP@0.25/0.5, recall, pose and heading errors, latency."""
    from rich.progress import Progress

    from robocal.model.evaluate import evaluate, write_json

    if threads:
        import torch

        torch.set_num_threads(threads)
    with Progress() as bar:
        task = bar.add_task("evaluating", total=limit or len(list((data / "frames").glob("*"))))
        m = evaluate(data, checkpoint, device=device, min_points=min_points, limit=limit,
                     progress=lambda n: bar.advance(task, n))
    typer.echo(m.table())
    if json_out:
        write_json(m, json_out, data=str(data), checkpoint=str(checkpoint or "default"))


@app.command()
def mine(
    data: Annotated[list[Path], typer.Argument(help="Datasets whose robot-free frames to score.")],
    json_out: Annotated[Path, typer.Option("--json", help="Write the scores here.")],
    checkpoint: Annotated[Path | None, typer.Option(help="Default: the shipped weights.")]
    = None,
    device: Annotated[str, typer.Option(help="auto, cpu or cuda.")] = "auto",
) -> None:
    """Score every robot-free frame: where the detector fires without a robot (hard negatives)."""
    import numpy as np
    from rich.progress import Progress

    from robocal.model.dataset import Dataset
    from robocal.model.mining import mine as run_mine
    from robocal.model.mining import write_scores

    try:
        total = sum(len(Dataset(d)) for d in data)
        with Progress() as bar:
            task = bar.add_task("mining", total=total)
            scores = run_mine(checkpoint, data, device=device,
                              progress=lambda n: bar.advance(task, n))
    except (FileNotFoundError, ValueError) as e:
        raise typer.BadParameter(str(e)) from e
    write_scores(scores, json_out, checkpoint)
    for root, s in scores.items():
        v = np.array(list(s.values()))
        typer.echo(f"{root}: {len(v)} robot-free frames, "
                   f"{int((v >= 0.5).sum())} with a detection >= 0.5")


@app.command()
def mix(
    data: Annotated[list[Path], typer.Argument(help="Source datasets (same sensor and robot).")],
    out: Annotated[Path, typer.Option(help="New dataset directory (symlinks).")],
    robot_repeats: Annotated[int, typer.Option(min=1, help="Copies of each robot frame.")] = 1,
    hard: Annotated[Path | None, typer.Option(help="Scores from `robocal mine`.")] = None,
    hard_threshold: Annotated[float, typer.Option(help="A robot-free frame scoring this or "
                                                       "more is hard.")] = 0.3,
    hard_repeats: Annotated[int, typer.Option(min=0, help="Extra copies of each hard frame.")]
    = 3,
) -> None:
    """Mix datasets into one for training, repeating robot frames and mined hard negatives."""
    from robocal.model.mining import build_mix, read_scores

    try:
        scores = read_scores(hard) if hard else None
        counts = build_mix(out, data, robot_repeats=robot_repeats, hard=scores,
                           hard_threshold=hard_threshold, hard_repeats=hard_repeats)
    except (FileExistsError, FileNotFoundError, ValueError) as e:
        raise typer.BadParameter(str(e)) from e
    typer.echo(json.dumps(counts))


@app.command()
def export(
    checkpoint: Annotated[Path, typer.Argument(help="A training checkpoint (best.pt).")],
    out: Annotated[Path, typer.Argument(help="Where to write the inference-only weights.")],
) -> None:
    """Strip a training checkpoint to inference weights (what model/weights/ ships)."""
    from robocal.model.train import export_weights

    path = export_weights(checkpoint, out)
    typer.echo(f"{path} ({path.stat().st_size / 1e6:.1f} MB)")


@app.command()
def serve(
    host: Annotated[str | None, typer.Option(help="Address to bind [env ROBOCAL_HOST; "
                                                   "default 127.0.0.1].")] = None,
    port: Annotated[int | None, typer.Option(help="Port [env ROBOCAL_PORT; default 8000].")]
    = None,
    checkpoint: Annotated[Path | None, typer.Option(
        help="Detector checkpoint [env ROBOCAL_CHECKPOINT; default: shipped weights].")]
    = None,
    device: Annotated[str | None, typer.Option(
        help="auto, cpu or cuda [env ROBOCAL_DEVICE; default auto].")] = None,
    token: Annotated[str | None, typer.Option(
        help="Bearer token clients must send [env ROBOCAL_TOKEN; default none].")] = None,
    record: Annotated[Path | None, typer.Option(
        "--record", help="Write every frame and its detection (a proposed label) into this "
                         "dataset directory [env ROBOCAL_RECORD_DIR].")] = None,
) -> None:
    """Serve the detector and calibration over HTTP and WebSocket (PROTOCOL.md v1).

    Every setting is also a ROBOCAL_* environment variable (see server/settings.py); options
    given here win over the environment.
    """
    from pydantic import ValidationError

    from robocal.server.serve import run
    from robocal.server.settings import Settings

    given = dict(host=host, port=port, checkpoint=checkpoint, device=device, token=token,
                 record_dir=record)
    try:
        settings = Settings(**{k: v for k, v in given.items() if v is not None})
    except ValidationError as e:
        raise typer.BadParameter(str(e)) from e
    if settings.record_dir is not None:
        from robocal.server.recorder import check_record_dir

        try:
            check_record_dir(settings.record_dir)
        except ValueError as e:
            raise typer.BadParameter(str(e)) from e
    if settings.checkpoint is not None and not settings.checkpoint.exists():
        raise typer.BadParameter(f"checkpoint not found: {settings.checkpoint}")
    if settings.checkpoint is None:
        from robocal.model.detector import DEFAULT_WEIGHTS

        if not DEFAULT_WEIGHTS.exists():
            raise typer.BadParameter(f"no shipped weights at {DEFAULT_WEIGHTS} yet: pass "
                                     "--checkpoint (or ROBOCAL_CHECKPOINT)")
    raise typer.Exit(run(settings))


def _console():
    """The rich Console of sim, load and demo (rich imported lazily, as every command does)."""
    import sys

    from rich.console import Console

    # Not a terminal (CI, a pipe): wide enough for one table row per line.
    return Console() if sys.stdout.isatty() else Console(width=140)


@app.command()
def sim(
    url: Annotated[str, typer.Option(help="The server's stream, ws://HOST:PORT/v1/stream.")],
    token: Annotated[str | None, typer.Option(help="Bearer token, if the server wants one.")]
    = None,
    fps: Annotated[float | None, typer.Option(help="Frames per second (default: the "
                                                    "sensor's: 5 long throw, 45 AHAT).")]
    = None,
    frames: Annotated[int | None, typer.Option(min=1, help="Frames to send (default: 60 "
                                                           "live, all of a dataset).")] = None,
    codec: Annotated[str, typer.Option(help="Depth codec: rvl, zstd, lz4, png, raw, or "
                                            "points (a float32 cloud).")] = "rvl",
    dataset: Annotated[Path | None, typer.Option(help="Replay this dataset instead of "
                                                      "rendering live.")] = None,
    sensor: Annotated[str, typer.Option(help="Live: hl2_longthrow, hl2_ahat or "
                                             "hl1_longthrow.")] = "hl2_longthrow",
    seed: Annotated[int, typer.Option(help="Live: the session's room and walk.")] = 0,
    plot: Annotated[Path | None, typer.Option(help="Save error and latency per frame "
                                                   "(PNG).")] = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the summary here.")]
    = None,
) -> None:
    """Play a simulated headset session against a server; errors against the truth, live."""
    from robocal.client_sim.sim import SimOptions, run_sim

    opts = SimOptions(url=url, token=token, fps=fps, frames=frames, codec=codec,
                      dataset=dataset, sensor=sensor, seed=seed, plot=plot, json_out=json_out)
    try:
        code = run_sim(opts, _console())
    except ValueError as e:  # a bad codec or dataset
        raise typer.BadParameter(str(e)) from e
    raise typer.Exit(code)


@app.command()
def load(
    url: Annotated[str, typer.Option(help="The server's stream, ws://HOST:PORT/v1/stream.")],
    clients: Annotated[int, typer.Option(min=1, help="Concurrent sessions.")] = 8,
    duration: Annotated[float, typer.Option(min=0.1, help="Seconds each session sends.")]
    = 30.0,
    fps: Annotated[float | None, typer.Option(help="Frames per second per session "
                                                    "(default: the sensor's).")] = None,
    codec: Annotated[str, typer.Option(help="Depth codec (see robocal sim).")] = "rvl",
    token: Annotated[str | None, typer.Option(help="Bearer token.")] = None,
    dataset: Annotated[Path | None, typer.Option(help="Send this dataset's frames "
                                                      "(default: render 10).")] = None,
    sensor: Annotated[str, typer.Option(help="Sensor preset of rendered frames.")]
    = "hl2_longthrow",
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the report here.")]
    = None,
) -> None:
    """Load-test a server: N sessions; latency percentiles, throughput, drops; exit 1 on errors."""
    from robocal.client_sim.load import LoadOptions, report_table, run_load

    console = _console()
    opts = LoadOptions(url=url, clients=clients, duration_s=duration, fps=fps, codec=codec,
                       token=token, dataset=dataset, sensor=sensor)
    try:
        report = run_load(opts)
    except ValueError as e:
        raise typer.BadParameter(str(e)) from e
    console.print(report_table(report))
    if json_out is not None:
        json_out.write_text(report.model_dump_json(indent=2))
        console.print(f"report: {json_out}")
    raise typer.Exit(1 if report.errors else 0)


@app.command()
def demo(
    checkpoint: Annotated[Path | None, typer.Option(help="Model (default: the shipped "
                                                         "weights).")] = None,
    frames: Annotated[int | None, typer.Option(min=1, help="Frames of the session, at 5 Hz "
                                                           "(default: 120).")] = None,
    seed: Annotated[int | None, typer.Option(help="The session's room and walk (default: "
                                                  "the README's).")] = None,
    plot: Annotated[Path | None, typer.Option(help="Save error and latency per frame "
                                                   "(PNG).")] = None,
) -> None:
    """Start a server on loopback, stream a simulated headset to it, show the calibration
    converge; exit 0 if it ends within 5 cm (at the robot) and 2 degrees of the truth."""
    from robocal.client_sim.demo import DemoOptions, run_demo

    given = {k: v for k, v in {"frames": frames, "seed": seed}.items() if v is not None}
    raise typer.Exit(run_demo(DemoOptions(checkpoint=checkpoint, plot=plot, **given),
                              _console()))


@app.command()
def label(
    data: Annotated[Path, typer.Argument(help="Dataset directory (robocal synth, serve "
                                              "--record).")],
    port: Annotated[int, typer.Option(help="Port of the page.")] = 8001,
    host: Annotated[str, typer.Option(help="Address to bind (no authentication: keep it "
                                           "on loopback).")] = "127.0.0.1",
    checkpoint: Annotated[Path | None, typer.Option(help="Detector for pre-labels (a box to "
                                                         "accept with Enter).")] = None,
    device: Annotated[str, typer.Option(help="Pre-label device: auto, cpu or cuda.")] = "cpu",
    max_height: Annotated[float | None, typer.Option(help="Points higher above the base are "
                                                          "not the robot (m; default 2.5).")]
    = None,
    frame: Annotated[str | None, typer.Option(help="Headless: label this frame id ...")]
    = None,
    corners: Annotated[str | None, typer.Option(help="... from 3 base corners, world frame: "
                                                     "'x,y,z;x,y,z;x,y,z'.")] = None,
    front: Annotated[str | None, typer.Option(help="Headless: a world direction the front "
                                                   "points along (default: the headset).")]
    = None,
    flip: Annotated[bool, typer.Option(help="Headless: turn the front round.")] = False,
    dry_run: Annotated[bool, typer.Option(help="Headless: print the box, write nothing.")]
    = False,
) -> None:
    """Label robot boxes in a dataset's point clouds: a local web page (3 clicks on the base's
    corners), or one frame headless with --frame and --corners (docs/labeling.md)."""
    if (frame is None) != (corners is None):
        raise typer.BadParameter("--frame and --corners go together")
    if checkpoint is not None and not checkpoint.exists():
        raise typer.BadParameter(f"checkpoint not found: {checkpoint}")
    try:
        if frame is not None:
            from robocal.labeler.cli import dumps, headless

            typer.echo(dumps(headless(data, frame, corners, front, flip, dry_run, max_height)))
            return
        from robocal.labeler.serve import make_app, run

        app_ = make_app(data, checkpoint, device=device, max_height_m=max_height)
    except (FileNotFoundError, KeyError, ValueError) as e:
        raise typer.BadParameter(str(e).strip("'\"")) from e
    run(app_, host, port)


def dataset_stats(root: Path) -> dict:
    """Counts of a dataset's labels (robot visible, no robot, unlabelled)."""
    from robocal.model.dataset import Dataset

    ds = Dataset(root)
    counts: dict[str, int] = {"frames": len(ds)}
    for i in range(len(ds)):
        lab = ds.label(i)
        key = lab.status if lab is not None else "unlabelled"
        counts[key] = counts.get(key, 0) + 1
    return counts


def main() -> None:
    app()


if __name__ == "__main__":
    main()
