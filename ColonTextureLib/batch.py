"""Many cases at once on a Dask cluster: resumable, fault-isolated, with a summary.

Each case runs :func:`ColonTextureLib.runner.run_to_folder` in a Dask worker process and writes
``ROOT/<id>/`` exactly as ``colontexture run`` would. A case whose ``report.json`` already matches
its input (sha256), parameters and points is skipped. A failing case is recorded with its error
and the others go on; a case lost with its worker is retried once (Dask reschedules work lost
with a worker; ``distributed.scheduler.allowed-failures`` is set to 1). Without a scheduler
address a local cluster of worker processes is started, as many as memory allows for the
largest case.

Manifest (CSV, header row): ``id, input, mode, rectum, caecum, seeds, parameters`` where ``mode`` is
``ct``, ``mask`` or empty (decided from the voxels), points are ``X Y Z`` in LPS mm, ``seeds`` is
several points separated by ``;`` and ``parameters`` a JSON object of pipeline and CT
segmentation parameter overrides (e.g. ``{"decimation": 0.5, "air_threshold_hu": -850}``), plus
``position``, ``closed``, ``roi`` and ``label`` keys.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import json
import os
import re
import shutil
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from .errors import InputError, out_of_memory_message
from .files import input_sha256
from .memory import huge_page_environment
from .parameters import Parameters, SegmentationParameters
from .report import Report
from .runfolder import read_complete_run
from .targets import same_file

__all__ = ["Case", "case_request", "check_summary_targets", "local_workers", "read_cases", "run_batch", "run_case",
           "summarise"]  # fmt: skip

MANIFEST_COLUMNS = ("id", "input", "mode", "rectum", "caecum", "seeds", "parameters")
ID_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")  # a case id is a folder name under ROOT
RESERVED_IDS = ("summary.csv", "summary.json")
MAX_ID_LENGTH = 100  # characters: a case id names its folder, and the staging folders beside it add to it
SCHEDULER_TIMEOUT_S = 30.0  # how long to try to reach a --scheduler before giving up
ATTEMPTS = ".attempts"  # bookkeeping folder inside ROOT while a batch runs
IMAGE_SUFFIXES = (".nrrd", ".nhdr", ".nii", ".nii.gz", ".mha", ".mhd", ".dcm")
SUMMARY_COLUMNS = (
    "id",
    "status",
    "error",
    "attempts",
    "seconds",
    "mode",
    "input",
    "output",
    "triangles",
    "centreline_length_mm",
    "folded_triangles",
    "tears",
    "filled_by_nearest",
    "warnings",
)


@dataclass
class Case:
    """One row of a manifest."""

    id: str
    input: str
    mode: str | None = None  # "ct", "mask" or None (from the voxels)
    rectum: list[float] | None = None
    caecum: list[float] | None = None
    seeds: list[list[float]] = field(default_factory=list)
    parameters: dict = field(default_factory=dict)


def _point(text: str, where: str) -> list[float] | None:
    text = (text or "").strip()
    if not text:
        return None
    values = re.split(r"[\s,]+", text)
    try:
        point = [float(v) for v in values]
    except ValueError:
        point = []
    if len(point) != 3:
        msg = f"{where}: a point needs three numbers 'X Y Z' (LPS mm), got {text!r}"
        raise InputError(msg)
    return point


def read_cases(source: str | os.PathLike, *, root: str | os.PathLike | None = None) -> list[Case]:
    """Cases from a manifest CSV, or one per image file / DICOM series folder in a folder (less the
    folder that holds ``root``, the batch's output, when it lies inside)."""
    source = Path(source)
    if not source.exists():
        msg = f"'{source}' does not exist"
        raise InputError(msg)
    if source.is_dir():
        cases = []
        output = Path(root).resolve() if root is not None else None
        for item in sorted(source.iterdir()):
            if output is not None and (item.resolve() == output or item.resolve() in output.parents):
                continue  # (the library of cases written by this batch)
            name = item.name.lower()
            if item.is_dir() or name.endswith(IMAGE_SUFFIXES):
                stem = item.name.split(".")[0] if item.is_file() else item.name
                stem = re.sub(r"[^A-Za-z0-9._-]", "_", stem).lstrip("._-") or "case"
                case_id, number = stem, 2
                while case_id in {c.id for c in cases}:  # ct.nrrd beside ct.nii.gz
                    case_id, number = f"{stem}-{number}", number + 1
                cases.append(Case(id=case_id, input=str(item)))
        if not cases:
            msg = f"'{source}' holds no image files or DICOM folders"
            raise InputError(msg)
        return cases
    try:
        with open(source, newline="", encoding="utf-8-sig") as handle:  # Excel writes a byte-order mark
            rows = list(csv.DictReader(handle))
    except UnicodeDecodeError as error:
        msg = f"'{source}' is not UTF-8 text (byte {error.start}); save the manifest as UTF-8 CSV"
        raise InputError(msg) from error
    if not rows or "id" not in rows[0] or "input" not in rows[0]:
        msg = f"'{source}' must be a CSV with at least the columns id and input"
        raise InputError(msg)
    unknown = sorted(set(rows[0]) - set(MANIFEST_COLUMNS) - {None})
    if unknown:
        msg = (
            f"'{source}' has unknown column(s) {', '.join(unknown)}; the columns are {', '.join(MANIFEST_COLUMNS)} "
            "(position, closed, roi and label go in the parameters JSON)"
        )
        raise InputError(msg)
    cases, seen = [], set()
    for number, row in enumerate(rows, start=2):
        where = f"{source.name} line {number}"
        case_id = (row.get("id") or "").strip()
        if None in row:
            msg = f"{where}: {len(row[None])} cell(s) more than the header's {len(rows[0]) - 1} columns"
            raise InputError(msg)
        if not ID_PATTERN.fullmatch(case_id) or case_id in seen or case_id in RESERVED_IDS:
            msg = (
                f"{where}: the id must be unique, start with a letter or digit and hold only letters, digits, "
                f"'.', '_' or '-', got {case_id[:60]!r}"
            )
            raise InputError(msg)
        if len(case_id) > MAX_ID_LENGTH:
            msg = f"{where}: the id is {len(case_id)} characters long; at most {MAX_ID_LENGTH} (it names a folder)"
            raise InputError(msg)
        seen.add(case_id)
        path = Path((row.get("input") or "").strip())
        if not path.is_absolute():
            path = (source.parent / path).resolve()
        mode = (row.get("mode") or "").strip().lower() or None
        if mode not in (None, "ct", "mask"):
            msg = f"{where}: mode must be ct, mask or empty, got {mode!r}"
            raise InputError(msg)
        try:
            parameters = json.loads(row.get("parameters") or "{}")
        except json.JSONDecodeError as error:
            msg = f"{where}: parameters must be a JSON object ({error.msg})"
            raise InputError(msg) from error
        if not isinstance(parameters, dict):
            msg = f"{where}: parameters must be a JSON object"
            raise InputError(msg)
        seeds = [_point(s, where) for s in (row.get("seeds") or "").split(";") if s.strip()]
        case = Case(
            case_id, str(path), mode, _point(row.get("rectum"), where), _point(row.get("caecum"), where), seeds,
            parameters,
        )  # fmt: skip
        try:
            case_request(case)
        except (InputError, TypeError, ValueError) as error:
            msg = f"{where}: {error}"
            raise InputError(msg) from error
        cases.append(case)
    return cases


def _boolean(value, name: str) -> bool:
    """A manifest boolean, read strictly: JSON ``true`` or ``false`` (or those words as a string)."""
    if isinstance(value, bool):
        return value
    words = {"true": True, "false": False}
    text = value.strip().lower() if isinstance(value, str) else None
    if text not in words:
        msg = f"{name} must be true or false, got {json.dumps(value)}"
        raise InputError(msg)
    return words[text]


def case_request(case: Case):
    """The :class:`~ColonTextureLib.request.CaseRequest` of a manifest row (what ``colontexture run`` would get)."""
    pipeline_names = {f.name for f in dataclasses.fields(Parameters)}
    segmentation_names = {f.name for f in dataclasses.fields(SegmentationParameters)}
    extra = {"position", "closed", "roi", "label"}
    unknown = set(case.parameters) - pipeline_names - segmentation_names - extra
    if unknown:
        msg = f"unknown parameter(s) {', '.join(sorted(unknown))}"
        raise InputError(msg)
    try:
        return _request(case, pipeline_names, segmentation_names)
    except (InputError, TypeError, ValueError) as error:
        _name_the_parameter(case.parameters, pipeline_names, segmentation_names)
        raise InputError(str(error)) from None


def _name_the_parameter(parameters: dict, pipeline_names: set, segmentation_names: set) -> None:
    """Raise naming the first parameter that is wrong on its own (the rest at their defaults)."""
    for name, value in parameters.items():
        kind = Parameters if name in pipeline_names else SegmentationParameters if name in segmentation_names else None
        if kind is None:
            continue
        try:
            kind(**{name: value})
        except (InputError, TypeError, ValueError) as error:
            msg = f"parameter {name} = {json.dumps(value)}: {error}"
            raise InputError(msg) from None


def _request(case: Case, pipeline_names: set, segmentation_names: set):
    from .request import CaseRequest  # (heavy: the request loads VTK and SciPy)

    return CaseRequest(
        case.input,
        mode=case.mode,
        rectum=case.rectum,
        caecum=case.caecum,
        seeds=case.seeds,
        position=case.parameters.get("position"),
        closed=_boolean(case.parameters.get("closed", False), "closed"),
        roi=case.parameters.get("roi"),
        label=case.parameters.get("label"),
        parameters=Parameters(**{k: v for k, v in case.parameters.items() if k in pipeline_names}),
        segmentation_parameters=SegmentationParameters(
            **{k: v for k, v in case.parameters.items() if k in segmentation_names}
        ),
    )


def _up_to_date(request, folder: Path) -> bool:
    """Whether ``folder`` holds a complete run of this very request (same input checksum, every option)."""
    try:
        report = read_complete_run(folder)
    except InputError:  # missing, or incomplete (an interrupted run): absent
        return False
    wanted = json.loads(json.dumps(request.fingerprint(input_sha256(request.path), report.input.mode)))
    return report.request == wanted


def run_case(case: Case, root: str, force: bool = False, threads: int | None = None) -> dict:
    """Run one case (in a Dask worker); never raises: failures come back as records.

    ``threads`` caps ITK's threads so that local workers side by side do not oversubscribe the cores
    (results do not depend on it).
    """
    from .runner import run_to_folder  # (heavy: the pipeline's VTK, SciPy and ITK, only in a worker)

    if threads:
        import SimpleITK as sitk  # (heavy: SimpleITK, only in a worker)

        sitk.ProcessObject.SetGlobalDefaultNumberOfThreads(threads)
    start = time.perf_counter()
    folder = Path(root) / case.id
    # the attempt count survives a worker that dies: Dask runs the case again in a fresh process
    marker = Path(root) / ATTEMPTS / f"{case.id}.json"
    marker.parent.mkdir(parents=True, exist_ok=True)
    attempts = json.loads(marker.read_text(encoding="utf-8"))["attempts"] + 1 if marker.is_file() else 1
    marker.write_text(json.dumps({"attempts": attempts, "pid": os.getpid()}), encoding="utf-8")
    record = {
        "id": case.id,
        "input": case.input,
        "output": str(folder),
        "attempts": attempts,
        "error": "",
        "mode": case.mode or "",
    }
    try:
        request = case_request(case)
        if not force and _up_to_date(request, folder):
            report = Report.read(folder)
            record["status"] = "skipped"
        else:
            with contextlib.redirect_stderr(io.StringIO()):
                report = run_to_folder(request, folder)
            record["status"] = "done"
        record.update(_quality(report))
    except InputError as error:
        record.update(status="failed", error=str(error))
    except MemoryError as error:
        record.update(status="failed", error=f"{out_of_memory_message(error)} (or alone)")
    except Exception as error:
        record.update(status="failed", error=f"{type(error).__name__}: {error}".splitlines()[0][:500])
    record["seconds"] = round(time.perf_counter() - start, 2)
    return record


def _quality(report) -> dict:
    quality = report.quality
    return {
        "mode": report.input.mode,
        "triangles": report.counts.get("triangles"),
        "centreline_length_mm": report.centreline_length_mm,
        "folded_triangles": quality.get("folded_triangles"),
        "tears": quality.get("tears"),
        "filled_by_nearest": quality.get("filled_by_nearest"),
        "warnings": report.warning_messages,  # input that textured, but maybe not as meant
        "timings_s": report.timings_s,
    }


def check_summary_targets(source: str | os.PathLike, root: str | os.PathLike) -> None:
    """Refuse before any case runs where ``summary.csv`` or ``summary.json`` in ``root`` would replace
    the manifest, a folder, or a file this tool did not write (a summary has its own header and keys)."""
    source = Path(source)
    for name in RESERVED_IDS:
        target = Path(root) / name
        if not (target.exists() or target.is_symlink()):
            continue
        if target.is_dir() or not target.is_file():
            msg = f"'{target}' is not a file; the batch writes its summary there: move it or use another --out"
            raise InputError(msg)
        if source.is_file() and same_file(target, source):
            msg = f"the manifest '{source}' is the batch's '{name}': --out must not be the manifest's folder"
            raise InputError(msg)
        if not _is_summary(target):
            msg = f"'{target}' exists and was not written by 'colontexture batch'; move it or use another --out"
            raise InputError(msg)


def _is_summary(path: Path) -> bool:
    try:
        if path.suffix == ".csv":
            with open(path, newline="", encoding="utf-8") as handle:
                return next(csv.reader(handle), None) == list(SUMMARY_COLUMNS)
        summary = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, csv.Error):
        return False
    return isinstance(summary, dict) and {"counts", "cases"} <= set(summary)


def summarise(records: list[dict], root: Path, cluster: dict | None = None) -> tuple[Path, Path]:
    """Write ``summary.csv`` and ``summary.json`` (atomically) and return their paths."""
    records = sorted(records, key=lambda r: r["id"])
    csv_path, json_path = root / "summary.csv", root / "summary.json"
    temporary = root / ".summary.csv.partial"
    with open(temporary, "w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=SUMMARY_COLUMNS, extrasaction="ignore")
        writer.writeheader()
        for record in records:
            writer.writerow({**record, "warnings": " | ".join(record.get("warnings") or [])})
    os.replace(temporary, csv_path)
    counts = {status: sum(r["status"] == status for r in records) for status in ("done", "skipped", "failed")}
    temporary = root / ".summary.json.partial"
    temporary.write_text(
        json.dumps({"counts": counts, "cluster": cluster or {}, "cases": records}, indent=2) + "\n", encoding="utf-8"
    )
    os.replace(temporary, json_path)
    return csv_path, json_path


MEMORY_SHARE = 0.85  # of the available memory, for the local workers together
MIN_CASE_BYTES = 1.0e9  # a worker process with the libraries loaded, whatever the image


def local_workers(
    cases: list[Case], requested: int | None = None, *, available_bytes: float | None = None, cpus: int | None = None
) -> tuple[int, int]:
    """Worker count and per-worker memory limit (bytes) so that the largest case fits beside the others.

    Each case's peak is estimated from its image header (:func:`ColonTextureLib.request.estimate_memory_bytes`);
    unreadable inputs count as small (they fail fast). ``requested`` is an upper bound.
    """
    from .io import available_memory_bytes  # (heavy: VTK and SimpleITK)
    from .request import BYTES_PER_VOXEL, estimate_memory_bytes  # (heavy: the request loads VTK and SciPy)

    largest = MIN_CASE_BYTES
    for case in cases:
        modes = [case.mode] if case.mode else list(BYTES_PER_VOXEL)
        for mode in modes:
            with contextlib.suppress(Exception):
                largest = max(largest, estimate_memory_bytes(case.input, mode) or 0.0)
    available = available_bytes or available_memory_bytes() or 8 * 2**30
    cpus = cpus or os.cpu_count() or 1
    fit = max(1, int(MEMORY_SHARE * available // largest))
    workers = max(1, min(requested or cpus, fit, len(cases)))
    return workers, int(MEMORY_SHARE * available / workers)


def run_batch(
    source: str | os.PathLike,
    root: str | os.PathLike,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    force: bool = False,
    progress: bool = True,
) -> list[dict]:
    """Run every case of a manifest (or folder) and write the summary; returns the case records."""
    try:
        import dask  # (heavy, and optional: Dask only for a batch)
        import distributed  # noqa: F401  (its config defaults loaded before some are set below: a
        # first import inside dask.config.set drops them all when the set ends, so a second batch in
        # the same Python failed to make its cluster)
    except ImportError as error:
        msg = "batch processing needs Dask: pip install 'colontexture[batch]'"
        raise InputError(msg) from error

    cases = read_cases(source, root=root)
    check_summary_targets(source, root)
    root = Path(root).absolute()
    root.mkdir(parents=True, exist_ok=True)
    shutil.rmtree(root / ATTEMPTS, ignore_errors=True)  # attempts count within one run
    with dask.config.set(
        {
            "distributed.scheduler.allowed-failures": 1,
            "distributed.worker.daemon": False,
            "distributed.logging.distributed": "error",
        }
    ), _cluster(cases, workers, scheduler) as (client, threads, info):  # fmt: skip
        records = _run_cases(client, cases, root, force, threads, progress)
    shutil.rmtree(root / ATTEMPTS, ignore_errors=True)
    summarise(records, root, info)
    return records


@contextlib.contextmanager
def _huge_page_workers():
    """Local workers started (and restarted) with malloc on huge pages, as the colontexture command
    (:mod:`ColonTextureLib.memory`; glibc reads it when a worker starts). Dask's nanny takes the
    pre-spawn value from this process's environment where it has the variable, so both are set
    while the cluster is made; the environment is then put back as it was."""
    import dask  # (heavy, and optional: Dask only for a batch)

    environ = huge_page_environment()
    if environ is None:
        yield
        return
    before = os.environ.get("GLIBC_TUNABLES")
    os.environ["GLIBC_TUNABLES"] = environ["GLIBC_TUNABLES"]
    try:
        with dask.config.set({"distributed.nanny.pre-spawn-environ.GLIBC_TUNABLES": environ["GLIBC_TUNABLES"]}):
            yield
    finally:
        if before is None:
            os.environ.pop("GLIBC_TUNABLES", None)
        else:
            os.environ["GLIBC_TUNABLES"] = before


@contextlib.contextmanager
def _cluster(cases: list[Case], workers: int | None, scheduler: str | None):
    """A Dask client: on ``scheduler``, or on a local cluster sized for the largest case; with the
    ITK thread cap per case and the cluster's description for the summary."""
    from dask.distributed import Client, LocalCluster  # (heavy, and optional: Dask only for a batch)

    cluster, threads, memory = None, None, None
    if scheduler:
        began = time.monotonic()
        try:
            client = Client(scheduler, timeout=SCHEDULER_TIMEOUT_S)
        except (OSError, TimeoutError, ValueError) as error:  # (refused, unreachable, or not an address)
            waited = time.monotonic() - began >= SCHEDULER_TIMEOUT_S
            why = f"no answer within {SCHEDULER_TIMEOUT_S:g} s" if waited else _first_line(error)
            msg = (
                f"cannot reach the Dask scheduler at {scheduler} ({why}); check the address (tcp://HOST:PORT) "
                "and that the scheduler runs, or leave --scheduler out to use a local cluster"
            )
            raise InputError(msg) from None
    else:
        count, memory = local_workers(cases, workers)
        threads = max(1, (os.cpu_count() or 1) // count)
        with _huge_page_workers():
            cluster = LocalCluster(
                n_workers=count,
                threads_per_worker=1,
                processes=True,
                memory_limit=memory,
                dashboard_address=None,
                silence_logs=50,
            )
        client = Client(cluster)
    info = {
        "scheduler": scheduler or "local",
        "workers": len(client.scheduler_info(n_workers=-1)["workers"]) if scheduler else count,
        "memory_limit_per_worker_bytes": memory,
    }
    if scheduler and not info["workers"]:
        sys.stderr.write(f"note: {scheduler} has no workers yet; the cases wait until workers join\n")
    try:
        yield client, threads, info
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _first_line(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    return f"{type(error).__name__}: {text[0][:120]}" if text else type(error).__name__


def _run_cases(client, cases: list[Case], root: Path, force: bool, threads, progress: bool) -> list[dict]:
    """Submit every case and collect its record as it finishes (a case whose worker died twice is failed)."""
    from dask.distributed import as_completed  # (heavy, and optional: Dask only for a batch)

    token = uuid.uuid4().hex[:8]  # two batches on one scheduler must not share task keys
    futures = {
        client.submit(run_case, case, str(root), force, threads, key=f"colontexture-{case.id}-{token}"): case
        for case in cases
    }
    bar = None
    if progress:
        from tqdm import tqdm  # (tqdm only when the bar is shown)

        bar = tqdm(total=len(futures), desc="cases", unit="case", file=sys.stderr)
    records = []
    for future in as_completed(futures):
        case = futures[future]
        try:
            record = future.result()
        except Exception as error:  # the case's worker died twice (killed, out of memory)
            record = {
                "id": case.id,
                "input": case.input,
                "output": str(root / case.id),
                "status": "failed",
                "error": f"worker lost twice ({type(error).__name__}): killed or out of memory",
                "attempts": 2,
                "seconds": None,
                "mode": case.mode or "",
            }
        records.append(record)
        if bar:
            bar.update(1)
            bar.set_postfix(failed=sum(r["status"] == "failed" for r in records))
    if bar:
        bar.close()
    return records
