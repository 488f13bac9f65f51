"""The training command's arguments, shared by `rmbp train-mvdesc` and `python -m mvdesc`."""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["add_train_arguments", "run_train"]


def _frames(text: str) -> range:
    try:
        parts = [int(part) for part in text.split(":")]
        if len(parts) not in (2, 3):
            raise ValueError
    except ValueError:
        raise argparse.ArgumentTypeError(f"--frames: expected START:STOP or START:STOP:STEP (e.g. 0:600), got {text!r}") from None
    start, stop, step = (*parts, 1) if len(parts) == 2 else parts
    if start < 0 or stop <= start or step < 1:
        raise argparse.ArgumentTypeError(f"--frames: expected 0 <= START < STOP and STEP >= 1, got {text!r}")
    return range(start, stop, step)


# The benchmark's held-out frames (`rmbp bench` evaluates MVDesc on 7-Scenes redkitchen frames
# 600-999, `rmbp_rs.bench.cases.DEFAULT_DATA`; this package does not import rmbp_rs). Weights
# trained on them would make every descriptor figure of that benchmark a training-data figure.
EVALUATION_SEQUENCE, EVALUATION_FRAMES = "7scenes-redkitchen", range(600, 1000)


def _evaluation_frames_used(data: str, frames: range) -> range | None:
    """The benchmark's held-out frames among `frames` of `data`, or None. A folder of links (or
    copies' links) to the evaluation sequence's frames counts too: each frame's depth image is
    followed to its file, whose folder and number are what the guard compares."""
    folder = Path(data)
    used = []
    for frame_id in frames:
        depth = (folder / f"frame-{frame_id:06d}.depth.png").resolve()
        number = depth.name.split(".")[0].removeprefix("frame-")
        source_id = int(number) if number.isdigit() else frame_id
        if depth.parent.name == EVALUATION_SEQUENCE and source_id in EVALUATION_FRAMES:
            used.append(source_id)
        elif folder.resolve().name == EVALUATION_SEQUENCE and frame_id in EVALUATION_FRAMES:
            # The folder itself is the sequence, whatever its frames link to (a content store).
            used.append(frame_id)
    return range(min(used), max(used) + 1) if used else None


def _outputs(out: Path, keep_at: list[int] | tuple[int, ...]) -> list[Path]:
    """The files a training run writes for `--out OUT.pt`: the weights, the checkpoint, the curve,
    the record (OUT.json), and per --keep-at step its weights and record."""
    paths = [out, out.with_name(out.name + ".ckpt"), out.with_name(out.stem + ".curve.png"), out.with_name(out.stem + ".json")]
    for step in keep_at:
        kept = out.with_name(f"{out.stem}@{step}{out.suffix}")
        paths += [kept, kept.with_name(kept.stem + ".json")]
    return paths


def _inside(path: Path, folder: Path) -> bool:
    """Whether `path` (existing or not) lies inside `folder`, links resolved."""
    try:
        path.resolve().relative_to(folder.resolve())
    except ValueError:
        return False
    return True


def add_train_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    from mvdesc.settings import TrainSettings

    d = TrainSettings()
    parser.add_argument("--data", required=True, help="a posed RGB-D sequence folder (7-Scenes layout)")
    parser.add_argument("--frames", type=_frames, required=True, help="START:STOP[:STEP], the frames to train on (every STEP-th: a smaller copy to carry)")
    parser.add_argument("--out", required=True, help="the weights file to write (.pt); beside it OUT.ckpt (w.pt.ckpt for w.pt), w.curve.png and w.json")
    parser.add_argument("--dim", type=int, default=32, choices=(32, 128), help="descriptor dimension")
    parser.add_argument(
        "--tower", default="auto", choices=("auto", "light", "tfeat", "matchnet"),
        help="light: TFeat-sized on 32x32 views (for the CPU); tfeat: TFeat's own feature network (per-patch "
        "normalisation, tanh; --init-tower loads its weights); matchnet: the paper's on 64x64; auto (default): matchnet "
        "with --device cuda, light on the CPU",
    )  # fmt: skip
    parser.add_argument("--init-tower", default=None, help="with --tower tfeat: a TFeat state dict (e.g. tfeat/tfeat-liberty.params) to start the tower from")
    parser.add_argument("--fusion", default="frn", choices=("frn", "pool"), help="Fuseption-ResNet or view pooling alone")
    parser.add_argument("--views", type=int, default=3, help="views per keypoint (1 = single-view)")
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    parser.add_argument("--resume", action="store_true", help="continue from OUT.ckpt")
    parser.add_argument("--steps", type=int, default=d.steps)
    parser.add_argument("--batch", type=int, default=d.batch)
    parser.add_argument("--optimizer", default=d.optimizer, choices=("sgd", "adam"))
    parser.add_argument("--lr", type=float, default=d.lr)
    parser.add_argument("--weight-decay", type=float, default=d.weight_decay)
    parser.add_argument("--epoch-steps", type=int, default=d.epoch_steps, help="steps per epoch (the lr drops 30%% after each)")
    parser.add_argument("--checkpoint-every", type=int, default=d.checkpoint_every)
    parser.add_argument("--max-minutes", type=float, default=None, help="stop (and save) after this much training time")
    parser.add_argument("--keep-at", type=int, nargs="*", default=(), help="steps at which to keep a copy of the weights as OUT@STEP.pt")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--seed", type=int, default=d.seed)
    parser.add_argument(
        "--points-per-ref", type=int, default=d.points_per_ref,
        help="points drawn from each reference frame's depth (every 5th frame loaded) to make tracks",
    )  # fmt: skip
    parser.add_argument("--support-radius", type=float, default=0.12, help="patch half-side at the point, metres")
    parser.add_argument(
        "--orientation", default="centroid", choices=("centroid", "upright"),
        help="centroid: each patch turned to its intensity centroid (rotation-invariant); upright: the image's own up "
        "(cameras that do not roll far between scans)",
    )  # fmt: skip
    parser.add_argument("--blur", type=float, default=d.blur, help="augmentation: blur each view by a Gaussian of sigma U(0, BLUR) patch pixels (0: none)")
    parser.add_argument(
        "--pixel-jitter", type=float, default=d.pixel_jitter, metavar="PX",
        help="augmentation: move each view's patch centre by U(-PX, PX) image pixels in x and y",
    )  # fmt: skip
    parser.add_argument(
        "--negative-radius", type=float, default=d.negative_radius,
        help="metres: points closer than this are never each other's negatives (the spatial neighbours lie beyond it)",
    )  # fmt: skip
    parser.add_argument(
        "--whiten-pairs", type=int, default=d.whiten_pairs,
        help="positive training pairs that fit the output's learned whitening when the run ends (0: none)",
    )  # fmt: skip
    parser.add_argument(
        "--whiten-only", action="store_true",
        help="train nothing: write --out as the --init weights plus a learned whitening fitted on these frames' training tracks",
    )  # fmt: skip
    parser.add_argument("--init", default=None, help="an MVDesc weights file of the same model to start from (e.g. to continue a run under new patch settings)")
    parser.add_argument(
        "--allow-evaluation-frames", action="store_true",
        help="allow frames 600-999 of 7scenes-redkitchen, which the benchmark holds out for evaluation",
    )  # fmt: skip
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def run_train(args: argparse.Namespace) -> int:
    import sys

    from mvdesc.model import ModelSpec
    from mvdesc.patches import PatchSettings
    from mvdesc.settings import TrainSettings
    from mvdesc.training import train

    if args.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            print("error: --device cuda: torch sees no CUDA device here; use --device cpu", file=sys.stderr)
            return 2
    if not Path(args.data).is_dir():
        print(f"error: --data: no such folder {args.data!r}", file=sys.stderr)
        return 2
    held_out = _evaluation_frames_used(args.data, args.frames)
    if held_out is not None and not args.allow_evaluation_frames:
        print(
            f"error: --frames: frames {held_out.start}-{held_out.stop - 1} of {EVALUATION_SEQUENCE} are the benchmark's held-out "
            f"frames (`rmbp bench` evaluates MVDesc on {EVALUATION_FRAMES.start}-{EVALUATION_FRAMES.stop - 1}); train on 0:600, "
            "or pass --allow-evaluation-frames for weights that will not be benchmarked on them",
            file=sys.stderr,
        )
        return 2
    if Path(args.out).suffix != ".pt":
        print(f"error: --out: expected a weights file name ending in .pt (its record is written beside it as .json), got {args.out!r}", file=sys.stderr)
        return 2
    out = Path(args.out)
    if _inside(out, Path(args.data)):
        print(f"error: --out: {args.out!r} lies inside the --data folder {args.data!r}; write the weights elsewhere", file=sys.stderr)
        return 2
    bad_keep = [s for s in args.keep_at if not 1 <= s <= args.steps]
    if bad_keep:
        print(f"error: --keep-at: expected steps in 1..{args.steps} (--steps), got {bad_keep}", file=sys.stderr)
        return 2
    if not args.resume:
        # Every file the run writes, checked before any work: nothing of the user's is replaced.
        existing = [str(path) for path in _outputs(out, args.keep_at) if path.exists()]
        if existing:
            print(
                f"error: --out: {existing[0]!r} exists; pass --resume to continue its run, or choose another --out (nothing is overwritten)",
                file=sys.stderr,
            )
            return 2
    try:
        tower = args.tower if args.tower != "auto" else ("matchnet" if args.device == "cuda" else "light")
        spec = ModelSpec(dim=args.dim, tower=tower, fusion=args.fusion, views=args.views)  # type: ignore[arg-type]
        settings = TrainSettings(
            steps=args.steps, batch=args.batch, optimizer=args.optimizer, lr=args.lr, weight_decay=args.weight_decay,
            epoch_steps=args.epoch_steps, checkpoint_every=args.checkpoint_every, max_minutes=args.max_minutes,
            threads=args.threads, seed=args.seed, keep_at=tuple(args.keep_at), init_tower=args.init_tower,
            init_weights=args.init, points_per_ref=args.points_per_ref, blur=args.blur, pixel_jitter=args.pixel_jitter, whiten_pairs=args.whiten_pairs,
            negative_radius=args.negative_radius,
        )  # fmt: skip
        # The settings are valid; fail now, not after the first checkpoint interval, when --out
        # cannot be written (its folder is created only here, so a refused command leaves none).
        import tempfile

        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            tempfile.TemporaryFile(dir=out.parent).close()
        except OSError as error:
            print(f"error: --out: cannot write in {str(out.parent)!r}: {error}", file=sys.stderr)
            return 2
        if args.whiten_only:
            if args.init is None or args.resume:
                print("error: --whiten-only: give the weights to whiten as --init (and no --resume)", file=sys.stderr)
                return 2
            from mvdesc.training import whiten_weights

            whiten_weights(args.init, args.data, args.frames, out, settings, device=args.device)
            return 0
        train(
            args.data, args.frames, out, spec, settings, PatchSettings(support_radius=args.support_radius, orient=args.orientation == "centroid"),
            device=args.device, resume=args.resume, progress=not args.quiet,
        )  # fmt: skip
    except (ValueError, FileNotFoundError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except OSError as error:  # e.g. --out in a folder that cannot be written
        print(f"error: --out: cannot write {str(out)!r} or its checkpoint: {error}", file=sys.stderr)
        return 2
    return 0
