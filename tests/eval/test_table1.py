"""Table 1 as a Dask job: a local cluster with a worker killed mid-run gives the single-process
table exactly; a failed encoding loses one target only; bad requests are one line."""

from __future__ import annotations

import json
import os
import signal
import threading
import time

import pytest

from mi_lego.eval import table1 as T
from mi_lego.batch import run_tasks


def tiny() -> T.Table1Config:
    return T.Table1Config(styles=["big_eyes"], methods=["lego", "lego_vertex", "lego_readback", "lego_no-detail", "dt", "offset_encoded", "offset_true",
                                                        "span"],
                          forms=["original", "simplified"], n_identities=2, expressive=False, dlib=False,
                          encoder_scores=False, expression_identities=1)


@pytest.fixture(scope="module")
def sync_table(tmp_path_factory):
    out = tmp_path_factory.mktemp("t1sync")
    cfg = tiny()
    m = run_tasks(T.build_tasks(cfg, out), out, scheduler="sync", progress=False)
    assert not m.failed, {k: r.error for k, r in m.failed.items()}
    return T.assemble(cfg, out)


def test_judges_rank_the_methods_sensibly(sync_table):
    s = sync_table["summary"]
    # the same-topology oracle copies the exemplar's offset: a positive style fraction, small GT error
    assert 0.5 < s["offset_true"]["all"]["style_fraction"] <= 1.0
    assert s["offset_true"]["all"]["face_mean"] < s["offset_encoded"]["all"]["face_mean"]
    # DT applies to both meshes; offset_true only to the original topology
    assert sync_table["cells"]["big_eyes"]["dt"]["all"]["n"] == 4
    assert sync_table["cells"]["big_eyes"]["offset_true"]["all"]["n"] == 2
    e = sync_table["expression"]["big_eyes"]["lego"]
    assert e["ratio_min"] > 0 and len(e["lip_gap"]) == 3
    # the shipped pipeline keeps the target's surface: read at the vertex, the same style displacement
    # as D_T(c) alone, a GT error that is the style error only on the original topology, and a closer
    # surface on both; the landmark-warp read-out changes the style displacement, not the surface
    lego, vert, plain = s["lego"], s["lego_vertex"], s["lego_no-detail"]
    assert abs(vert["all"]["style_fraction"] - plain["all"]["style_fraction"]) < 1e-4
    assert abs(lego["all"]["style_fraction"] - vert["all"]["style_fraction"]) > 1e-4
    assert lego["all"]["style_fraction"] > 0.5
    # read back at the true positions (as DT is): the same on the original topology; on the
    # remeshed input the mage+fit encoding leaves little sliding to remove (MAGE alone: 0.4-0.7 %)
    back = s["lego_readback"]
    assert back["original"] == lego["original"]
    enc = sync_table["encoding"]
    assert enc["simplified"]["face_mean"] < 0.15 and enc["original"]["face_mean"] < 0.1, enc
    assert lego["simplified"]["face_mean"] < 0.25
    assert back["simplified"]["face_mean"] <= lego["simplified"]["face_mean"]  # no correspondence error left
    for row in (lego, vert):  # D_T(c) alone keeps D_S's own error (about 0.12 %), the carry does not
        assert row["original"]["face_mean"] < 0.5 * plain["original"]["face_mean"]
        for g in ("original", "simplified"):
            assert row[g]["surface_mean"] < 0.75 * plain[g]["surface_mean"], g


def test_carry_fills_left_out_rows_from_the_same_benchmark_only(sync_table, tmp_path):
    import copy

    prev = tmp_path / "table1.json"
    prev.write_text(json.dumps({**sync_table, "provenance": {"finished": "then", "command": "x"}}))
    cfg = tiny()
    res = copy.deepcopy(sync_table)
    for part in ("cells", "per_form", "sign"):
        del res[part]["big_eyes"]["dt"]
    res["summary"].pop("dt")
    res["left_out"] = ["big_eyes/dt"]
    assert T.carry_rows(res, cfg, prev) == ["big_eyes/dt"]
    assert res["cells"]["big_eyes"]["dt"] == sync_table["cells"]["big_eyes"]["dt"]
    assert res["summary"]["dt"] == sync_table["summary"]["dt"] and res["left_out"] == []
    assert res["carried"]["origin"]["big_eyes/dt"] == {"finished": "then", "encode": "mage+fit"}
    # carried again from a table that carried it: the cell keeps where it was computed
    twice = tmp_path / "twice.json"
    twice.write_text(json.dumps({**res, "provenance": {"finished": "later"}}))
    res2 = copy.deepcopy(sync_table)
    for part in ("cells", "per_form", "sign"):
        del res2[part]["big_eyes"]["dt"]
    T.carry_rows(res2, cfg, twice)
    assert res2["carried"]["origin"]["big_eyes/dt"]["finished"] == "then"
    # a table from before the encode setting was encoded by MAGE: carried, and said so
    old = json.loads(prev.read_text())
    del old["config"]["encode"]
    prev.write_text(json.dumps(old))
    res3 = copy.deepcopy(sync_table)
    for part in ("cells", "per_form", "sign"):
        del res3[part]["big_eyes"]["dt"]
    T.carry_rows(res3, cfg, prev)
    assert res3["carried"]["origin"]["big_eyes/dt"]["encode"] == "mage"
    other = tiny()
    other.seed = 1
    with pytest.raises(T.Table1Error, match="seed"):
        T.carry_rows(copy.deepcopy(sync_table), other, prev)
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(T.Table1Error, match="not a readable"):
        T.carry_rows(copy.deepcopy(sync_table), cfg, tmp_path / "bad.json")


def _kill_one_worker_after(out, n_records: int, done: list) -> None:
    import psutil

    deadline = time.time() + 240
    while time.time() < deadline and not done:
        if len(list((out / ".tasks").glob("*.json"))) >= n_records:
            kids = [p for p in psutil.Process().children(recursive=True)
                    if "spawn_main" in " ".join(p.cmdline()) and "resource_tracker" not in " ".join(p.cmdline())]
            if kids:
                os.kill(kids[0].pid, signal.SIGKILL)
                done.append(kids[0].pid)
                return
        time.sleep(0.2)


def test_local_cluster_with_a_killed_worker_gives_the_sync_table(sync_table, tmp_path):
    out = tmp_path / "t1cluster"
    cfg = tiny()
    tasks = T.build_tasks(cfg, out)
    killed: list = []
    th = threading.Thread(target=_kill_one_worker_after, args=(out, 4, killed), daemon=True)
    th.start()
    m = run_tasks(tasks, out, n_workers=2, retries=2, progress=False)
    th.join(1)
    assert killed, "no worker was killed"
    assert not m.failed, {k: r.error for k, r in m.failed.items()}
    assert len(list((out / ".tasks").glob("*.json"))) == len(tasks)  # each task landed once
    assert not [p for p in out.rglob("*") if ".tmp" in p.name]
    res = T.assemble(cfg, out)
    for key in ("cells", "per_form", "sign", "expression"):
        assert json.dumps(res[key], sort_keys=True) == json.dumps(sync_table[key], sort_keys=True), key


def test_a_failed_encoding_loses_that_target_only(tmp_path, monkeypatch):
    cfg = tiny()
    cfg.methods = ["offset_encoded"]
    cfg.forms = ["original"]
    import mi_lego.lego.fit as S  # task_encode imports fit_coefficients from here at call time
    from mi_lego.lego.stylize import StyleError

    calls = {"n": 0}
    orig = S.fit_coefficients

    def flaky(target, model, config=None, method="fit", mage=None):
        calls["n"] += 1
        if calls["n"] == 1:
            raise StyleError("this target cannot be encoded")
        return orig(target, model, config, method, mage)

    monkeypatch.setattr(S, "fit_coefficients", flaky)
    m = run_tasks(T.build_tasks(cfg, tmp_path), tmp_path, scheduler="sync", progress=False)
    assert not m.failed
    res = T.assemble(cfg, tmp_path)
    assert res["cells"]["big_eyes"]["offset_encoded"]["all"]["n"] == 1
    assert len(res["target_errors"]) == 1 and "cannot be encoded" in res["target_errors"][0]


@pytest.mark.parametrize("args, message", [
    (["--styles", "no_such_style"], "unknown style 'no_such_style'"),
    (["--methods", "magic"], "unknown method 'magic'"),
    (["--quick", "--scheduler", "tcp://127.0.0.1:1"], "tcp://127.0.0.1:1"),
])
def test_bad_requests_are_one_line(tmp_path, capsys, args, message):
    from mi_lego.cli import main

    rc = main(["evaluate", "--out", str(tmp_path / "o")] + args)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and message in err[0], err


def test_an_unknown_encoding_is_refused():
    cfg = tiny()
    cfg.encode = "magic"
    with pytest.raises(T.Table1Error, match="unknown encoding 'magic'"):
        cfg.validate()
