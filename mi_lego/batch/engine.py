"""A small resumable task-graph runner on Dask ``distributed``.

A job is a list of :class:`Task` objects. Each names a plain module-level function by
dotted path, a JSON config, the files it writes (relative to the job's output folder) and
the tasks whose outputs it reads. :func:`run_tasks` orders them, skips what an earlier run
already finished, runs the rest (in-process, on a local cluster of worker processes, or on
an existing ``dask scheduler``) and writes ``OUT/manifest.json``.

Contract of a task function::

    def fn(config: dict, out_dir: pathlib.Path, dep_outputs: dict[str, tuple[pathlib.Path, ...]]) -> None

It writes every path in ``Task.outputs`` (under ``out_dir``), each atomically
(:func:`mi_lego.io.atomic_path`), and raises on failure. ``dep_outputs`` maps each
dependency key to the absolute paths of that dependency's outputs. After the function
returns, the engine checks the outputs exist and writes a done-record
``OUT/.tasks/<key>.json`` (sizes, sha256, wall time, host, pid, a fingerprint of
``fn`` + ``config`` + ``outputs``).

Resume rule: a task is ``cached`` (not run) when its done-record exists, the record's
fingerprint matches the task (same function, config and outputs) and every output exists
with the recorded size. Otherwise it runs again, overwriting its outputs. A killed job
loses at most the tasks that were running; temporary files a killed attempt left next to
its outputs are removed before the task runs again.

Every worker must see ``out_dir`` at the same path (one machine, or a shared file system).
Local-cluster workers are spawned processes: a script that calls :func:`run_tasks` needs the
usual ``if __name__ == "__main__":`` guard.
"""

from __future__ import annotations

import contextlib
import dataclasses
import glob
import hashlib
import importlib
import json
import logging
import os
import re
import socket
import time
import traceback
import uuid
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Iterable, Sequence

from ..errors import MiLegoError

STATUSES = ("done", "cached", "failed", "skipped", "interrupted")
TASKS_DIR = ".tasks"
MANIFEST = "manifest.json"
_KEY_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9._+-]*$")
_THREADS: int | None = None  # CPU threads the running task may use (None: the whole machine)


class BatchError(MiLegoError):
    """A job that cannot run as given (bad task list, unreachable scheduler, bad inputs), or a
    failed job (:meth:`Manifest.raise_if_failed`). One line, for the user."""


@dataclass(frozen=True)
class Task:
    """One unit of work.

    Attributes:
        key: unique in the job, filesystem-safe (``[A-Za-z0-9_][A-Za-z0-9._+-]*``).
        fn: ``"package.module:function"``, a plain module-level function (so it pickles and
            imports on every worker), called as ``fn(config, out_dir, dep_outputs)``.
        config: JSON-serialisable keyword data for ``fn``.
        outputs: paths relative to the job's output folder that ``fn`` writes.
        deps: keys of the tasks whose outputs ``fn`` reads.
    """

    key: str
    fn: str
    config: dict = field(default_factory=dict, hash=False)
    outputs: tuple[str, ...] = ()
    deps: tuple[str, ...] = ()

    def __post_init__(self):
        # accept lists for convenience; store tuples (the dataclass is frozen)
        for name in ("outputs", "deps"):
            v = getattr(self, name)
            object.__setattr__(self, name, (str(v),) if isinstance(v, (str, os.PathLike)) else tuple(str(x) for x in v))

    def fingerprint(self) -> str:
        """sha256 of ``fn``, ``config`` and ``outputs``: a done-record only counts for the same task."""
        doc = json.dumps({"fn": self.fn, "config": self.config, "outputs": list(self.outputs)},
                         sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(doc.encode()).hexdigest()


@dataclass
class TaskResult:
    """What happened to one task in one :func:`run_tasks` call."""

    key: str
    status: str  # one of STATUSES
    outputs: tuple[str, ...] = ()
    error: str | None = None  # "ExceptionType: message", or why it was skipped
    wall_s: float | None = None  # the task function's own time (this run, or the cached record's)
    host: str | None = None
    pid: int | None = None
    started: str | None = None
    finished: str | None = None
    log: str | None = None  # traceback file (relative to out_dir) of a failed task

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["outputs"] = list(self.outputs)
        return d


@dataclass
class Manifest:
    """The record of one :func:`run_tasks` call (also written to ``OUT/manifest.json``)."""

    out_dir: Path
    tasks: dict[str, TaskResult]
    scheduler: str
    started: str
    finished: str
    wall_s: float
    versions: dict = field(default_factory=dict)
    machine: dict = field(default_factory=dict)

    def _with(self, *statuses: str) -> dict[str, TaskResult]:
        return {k: r for k, r in self.tasks.items() if r.status in statuses}

    @property
    def done(self) -> dict[str, TaskResult]:
        """Tasks whose outputs are in place: ``done`` this run or ``cached`` from an earlier one."""
        return self._with("done", "cached")

    @property
    def ran(self) -> dict[str, TaskResult]:
        """Tasks that ran (and succeeded) in this call."""
        return self._with("done")

    @property
    def cached(self) -> dict[str, TaskResult]:
        return self._with("cached")

    @property
    def failed(self) -> dict[str, TaskResult]:
        return self._with("failed")

    @property
    def skipped(self) -> dict[str, TaskResult]:
        return self._with("skipped")

    @property
    def statuses(self) -> dict[str, str]:
        """``{key: status}``."""
        return {k: r.status for k, r in self.tasks.items()}

    def counts(self) -> dict[str, int]:
        return {s: sum(r.status == s for r in self.tasks.values()) for s in STATUSES}

    def summary(self) -> str:
        """``"3 done, 1 cached, 1 failed, 1 skipped"`` (zero counts of failed/skipped omitted)."""
        c = self.counts()
        parts = [f"{c['done']} done", f"{c['cached']} cached"]
        parts += [f"{c[s]} {s}" for s in ("failed", "skipped", "interrupted") if c[s]]
        return ", ".join(parts)

    def raise_if_failed(self) -> None:
        """Raise :class:`BatchError` (one line) when a task failed, was skipped or did not run."""
        bad = {k: r for k, r in self.tasks.items() if r.status not in ("done", "cached")}
        if bad:
            first = next(iter(self.failed.values()), None) or next(iter(bad.values()))
            raise BatchError(f"{len(bad)} of {len(self.tasks)} tasks did not finish ({self.summary()}); "
                             f"first: {first.key}: {first.error}; see {self.out_dir / MANIFEST}")

    def to_json(self) -> dict:
        return {"out_dir": str(self.out_dir), "scheduler": self.scheduler, "started": self.started,
                "finished": self.finished, "wall_s": self.wall_s, "counts": self.counts(),
                "versions": self.versions, "machine": self.machine,
                "tasks": {k: r.to_json() for k, r in self.tasks.items()}}


def task_threads() -> int | None:
    """CPU threads the running task may use (for Dr.Jit / torch thread pools).

    ``None`` in ``scheduler="sync"`` mode (the task has the machine); on a cluster, the
    machine's cores divided by the local cluster's task slots (at least 1), or 1 on an
    existing scheduler.
    """
    return _THREADS


# ----------------------------------------------------------------------------- validation

def resolve_fn(spec: str) -> Callable:
    """``"package.module:function"`` -> the function; raises :class:`BatchError`."""
    mod, sep, name = str(spec).partition(":")
    if not sep or not mod or not name or not name.isidentifier():
        raise BatchError(f"fn {spec!r}: expected 'package.module:function'")
    try:
        module = importlib.import_module(mod)
    except Exception as e:  # noqa: BLE001 - any import failure is the same user error
        raise BatchError(f"fn {spec!r} does not import ({type(e).__name__}: {e})") from None
    fn = getattr(module, name, None)
    if not callable(fn):
        raise BatchError(f"fn {spec!r}: module {mod} has no function {name!r}")
    return fn


def _check_output_path(task: Task, rel: str) -> None:
    p = Path(rel)
    if not rel or p.is_absolute() or ".." in p.parts or p.parts[0] in (TASKS_DIR, MANIFEST) or rel.endswith("/"):
        raise BatchError(f"task {task.key}: output {rel!r} must be a file path inside the output folder "
                         f"(relative, no '..', not under {TASKS_DIR}/ or {MANIFEST})")


def toposort(tasks: Sequence[Task]) -> list[Task]:
    """Validate ``tasks`` and return them in dependency order (stable: input order among equals).

    Raises :class:`BatchError` on a non-Task item, a duplicate or unsafe key, an unknown
    dependency, a dependency cycle, an output path outside the folder or written by two
    tasks, a config that is not JSON, or an ``fn`` that does not import.
    """
    by_key: dict[str, Task] = {}
    owner: dict[str, str] = {}
    for t in tasks:
        if not isinstance(t, Task):
            raise BatchError(f"expected Task objects, got {type(t).__name__}")
        if not isinstance(t.key, str) or not _KEY_RE.match(t.key):
            raise BatchError(f"task key {t.key!r} is not filesystem-safe (letters, digits, '._+-'; "
                             "not starting with '.', '+' or '-')")
        if t.key in by_key:
            raise BatchError(f"duplicate task key {t.key!r}")
        by_key[t.key] = t
        if not isinstance(t.config, dict):
            raise BatchError(f"task {t.key}: config must be a dict, got {type(t.config).__name__}")
        try:
            json.dumps(t.config, allow_nan=False)
        except (TypeError, ValueError) as e:
            raise BatchError(f"task {t.key}: config is not JSON-serialisable ({e})") from None
        for rel in t.outputs:
            _check_output_path(t, rel)
            norm = os.path.normpath(rel)
            if norm in owner:
                raise BatchError(f"output {rel!r} is written by two tasks: {owner[norm]} and {t.key}")
            owner[norm] = t.key
    for t in by_key.values():
        for d in t.deps:
            if d not in by_key:
                raise BatchError(f"task {t.key}: unknown dependency {d!r}")
            if d == t.key:
                raise BatchError(f"task {t.key} depends on itself")
    # Kahn's algorithm, input order among the ready tasks
    indeg = {k: len(set(t.deps)) for k, t in by_key.items()}
    users: dict[str, list[str]] = {k: [] for k in by_key}
    for t in by_key.values():
        for d in set(t.deps):
            users[d].append(t.key)
    order: list[Task] = []
    ready = [k for k in by_key if indeg[k] == 0]
    while ready:
        k = ready.pop(0)
        order.append(by_key[k])
        for u in users[k]:
            indeg[u] -= 1
            if indeg[u] == 0:
                ready.append(u)
    if len(order) < len(by_key):
        raise BatchError(f"dependency cycle: {' -> '.join(_find_cycle(by_key, {k for k in indeg if indeg[k]}))}")
    for spec in dict.fromkeys(t.fn for t in order):
        resolve_fn(spec)
    return order


def _find_cycle(by_key: dict[str, Task], left: set[str]) -> list[str]:
    start = min(left)
    path, seen = [start], {start: 0}
    k = start
    while True:  # every task left has a dependency that is left too: walk until one repeats
        k = next(d for d in by_key[k].deps if d in left)
        if k in seen:
            return path[seen[k]:] + [k]
        seen[k] = len(path)
        path.append(k)


# ----------------------------------------------------------------------------- records

def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def record_path(out_dir: str | os.PathLike, key: str) -> Path:
    """The done-record of task ``key``: ``out_dir/.tasks/<key>.json``."""
    return Path(out_dir) / TASKS_DIR / f"{key}.json"


def read_record(out_dir: str | os.PathLike, task: Task) -> dict | None:
    """The task's done-record when it still vouches for the outputs (see the module docstring), else None."""
    p = record_path(out_dir, task.key)
    try:
        rec = json.loads(p.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(rec, dict) or rec.get("fingerprint") != task.fingerprint():
        return None
    files = rec.get("outputs") or {}
    for rel in task.outputs:
        try:
            if (Path(out_dir) / rel).stat().st_size != files[rel]["size"]:
                return None
        except (OSError, KeyError, TypeError):
            return None
    return rec


def _clean_partial(path: Path) -> None:
    """Remove temporary files that a killed :func:`mi_lego.io.atomic_path` left next to ``path``."""
    pattern = os.path.join(glob.escape(str(path.parent)), f".{glob.escape(path.stem)}.*.tmp{glob.escape(path.suffix)}")
    for tmp in glob.glob(pattern):
        with contextlib.suppress(OSError):
            os.unlink(tmp)


def _execute(task: Task, out_dir: str, dep_outputs: dict[str, list[str]], threads: int | None) -> dict:
    """Run one task where it lands (worker process or in-process); never raises for the task's own errors.

    Returns a :class:`TaskResult` as a dict (plain data travels back from workers).
    """
    from ..io import atomic_write_text

    global _THREADS
    out = Path(out_dir)
    host, pid = socket.gethostname(), os.getpid()
    started = _now()
    log_rel = f"{TASKS_DIR}/{task.key}.error.log"
    t0 = time.perf_counter()
    with contextlib.suppress(OSError):
        record_path(out, task.key).unlink()
    for rel in task.outputs:
        _clean_partial(out / rel)
    prev, _THREADS = _THREADS, threads
    try:
        fn = resolve_fn(task.fn)
        fn(dict(task.config), out, {k: tuple(Path(p) for p in v) for k, v in dep_outputs.items()})
        missing = [rel for rel in task.outputs if not (out / rel).is_file()]
        if missing:
            raise BatchError(f"{task.fn} returned without writing {', '.join(missing)}")
        wall = time.perf_counter() - t0
        files = {rel: {"size": (out / rel).stat().st_size, "sha256": _sha256(out / rel)} for rel in task.outputs}
        rec = {"key": task.key, "fn": task.fn, "fingerprint": task.fingerprint(), "outputs": files,
               "wall_s": wall, "host": host, "pid": pid, "started": started, "finished": _now()}
        atomic_write_text(record_path(out, task.key), json.dumps(rec, indent=1) + "\n")
        with contextlib.suppress(OSError):
            (out / log_rel).unlink()
        return TaskResult(task.key, "done", task.outputs, None, wall, host, pid, started, rec["finished"]).to_json()
    except Exception as e:  # noqa: BLE001 - a task's failure is data, the job goes on
        wall = time.perf_counter() - t0
        msg = f"{type(e).__name__}: {e}"
        with contextlib.suppress(OSError):
            atomic_write_text(out / log_rel, f"task {task.key} ({task.fn}) failed on {host} pid {pid} at {_now()}\n"
                                             f"config: {json.dumps(task.config)}\n\n{traceback.format_exc()}")
        return TaskResult(task.key, "failed", task.outputs, msg, wall, host, pid, started, _now(), log_rel).to_json()
    finally:
        _THREADS = prev


# ----------------------------------------------------------------------------- schedulers

@contextlib.contextmanager
def _client(scheduler: str | None, n_workers: int | None, threads_per_worker: int, retries: int,
            connect_timeout: float):
    """Yield ``(client, address, threads per task)``."""
    try:
        from distributed import Client, LocalCluster
    except ImportError as e:  # pragma: no cover - a dependency of the package
        raise BatchError(f"dask.distributed is not installed ({e}); use scheduler='sync'") from None
    if scheduler in (None, "", "local"):
        n = int(n_workers or os.cpu_count() or 1)
        if n < 1 or threads_per_worker < 1:
            raise BatchError(f"n_workers and threads_per_worker must be >= 1 (got {n}, {threads_per_worker})")
        threads = max(1, (os.cpu_count() or 1) // (n * threads_per_worker))
        # the scheduler and nannies run in this process: their logs (worker restarts, lost keys)
        # would interleave with the progress bar; what matters ends up in the manifest
        loggers = [logging.getLogger(name) for name in ("distributed", "bokeh", "tornado")]
        levels = [lg.level for lg in loggers]
        for lg in loggers:
            lg.setLevel(logging.CRITICAL)
        try:
            cluster = LocalCluster(n_workers=n, threads_per_worker=threads_per_worker, processes=True,
                                   host="127.0.0.1", dashboard_address=None, silence_logs=logging.CRITICAL,
                                   scheduler_kwargs={"allowed_failures": int(retries)})
            try:
                client = Client(cluster, set_as_default=False)
                try:
                    yield client, cluster.scheduler_address, threads
                finally:
                    client.close()
            finally:
                cluster.close()
        finally:
            for lg, level in zip(loggers, levels):
                lg.setLevel(level)
        return
    if "://" not in scheduler:
        raise BatchError(f"scheduler {scheduler!r}: expected 'sync', nothing (a local cluster) or "
                         "an address like tcp://HOST:PORT")
    try:
        client = Client(scheduler, timeout=connect_timeout, set_as_default=False)
    except Exception:  # noqa: BLE001 - OSError / TimeoutError / CommClosedError: all "no answer"
        raise BatchError(f"scheduler {scheduler}: no answer within {connect_timeout:g} s; start one with "
                         "`dask scheduler` or leave --scheduler out") from None
    try:
        yield client, scheduler, 1
    finally:
        client.close()


def _killed_message(exc: BaseException) -> str:
    name = type(exc).__name__
    if name == "KilledWorker":
        n = getattr(exc, "allowed_failures", None)
        tries = f" on {n + 1} workers" if isinstance(n, int) else ""
        return (f"KilledWorker: the worker process died each time it ran this task{tries} "
                "(a crash or out of memory?)")
    return f"{name}: {exc}"


def run_tasks(tasks: Iterable[Task], out_dir: str | os.PathLike, scheduler: str | None = None,
              n_workers: int | None = None, threads_per_worker: int = 1, retries: int = 1,
              progress: bool = True, connect_timeout: float = 10.0) -> Manifest:
    """Run ``tasks`` into ``out_dir``; return (and write ``out_dir/manifest.json``) the :class:`Manifest`.

    Args:
        tasks: the job. Checked first (:func:`toposort`); a bad job raises :class:`BatchError`
            before anything runs.
        out_dir: the job's output folder (created). Tasks whose done-record and outputs are
            in place are ``cached`` and do not run.
        scheduler: ``None`` / ``"local"``: start a :class:`distributed.LocalCluster` of worker
            processes on this machine; ``"tcp://HOST:PORT"``: use that running ``dask scheduler``;
            ``"sync"``: run everything in this process, one task after another.
        n_workers: local cluster size (default ``os.cpu_count()``).
        threads_per_worker: task slots per local worker process.
        retries: for a local cluster, how many times a task whose worker process died is tried
            again (distributed's ``allowed-failures``). An existing scheduler applies its own
            ``distributed.scheduler.allowed-failures``. A task that raises is not retried.
        progress: show a tqdm bar (done / cached / failed / skipped counts).
        connect_timeout: seconds to wait for an existing scheduler to answer.

    A failed task is recorded with ``"ExceptionType: message"`` (traceback in
    ``out_dir/.tasks/<key>.error.log``); the tasks that depend on it, directly or not, are
    ``skipped`` (``"dependency KEY failed"``); everything else goes on. Raises
    :class:`BatchError` only for a bad job or an unreachable scheduler: call
    :meth:`Manifest.raise_if_failed` to turn failed tasks into an exception.
    """
    from tqdm.auto import tqdm

    from ..io import atomic_write_text, machine_info, package_versions

    order = toposort(list(tasks))
    if scheduler is not None and not isinstance(scheduler, str):
        raise BatchError(f"scheduler {scheduler!r}: expected a string")
    out = Path(out_dir).resolve()
    t_start, started = time.perf_counter(), _now()
    by_key = {t.key: t for t in order}
    results: dict[str, TaskResult] = {}
    for t in order:
        rec = read_record(out, t)
        if rec is not None:
            results[t.key] = TaskResult(t.key, "cached", t.outputs, None, rec.get("wall_s"), rec.get("host"),
                                        rec.get("pid"), rec.get("started"), rec.get("finished"))
    todo = [t for t in order if t.key not in results]
    users: dict[str, list[str]] = {k: [] for k in by_key}
    for t in order:
        for d in dict.fromkeys(t.deps):
            users[d].append(t.key)
    submitted: set[str] = set()

    with contextlib.ExitStack() as stack:
        client, threads, address = None, None, "sync"
        if todo and scheduler != "sync":  # connect (or start a cluster) before anything is written
            client, address, threads = stack.enter_context(
                _client(scheduler, n_workers, threads_per_worker, retries, connect_timeout))
        elif scheduler != "sync":
            address = scheduler or "local (nothing to run)"
        out.mkdir(parents=True, exist_ok=True)
        (out / TASKS_DIR).mkdir(exist_ok=True)
        bar = tqdm(total=len(order), desc=f"batch {out.name}", unit="task", disable=not progress, leave=True)
        bar.update(len(results))

        def postfix() -> None:
            c = {s: sum(r.status == s for r in results.values()) for s in STATUSES}
            bar.set_postfix_str(f"done {c['done']} cached {c['cached']} failed {c['failed']} "
                                f"skipped {c['skipped']}", refresh=False)

        def dep_paths(t: Task) -> dict[str, list[str]]:
            return {d: [str(out / rel) for rel in by_key[d].outputs] for d in t.deps}

        def skip_users(key: str, root: str) -> None:
            for u in users[key]:
                if u not in results:
                    results[u] = TaskResult(u, "skipped", by_key[u].outputs, f"dependency {root} failed")
                    bar.update(1)
                    skip_users(u, root)

        def ok(key: str) -> bool:
            return key in results and results[key].status in ("done", "cached")

        def record(res: TaskResult) -> list[Task]:
            """Record ``res``; return the tasks it made ready (marked submitted)."""
            results[res.key] = res
            if res.status == "failed":
                skip_users(res.key, res.key)
            postfix()
            bar.update(1)
            new = [] if not ok(res.key) else [by_key[u] for u in users[res.key] if u not in results
                                               and u not in submitted and all(ok(d) for d in by_key[u].deps)]
            submitted.update(t.key for t in new)
            return new

        postfix()
        ready = [t for t in todo if all(ok(d) for d in t.deps)]
        submitted.update(t.key for t in ready)
        try:
            if client is None:  # sync: in this process, in order
                while ready:
                    t = ready.pop(0)
                    ready.extend(record(TaskResult(**_execute(t, str(out), dep_paths(t), None))))
            elif ready:
                from distributed import as_completed

                token = uuid.uuid4().hex[:8]
                key_of: dict[str, str] = {}
                ac = as_completed(loop=client.loop)

                def submit(t: Task) -> None:
                    fut = client.submit(_execute, t, str(out), dep_paths(t), threads,
                                        key=f"mi-lego-batch-{t.key}-{token}", pure=False)
                    key_of[fut.key] = t.key
                    ac.add(fut)

                for t in ready:
                    submit(t)
                for fut in ac:
                    k = key_of.pop(fut.key)
                    if fut.status == "finished":
                        res = TaskResult(**fut.result())
                    else:  # the wrapper never raises: a dead worker, or a pickling / transport problem
                        res = TaskResult(k, "failed", by_key[k].outputs, _killed_message(fut.exception()))
                        for rel in by_key[k].outputs:  # what the dead attempt left half-written
                            _clean_partial(out / rel)
                    fut.release()
                    for t in record(res):
                        submit(t)
        finally:
            for t in order:
                if t.key not in results:
                    results[t.key] = TaskResult(t.key, "interrupted", t.outputs,
                                                "the job stopped before this task finished")
            postfix()
            bar.close()
            manifest = Manifest(out, {t.key: results[t.key] for t in order}, address, started, _now(),
                                time.perf_counter() - t_start, package_versions(), machine_info())
            atomic_write_text(out / MANIFEST, json.dumps(manifest.to_json(), indent=1) + "\n")
    return manifest


def load_manifest(out_dir: str | os.PathLike) -> Manifest:
    """Read ``out_dir/manifest.json`` back into a :class:`Manifest`."""
    p = Path(out_dir) / MANIFEST
    try:
        doc = json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise BatchError(f"{p}: cannot read the manifest ({e})") from None
    tasks = {k: TaskResult(**{**r, "outputs": tuple(r.get("outputs") or ())}) for k, r in doc["tasks"].items()}
    return Manifest(Path(doc["out_dir"]), tasks, doc["scheduler"], doc["started"], doc["finished"],
                    doc["wall_s"], doc.get("versions") or {}, doc.get("machine") or {})


__all__ = ["BatchError", "Manifest", "Task", "TaskResult", "load_manifest", "read_record", "record_path",
           "resolve_fn", "run_tasks", "task_threads", "toposort"]
