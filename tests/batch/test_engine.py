"""The batch engine: sync vs local cluster, a worker killed mid-task, resume, failures, bad input.

The toy task functions live in ``mi_lego.batch._selftest`` (worker processes import them
by dotted path; they cannot import this folder).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from mi_lego.batch import BatchError, Task, load_manifest, run_tasks
from mi_lego.batch.engine import record_path

T = "mi_lego.batch._selftest:"


def _t(key, fn, deps=(), out=None, **config):
    out = out or f"{key}.json"
    return Task(key, T + fn, {"out": out, **config}, (out,), tuple(deps))


def dag(marker: Path | None = None) -> list[Task]:
    """a=9, b=16, c=1+a+b=26 (in a sub-folder), d=c=26, e=7 independent, f fails, g after f and a."""
    c_fn = dict(fn="die_once", marker=str(marker)) if marker else dict(fn="add")
    return [
        _t("a", "square", x=3, sleep=0.2),
        _t("b", "square", x=4, sleep=0.2),
        _t("c", deps=("a", "b"), out="sub/c.json", x=1, **c_fn),
        _t("d", "add", deps=("c",)),
        _t("e", "add", x=7, sleep=0.2),
        _t("f", "fail", message="toy failure 42"),
        _t("g", "add", deps=("f", "a")),
        _t("h", "add", deps=("g",)),
    ]


EXPECTED = {"a.json": 9, "b.json": 16, "sub/c.json": 26, "d.json": 26, "e.json": 7}
STATUSES = {"a": "done", "b": "done", "c": "done", "d": "done", "e": "done", "f": "failed",
            "g": "skipped", "h": "skipped"}


def files(root: Path) -> dict[str, bytes]:
    """Every output file (manifest and done-records aside) -> its bytes."""
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and ".tasks" not in p.parts and p.name != "manifest.json"}


def value(root: Path, rel: str):
    return json.loads((root / rel).read_text())["value"]


@pytest.fixture(scope="module")
def sync_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sync")
    return out, run_tasks(dag(), out, scheduler="sync", progress=False)


def test_sync_run_values_failure_and_manifest(sync_run):
    out, m = sync_run
    assert m.statuses == STATUSES
    assert {rel: value(out, rel) for rel in EXPECTED} == EXPECTED
    assert not (out / "f.json").exists() and not (out / "g.json").exists()
    assert m.failed["f"].error == "ValueError: toy failure 42"
    assert "toy failure 42" in (out / m.failed["f"].log).read_text()
    assert "Traceback" in (out / m.failed["f"].log).read_text()
    assert m.skipped["g"].error == "dependency f failed" and m.skipped["h"].error == "dependency f failed"
    assert sorted(m.done) == ["a", "b", "c", "d", "e"]
    doc = json.loads((out / "manifest.json").read_text())
    assert {k: r["status"] for k, r in doc["tasks"].items()} == STATUSES
    assert doc["tasks"]["f"]["error"] == "ValueError: toy failure 42"
    assert doc["scheduler"] == "sync" and doc["versions"]["mi_lego"] and doc["machine"]["cpu_count"] >= 1
    assert doc["counts"] == {"done": 5, "cached": 0, "failed": 1, "skipped": 2, "interrupted": 0}
    rec = json.loads(record_path(out, "c").read_text())
    assert rec["outputs"]["sub/c.json"]["size"] == (out / "sub/c.json").stat().st_size
    assert len(rec["outputs"]["sub/c.json"]["sha256"]) == 64 and rec["wall_s"] >= 0 and rec["pid"] > 0
    assert not record_path(out, "f").exists()
    assert load_manifest(out).statuses == STATUSES
    with pytest.raises(BatchError, match=r"3 of 8 tasks did not finish .*first: f: ValueError: toy failure 42"):
        m.raise_if_failed()


def test_local_cluster_matches_sync(sync_run, tmp_path):
    ref, m_ref = sync_run
    m = run_tasks(dag(), tmp_path, n_workers=2, progress=False)
    assert m.statuses == m_ref.statuses
    assert m.failed["f"].error == m_ref.failed["f"].error
    assert files(tmp_path) == files(ref)
    assert m.scheduler.startswith("tcp://127.0.0.1:")


def test_worker_killed_mid_task(sync_run, tmp_path):
    """Task c SIGKILLs its worker process halfway through writing its output, the first time."""
    ref, _ = sync_run
    marker = tmp_path / "killed.pid"
    out = tmp_path / "job"
    m = run_tasks(dag(marker), out, n_workers=2, retries=1, progress=False)
    assert marker.exists(), "the toy task did not kill its worker"
    assert m.statuses == STATUSES
    rec = json.loads(record_path(out, "c").read_text())
    assert rec["pid"] != int(marker.read_text())  # the retry ran in another process
    assert files(out) == files(ref)  # each output exactly once, correct bytes, no temp file left
    assert not [p for p in out.rglob("*tmp*")]
    assert len(list((out / ".tasks").glob("*.json"))) == len(m.done) == 5


def test_resume(tmp_path):
    tasks = [t for t in dag() if t.key in "abcde"]
    m1 = run_tasks(tasks, tmp_path, scheduler="sync", progress=False)
    assert set(m1.statuses.values()) == {"done"}
    before = files(tmp_path)
    stamps = {p.name: p.stat().st_mtime_ns for p in (tmp_path / ".tasks").iterdir()}
    m2 = run_tasks(tasks, tmp_path, scheduler="sync", progress=False)
    assert set(m2.statuses.values()) == {"cached"}
    assert {p.name: p.stat().st_mtime_ns for p in (tmp_path / ".tasks").iterdir()} == stamps
    (tmp_path / "sub/c.json").unlink()
    m3 = run_tasks(tasks, tmp_path, scheduler="sync", progress=False)
    assert m3.statuses == {"a": "cached", "b": "cached", "c": "done", "d": "cached", "e": "cached"}
    assert files(tmp_path) == before
    # a changed config is a different task: only that one reruns
    tasks[4] = _t("e", "add", x=8)
    m4 = run_tasks(tasks, tmp_path, scheduler="sync", progress=False)
    assert list(m4.ran) == ["e"] and value(tmp_path, "e.json") == 8


def test_bad_scheduler_address_is_quick(tmp_path):
    t0 = time.perf_counter()
    with pytest.raises(BatchError, match=r"^scheduler tcp://127\.0\.0\.1:1: no answer within 1 s; start one "
                                         r"with `dask scheduler` or leave --scheduler out$"):
        run_tasks(dag(), tmp_path, scheduler="tcp://127.0.0.1:1", progress=False, connect_timeout=1.0)
    assert time.perf_counter() - t0 < 8
    assert not (tmp_path / "a.json").exists()
    with pytest.raises(BatchError, match="expected 'sync'"):
        run_tasks(dag(), tmp_path, scheduler="127.0.0.1:1", progress=False)


@pytest.mark.parametrize("tasks, message", [
    ([_t("a", "square", x=1), _t("a", "square", x=2, out="a2.json")], r"^duplicate task key 'a'$"),
    ([_t("a", "add", deps=("zz",))], r"^task a: unknown dependency 'zz'$"),
    ([_t("a", "add", deps=("c",)), _t("b", "add", deps=("a",)), _t("c", "add", deps=("b",)),
      _t("x", "square", x=1)], r"^dependency cycle: a -> c -> b -> a$"),
    ([_t("a", "add", deps=("a",))], r"^task a depends on itself$"),
    ([Task("a", "mi_lego.no_such_module:f", {}, ("a.json",))],
     r"^fn 'mi_lego.no_such_module:f' does not import \(ModuleNotFoundError: No module named "),
    ([Task("a", T + "nope", {}, ("a.json",))], r"module mi_lego.batch._selftest has no function 'nope'"),
    ([Task("a", "mi_lego.batch._selftest.square", {}, ("a.json",))], r"expected 'package.module:function'"),
    ([Task("a/b", T + "square", {}, ("a.json",))], r"^task key 'a/b' is not filesystem-safe"),
    ([Task("a", T + "square", {"x": {1, 2}}, ("a.json",))], r"^task a: config is not JSON-serialisable"),
    ([Task("a", T + "square", {}, ("../a.json",))], r"^task a: output '../a.json' must be a file path inside"),
    ([_t("a", "square", x=1), _t("b", "square", x=2, out="a.json")], r"^output 'a.json' is written by two tasks"),
])
def test_bad_input_raises_before_running(tmp_path, tasks, message):
    with pytest.raises(BatchError, match=message):
        run_tasks(tasks + [_t("ok", "square", x=2)], tmp_path, scheduler="sync", progress=False)
    assert not list(tmp_path.iterdir())  # nothing ran, nothing written


def test_worker_killed_without_retries_fails_that_task_only(tmp_path):
    m = run_tasks(dag(tmp_path / "killed.pid"), tmp_path / "job", n_workers=2, retries=0, progress=False)
    assert m.statuses == {**STATUSES, "c": "failed", "d": "skipped"}
    assert m.failed["c"].error.startswith("KilledWorker: the worker process died each time it ran this task")
    assert m.skipped["d"].error == "dependency c failed"
    assert value(tmp_path / "job", "e.json") == 7 and not (tmp_path / "job/sub/c.json").exists()
    assert not list((tmp_path / "job").rglob("*tmp*"))  # the dead attempt's half-written file is gone
