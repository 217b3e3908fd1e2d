"""``colontexture batch``: many cases on a local or remote Dask cluster, resumable, with a summary."""

from __future__ import annotations

import argparse
import sys

from ..errors import InputError
from .common import path

COMMANDS = ("batch",)


def add_parser(subparsers) -> None:
    """The ``batch`` command's options: the cases, the output root and the cluster."""
    batch = subparsers.add_parser(
        "batch",
        help="texture many cases on a local or remote Dask cluster (resumable, with a summary)",
        description=(
            "Run every case of a manifest CSV (columns id, input, mode, rectum, caecum, seeds, parameters) or every "
            "image file / DICOM folder in a folder. Each case writes ROOT/<id>/ as 'colontexture run' does; "
            "ROOT/summary.csv and ROOT/summary.json list every case. Exit status 0 if every case succeeded, "
            "1 if some failed, 2 for bad arguments."
        ),
    )
    batch.add_argument("manifest", help="manifest CSV, or a folder of inputs (one case per file or DICOM folder)")
    batch.add_argument("--out", required=True, type=path, metavar="ROOT", help="output root folder")
    batch.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="N",
        help="local worker processes (default: as many as cores and memory allow for the largest case)",
    )
    batch.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="submit to an existing Dask scheduler (tcp://HOST:PORT) instead of starting a local cluster",
    )
    batch.add_argument("--force", action="store_true", help="recompute cases whose outputs are up to date")
    batch.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Run the cases; exit status 1 when some failed (each named on stderr unless ``--quiet``)."""
    from ..batch import check_summary_targets, read_cases, run_batch  # (imported here: --help stays fast)

    if args.workers is not None and args.workers < 1:
        msg = "--workers must be at least 1"
        raise InputError(msg)
    if args.scheduler and args.workers:
        msg = "--workers is for the local cluster; a --scheduler's cluster has its own workers"
        raise InputError(msg)
    if args.out.exists() and not args.out.is_dir():
        msg = f"--out '{args.out}' exists and is not a folder"
        raise InputError(msg)
    read_cases(args.manifest, root=args.out)  # a bad manifest is a bad argument: exit 2 before any cluster starts
    check_summary_targets(args.manifest, args.out)
    records = run_batch(
        args.manifest,
        args.out,
        workers=args.workers,
        scheduler=args.scheduler,
        force=args.force,
        progress=not args.quiet and sys.stderr.isatty(),
    )
    counts = {status: sum(r["status"] == status for r in records) for status in ("done", "skipped", "failed")}
    if not args.quiet:
        sys.stderr.write(
            f"{len(records)} cases: {counts['done']} done, {counts['skipped']} skipped, {counts['failed']} failed; "
            f"see {args.out}/summary.csv\n"
        )
        for record in records:
            if record["status"] == "failed":
                sys.stderr.write(f"  {record['id']}: {record['error']}\n")
    return 1 if counts["failed"] else 0
