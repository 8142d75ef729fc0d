"""``python -m pcam ...``: the Rust command ``pcam`` itself (``register``, ``eval``, ``models``,
``--help``, ``--version``), run inside the extension (:func:`pcam._pcam.cli_main`): the same
flags, records, files, messages and exit codes as ``pcam``.

``python -m pcam batch PAIRS --out-dir DIR [--ray ADDRESS]`` registers a pair list in this
process or on a Ray cluster (:mod:`pcam.distributed`), into the layout of the Rust ``pcam batch``.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import warnings
from typing import Any, Dict, List, Optional

from . import PcamError
from ._pcam import _SETTING_VALUES, _presets, cli_main

# The released configurations (spec §13): the core's preset table, the one `pcam --config` reads.
PRESETS: Dict[str, Dict[str, Any]] = _presets()

_UNSET = object()


def _maybe(kind):
    """A number, or 'none' / 'off' to switch the setting off (as in the Rust command)."""

    def parse(text: str):
        if text.strip().lower() in ("none", "off"):
            return None
        try:
            return kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"invalid value {text!r} (a number or 'none')")

    return parse


def _add_pipeline_options(p: argparse.ArgumentParser) -> None:
    """The registration options shared by ``register`` and ``batch``."""
    p.add_argument("--model", metavar="PATH",
                   help="model weights (safetensors); default: env PCAM_MODEL, else the bundled model")
    p.add_argument("--config", choices=sorted(PRESETS), metavar="NAME",
                   help="start from a released configuration; explicit options override it: "
                   + ", ".join(PRESETS))
    p.add_argument("--map", choices=_SETTING_VALUES["map"], default=_UNSET,
                   help="soft or sparse map (default: the model's own)")
    p.add_argument("--threshold", type=_maybe(float), default=_UNSET, metavar="PHI",
                   help="confidence threshold (strict >); 'none' disables it")
    p.add_argument("--top", type=_maybe(int), default=_UNSET, metavar="N",
                   help="keep only the N most confident matches; 'none' keeps all")
    p.add_argument("--voxel", type=_maybe(float), default=_UNSET, metavar="V",
                   help="voxel size before sampling; 'none' disables it")
    p.add_argument("--num-points", type=int, default=_UNSET, metavar="N",
                   help="random sample size after voxelisation; 0 keeps all points "
                   "(default: the model's convention, else 4096)")
    centre = p.add_mutually_exclusive_group()
    centre.add_argument("--center", action="store_const", const=True, default=_UNSET,
                        dest="center", help="centre each cloud on its mean first")
    centre.add_argument("--no-center", action="store_const", const=False, dest="center",
                        help="do not centre (overrides a --config that centres)")
    p.add_argument("--refine", choices=_SETTING_VALUES["refine"], default=_UNSET,
                   metavar="METHOD", help="refinement: none, icp, icp-plane or opt")
    p.add_argument("--rotation-search", choices=_SETTING_VALUES["rotation_search"], default=_UNSET,
                   metavar="MODE", help="rotation hypotheses: none, yaw, full or auto (default)")
    p.add_argument("--units", choices=_SETTING_VALUES["units"], default=_UNSET,
                   help="units of the network's input sizes (default: the model's convention)")
    p.add_argument("--precision", choices=_SETTING_VALUES["precision"], default=_UNSET,
                   help="arithmetic of the network's large products (bf16: AMX or AVX512-BF16; default f32)")
    p.add_argument("--fine", choices=["on", "off"], default=_UNSET, metavar="ON|OFF",
                   help="the fine stage after the search's ICP, at the input's point spacing, "
                   "with the pose's uncertainty (default on)")
    sensors = p.add_mutually_exclusive_group()
    sensors.add_argument("--sensors-at-origin", action="store_const", const=True, default=_UNSET,
                         dest="sensors_at_origin",
                         help="each cloud's sensor sits at its origin: the verdict also flags a "
                         "pose that puts a cloud in the free space the other's sensor saw (on "
                         "by itself for two KITTI .bin files)")
    sensors.add_argument("--no-sensors-at-origin", action="store_const", const=False,
                         dest="sensors_at_origin",
                         help="the sensors are not at the origins, even for KITTI .bin files")
    p.add_argument("--reverse-check", action="store_const", const=True, default=_UNSET,
                   help="register the pair the other way round too and flag a pose the two "
                   "directions disagree on (a second search's time)")
    p.add_argument("--icp-distance", type=float, default=_UNSET, metavar="D",
                   help="maximum ICP correspondence distance")
    p.add_argument("--fitness-distance", type=float, default=_UNSET, metavar="D",
                   help="distance of the reported fitness / inlier RMSE")
    p.add_argument("--safeguard", type=_maybe(float), default=_UNSET, metavar="W",
                   help="fall back to RANSAC when the confidence mass is below W; 'none' disables it")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="seed of the sampling and RANSAC")
    p.add_argument("--max-points", type=int, default=50_000_000, metavar="N",
                   help="refuse input clouds with more points (memory guard)")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``python -m pcam batch`` (every other subcommand is the Rust
    command's own parser)."""
    parser = argparse.ArgumentParser(
        prog="python -m pcam",
        description=(
            "PCAM rigid point-cloud registration. Every transform is target_from_source: "
            "p_target = R p_source + t, a row-major 4x4 matrix [R t; 0 0 0 1]."
        ),
    )
    sub = parser.add_subparsers(dest="command", required=True)
    b = sub.add_parser(
        "batch",
        help="register every pair of a list into DIR, in this process or on a Ray cluster",
        description=(
            "Register every pair of PAIRS into DIR/<name>.json plus DIR/summary.json, the layout "
            "of the Rust `pcam batch` (so `pcam eval DIR` reads it). With --ray, each pair is a "
            "Ray task; see docs/distributed.md."
        ),
    )
    b.add_argument("pairs", metavar="PAIRS",
                   help="a TSV with a header naming source and target (optional name, gt), "
                   "or a 3DMatch gt.log")
    b.add_argument("--out-dir", required=True, metavar="DIR", help="output folder")
    b.add_argument("--fragments", metavar="DIR",
                   help="folder of the cloud_bin_*.ply of a gt.log (default: the log's folder)")
    b.add_argument("--ray", metavar="ADDRESS",
                   help="run on Ray: 'local' starts a Ray instance on this machine; else a cluster "
                   "address ('auto', HOST:PORT of `ray start --head`, ray://HOST:10001)")
    b.add_argument("--ray-cpus", type=int, metavar="N",
                   help="CPUs of the --ray local instance (default: all cores)")
    b.add_argument("--threads", type=int, metavar="T",
                   help="threads per registration = CPUs per Ray task (default: 1 with --ray, "
                   "else all cores)")
    b.add_argument("--chunk-size", type=int, default=1, metavar="K", help="pairs per Ray task (1)")
    b.add_argument("--force", action="store_true",
                   help="recompute pairs whose JSON already exists and is valid (default: skip them)")
    b.add_argument("-q", "--quiet", action="store_true", help="no progress lines")
    _add_pipeline_options(b)
    return parser


def _options(args: argparse.Namespace) -> Dict[str, Any]:
    opts: Dict[str, Any] = dict(PRESETS.get(args.config, {})) if args.config else {}
    explicit = {
        "map": args.map,
        "threshold": args.threshold,
        "top_n": args.top,
        "voxel": args.voxel,
        "num_points": args.num_points,
        "center": args.center,
        "refine": args.refine,
        "rotation_search": args.rotation_search,
        "units": args.units,
        "precision": args.precision,
        "fine": args.fine if args.fine is _UNSET else args.fine == "on",
        "sensors_at_origin": args.sensors_at_origin,
        "reverse_check": args.reverse_check,
        "icp_distance": args.icp_distance,
        "fitness_distance": args.fitness_distance,
        "safeguard": args.safeguard,
    }
    for key, value in explicit.items():
        if value is not _UNSET:
            opts[key] = value
    if args.config:
        # A released configuration is metric and runs the exact PCAM path, as in the Rust command.
        opts.setdefault("units", "metric")
        opts.setdefault("rotation_search", "none")
        opts.setdefault("refine", "none")
    opts["seed"] = args.seed
    opts["max_points"] = args.max_points
    return opts


def run_batch(args: argparse.Namespace) -> int:
    """``python -m pcam batch``: runs :func:`pcam.distributed.run_batch` with the parsed options
    ``args``. Returns the exit code: 0 when every pair succeeded, else 1."""
    from . import distributed

    model: Optional[str] = args.model or os.environ.get("PCAM_MODEL") or None
    opts = _options(args)
    summary = distributed.run_batch(
        args.pairs, args.out_dir, address=args.ray, fragments=args.fragments,
        threads=args.threads, chunk_size=args.chunk_size, num_cpus=args.ray_cpus,
        force=args.force, model=model, config=args.config, options=opts,
        progress=None if args.quiet else distributed.stderr_progress,
    )
    return 0 if summary["complete"] else 1


def _show_warning(message: Any, category: Any, filename: str, lineno: int, file: Any = None,
                  line: Optional[str] = None) -> None:
    """Warnings as the Rust command prints them: one line, ``warning: ...``."""
    print(f"warning: {message}", file=sys.stderr)


def run_command(argv: List[str]) -> int:
    """The Rust command on ``argv`` (without the program name); returns its exit code."""
    sys.stdout.flush()
    sys.stderr.flush()
    # Ctrl-C stops the command as it stops `pcam` (Python's handler would wait for it to return).
    previous = signal.signal(signal.SIGINT, signal.SIG_DFL)
    try:
        return cli_main(["python -m pcam", *argv])
    finally:
        signal.signal(signal.SIGINT, previous)


def main(argv: Optional[List[str]] = None) -> int:
    """The entry point of ``python -m pcam``: runs ``argv`` (default: ``sys.argv[1:]``) and returns
    the exit code. ``batch`` runs here (1 with one ``error:`` line for a PcamError, 130 on
    Ctrl-C); everything else is the Rust command."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] != "batch":
        return run_command(argv)
    args = build_parser().parse_args(argv)
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _show_warning
            return run_batch(args)
    except PcamError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
