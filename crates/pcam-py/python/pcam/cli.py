"""``python -m pcam register SOURCE TARGET ...``: the Rust command's ``register``, in Python.

``python -m pcam batch PAIRS --out-dir DIR [--ray ADDRESS]``: the Rust command's ``batch``, in this
process or on a Ray cluster (:mod:`pcam.distributed`).

Prints the JSON record (the same keys as ``pcam register``) on stdout and, with ``-o FILE``,
writes it there atomically. ``--format txt`` gives the 4x4 matrix alone, one row per line.
"""

from __future__ import annotations

import argparse
import decimal
import json
import math
import os
import sys
import tempfile
import warnings
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from . import PcamError, read_point_cloud, register, register_many, write_point_cloud
from ._pcam import _presets
from ._files import write_text_atomic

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
    p.add_argument("--map", choices=["soft", "sparse"], default=_UNSET,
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
    p.add_argument("--refine", choices=["none", "icp", "icp-plane", "opt"], default=_UNSET,
                   metavar="METHOD", help="refinement: none, icp, icp-plane or opt")
    p.add_argument("--rotation-search", choices=["none", "yaw", "full", "auto"], default=_UNSET,
                   metavar="MODE", help="rotation hypotheses: none, yaw, full or auto (default)")
    p.add_argument("--units", choices=["scale-free", "metric"], default=_UNSET,
                   help="units of the network's input sizes (default: the model's convention)")
    p.add_argument("--precision", choices=["f32", "bf16"], default=_UNSET,
                   help="arithmetic of the network's large products (bf16: AMX or AVX512-BF16; default f32)")
    p.add_argument("--fine", choices=["on", "off"], default=_UNSET, metavar="ON|OFF",
                   help="the fine stage after the search's ICP, at the input's point spacing, "
                   "with the pose's uncertainty (default on)")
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
    """The argument parser of ``python -m pcam``: the ``register`` and ``batch`` subcommands, with
    the options of the Rust command of the same name."""
    parser = argparse.ArgumentParser(
        prog="python -m pcam",
        description=(
            "PCAM rigid point-cloud registration. Every transform is target_from_source: "
            "p_target = R p_source + t, a row-major 4x4 matrix [R t; 0 0 0 1]."
        ),
    )
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser(
        "register",
        help="register SOURCE onto TARGET: print (and with -o write) target_from_source",
        description="Register SOURCE onto TARGET and print the JSON record.",
    )
    r.add_argument("source", help="the cloud that is moved")
    r.add_argument("target", help="the cloud that stays fixed")
    r.add_argument("-o", "--output", metavar="FILE", help="write the result here, atomically")
    r.add_argument("--format", choices=["json", "txt"], default="json",
                   help="json: the full record; txt: the 4x4 matrix alone")
    r.add_argument("--transformed", metavar="OUT",
                   help="write the full source moved into the target frame (.ply, .xyz/.txt or .npy)")
    r.add_argument("--save-matches", metavar="FILE",
                   help="write the matches: source xyz, matched xyz, raw weight, normalised weight "
                   "(.npy: N x 8 float64; anything else: TSV with a header)")
    _add_pipeline_options(r)
    r.add_argument("--threads", type=int, metavar="T", help="worker threads (default: all cores)")
    r.add_argument("-q", "--quiet", action="store_true",
                   help="with -o, do not print the result on stdout")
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


def format_number(v: float) -> str:
    """``v`` in the Rust command's number format: the shortest text that reads back as the same
    float, in scientific notation below 1e-4 or from 1e15 on."""
    if math.isnan(v):
        return "NaN"
    if math.isinf(v):
        return "inf" if v > 0 else "-inf"
    if v == 0:
        return "0"
    if 1e-4 <= abs(v) < 1e15:
        text = repr(float(v))
        return text[:-2] if text.endswith(".0") else text
    sign, digits, exp = decimal.Decimal(repr(float(v))).as_tuple()
    mantissa = "".join(map(str, digits)).rstrip("0") or "0"
    e = int(exp) + len(digits) - 1
    body = mantissa[0] + ("." + mantissa[1:] if len(mantissa) > 1 else "")
    return f"{'-' if sign else ''}{body}e{e}"


def matrix_text(m: Sequence[Sequence[float]]) -> str:
    """The 4x4 matrix ``m`` as ``--format txt`` writes it: four lines of four numbers."""
    return "".join(" ".join(format_number(float(x)) for x in row) + "\n" for row in m)


def _check_output(path: str, what: str = "result") -> None:
    if os.path.isdir(path):
        raise SystemExit(f"error: cannot write the {what} to {path}: is a directory")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise SystemExit(f"error: cannot write the {what} to {path}: the folder {folder} does not exist")


def _write_matches(path: str, reg: Any) -> None:
    src, matched = reg.matches
    table = np.column_stack([src, matched, reg.weights_raw.astype(np.float64), reg.weights])
    if path.lower().endswith(".npy"):
        folder = os.path.dirname(os.path.abspath(path))
        fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp", dir=folder)
        with os.fdopen(fd, "wb") as f:
            np.save(f, table)
        os.replace(tmp, path)
    else:
        header = "source_x\tsource_y\tsource_z\tmatched_x\tmatched_y\tmatched_z\tweight_raw\tweight\n"
        rows = "".join("\t".join(repr(float(x)) for x in row) + "\n" for row in table)
        write_text_atomic(path, header + rows)


def run_register(args: argparse.Namespace) -> int:
    """``python -m pcam register``: registers ``args.source`` onto ``args.target`` with the parsed
    options ``args``, prints the record (or the matrix with ``--format txt``) and writes the
    requested files. Returns the exit code (0)."""
    if args.output:
        _check_output(args.output)
    if args.transformed:
        _check_output(args.transformed, "transformed cloud")
        ext = os.path.splitext(args.transformed)[1].lower()
        if ext not in (".ply", ".xyz", ".txt", ".npy"):
            raise SystemExit(f"error: cannot write the transformed cloud to {args.transformed}: "
                             f"unsupported extension '{ext}' (use .ply, .xyz, .txt or .npy)")
    if args.save_matches:
        _check_output(args.save_matches, "matches")
    opts = _options(args)
    model: Optional[str] = args.model or os.environ.get("PCAM_MODEL") or None
    if args.threads is not None:
        (reg,) = register_many([(args.source, args.target)], threads=args.threads, model=model, **opts)
    else:
        reg = register(args.source, args.target, model=model, **opts)
    record = reg.to_dict()
    record["options"]["config"] = args.config
    if args.format == "json":
        text = json.dumps(record, indent=2, ensure_ascii=False) + "\n"
    else:
        text = matrix_text(record["target_from_source"])
    if args.output:
        write_text_atomic(args.output, text)
    if args.transformed:
        points = read_point_cloud(args.source)
        write_point_cloud(args.transformed, points @ reg.rotation.T + reg.translation)
    if args.save_matches:
        _write_matches(args.save_matches, reg)
    if not (args.output and args.quiet):
        sys.stdout.write(text)
    return 0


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


def main(argv: Optional[List[str]] = None) -> int:
    """The entry point of ``python -m pcam``: parses ``argv`` (default: ``sys.argv[1:]``), runs the
    subcommand and returns the exit code (1 with one ``error:`` line for a PcamError, 130 on
    Ctrl-C)."""
    args = build_parser().parse_args(argv)
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _show_warning
            if args.command == "register":
                return run_register(args)
            if args.command == "batch":
                return run_batch(args)
    except PcamError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return 2
