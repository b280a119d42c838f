"""Run one nrusd stage over many takes in parallel with Dask (DESIGN.md, "Scale").

A take is one input file (a capture or a USD layer) and the one output layer
the stage writes for it. Every take runs the stage as its own ``nrusd``
process -- the same command line a TD would type for that file -- so its
behaviour, exit code and provenance (``customLayerData['nrusd']``) are those of
a single run, and a crash in one take cannot take the others with it. Dask
(``dask.distributed``, loaded lazily: the ``distributed`` extra) only spreads
those processes over a :class:`~distributed.LocalCluster` of worker processes
or over an existing cluster given by its scheduler address.

Pure Python, no pxr: the outputs are written by the stage itself (atomically,
through ``save_stage``).
"""
from __future__ import annotations

import contextlib
import glob
import logging
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

from nrusd.errors import NrusdError, ParameterError, require

# Suffixes scanned in a folder. Captures: what nrusd.capture.readers.detect_format tells apart
# (.txt only when named explicitly, as notes and logs share it). USD: nrusd.usd.USD_SUFFIXES,
# restated because importing nrusd.usd imports pxr.
CAPTURE_SUFFIXES = (".c3d", ".trc", ".csv")
USD_SUFFIXES = (".usd", ".usda", ".usdc")
CONNECT_TIMEOUT_S = 10.0  # seconds to reach a --scheduler before giving up
_ERROR_LINE = re.compile(r"\berror:", re.IGNORECASE)  # "nrusd ingest: error: ...", "internal error: ..."


@dataclass(frozen=True)
class StageSpec:
    """What a batchable subcommand reads and whether it writes an ``-o`` layer."""

    reads: tuple[str, ...]
    writes_output: bool = True


# The subcommands that take one input file (plus their own flags) and write one layer with -o;
# check writes nothing, its exit code is the result.
STAGES: dict[str, StageSpec] = {
    "ingest": StageSpec(CAPTURE_SUFFIXES),
    "track": StageSpec(USD_SUFFIXES),
    "repair": StageSpec(USD_SUFFIXES),
    "rope": StageSpec(USD_SUFFIXES),
    "skeleton": StageSpec(USD_SUFFIXES),
    "grow": StageSpec(USD_SUFFIXES),
    "wind": StageSpec(USD_SUFFIXES),
    "animate": StageSpec(USD_SUFFIXES),
    "check": StageSpec(USD_SUFFIXES, writes_output=False),
}


@dataclass(frozen=True)
class Take:
    """One input and the ``nrusd`` command line that processes it.

    ``argv`` excludes the program name: ``("ingest", "takes/a.c3d", "-o", "out/a.usd", ...)``.
    ``output`` is None for a stage that writes nothing (check).
    """

    input: str
    output: str | None
    argv: tuple[str, ...]


@dataclass(frozen=True)
class TakeResult:
    """How one take went.

    ``status`` is ``"ok"``, ``"failed"`` or ``"skipped"`` (its output existed);
    ``exit_code`` is the stage's (None when skipped or when its task never ran
    to the end, negative when a signal killed it); ``seconds`` is the take's own
    wall time; ``error`` is the first error line of its stderr ("" when ok).
    """

    input: str
    output: str | None
    status: str
    exit_code: int | None
    seconds: float
    error: str = ""

    def as_record(self) -> dict:
        """A JSON-ready dict of the fields."""
        return asdict(self)


def has_glob_magic(pattern: str) -> bool:
    """Whether ``pattern`` holds a glob wildcard (``*``, ``?`` or ``[``)."""
    return any(char in pattern for char in "*?[")


def find_inputs(stage: str, patterns: Sequence[str]) -> list[Path]:
    """The input files named by ``patterns``: files, folders (scanned) and glob patterns.

    A folder gives its files of the suffixes ``stage`` reads (not recursing,
    skipping hidden files such as the temporary files of an atomic write in
    progress), a glob pattern (``**`` recurses) its matching files of those
    suffixes, a file itself whatever its suffix (the stage judges it).
    Each file appears once, in the order given, folders and globs sorted by name.

    Raises
    ------
    ParameterError
        For an unknown stage, or a pattern that matches no file.
    """
    require(stage in STAGES, ParameterError, f"unknown stage {stage!r} (expected one of {', '.join(STAGES)})")
    suffixes = STAGES[stage].reads

    def readable(path: Path) -> bool:
        return path.is_file() and path.suffix.lower() in suffixes and not path.name.startswith(".")

    found: dict[Path, Path] = {}
    for pattern in patterns:
        path = Path(pattern)
        if path.is_dir():
            matches = sorted(item for item in path.iterdir() if readable(item))
        elif path.is_file():
            matches = [path]
        elif has_glob_magic(str(pattern)):
            matches = sorted(item for item in map(Path, glob.glob(str(pattern), recursive=True)) if readable(item))
        else:
            raise ParameterError(f"{pattern}: no such file or folder")
        require(bool(matches), ParameterError, f"{pattern}: no {stage} inputs ({', '.join(suffixes)}) matched")
        for match in matches:
            found.setdefault(match.resolve(), match)
    return list(found.values())


def sets_output(flag: str) -> bool:
    """Whether a stage flag is ``-o``/``--output`` (or an abbreviation argparse would accept, or ``-oPATH``)."""
    name = flag.split("=", 1)[0]
    return flag.startswith("-o") or (len(name) > 2 and "--output".startswith(name))


def plan_takes(stage: str, inputs: Sequence[Path], output_dir: Path | None, stage_args: Sequence[str] = (),
               suffix: str = ".usd", absolute: bool = False) -> list[Take]:
    """One :class:`Take` per input: ``nrusd STAGE INPUT -o OUTDIR/<stem><suffix> STAGE_ARGS...``.

    ``stage_args`` are passed through unchanged. ``absolute`` writes every
    path absolute (for workers whose working folder is not this one).

    Raises
    ------
    ParameterError
        When ``stage_args`` set the output, the stage needs ``output_dir`` and
        none is given, two inputs would write the same output, or an output
        would overwrite its own input.
    """
    require(suffix in USD_SUFFIXES, ParameterError, f"--suffix must be one of {', '.join(USD_SUFFIXES)}, got {suffix!r}")
    for flag in stage_args:
        require(not sets_output(flag), ParameterError,
                f"the output is set by batch (-o OUTDIR), not by the stage flag {flag!r}")
    spec = STAGES[stage]
    require(output_dir is not None or not spec.writes_output, ParameterError,
            f"-o OUTDIR is required: {stage} writes a layer per take")
    owner: dict[Path, Path] = {}
    takes = []
    for path in inputs:
        source = path.resolve() if absolute else path
        if not spec.writes_output:
            takes.append(Take(str(source), None, (stage, str(source), *stage_args)))
            continue
        output = (output_dir.resolve() if absolute else output_dir) / f"{path.stem}{suffix}"
        key = output.resolve()
        require(key != path.resolve(), ParameterError, f"{path}: its output {output} would overwrite the input")
        require(key not in owner, ParameterError,
                f"{owner.get(key)} and {path} would both write {output} (rename one, or batch them separately)")
        owner[key] = path
        takes.append(Take(str(source), str(output), (stage, str(source), "-o", str(output), *stage_args)))
    return takes


def nrusd_command() -> list[str]:
    """The program that runs a take: this environment's ``nrusd`` script, else ``python -m nrusd.cli.main``.

    The script is what a TD types, so a take's recorded command line matches a single run's.
    """
    # beside this interpreter only: an nrusd found elsewhere on PATH may be another installation
    script = Path(sys.executable).with_name("nrusd")
    if script.is_file() and os.access(script, os.X_OK):
        return [str(script)]
    return [sys.executable, "-m", "nrusd.cli.main"]


def first_error_line(stderr: str, exit_code: int) -> str:
    """The line that says why a take failed: the first ``error:`` line of its stderr, else its last line."""
    lines = [line.strip() for line in stderr.splitlines() if line.strip()]
    reason = next((line for line in lines if _ERROR_LINE.search(line)), lines[-1] if lines else "")
    if exit_code < 0:
        try:
            killed = f"killed by signal {signal.Signals(-exit_code).name}"
        except ValueError:
            killed = f"killed by signal {-exit_code}"
        return f"{killed}: {reason}" if reason else killed
    return reason or f"exit code {exit_code} with nothing on stderr"


def run_take(take: Take, cwd: str | None = None) -> TakeResult:
    """Run one take's ``nrusd`` command in its own process and report how it went (never raises for the stage).

    ``cwd`` is the folder relative paths in the command line are relative to;
    ignored on a worker where it does not exist.
    """
    start = time.perf_counter()
    completed = subprocess.run([*nrusd_command(), *take.argv], check=False, stdin=subprocess.DEVNULL,
                               capture_output=True, encoding="utf-8", errors="replace",
                               cwd=cwd if cwd and os.path.isdir(cwd) else None)
    seconds = time.perf_counter() - start
    code = completed.returncode
    if code == 0:
        return TakeResult(take.input, take.output, "ok", 0, seconds)
    return TakeResult(take.input, take.output, "failed", code, seconds, first_error_line(completed.stderr, code))


def import_distributed():
    """``dask.distributed``, or a one-line error naming the extra that installs it."""
    try:
        import dask.distributed
    except ImportError:
        raise NrusdError("batch needs dask.distributed, which is not installed: "
                         "pip install 'nrusd[distributed]'") from None
    return dask.distributed


def check_workers(n_workers: int | None) -> None:
    """Raise ParameterError unless ``n_workers`` is None (the default) or at least 1."""
    require(n_workers is None or n_workers >= 1, ParameterError, f"--workers must be 1 or more, got {n_workers}")


def default_workers() -> int:
    """min(2, CPU count): the local cluster's default number of worker processes."""
    return min(2, os.cpu_count() or 1)


@contextlib.contextmanager
def dask_client(n_workers: int | None = None, scheduler: str | None = None) -> Iterator:
    """A Dask client: on an existing cluster (``scheduler`` address) or on a new local one.

    The local cluster has ``n_workers`` worker processes of one thread each:
    a take is a process of its own, so one thread per worker keeps one take
    per worker at a time. It is shut down on leaving the block.
    """
    distributed = import_distributed()
    if scheduler is not None:
        try:
            client = distributed.Client(scheduler, timeout=f"{CONNECT_TIMEOUT_S}s")
        except (OSError, TimeoutError, ValueError) as error:
            raise NrusdError(f"cannot reach the Dask scheduler at {scheduler}: {error}") from None
        with client:
            yield client
        return
    n_workers = default_workers() if n_workers is None else n_workers
    # no dashboard, and the scheduler's HTTP server on any free local port: the default 8787 may be
    # another cluster's, which would print a warning into the batch's stderr
    with distributed.LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                                  dashboard_address=None, scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                                  silence_logs=logging.ERROR) as cluster, \
            distributed.Client(cluster) as client:
        yield client


def is_done(take: Take) -> bool:
    """Whether the take's output already exists (a finished earlier run)."""
    return take.output is not None and Path(take.output).exists()


def run_batch(takes: Sequence[Take], *, n_workers: int | None = None, scheduler: str | None = None,
              overwrite: bool = False, cwd: str | None = None,
              on_result: Callable[[TakeResult, int, int], None] | None = None) -> list[TakeResult]:
    """Run every take on Dask; one take failing does not stop the others.

    Parameters
    ----------
    takes : sequence of Take
    n_workers : int or None
        Worker processes of the local cluster (default :func:`default_workers`).
    scheduler : str or None
        Address of an existing cluster's scheduler (``tcp://host:8786``) to run on instead.
    overwrite : bool
        Run takes whose output exists too (by default they are skipped).
    cwd : str or None
        Folder the takes' relative paths are relative to (default: this process's).
    on_result : callable(result, n_done, n_total) or None
        Called as each take finishes (skipped ones first), in finishing order.

    Returns
    -------
    list of TakeResult
        In the order of ``takes``.
    """
    check_workers(n_workers)
    cwd = os.getcwd() if cwd is None else cwd
    results: dict[int, TakeResult] = {}
    n_total = len(takes)

    def finish(index: int, result: TakeResult) -> None:
        results[index] = result
        if on_result is not None:
            on_result(result, len(results), n_total)

    to_run = []
    for index, take in enumerate(takes):
        if not overwrite and is_done(take):
            finish(index, TakeResult(take.input, take.output, "skipped", None, 0.0))
        else:
            to_run.append(index)
    if to_run:
        distributed = import_distributed()
        # no more local workers than takes to run: each one costs a process start
        n_workers = min(default_workers() if n_workers is None else n_workers, len(to_run))
        with dask_client(n_workers, scheduler) as client:
            # pure=False: every submission is work to do, never a result Dask may share between equal calls
            futures = {client.submit(run_take, takes[index], cwd, pure=False): index for index in to_run}
            for future in distributed.as_completed(futures):
                index = futures[future]
                try:
                    result = future.result()
                except Exception as error:  # noqa: BLE001 -- the task itself died (e.g. its worker was killed)
                    take = takes[index]
                    result = TakeResult(take.input, take.output, "failed", None, 0.0,
                                        f"task failed: {type(error).__name__}: {error}")
                finish(index, result)
    return [results[index] for index in range(n_total)]


def summarize(results: Sequence[TakeResult], seconds: float) -> dict:
    """Totals of a batch: takes, ok, failed, skipped, and the batch's wall time ``seconds``."""
    counts = {status: sum(result.status == status for result in results) for status in ("ok", "failed", "skipped")}
    return {"takes": len(results), **counts, "seconds": seconds}
