"""The `robocal` command: one entry point, a subcommand per job.

Every command imports what it needs inside its body: with only the ``client`` extra installed
(no torch, no FastAPI) ``robocal --help``, ``robocal sim`` and ``robocal load`` still work.

A user's mistake (a missing path, a bad option, an unreadable checkpoint, a taken port) ends
in one line on stderr and exit code 2, never a traceback: commands check what the user gave
and raise ``robocal.errors.UsageError``; ``Commands.main`` turns it, and click's own usage
errors, into that line.
"""

from __future__ import annotations

import contextlib
import json
import sys
from collections.abc import Iterator
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer
from typer.core import TyperGroup

from robocal import __version__
from robocal.errors import UsageError

EXIT_CODES = """\b
Exit codes:
  0    done (sim, demo: the calibration passed or was not judged)
  1    ran but failed: sim FAIL or errors, load errors, demo outside its bounds,
       serve's model did not load
  2    a usage error (a bad option, a missing path, an unreadable checkpoint,
       a taken port, a missing extra): one line on stderr, no traceback
  130  interrupted (Ctrl-C; train checkpoints first)"""


def _one_line(text: str) -> str:
    # pydantic and click messages may span lines; the contract is one line.
    return " ".join(str(text).split())


# click's exceptions, from wherever this typer takes click (newer ones carry their own copy).
_click = sys.modules[typer.BadParameter.__module__]
# click >= 8.2 raises this for a bare `robocal` (no_args_is_help); older ones exit by themselves.
_NO_ARGS_IS_HELP: tuple[type[Exception], ...] = tuple(
    e for e in (getattr(_click, "NoArgsIsHelpError", None),) if e is not None)


def _fail(message: str) -> int:
    print(f"robocal: error: {_one_line(message)}", file=sys.stderr)
    return 2


class Commands(TyperGroup):
    """The command group, with the one place where a user's mistake becomes a line and exit 2.

    It wraps ``main`` (not only the console script's entry), so that ``robocal``, ``python -m
    robocal`` and typer's CliRunner in the tests all behave the same.
    """

    def main(self, args: Any = None, prog_name: str | None = None,
             complete_var: str | None = None, standalone_mode: bool = True,
             **extra: Any) -> Any:
        try:
            code = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except UsageError as e:
            code = _fail(str(e))
        except _NO_ARGS_IS_HELP as e:  # bare `robocal`: the help
            e.show()
            code = e.exit_code
        except _click.UsageError as e:  # click's own: a bad option, a missing argument
            hint = f" (see '{e.ctx.command_path} --help')" if e.ctx is not None else ""
            # typer validates choices with pydantic, whose messages start "Value error, ".
            code = _fail(e.format_message().replace("Value error, ", "") + hint)
        except _click.ClickException as e:
            _fail(e.format_message())
            code = e.exit_code
        except typer.Abort:
            print("robocal: aborted", file=sys.stderr)
            code = 1
        except ModuleNotFoundError as e:
            # Commands import their extra's packages lazily; a client-only install that runs
            # `robocal train` is an install to complete, not a bug to debug.
            code = _fail(f"{e.name} is not installed: this command needs another of "
                         "robocal's extras (pip install 'robocal[all]'; README, Install)")
        code = code if isinstance(code, int) else 0
        if standalone_mode:
            sys.exit(code)
        return code


app = typer.Typer(
    name="robocal",
    cls=Commands,
    help="Marker-less calibration between an AR headset and a mobile robot from depth data.",
    epilog=EXIT_CODES,
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    # Plain help: rich markup would eat the [env var: ...] and [default: ...] brackets.
    rich_markup_mode=None,
)


# -- fixed choices: Enums, so that --help lists them and typer refuses anything else --------
# Written out here rather than read from the libraries, so that --help imports none of them;
# tests/test_cli.py checks that they match.


# StrEnum's functional form: each member's value is its name.
Device = StrEnum("Device", ["auto", "cpu", "cuda"])
TrainConfigName = StrEnum("TrainConfigName", ["cpu", "paper"])
Heading = StrEnum("Heading", ["bins", "direct"])
SensorPreset = StrEnum("SensorPreset", ["hl2_longthrow", "hl2_ahat", "hl1_longthrow"])
Codec = StrEnum("Codec", ["rvl", "zstd", "lz4", "png", "raw", "points"])
LiveArm = StrEnum("LiveArm", ["working", "transport"])
LogLevel = StrEnum("LogLevel", ["debug", "info", "warning", "error"])
ArmMotion = StrEnum("ArmMotion", ["transport", "random"])


# -- checks of what the user gave -------------------------------------------------------------


def _dataset(path: Path, what: str) -> Path:
    """``path`` if it is a dataset directory (docs/dataset.md: it holds meta.json)."""
    if not path.exists():
        raise UsageError(f"{what} {path}: no such directory")
    if not (path / "meta.json").is_file():
        raise UsageError(f"{what} {path}: not a dataset (no meta.json)")
    return path


def _file(path: Path, what: str) -> Path:
    if not path.is_file():
        raise UsageError(f"{what} {path}: no such file")
    return path


def _new_file(path: Path | None, what: str) -> None:
    """An output file's folder must exist: found out after a long run, it would lose it."""
    if path is not None and not path.parent.is_dir():
        raise UsageError(f"{what} {path}: no folder {path.parent}")


def _ws_url(url: str) -> str:
    from urllib.parse import urlsplit

    parts = urlsplit(url)
    if parts.scheme not in ("ws", "wss") or not parts.netloc:
        raise UsageError(f"--url {url!r}: give the server's WebSocket, "
                         "ws://HOST:PORT/v1/stream (or wss://)")
    return url


def _checkpoint(path: Path | None) -> None:
    """A checkpoint the user named must load; None (the shipped weights) must be shipped.

    Read here, before a progress bar opens, so that the one line is all that shows;
    model/checkpoint.py raises UsageError for a missing, corrupt or foreign file. Cheap: the
    weights are a few MB.
    """
    if path is None:
        from robocal.model.detector import DEFAULT_WEIGHTS

        if not DEFAULT_WEIGHTS.is_file():
            raise UsageError(f"no shipped weights at {DEFAULT_WEIGHTS}: pass --checkpoint")
        return
    from robocal.model.checkpoint import load_checkpoint

    load_checkpoint(path, "cpu")


def _device(device: Device) -> str:
    if device is Device.cuda:
        import torch

        if not torch.cuda.is_available():
            raise UsageError("--device cuda: CUDA is not available here (use cpu or auto)")
    return device.value


@contextlib.contextmanager
def _refused(*kinds: type[Exception]) -> Iterator[None]:
    """Where a library refuses the user's input (an existing output, an unknown robot)."""
    try:
        yield
    except kinds as e:
        raise UsageError(str(e).strip("'\"")) from e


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


# -- the detector: data, training, evaluation -------------------------------------------------


@app.command()
def synth(
    out: Annotated[Path, typer.Option(help="New dataset directory to write.")],
    frames: Annotated[int, typer.Option(min=1, help="Number of frames to render.")] = 200,
    seed: Annotated[int, typer.Option(help="Random seed: the same seed, identical files.")] = 0,
    robot: Annotated[str, typer.Option(help="Built-in robot profile name or a profile JSON path.")]
    = "husky_iiwa",
    sensor: Annotated[SensorPreset, typer.Option(help="Sensor preset.")]
    = SensorPreset.hl2_longthrow,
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
    partial: Annotated[float | None, typer.Option(
        min=0.0, max=1.0, help="Share of sequences aimed off the robot, partly out of view "
                               "(default 0.15).")] = None,
    partial_aim: Annotated[float | None, typer.Option(
        min=0.0, help="How far off those aim: sigma of the aim point's offset from the "
                      "robot, metres (default 0.7; 1.0 cuts more robots by the image's "
                      "edge and loses more from view).")] = None,
    decoys: Annotated[float, typer.Option(
        min=0.0, max=1.0, help="Share of robot-free sequences with a look-alike (a robot-sized "
                               "cabinet, a Husky alone) where the robot would be.")] = 0.0,
    arm: Annotated[ArmMotion, typer.Option(
        help="transport: the profile's arm pose held; random: each sequence moves the arm "
             "between two poses within the URDF's joint limits (frames record the joints).")]
    = ArmMotion.transport,
    lut: Annotated[Path | None, typer.Option(
        help="A real lens: a (H,W,2) float32 .npy unit-plane LUT replacing the preset's "
             "(model/lenses/hl2_longthrow_uv2xy_hl2ss.npy is a real HoloLens 2's).")] = None,
    lens_jitter_deg: Annotated[float, typer.Option(
        min=0.0, help="Move the lens's focal scale and centre by about this many degrees, as "
                      "one device differs from another (HL2: about 1).")] = 0.0,
    tof: Annotated[str, typer.Option(
        help="full: time-of-flight artefacts driven by returned power (albedo, incidence, "
             "distance: noise, dark/far dropout, saturation, multipath, range fade); basic: "
             "synth-2's artefacts only.")] = "full",
    people: Annotated[tuple[int, int] | None, typer.Option(
        help="People standing or walking per room, min max (default 0 3).")] = None,
    occluders: Annotated[float | None, typer.Option(
        min=0.0, max=1.0, help="Share of sequences with a crate, table, person or cart between "
                               "the headset and the robot, hiding part of it (default 0.25).")]
    = None,
    shelves: Annotated[tuple[int, int] | None, typer.Option(
        help="Tall shelves per room, min max (default 0 3).")] = None,
    carts: Annotated[tuple[int, int] | None, typer.Option(
        help="Carts per room, min max (default 0 2).")] = None,
    crowded: Annotated[float, typer.Option(
        min=0.0, max=1.0, help="Share of sequences in which the robot stands among things: "
                               "1-4 tables, shelves, plants, crates, carts or people 3-40 cm "
                               "off its box (otherwise the room keeps clear of it).")] = 0.0,
    distance: Annotated[tuple[float, float] | None, typer.Option(
        help="Headset to robot, horizontal metres, min max (default 0.8 5.0).")] = None,
    look_down: Annotated[float, typer.Option(
        min=0.0, max=1.0, help="Share of sequences in which the headset looks down at the "
                               "floor near the robot (pitched, turned off it), so that the "
                               "image's edges cut the robot from above, as in most "
                               "composites of real recordings.")] = 0.0,
    look_down_pitch: Annotated[tuple[float, float] | None, typer.Option(
        help="Those sequences' pitch below the horizon, degrees, min max (default 20 55).")]
    = None,
    look_down_yaw: Annotated[float | None, typer.Option(
        min=0.0, max=180.0, help="How far they turn off the robot's direction, at most, "
                                 "degrees (default 40).")] = None,
) -> None:
    """Render synthetic headset depth frames of the robot in randomised rooms."""
    if lut is not None and not lut.is_file():
        raise UsageError(f"--lut {lut}: no such file")
    if tof not in ("full", "basic"):
        raise UsageError(f"--tof must be full or basic, got {tof!r}")
    over: dict = {"frames_per_sequence": frames_per_sequence, "p_decoy": decoys,
                  "arm": arm.value, "tof": tof, "p_crowded": crowded,
                  "p_look_down": look_down}
    if robot_absent is not None:
        over["p_robot_absent"] = robot_absent
    if look_away is not None:
        over["p_look_away"] = look_away
    if occluders is not None:
        over["p_occluder"] = occluders
    if partial is not None:
        over["p_partial"] = partial
    if partial_aim is not None:
        over["partial_aim_sigma_m"] = partial_aim
    if look_down_pitch is not None:
        if not 0 <= look_down_pitch[0] <= look_down_pitch[1] <= 85:
            raise UsageError(f"--look-down-pitch needs 0 <= min <= max <= 85, got "
                             f"{look_down_pitch}")
        over["look_down_pitch_deg"] = tuple(look_down_pitch)
    if look_down_yaw is not None:
        over["look_down_yaw_deg"] = look_down_yaw
    if distance is not None:
        if not 0 < distance[0] <= distance[1]:
            raise UsageError(f"--distance needs 0 < min <= max, got {distance}")
        over["distance_m"] = tuple(distance)
    for name, key, value in (("--distractors", "n_distractors", distractors),
                             ("--boxes", "n_boxes", boxes), ("--people", "n_people", people),
                             ("--shelves", "n_shelves", shelves), ("--carts", "n_carts", carts)):
        if value is not None:
            if not 0 <= value[0] <= value[1]:
                raise UsageError(f"{name} needs 0 <= min <= max, got {value}")
            over[key] = tuple(value)

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    from robocal.model.synth import SynthConfig, generate

    cfg = SynthConfig(**over)
    with Progress("[progress.description]{task.description}", BarColumn(),
                  MofNCompleteColumn(), "{task.fields[rate]}", TimeRemainingColumn()) as bar:
        task = bar.add_task("rendering", total=frames, rate="")

        def advance(n: int) -> None:
            bar.advance(task, n)
            t = bar.tasks[task]
            if t.elapsed:
                bar.update(task, rate=f"{t.completed / t.elapsed:.1f} frames/s")

        with _refused(FileExistsError, ValueError):  # an existing output, an unknown robot
            summary = generate(out, frames, seed, robot=robot, sensor=sensor.value,
                               workers=workers, cfg=cfg, progress=advance, lut=lut,
                               lens_jitter_deg=lens_jitter_deg)
    typer.echo(f"{summary['frames']} frames in {summary['seconds']:.1f} s "
               f"({summary['frames_per_s']:.1f} frames/s, {workers} workers) -> {out}")
    typer.echo(json.dumps(dataset_stats(out)))


RealSplit = StrEnum("RealSplit", ["train", "heldout", "train-fit", "train-val"])
RealKind = StrEnum("RealKind", ["negatives", "composites"])


@app.command()
def composite(
    out: Annotated[Path, typer.Option(help="Output folder: one new dataset per real file "
                                           "(OUT/tum_fr1_xyz, OUT/hrt1, ...).")],
    real: Annotated[Path, typer.Option(help="The real recordings (../shared/real/README.md).")]
    = Path(__file__).parents[1] / ".." / "shared" / "real",
    split: Annotated[RealSplit, typer.Option(
        help="train, or heldout (frames never to train on; docs/real-data.md); train-fit "
             "and train-val split train once more, to select on real frames.")]
    = RealSplit.train,
    kind: Annotated[RealKind, typer.Option(
        help="negatives: the real frames as robot-free frames; composites: the robot "
             "rendered onto their floors.")] = RealKind.composites,
    per_frame: Annotated[int, typer.Option(min=1, help="Composites: placements per real "
                                                       "frame.")] = 3,
    seed: Annotated[int, typer.Option(help="Random seed: the same seed, identical files.")] = 0,
    robot: Annotated[str, typer.Option(help="Built-in robot profile name or a profile JSON path.")]
    = "husky_iiwa",
    box_in_view: Annotated[float, typer.Option(
        min=0.0, max=1.0, help="Composites: the share of the robot's box (8 corners and centre) "
                               "that must lie in the image (0: any placement with enough "
                               "points in view; 1: the whole box).")] = 0.0,
) -> None:
    """Turn real depth frames into datasets: real negatives, or the robot composited in."""
    if not real.is_dir():
        raise UsageError(f"--real {real}: no such directory")
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a directory")

    from robocal.model.composite import write_composites, write_real_negatives

    # An existing output, an unknown robot, a folder without the real files.
    with _refused(FileExistsError, FileNotFoundError, ValueError):
        if kind is RealKind.negatives:
            summary = write_real_negatives(out, real, split.value, profile=robot)
        else:
            from robocal.model.composite import CompositeConfig

            summary = write_composites(out, real, split.value, per_frame=per_frame, seed=seed,
                                       profile=robot,
                                       cfg=CompositeConfig(min_box_in_view=box_in_view))
    for name, d in summary["datasets"].items():
        typer.echo(f"{name}: {d['frames']} frames -> {d['path']}")
    for name, why in summary["left_out"].items():
        typer.echo(f"{name}: left out ({why})")
    typer.echo(f"{summary['frames']} frames in {summary['seconds']:.1f} s")


@app.command()
def train(
    data: Annotated[list[Path], typer.Option(
        help="Training dataset directory; repeat it to train on several together (their "
             "sensors may differ).")],
    out: Annotated[Path, typer.Option(help="Run directory: checkpoints, metrics, loss curve.")],
    config: Annotated[TrainConfigName, typer.Option(
        help="paper (the seed paper's schedule) or cpu.")] = TrainConfigName.cpu,
    resume: Annotated[bool, typer.Option(help="Go on from OUT/last.pt.")] = False,
    device: Annotated[Device, typer.Option(help="Where to train.")] = Device.auto,
    val: Annotated[list[Path] | None, typer.Option(
        help="Validation dataset (best.pt by its loss); may be repeated.")] = None,
    heading: Annotated[Heading | None, typer.Option(help="Override the heading head.")]
    = None,
    iterations: Annotated[int | None, typer.Option(min=1, help="Override the schedule's "
                                                               "length.")] = None,
    threads: Annotated[int | None, typer.Option(min=1, help="Torch threads (default: all "
                                                            "cores).")] = None,
    max_minutes: Annotated[float | None, typer.Option(help="Stop (and checkpoint) after this.")]
    = None,
    init: Annotated[Path | None, typer.Option(help="Fine-tune: start from these weights.")]
    = None,
    lr: Annotated[float | None, typer.Option(help="Override the learning rate.")] = None,
    time_budget: Annotated[float | None, typer.Option(help="Override the schedule's minutes.")]
    = None,
) -> None:
    """Train the detector on a dataset (Ctrl-C checkpoints; --resume goes on)."""
    # Everything the user gave is checked before the run directory is created.
    for d in data:
        _dataset(d, "--data")
    for v in val or []:
        _dataset(v, "--val")
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a directory")
    dev = _device(device)

    from robocal.model.train import train as run_train

    model_over = {"heading": heading.value} if heading else None
    train_over = {k: v for k, v in {"iterations": iterations, "threads": threads, "lr": lr,
                                    "time_budget_min": time_budget}.items() if v is not None}
    with _refused(FileExistsError, ValueError):  # OUT/last.pt without --resume, no labels
        res = run_train(data, config.value, out, resume=resume, device=dev, val_dir=val or None,
                        max_minutes=max_minutes, model_overrides=model_over,
                        train_overrides=train_over or None, init_from=init)
    typer.echo(f"stopped ({res.stopped}) at iteration {res.iteration}; last: {res.last}"
               + (f", best: {res.best} (val {res.best_val:.4f})" if res.best else ""))


@app.command("eval")
def eval_(
    data: Annotated[list[Path], typer.Option(
        help="Labelled dataset directory; repeat it to pool several (one AP over all).")],
    checkpoint: Annotated[Path | None, typer.Option(help="Default: the shipped weights.")]
    = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the metrics here.")]
    = None,
    device: Annotated[Device, typer.Option(help="Where to run the detector.")] = Device.auto,
    min_points: Annotated[int, typer.Option(help="Robots with fewer points are 'hard'.")] = 100,
    limit: Annotated[int | None, typer.Option(min=1, help="Only the first N frames.")] = None,
    threads: Annotated[int | None, typer.Option(min=1, help="Torch threads (default: all "
                                                            "cores).")] = None,
    verify: Annotated[bool, typer.Option(help="Also refine and verify each detection against "
                                              "the robot's geometric model, as the server "
                                              "does, and report both side by side.")] = True,
    joints: Annotated[bool, typer.Option(help="Give the fit the arm's joint positions the "
                                              "frames record (what a client sends as "
                                              "joints).")] = False,
) -> None:
    """Score the detector, alone and after refinement + verification: AP@0.25/0.5, recall,
    pose and heading errors, heading flips, false positives raw and verified, latency."""
    for d in data:
        _dataset(d, "--data")
    _new_file(json_out, "--json")
    _checkpoint(checkpoint)
    dev = _device(device)

    from rich.progress import Progress

    from robocal.model.evaluate import evaluate, evaluate_fit, write_fit_json, write_json

    if threads:
        import torch

        torch.set_num_threads(threads)
    context = {"data": str(data[0]) if len(data) == 1 else [str(d) for d in data],
               "checkpoint": str(checkpoint or "default")}
    with Progress() as bar:
        total = sum(min(limit or 1 << 62, len(list((d / "frames").glob("*")))) for d in data)
        task = bar.add_task("evaluating", total=total)
        advance = lambda n: bar.advance(task, n)  # noqa: E731
        if verify:
            ev = evaluate_fit(data, checkpoint, device=dev, min_points=min_points, limit=limit,
                              progress=advance, joints=joints)
        else:
            m = evaluate(data, checkpoint, device=dev, min_points=min_points, limit=limit,
                         progress=advance)
    if verify:
        typer.echo(ev.detector.table())
        typer.echo("")
        typer.echo(ev.table())
        if json_out:
            write_fit_json(ev, json_out, **context)
    else:
        typer.echo(m.table())
        if json_out:
            write_json(m, json_out, **context)


@app.command()
def mine(
    data: Annotated[list[Path], typer.Argument(help="Datasets whose robot-free frames to score.")],
    json_out: Annotated[Path, typer.Option("--json", help="Write the scores here.")],
    checkpoint: Annotated[Path | None, typer.Option(help="Default: the shipped weights.")]
    = None,
    device: Annotated[Device, typer.Option(help="Where to run the detector.")] = Device.auto,
) -> None:
    """Score every robot-free frame: where the detector fires without a robot (hard negatives)."""
    for d in data:
        _dataset(d, "dataset")
    _new_file(json_out, "--json")
    _checkpoint(checkpoint)
    dev = _device(device)

    import numpy as np
    from rich.progress import Progress

    from robocal.model.dataset import Dataset
    from robocal.model.mining import mine as run_mine
    from robocal.model.mining import write_scores

    total = sum(len(Dataset(d)) for d in data)
    with Progress() as bar:
        task = bar.add_task("mining", total=total)
        scores = run_mine(checkpoint, data, device=dev, progress=lambda n: bar.advance(task, n))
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
    for d in data:
        _dataset(d, "dataset")
    if hard is not None:
        _file(hard, "--hard")

    from robocal.model.mining import build_mix, read_scores

    # An existing output, datasets that differ, scores that are not `robocal mine`'s.
    with _refused(FileExistsError, ValueError):
        scores = read_scores(hard) if hard else None
        counts = build_mix(out, data, robot_repeats=robot_repeats, hard=scores,
                           hard_threshold=hard_threshold, hard_repeats=hard_repeats)
    typer.echo(json.dumps(counts))


@app.command()
def crops(
    data: Annotated[list[Path], typer.Argument(help="Datasets whose frames to crop.")],
    out: Annotated[Path, typer.Option(help="Directory for the crops (one .npz per dataset).")],
    checkpoint: Annotated[Path | None, typer.Option(help="The first stage (default: the "
                                                         "shipped weights).")] = None,
    passes: Annotated[list[int] | None, typer.Option(
        help="Augmented passes over a dataset: once, or once per dataset in order.")] = None,
    seed: Annotated[int, typer.Option(help="Seeds the augmentation and the jitter.")] = 0,
    jitter_boxes: Annotated[int, typer.Option(
        min=0, help="Jittered true boxes per robot per pass.")] = 2,
    any_yaw: Annotated[float, typer.Option(
        min=0.0, max=1.0, help="Share of the jittered boxes given any heading (version 3: 0; "
                               "version 4: 0.3).")] = 0.0,
    points: Annotated[int, typer.Option(
        min=0, help="Points per crop (0: the checkpoint's roi_points, 512 in versions 3 to 5; "
                    "a head trained on these crops runs with as many).")] = 0,
) -> None:
    """Crop every frame's first-stage proposals (and jittered true boxes) for train-roi."""
    for d in data:
        _dataset(d, "dataset")
    _checkpoint(checkpoint)
    n_pass = list(passes or [1])
    if len(n_pass) == 1:
        n_pass = n_pass * len(data)
    if len(n_pass) != len(data) or min(n_pass) < 1:
        raise UsageError(f"--passes: one count >= 1, or one per dataset ({len(data)})")

    from rich.progress import Progress

    from robocal.model.dataset import Dataset
    from robocal.model.roi_train import CropConfig, build_crops

    total = sum(len(Dataset(d)) * k for d, k in zip(data, n_pass, strict=True))
    with Progress() as bar:
        task = bar.add_task("cropping", total=total)
        ccfg = CropConfig(seed=seed, jitter_boxes=jitter_boxes, any_yaw_prob=any_yaw,
                          points=points)
        with _refused(ValueError):  # an existing crops file made with other settings
            files = build_crops(data, checkpoint, out, passes=n_pass, ccfg=ccfg,
                                progress=lambda n: bar.advance(task, n))
    for f in files:
        typer.echo(str(f))


@app.command("train-roi")
def train_roi(
    crops_dir: Annotated[list[Path], typer.Argument(help="Crops from `robocal crops` (files "
                                                         "or directories).")],
    out: Annotated[Path, typer.Option(help="Run directory: best.pt, last.pt, metrics.jsonl.")],
    checkpoint: Annotated[Path | None, typer.Option(help="The first stage the crops came "
                                                         "from (default: shipped).")] = None,
    time_budget: Annotated[float, typer.Option(min=0.01, help="Minutes of training.")] = 30.0,
    lr: Annotated[float, typer.Option(help="Adam's learning rate.")] = 2e-3,
    batch_size: Annotated[int, typer.Option(min=2, help="Crops per step.")] = 128,
    threads: Annotated[int | None, typer.Option(min=1, help="Torch threads.")] = None,
    groups: Annotated[int, typer.Option(
        min=0, help="A new head's local-feature groups per crop (0: a plain PointNet, "
                    "version 3; version 4: 64).")] = 0,
    heading_bins: Annotated[int, typer.Option(
        min=0, help="A new head's heading: 0 regresses (cos d, sin d) of the correction d "
                    "(versions 3 to 5); H >= 2 classifies d into H bins plus a residual.")] = 0,
    points: Annotated[int, typer.Option(
        min=0, help="Points a new head draws per crop (0: all the crops hold; fewer: the "
                    "first of each crop's, as a crop of that many would draw).")] = 0,
    resample_points: Annotated[bool, typer.Option(
        "--resample-points", help="With --points fewer than the crops hold: each step draws "
                                  "them at random among a crop's points, not its first.")
    ] = False,
    mirror: Annotated[float, typer.Option(
        min=0.0, max=1.0, help="Share of crops mirrored left to right in the proposal's "
                               "frame, their truth with them.")] = 0.0,
    floor_cut: Annotated[float, typer.Option(
        min=0.0, help="A new head's crops leave out the points within this many metres of "
                      "the floor (0: keep them, versions 3 to 7).")] = 0.0,
    cut: Annotated[float, typer.Option(
        min=0.0, max=1.0, help="Share of crops cut by a random plane before their points "
                               "are drawn (the image's edge or a nearer surface hiding part "
                               "of the robot); each keeps 25-100 % of its points.")] = 0.0,
) -> None:
    """Train the detector's second stage on crops; writes the first stage plus the head."""
    if heading_bins == 1:
        raise UsageError("--heading-bins 1: 0 (direct) or at least 2 bins")
    for c in crops_dir:
        if not c.exists():
            raise UsageError(f"crops {c}: no such file or directory")
    _checkpoint(checkpoint)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a directory")

    from robocal.model.detector import DEFAULT_WEIGHTS
    from robocal.model.roi_train import RoiTrainConfig
    from robocal.model.roi_train import train_roi as run

    rcfg = RoiTrainConfig(time_budget_min=time_budget, lr=lr, batch_size=batch_size,
                          threads=threads, roi_groups=groups, roi_heading_bins=heading_bins,
                          points=points, resample=resample_points, mirror_prob=mirror,
                          roi_floor_cut=floor_cut, cut_prob=cut)
    with _refused(ValueError):  # no crops in the files
        best = run(crops_dir, checkpoint or DEFAULT_WEIGHTS, out, rcfg, log=typer.echo)
    typer.echo(f"best: {best}")


@app.command()
def export(
    checkpoint: Annotated[Path, typer.Argument(help="A training checkpoint (best.pt).")],
    out: Annotated[Path, typer.Argument(help="Where to write the inference-only weights.")],
    roi_turns: Annotated[int | None, typer.Option(
        min=1, help="Heading hypotheses per proposal in the second stage (default: the "
                    "checkpoint's; version 4 ships 1).")] = None,
    roi_points: Annotated[int | None, typer.Option(
        min=1, help="Points the first head's crop draws, and the second's where it has no "
                    "roi2_points of its own (default: the checkpoint's).")] = None,
    roi2_points: Annotated[int | None, typer.Option(
        min=1, help="Points the second head's crop draws (default: the checkpoint's).")] = None,
    roi_heading_score: Annotated[float | None, typer.Option(
        min=0.0, help="The score times the first head's heading certainty to this power "
                      "(a heading-bins head only; 0: not at all).")] = None,
    roi_draws: Annotated[int | None, typer.Option(
        min=1, help="Draws of each crop's points the first head judges, its outputs "
                    "averaged (default: the checkpoint's; 1 through version 7).")] = None,
    roi_mirror: Annotated[bool | None, typer.Option(
        "--roi-mirror/--no-roi-mirror", help="Also judge each draw mirrored through the "
        "box's x-z plane (default: the checkpoint's; off through version 7).")] = None,
    then: Annotated[Path | None, typer.Option(
        help="A checkpoint on the same first stage whose head runs after this one's, once, "
             "on its boxes (a cascade: version 4 is v4's head, then version 3's).")] = None,
    heads_from: Annotated[Path | None, typer.Option(
        help="Weights whose second stage (heads) goes on this first stage: a first stage "
             "retrained under heads trained before it.")] = None,
    no_heads: Annotated[bool, typer.Option(
        "--no-heads", help="Write the first stage alone, without its heads: what a new head "
                           "trains on (robocal train-roi).")] = False,
) -> None:
    """Strip a training checkpoint to inference weights (what model/weights/ ships)."""
    from robocal.model.checkpoint import export_weights  # UsageError for a bad checkpoint

    inference = {k: v for k, v in (("roi_turns", roi_turns), ("roi_points", roi_points),
                                   ("roi2_points", roi2_points),
                                   ("roi_heading_score", roi_heading_score),
                                   ("roi_draws", roi_draws), ("roi_mirror", roi_mirror))
                 if v is not None}
    path = export_weights(checkpoint, out, inference, then=then, heads_from=heads_from,
                          no_heads=no_heads)
    typer.echo(f"{path} ({path.stat().st_size / 1e6:.1f} MB)")


# -- the server and its clients ---------------------------------------------------------------


@app.command()
def serve(
    host: Annotated[str | None, typer.Option(
        help="Address to bind.", envvar="ROBOCAL_HOST", show_envvar=True,
        show_default="127.0.0.1")] = None,
    port: Annotated[int | None, typer.Option(
        min=0, max=65535, help="Port.", envvar="ROBOCAL_PORT", show_envvar=True,
        show_default="8000")] = None,
    checkpoint: Annotated[Path | None, typer.Option(
        help="Detector checkpoint.", envvar="ROBOCAL_CHECKPOINT", show_envvar=True,
        show_default="the shipped weights")] = None,
    device: Annotated[Device | None, typer.Option(
        help="Where the detector runs.", envvar="ROBOCAL_DEVICE", show_envvar=True,
        show_default="auto")] = None,
    token: Annotated[str | None, typer.Option(
        help="Bearer token clients must send.", envvar="ROBOCAL_TOKEN", show_envvar=True,
        show_default="none: no authentication")] = None,
    record: Annotated[Path | None, typer.Option(
        "--record", help="Write every frame and its detection (a proposed label) into this "
                         "dataset directory.", envvar="ROBOCAL_RECORD_DIR", show_envvar=True,
        show_default="no recording")] = None,
    log_level: Annotated[LogLevel | None, typer.Option(
        help="Log level.", envvar="ROBOCAL_LOG_LEVEL", show_envvar=True,
        show_default="info")] = None,
) -> None:
    """Serve the detector and calibration over HTTP and WebSocket (PROTOCOL.md v1).

    Every setting is also a ROBOCAL_* environment variable (server/settings.py: limits,
    batching, calibration tolerances, more than these options); an option given here wins
    over the environment.
    """
    from pydantic import ValidationError

    from robocal.server.settings import Settings

    given = dict(host=host, port=port, checkpoint=checkpoint, token=token, record_dir=record,
                 device=device.value if device else None,
                 log_level=log_level.value if log_level else None)
    try:
        settings = Settings(**{k: v for k, v in given.items() if v is not None})
    except ValidationError as e:
        raise UsageError("; ".join(f"ROBOCAL_{'_'.join(map(str, err['loc'])).upper()}: "
                                   f"{err['msg']}" for err in e.errors())) from e
    from robocal.server.serve import run

    # run() checks the port, the checkpoint and --record before it loads anything
    # (server/serve.py, preflight); what it finds wrong is a UsageError, as here.
    raise typer.Exit(run(settings))


def _console():
    """The rich Console of sim, load and demo (rich imported lazily, as every command does)."""
    from rich.console import Console

    # Not a terminal (CI, a pipe): wide enough for one table row per line.
    return Console() if sys.stdout.isatty() else Console(width=140)


URL_HELP = "The server's stream, ws://HOST:PORT/v1/stream (or wss://)."


@app.command()
def sim(
    url: Annotated[str, typer.Option(help=URL_HELP)],
    token: Annotated[str | None, typer.Option(help="Bearer token, if the server wants one.")]
    = None,
    fps: Annotated[float | None, typer.Option(min=0.1, help="Frames per second (default: the "
                                                            "sensor's: 5 long throw, 45 "
                                                            "AHAT).")] = None,
    frames: Annotated[int | None, typer.Option(min=1, help="Frames to send (default: 60 "
                                                           "live, all of a dataset).")] = None,
    codec: Annotated[Codec, typer.Option(help="Depth codec, or points (a float32 cloud).")]
    = Codec.rvl,
    dataset: Annotated[Path | None, typer.Option(help="Replay this dataset instead of "
                                                      "rendering live.")] = None,
    sensor: Annotated[SensorPreset, typer.Option(help="Live: the sensor preset.")]
    = SensorPreset.hl2_longthrow,
    seed: Annotated[int, typer.Option(help="Live: the session's room and walk.")] = 0,
    arm: Annotated[LiveArm, typer.Option(help="Live: the arm at work (holding, moving to "
                                              "poses within its limits) or held in the "
                                              "transport pose.")] = LiveArm.working,
    joints: Annotated[bool, typer.Option(help="Live: send the arm's joint positions with "
                                              "each frame (PROTOCOL.md joints).")] = True,
    plot: Annotated[Path | None, typer.Option(help="Save error and latency per frame "
                                                   "(PNG).")] = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the summary here.")]
    = None,
) -> None:
    """Play a simulated headset session against a server; errors against the truth, live.
    Exit 1 on errors or when the fused calibration is judged FAIL."""
    _ws_url(url)
    if dataset is not None:
        _dataset(dataset, "--dataset")
    _new_file(json_out, "--json")

    from robocal.client_sim.sim import SimOptions, run_sim

    opts = SimOptions(url=url, token=token, fps=fps, frames=frames, codec=codec.value,
                      dataset=dataset, sensor=sensor.value, seed=seed, plot=plot,
                      json_out=json_out, arm_working=arm is LiveArm.working,
                      send_joints=joints)
    raise typer.Exit(run_sim(opts, _console()))


class RobotKind(StrEnum):
    ros1 = "ros1"
    none = "none"


@app.command()
def relay(
    hl2ss: Annotated[str, typer.Option(help="The HoloLens running the hl2ss app (host or IP).",
                                       envvar="ROBOCAL_HL2SS_HOST", show_envvar=True)],
    url: Annotated[str, typer.Option(help=URL_HELP, envvar="ROBOCAL_URL", show_envvar=True)],
    token: Annotated[str | None, typer.Option(help="Bearer token, if the server wants one.",
                                              envvar="ROBOCAL_TOKEN", show_envvar=True)] = None,
    robot: Annotated[RobotKind, typer.Option(help="Where T_map_base comes from and the "
                                                  "calibration goes: ros1 (tf) or none.")]
    = RobotKind.ros1,
    clock_offset: Annotated[float, typer.Option(
        help="Seconds the robot's clock is ahead of the headset's UTC (0 when both are "
             "NTP-synced).", envvar="ROBOCAL_CLOCK_OFFSET_S", show_envvar=True)] = 0.0,
    max_wait: Annotated[float, typer.Option(min=0.0, help="Seconds to wait for the robot's "
                                                          "pose after a frame's time.")] = 0.3,
    hl2ss_port: Annotated[int, typer.Option(min=1, max=65535, help="hl2ss long-throw port.")]
    = 3805,
    rc_port: Annotated[int, typer.Option(min=1, max=65535, help="hl2ss remote-configuration "
                                                                "port (UTC offset).")] = 3809,
    codec: Annotated[Codec, typer.Option(help="Depth codec towards the server.")] = Codec.rvl,
    frames: Annotated[int | None, typer.Option(min=1, help="Stop after this many headset "
                                                           "frames (default: run on).")] = None,
    map_frame: Annotated[str, typer.Option(help="ros1: the map frame.")] = "map",
    base_frame: Annotated[str, typer.Option(help="ros1: the robot's base frame.")]
    = "base_footprint",
    world_frame: Annotated[str, typer.Option(help="ros1: the tf child frame published for "
                                                  "the headset's world.")] = "hololens_world",
) -> None:
    """Relay a HoloLens 2 (hl2ss long-throw depth + pose) to a server, with the robot's pose
    from ROS tf at each frame's time; publish the fused calibration back as a tf."""
    _ws_url(url)
    if codec.value == "points":
        raise UsageError("--codec points: the relay sends depth; choose a depth codec")

    from robocal.relay.relay import Relay, RelayConfig

    link = None
    if robot is RobotKind.ros1:
        from robocal.relay.ros1 import Ros1Link

        with _refused(OSError):
            link = Ros1Link(map_frame=map_frame, base_frame=base_frame, world_frame=world_frame)
    cfg = RelayConfig(hl2ss_host=hl2ss, hl2ss_port=hl2ss_port, rc_port=rc_port,
                      server_url=url, token=token, codec=codec.value,
                      clock_offset_s=clock_offset, max_wait_s=max_wait, max_frames=frames)
    tty = sys.stderr.isatty()

    def show(stats) -> None:  # noqa: ANN001
        line = f"session {stats.session or '-'}  {stats.line()}"
        typer.echo(("\r" + line + "\x1b[K") if tty else line, err=True, nl=not tty)

    r = Relay(cfg, link, on_status=show)
    try:
        r.run()
    except KeyboardInterrupt:
        r.stop()
    finally:
        if tty:
            typer.echo("", err=True)
        if link is not None:
            link.close()


@app.command()
def load(
    url: Annotated[str, typer.Option(help=URL_HELP)],
    clients: Annotated[int, typer.Option(min=1, help="Concurrent sessions.")] = 8,
    duration: Annotated[float, typer.Option(min=0.1, help="Seconds each session sends.")]
    = 30.0,
    fps: Annotated[float | None, typer.Option(min=0.1, help="Frames per second per session "
                                                            "(default: the sensor's).")] = None,
    codec: Annotated[Codec, typer.Option(help="Depth codec, or points (a float32 cloud).")]
    = Codec.rvl,
    token: Annotated[str | None, typer.Option(help="Bearer token.")] = None,
    dataset: Annotated[Path | None, typer.Option(help="Send this dataset's frames "
                                                      "(default: render 10).")] = None,
    sensor: Annotated[SensorPreset, typer.Option(help="Sensor preset of rendered frames.")]
    = SensorPreset.hl2_longthrow,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the report here.")]
    = None,
) -> None:
    """Load-test a server: N sessions; latency percentiles, throughput, drops, live progress;
    exit 1 on errors."""
    _ws_url(url)
    if dataset is not None:
        _dataset(dataset, "--dataset")
    _new_file(json_out, "--json")

    from robocal.client_sim.load import LoadOptions, ProgressLine, report_table, run_load

    console = _console()
    opts = LoadOptions(url=url, clients=clients, duration_s=duration, fps=fps,
                       codec=codec.value, token=token, dataset=dataset, sensor=sensor.value)
    console.print(f"robocal load: preparing {opts.frames} frames "
                  f"({'from ' + str(dataset) if dataset else 'rendering ' + sensor.value}), "
                  f"then {clients} sessions for {duration:g} s -> {url}")
    with ProgressLine(console) as progress:
        report = run_load(opts, progress=progress.update)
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
    _checkpoint(checkpoint)

    from robocal.client_sim.demo import DemoOptions, run_demo

    given = {k: v for k, v in {"frames": frames, "seed": seed}.items() if v is not None}
    raise typer.Exit(run_demo(DemoOptions(checkpoint=checkpoint, plot=plot, **given),
                              _console()))


# -- labeling ---------------------------------------------------------------------------------


@app.command()
def label(
    data: Annotated[Path, typer.Argument(help="Dataset directory (robocal synth, serve "
                                              "--record).")],
    port: Annotated[int, typer.Option(min=0, max=65535, help="Port of the page.")] = 8001,
    host: Annotated[str, typer.Option(help="Address to bind (no authentication: keep it "
                                           "on loopback).")] = "127.0.0.1",
    checkpoint: Annotated[Path | None, typer.Option(help="Detector for pre-labels (a box to "
                                                         "accept with Enter).")] = None,
    device: Annotated[Device, typer.Option(help="Pre-label device.")] = Device.cpu,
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
        raise UsageError("--frame and --corners go together")
    _dataset(data, "DATA")
    if checkpoint is not None and not checkpoint.is_file():
        raise UsageError(f"--checkpoint {checkpoint}: checkpoint not found")
    if frame is not None:
        from robocal.labeler.cli import dumps, headless

        # Corners that are not 9 numbers, an unknown frame, clicks on a line.
        with _refused(KeyError, ValueError):
            box = headless(data, frame, corners, front, flip, dry_run, max_height)
        typer.echo(dumps(box))
        return
    from robocal.ports import check_port_free

    check_port_free(host, port)  # before the dataset and the detector load
    from robocal.labeler.serve import make_app, run

    with _refused(FileNotFoundError, ValueError):
        app_ = make_app(data, checkpoint, device=_device(device), max_height_m=max_height)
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
    app(prog_name="robocal")  # Commands.main exits with the command's code


if __name__ == "__main__":
    main()
