"""Running a sweep: serially in-process, on an embedded LocalCluster, or on a scheduler."""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from tetherocp import progress as progress_messages
from tetherocp.io import OutputWriteError
from tetherocp.problem import ProblemError
from tetherocp.sweep.spec import Sweep
from tetherocp.sweep.store import SweepStore
from tetherocp.sweep.tasks import (
    apply_settings,
    base_scenario,
    checked_reference,
    resolved_reference,
    run_one,
    solve_row,
)


@dataclass
class SweepSummary:
    """What one call of :func:`run_sweep` did.

    Attributes
    ----------
    path : pathlib.Path
        The results file.
    total : int
        Runs (or chart points) the sweep defines.
    skipped : int
        Already in the file when the call started (``resume``).
    executed : int
        Tasks' records written by this call (runs, or chart points).
    failed : int
        Of those, recorded as failed.
    lost : int
        Tasks that did not come back (worker lost too often, or an unexpected error); they
        are not in the file, and ``--resume`` runs them again.
    errors : list of str
        The lost tasks' errors.
    seconds : float
        Wall time, s.
    workers : int
        Workers used (0: serial).
    """

    path: Path
    total: int
    skipped: int = 0
    executed: int = 0
    failed: int = 0
    lost: int = 0
    errors: list = field(default_factory=list)
    seconds: float = 0.0
    workers: int = 0

    @property
    def complete(self) -> bool:
        """Whether every run is in the file."""
        return self.skipped + self.executed == self.total


def default_workers() -> int:
    """Number of usable cores (the default of ``--workers``).

    Returns
    -------
    int
        The cores this process may run on, at least 1.
    """
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not on Linux
        return max(1, os.cpu_count() or 1)


def _tasks(sweep: Sweep, done: set[int]) -> list[tuple[Callable, dict, int]]:
    """(function, plain-data spec, records it yields) of every task still to run."""
    if sweep.kind == "runs":
        return [(run_one, sweep.run_spec(i), 1) for i in range(sweep.size) if i not in done]
    out = []
    for r, indices in enumerate(sweep.rows()):
        if not all(i in done for i in indices):
            out.append((solve_row, sweep.row_spec(r), len(indices)))
    return out


def _compile_once(spec: dict) -> None:
    """Build the kernels of a sweep's runs here, once, before any worker starts.

    The workers then load them from the kernel cache (on this machine, or wherever
    ``$TETHEROCP_CACHE`` points for all of them) instead of each compiling the same
    libraries at the same time; runs that differ in seed or noise level share them.
    """
    from tetherocp.codegen import Backend
    from tetherocp.simulation import build_experiment
    from tetherocp.simulation.loop import compile_kernels

    backend = Backend.resolve(spec.get("backend", "auto"))
    if backend != "c":
        return
    base = base_scenario(spec["scenario_path"], spec["scenario_sha256"])
    checked_reference(spec.get("reference_path", ""), spec.get("reference_sha256", ""))
    scenario, problem_settings = apply_settings(base, spec["settings"])
    reference = None
    if problem_settings and scenario.reference_path is not None:
        reference = resolved_reference(scenario, problem_settings)
    compile_kernels(build_experiment(scenario, reference), backend)


def _records(value) -> list[dict]:
    return value if isinstance(value, list) else [value]


def run_sweep(sweep: Sweep, output: str | Path, workers: int | None = None,
              scheduler: str | None = None, resume: bool = False, overwrite: bool = False,
              progress: bool = True,
              on_result: Callable[[list[dict], object], None] | None = None) -> SweepSummary:
    """Run every (missing) run of ``sweep`` and append it to ``output``.

    Parameters
    ----------
    sweep : Sweep
        From :func:`tetherocp.sweep.load_sweep`.
    output : str or pathlib.Path
        The HDF5 results file.
    workers : int, optional
        Worker processes of the embedded ``distributed.LocalCluster`` (one thread each);
        0 runs serially in this process; default: the number of cores. Ignored with
        ``scheduler``.
    scheduler : str, optional
        Address of a running Dask scheduler (e.g. ``"tcp://127.0.0.1:8786"``); its workers
        must see the same files (sweep, scenario, problem, reference orbit) at the same paths.
    resume : bool
        Reopen ``output`` and run only the runs it lacks (the stored sweep definition must
        match ``sweep``).
    overwrite : bool
        Replace an existing ``output`` (otherwise an existing file is refused).
    progress : bool
        Show a tqdm progress bar (with ETA) on stderr.
    on_result : callable, optional
        Called as ``on_result(records, client)`` after each task's records are written
        (``client`` is None when serial). A test hook: raising ``KeyboardInterrupt`` there
        interrupts the sweep as Ctrl-C would.

    Returns
    -------
    SweepSummary

    Raises
    ------
    ProblemError
        If ``output`` exists (without ``resume`` or ``overwrite``), cannot be resumed, or a
        worker cannot read the base files.
    KeyboardInterrupt
        When interrupted; every finished run is already in the file.
    OutputWriteError
        When the results file cannot take a finished run (full disk, quota, I/O error);
        every run appended before is in the file, and ``resume`` completes it.
    """
    output = Path(output)
    start = time.perf_counter()
    if scheduler is not None:
        # Before the results file exists: an unreachable scheduler must leave nothing behind.
        probe_scheduler(scheduler)
    if resume:
        if not output.exists():
            raise ProblemError(f"{output}: cannot resume: no such file (run without --resume "
                               "to start the sweep)")
        store = SweepStore.resume(output, sweep)
    else:
        if output.exists() and not overwrite:
            raise ProblemError(f"{output} exists; use --resume to complete it, or --overwrite "
                               "to start again")
        store = SweepStore.create(output, sweep)
    summary = SweepSummary(path=output, total=sweep.size)
    finished = False
    try:
        done = store.done()
        summary.skipped = len(done)
        tasks = _tasks(sweep, done)
        if tasks and sweep.kind == "runs":
            with progress_messages.enabled(progress), progress_messages.task(
                    f"{sweep.name}: building the runs' kernels once, before the workers start"):
                _compile_once(tasks[0][1])
        # The bar starts once the runs do (after the cluster's start-up line, not across it).
        bars: list = []

        def start_bar():
            bars.append(_progress_bar(sweep, summary, progress))

        try:
            def record(value, client):
                recs = [r for r in _records(value) if r["index"] not in done]
                store.append(recs)
                done.update(r["index"] for r in recs)
                summary.executed += len(recs)
                summary.failed += sum(r["status"] != "ok" for r in recs)
                bar = bars[0] if bars else None
                if bar is not None:
                    bar.update(len(recs))
                    bar.set_postfix(failed=summary.failed, refresh=False)
                if on_result is not None:
                    on_result(recs, client)

            if not tasks:
                pass
            elif scheduler is None and workers == 0:
                summary.workers = 0
                start_bar()
                with _interrupt_flag() as interrupted:
                    for fn, spec, _ in tasks:
                        with progress_messages.silenced():  # the sweep's bar says how far it is
                            value = fn(spec)
                        if interrupted:
                            # Ctrl-C during a CasADi call (e.g. CVODES) can come back as that
                            # run's failure rather than as KeyboardInterrupt: drop the run
                            # (--resume reruns it) instead of recording a false failure.
                            raise KeyboardInterrupt
                        record(value, None)
            else:
                _run_dask(tasks, sweep, summary, record, workers, scheduler, progress,
                          on_ready=start_bar)
            finished = True
        finally:
            if bars and bars[0] is not None:
                bars[0].close()
    finally:
        try:
            store.close()
        except OutputWriteError:
            if finished:
                raise
            # Another error is on its way out (e.g. the append that met a full disk); it
            # is the one to report.
        summary.seconds = time.perf_counter() - start
        if not finished and not resume and summary.executed == 0:
            # A new file that holds no run would only block the next attempt ("exists;
            # use --resume"): a sweep that failed before its first run leaves no file.
            output.unlink(missing_ok=True)
    return summary


def probe_scheduler(address: str, timeout_s: float = 5.0) -> None:
    """Fail fast when a ``tcp://`` scheduler address does not accept connections.

    Dask's client retries a refused connection until its timeout (10 s); a plain socket
    connect says at once whether anything listens there. Other protocols are left to Dask.

    Parameters
    ----------
    address : str
        The scheduler, ``tcp://HOST:PORT`` or ``HOST:PORT``.
    timeout_s : float
        How long to wait for the connection, s.

    Raises
    ------
    ProblemError
        If the address is malformed, refuses the connection, or does not answer within
        ``timeout_s`` seconds.
    """
    import socket
    from urllib.parse import urlsplit

    text = address if "://" in address else f"tcp://{address}"
    parts = urlsplit(text)
    if parts.scheme != "tcp":
        return
    try:
        host, port = parts.hostname, parts.port
    except ValueError:
        host = port = None
    if not host or port is None:
        raise ProblemError(f"--scheduler {address}: expected tcp://HOST:PORT")
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except TimeoutError:
        raise ProblemError(f"--scheduler {address}: no answer within {timeout_s:g} s") from None
    except OSError as exc:
        raise ProblemError(f"--scheduler {address}: cannot connect ({exc.strerror or exc})") \
            from None


@contextlib.contextmanager
def _interrupt_flag():
    """A list that becomes non-empty when SIGINT arrives (which still raises as usual)."""
    flag: list[bool] = []
    if threading.current_thread() is not threading.main_thread() or \
            signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        yield flag
        return

    def handler(signum, frame):
        flag.append(True)
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, handler)
    try:
        yield flag
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def _progress_bar(sweep: Sweep, summary: SweepSummary, progress: bool):
    if not progress:
        return None
    from tqdm import tqdm

    unit = "run" if sweep.kind == "runs" else "point"
    return tqdm(total=sweep.size, initial=summary.skipped, desc=sweep.name, unit=unit,
                file=sys.stderr, mininterval=0.5, smoothing=0.1)


def _run_dask(tasks, sweep: Sweep, summary: SweepSummary, record, workers, scheduler,
              show: bool = False, on_ready=None) -> None:
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise ProblemError("parallel sweeps need Dask: pip install 'tetherocp[sweep]' "
                           "(or run serially with --workers 0)") from None
    with contextlib.ExitStack() as stack:
        # Restored last, after the cluster is down (the stack unwinds in reverse).
        stack.callback(_set_dask_log_levels, _dask_log_levels())
        cluster, worker_pids = None, {}
        if scheduler is not None:
            try:
                client = stack.enter_context(Client(scheduler, timeout="10s"))
            except (OSError, TimeoutError) as exc:
                raise ProblemError(f"--scheduler {scheduler}: cannot connect ({exc})") from None
            summary.workers = len(client.nthreads())
        else:
            n = workers if workers is not None else default_workers()
            n = max(1, min(n, len(tasks)))
            # One single-threaded process per worker: CasADi's VM and the filter loop are
            # serial Python-level code, so threads would only contend for the GIL. No
            # dashboard: nothing should open a port beyond the cluster's own loopback ones.
            # No spilling: results are a few numbers, and Dask spills by pickling to disk.
            import dask

            stack.enter_context(dask.config.set({"distributed.worker.memory.target": False,
                                                 "distributed.worker.memory.spill": False}))
            with progress_messages.enabled(show), progress_messages.task(
                    f"{sweep.name}: starting {n} Dask worker process{'es' if n != 1 else ''}"), \
                    _children_ignore_sigint():
                # The scheduler's HTTP endpoints (health, metrics) are served even without a
                # dashboard, on the dashboard's port 8787 unless told otherwise: any free
                # loopback port, or a second cluster on the machine prints a warning.
                cluster = stack.enter_context(LocalCluster(
                    n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                    host="127.0.0.1", scheduler_kwargs={"dashboard_address": ":0"}))
                client = stack.enter_context(Client(cluster))
                worker_pids = client.run(os.getpid)
            summary.workers = n
        # First thing on the way out: a cluster being shut down logs every cancelled task
        # and closed connection (CancelledError, CommClosedError), none of it news.
        stack.callback(_set_dask_log_levels, dict.fromkeys(_DASK_LOGGERS, logging.CRITICAL + 1))
        if on_ready is not None:
            on_ready()
        # Unique keys: a submission never picks up a result an earlier sweep (say, the one
        # before --resume) left on a shared scheduler.
        futures = {}
        for fn, spec, _ in tasks:
            fut = client.submit(fn, spec, pure=False, key=_task_key(sweep, fn, spec))
            futures[fut.key] = fut
        try:
            for fut in as_completed(list(futures.values())):
                futures.pop(fut.key, None)
                try:
                    value = fut.result()
                except ProblemError as exc:
                    # A worker that cannot read the base files fails every task alike.
                    raise ProblemError(f"worker: {exc}") from None
                except Exception as exc:  # noqa: BLE001 - e.g. KilledWorker: resume reruns it
                    summary.lost += 1
                    summary.errors.append(f"{fut.key}: {type(exc).__name__}: {exc}")
                    continue
                finally:
                    fut.release()
                record(value, client)
        except KeyboardInterrupt:
            if cluster is not None:
                _stop_workers(cluster, worker_pids)
            raise
        finally:
            for fut in futures.values():
                fut.cancel()


#: The loggers of Dask's cluster machinery.
_DASK_LOGGERS = ("distributed", "tornado", "asyncio")


def _dask_log_levels() -> dict[str, int]:
    return {name: logging.getLogger(name).level for name in _DASK_LOGGERS}


def _set_dask_log_levels(levels: dict[str, int]) -> None:
    for name, level in levels.items():
        logging.getLogger(name).setLevel(level)


def _stop_workers(cluster, pids: dict) -> None:
    """Stop the embedded cluster's worker processes at once, on Ctrl-C.

    A worker asked to close in the middle of a run (a long CasADi call) cancels it with a
    warning and is killed by its nanny after seconds anyway; its run is lost either way
    (``--resume`` runs it again). Killed outright, it says nothing; its nanny is told not
    to start another.
    """
    _set_dask_log_levels(dict.fromkeys(_DASK_LOGGERS, logging.CRITICAL + 1))
    for nanny in getattr(cluster, "workers", {}).values():
        if hasattr(nanny, "auto_restart"):
            nanny.auto_restart = False
    for pid in pids.values():
        with contextlib.suppress(OSError):
            os.kill(int(pid), signal.SIGKILL)


@contextlib.contextmanager
def _children_ignore_sigint():
    """Ignore SIGINT while the worker processes are started, so that they inherit it.

    Ctrl-C signals the terminal's whole process group: without this every worker would
    stop with a KeyboardInterrupt traceback of its own while this process, which keeps the
    finished runs and shuts the cluster down, reports the interruption once. An ignored
    signal stays ignored across the exec of a spawned interpreter (Python installs its
    handler only over the default one). A Ctrl-C in those seconds is lost; press it again.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, before)


def _task_key(sweep: Sweep, fn, spec: dict) -> str:
    import uuid

    what = f"run-{spec['index']}" if fn is run_one else f"row-{spec['row']}"
    return f"tetherocp-sweep-{sweep.name}-{what}-{uuid.uuid4().hex[:8]}"
