"""The ``calidet`` command. Subcommands import their stack lazily, so ``serve`` never loads torch."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path

from detector.cliargs import non_negative_int, pixels_per_metre, positive_int

Handler = Callable[[argparse.Namespace], int]


def _simulate(args: argparse.Namespace) -> int:
    from detector.sim.generate import generate_dataset

    overrides = {}
    for item in args.set or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set {item!r}: expected FIELD=VALUE")
        overrides[key.strip()] = value.strip()
    counts = generate_dataset(
        args.profile, args.frames, args.seed, args.out, workers=args.workers, overrides=overrides
    )
    print(
        json.dumps(
            {"out": str(args.out), "frames": len(counts), "mean_points": sum(counts) / max(len(counts), 1)}
        )
    )
    return 0


def _load_frame(args: argparse.Namespace):
    """A frame from a KITTI root, or straight from the simulator."""
    if args.kitti_root:
        from detector.kitti import KittiDataset

        f = KittiDataset(args.kitti_root).read(args.frame)
        return f.points, f.boxes, [o.type for o in f.objects], f.objects
    from detector.sim.generate import simulate_frame

    sf = simulate_frame(args.profile, args.seed, int(args.frame))
    return sf.scan.points, sf.boxes, [o.type for o in sf.labels], sf.labels


def _show(args: argparse.Namespace) -> int:
    from detector.render import save_bev

    points, boxes, classes, objects = _load_frame(args)
    keep = [i for i, o in enumerate(objects) if not o.is_dontcare]
    out = save_bev(args.out, points, boxes[keep], [classes[i] for i in keep], pixels_per_metre=args.scale)
    print(out)
    return 0


def _inspect(args: argparse.Namespace) -> int:
    from detector.boxes import count_points_in_boxes
    from detector.kitti import DIFFICULTY_NAMES

    points, boxes, classes, objects = _load_frame(args)
    counts = count_points_in_boxes(points, boxes) if len(boxes) else []
    rows = []
    for obj, box, n in zip(objects, boxes, counts, strict=True):
        d = obj.difficulty()
        dontcare = obj.is_dontcare  # a 2D image region only: its 3D fields are KITTI's -1000 placeholders
        rows.append(
            {
                "class": obj.type,
                "box": None if dontcare else [round(float(v), 4) for v in box],
                "bbox_2d": [round(float(v), 2) for v in obj.bbox],
                "points_inside": None if dontcare else int(n),
                "difficulty": DIFFICULTY_NAMES[d] if d >= 0 else None,
                "truncated": obj.truncated,
                "occluded": obj.occluded,
            }
        )
    report = {"frame": str(args.frame), "points": int(len(points)), "objects": rows}
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(f"frame {report['frame']}: {report['points']} points, {len(rows)} objects")
        for r in rows:
            if r["box"] is None:
                print(f"  {r['class']:<11} image region {r['bbox_2d']} (ignored in evaluation)")
            else:
                print(
                    f"  {r['class']:<11} {r['box']} points={r['points_inside']} difficulty={r['difficulty']}"
                )
    return 0


def _frame_source(p: argparse.ArgumentParser) -> None:
    p.add_argument("--kitti-root", type=Path, help="a KITTI object dataset root (else: simulate)")
    p.add_argument("--frame", required=True, help="frame id (KITTI) or index (simulator)")
    p.add_argument("--profile", default="kitti64", help="simulated world when no --kitti-root (kitti64)")
    p.add_argument("--seed", type=int, default=0, help="simulator seed (default 0)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="calidet", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("simulate", help="write a synthetic KITTI-format dataset")
    p.add_argument("--profile", required=True, choices=["kitti64", "nuscenes32"], help="sensor and city")
    p.add_argument(
        "--frames", type=positive_int, required=True, help="frames to write (an interrupted run resumes)"
    )
    p.add_argument("--seed", type=non_negative_int, default=0, help="world seed: same seed, same dataset")
    p.add_argument("--out", type=Path, required=True, help="dataset root (KITTI layout)")
    p.add_argument("--workers", type=positive_int, default=None, help="processes (default: all cores)")
    p.add_argument(
        "--set",
        action="append",
        metavar="FIELD=VALUE",
        help="a profile field for this world, as a Python literal, e.g. --set glass_transmit=0 --set "
        "building_setback='(0.5, 6.0)' (repeatable; the world's README.txt records them)",
    )
    p.set_defaults(func=_simulate)

    p = sub.add_parser("show", help="render a frame in bird's-eye view to a PNG")
    _frame_source(p)
    p.add_argument("--out", type=Path, required=True, help="PNG to write")
    p.add_argument("--scale", type=pixels_per_metre, default=8.0, help="pixels per metre (1 to 40)")
    p.set_defaults(func=_show)

    p = sub.add_parser("inspect", help="print a frame's objects, boxes, point counts and difficulty")
    _frame_source(p)
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=_inspect)

    for register in _EXTENSIONS:
        register(sub)
    return parser


def _register_calibrate(sub: argparse._SubParsersAction) -> None:
    from calibrators.cli import register

    register(sub)


def _register_training(sub: argparse._SubParsersAction) -> None:
    from training.cli import register

    register(sub)


def _register_evaluation(sub: argparse._SubParsersAction) -> None:
    from evaluation.cli import register

    register(sub)


def _register_reproduce(sub: argparse._SubParsersAction) -> None:
    from reproduce.cli import register

    register(sub)


def _register_serve(sub: argparse._SubParsersAction) -> None:
    from service.cli import register

    register(sub)


def _register_realism(sub: argparse._SubParsersAction) -> None:
    from detector.sim.realism import register

    register(sub)


def _register_detect(sub: argparse._SubParsersAction) -> None:
    from .bag import register

    register(sub)


# Each stage adds its subcommands; none imports torch or the service stack at parse time.
_EXTENSIONS: list[Callable[[argparse._SubParsersAction], None]] = [
    _register_calibrate,
    _register_training,
    _register_evaluation,
    _register_reproduce,
    _register_serve,
    _register_realism,
    _register_detect,
]


# The optional packages a subcommand may need, by import name, and the extra of pyproject.toml that
# brings each (``make serve`` builds a torch-free environment: the training commands are not in it).
EXTRA_OF_MODULE: dict[str, str] = {
    "torch": "train",
    "onnx": "train",
    **dict.fromkeys(
        ("fastapi", "fastapi_offline", "uvicorn", "pydantic_settings", "onnxruntime", "multipart"), "serve"
    ),
    **dict.fromkeys(("prometheus_client", "pypcd4", "rosbags", "httpx", "orjson"), "serve"),
    "psycopg": "postgres",
}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as exc:
        print(f"calidet {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a path the command cannot use: a file where a folder goes, no permission
        where = f": {exc.filename}" if exc.filename else ""
        print(f"calidet {args.command}: error: {exc.strerror or exc}{where}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:  # an optional dependency this environment was built without
        extra = EXTRA_OF_MODULE.get((exc.name or "").partition(".")[0])
        if extra is None:
            raise
        print(
            f"calidet {args.command}: error: it needs the {exc.name!r} package, which this environment "
            f"lacks: install the {extra!r} extra (pip install -e '.[{extra}]'; make test's .venv has "
            "serve, train and dev)",
            file=sys.stderr,
        )
        return 2
    except Exception as exc:
        if not is_input_error(exc):
            raise
        print(f"calidet {args.command}: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2


# libraries whose exceptions are about what the user handed over (a damaged bag, ONNX file or YAML
# config, an unreachable URL), not about calidet: one line, like calidet's own errors
_INPUT_ERROR_MODULES = frozenset({"httpx", "httpcore", "rosbags", "yaml", "google", "onnxruntime", "onnx"})


def is_input_error(exc: BaseException) -> bool:
    import zipfile

    if isinstance(exc, EOFError | zipfile.BadZipFile):  # a cut-short or foreign .npz / checkpoint
        return True
    return type(exc).__module__.partition(".")[0] in _INPUT_ERROR_MODULES


if __name__ == "__main__":
    raise SystemExit(main())
