"""The project's grid jobs on the batch engine: one task per mesh.

- :func:`render_tasks` -- ``mi-lego render`` per mesh: ``OUT/<key>/<view>.exr`` + ``contact_sheet.png``.
- :func:`stylize_tasks` -- ``mi-lego stylize`` per mesh: ``OUT/<key>.obj``.
- :func:`score_tasks` -- the ``mi-lego score`` computation per mesh (SP against one exemplar,
  IP against the mesh's own target when targets are given): ``OUT/<key>.scores.json``; the
  exemplar's view embeddings are one shared task (``OUT/_exemplar/embedding.npy``).
  :func:`write_score_table` gathers the rows into ``OUT/scores.json`` and ``OUT/scores.csv``.

Each task's config carries the sha256 of the files it reads (mesh, rig, style checkpoint,
exemplar): an input edited in place reruns its task on resume. ``<key>`` is the mesh file's stem (characters other than ``A-Za-z0-9._+-`` become ``_``).
:func:`collect_meshes` turns command-line inputs (folders, mesh files, list files, an earlier
batch's ``manifest.json``) into mesh paths. Every path in a task's config is absolute, so
workers may run in any directory.
"""

from __future__ import annotations

import contextlib
import functools
import io
import json
import os
import re
from pathlib import Path
from typing import Iterable, Sequence

from .engine import BatchError, Manifest, Task, task_threads

MESH_SUFFIXES = (".obj", ".ply", ".off", ".stl")
_HERE = "mi_lego.batch.jobs:"


# ----------------------------------------------------------------------------- inputs

def _list_file(path: Path) -> list[Path]:
    """Mesh paths listed in a text file (one a line, ``#`` comments) or a JSON file (a list, ``{"meshes":
    [...]}``, or an ``mi-lego batch`` manifest, whose finished mesh outputs are taken)."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise BatchError(f"{path}: cannot read the list of meshes ({e})") from None
    base = path.parent
    if path.suffix.lower() == ".json":
        try:
            doc = json.loads(text)
        except ValueError as e:
            raise BatchError(f"{path}: not valid JSON ({e})") from None
        if isinstance(doc, dict) and isinstance(doc.get("tasks"), dict):  # an mi-lego batch manifest
            base = Path(doc.get("out_dir") or path.parent)
            items = [o for r in doc["tasks"].values() if r.get("status") in ("done", "cached")
                     for o in r.get("outputs") or () if Path(o).suffix.lower() in MESH_SUFFIXES]
        elif isinstance(doc, dict) and isinstance(doc.get("meshes"), list):
            items = doc["meshes"]
        elif isinstance(doc, list):
            items = doc
        else:
            raise BatchError(f"{path}: expected a JSON list of mesh paths, {{\"meshes\": [...]}} or an "
                             "mi-lego batch manifest")
        if not all(isinstance(i, str) for i in items):
            raise BatchError(f"{path}: every mesh entry must be a path string")
    else:
        items = [ln.split("#", 1)[0].strip() for ln in text.splitlines()]
    return [p if p.is_absolute() else base / p for p in (Path(i) for i in items if i)]


def collect_meshes(inputs: Iterable[str | os.PathLike]) -> list[Path]:
    """Command-line inputs -> absolute mesh paths, in order, without repeats.

    An input is a folder (its ``.obj`` / ``.ply`` / ``.off`` / ``.stl`` files, sorted, not
    recursive), a mesh file, or a list file (see :func:`_list_file`; relative entries are
    relative to the list's folder). Listed meshes are not opened here: one that is missing
    or unreadable becomes one failed task. Raises :class:`BatchError` for an input that does
    not exist, a folder without meshes, or an unreadable list.
    """
    out: list[Path] = []
    for inp in inputs:
        p = Path(inp)
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.is_file() and q.suffix.lower() in MESH_SUFFIXES)
            if not found:
                raise BatchError(f"{p}: no mesh files ({', '.join(MESH_SUFFIXES)}) in this folder")
            out += found
        elif p.is_file():
            out += [p] if p.suffix.lower() in MESH_SUFFIXES else _list_file(p)
        else:
            raise BatchError(f"{p}: no such file or folder")
    if not out:
        raise BatchError("no meshes given")
    return list(dict.fromkeys(Path(os.path.abspath(q)) for q in out))


def mesh_key(path: str | os.PathLike) -> str:
    """The task key (and output name) of a mesh: its stem, made filesystem-safe."""
    key = re.sub(r"[^A-Za-z0-9._+-]", "_", Path(path).stem)
    return key if key and key[0] not in ".+-" else f"_{key}"


def keyed(meshes: Sequence[str | os.PathLike]) -> list[tuple[str, Path]]:
    """``[(key, absolute path)]``; raises :class:`BatchError` when two meshes share a key."""
    seen: dict[str, Path] = {}
    for m in meshes:
        p = Path(os.path.abspath(m))
        k = mesh_key(p)
        if k in seen:
            raise BatchError(f"{seen[k]} and {p} would both write '{k}': rename one (outputs are named by "
                             "file stem)")
        seen[k] = p
    return list(seen.items())


def file_digest(path: str | os.PathLike) -> str | None:
    """sha256 of a file, None if it cannot be read. Task configs carry the digests of the files
    they read, so an input edited in place makes its task run again instead of ``cached``."""
    import hashlib

    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    except OSError:
        return None
    return h.hexdigest()


def _rig_path(rig: str | os.PathLike) -> Path:
    from ..render.errors import RenderError
    from ..render.rig import resolve_rig_path

    try:
        return resolve_rig_path(rig).resolve()
    except RenderError as e:
        raise BatchError(str(e)) from None


@contextlib.contextmanager
def _quiet():
    """The CLI functions behind the tasks print one line each; keep worker output to the bar."""
    with contextlib.redirect_stdout(io.StringIO()):
        yield


def _limit_threads() -> None:
    """Size Dr.Jit's and torch's thread pools to the task's share of the machine (cluster runs)."""
    n = task_threads()
    if n is None:
        return
    import torch

    from ..render.backend import DEFAULT_VARIANT, use_variant

    torch.set_num_threads(n)
    use_variant(DEFAULT_VARIANT, n)


# ----------------------------------------------------------------------------- render

def render_tasks(meshes: Sequence[str | os.PathLike], rig: str | os.PathLike = "scenes/lego_hierarchical.xml",
                 res: int = 224, spp: int = 64, seed: int = 0, frame: str = "auto",
                 jitter_seed: int | None = None, integrator: str | None = None) -> list[Task]:
    """One ``mi-lego render`` per mesh: ``<key>/<view>.exr`` for every view of ``rig`` + ``<key>/contact_sheet.png``."""
    from ..render import RenderError, read_rig

    rig_path = _rig_path(rig)
    try:
        views = read_rig(rig_path).view_ids
    except RenderError as e:
        raise BatchError(str(e)) from None
    if res < 1 or spp < 1:
        raise BatchError(f"res and spp must be >= 1 (got {res}, {spp})")
    rig_sha = file_digest(rig_path)
    tasks = []
    for key, path in keyed(meshes):
        cfg = {"mesh": str(path), "rig": str(rig_path), "out": key, "res": int(res), "spp": int(spp),
               "seed": int(seed), "frame": frame, "jitter_seed": jitter_seed, "integrator": integrator,
               "inputs_sha256": [file_digest(path), rig_sha]}
        tasks.append(Task(key, _HERE + "render_one", cfg,
                          tuple(f"{key}/{v}.exr" for v in views) + (f"{key}/contact_sheet.png",)))
    return tasks


def _cli_args(argv: list[str], **values):
    """The ``mi-lego`` command's own parse of ``argv`` (so every flag has its CLI default), with
    ``values`` set on top: the task calls the same function as the command line."""
    from ..cli import build_parser

    args = build_parser().parse_args(argv)
    for k, v in values.items():
        setattr(args, k, v)
    return args


def render_one(config: dict, out_dir: Path, dep_outputs: dict) -> None:
    """Task function: ``mi-lego render MESH --out OUT/<key> ...`` (see :func:`mi_lego.cli.render.render_cmd`)."""
    from ..cli.render import render_cmd

    _limit_threads()
    out = str(Path(out_dir) / config["out"])
    # the task owns its output folder: a rerun (resume) replaces what a killed attempt left
    args = _cli_args(["render", config["mesh"], "--out", out], rig=config["rig"], res=config["res"],
                     spp=config["spp"], seed=config["seed"], frame=config["frame"], jitter_seed=config["jitter_seed"],
                     integrator=config["integrator"], overwrite=True)
    with _quiet():
        render_cmd(args)


# ----------------------------------------------------------------------------- stylize

def resolve_style(style: str | os.PathLike) -> Path:
    """A style run folder, checkpoint or shipped style name -> its absolute path (checked, not loaded)."""
    from ..lego.stylize import STYLE_ASSETS

    p = Path(style)
    if not p.exists() and (STYLE_ASSETS / str(style)).is_dir():
        p = STYLE_ASSETS / str(style)
    if p.is_dir() and not any((p / n).is_file() for n in ("D_T.pt", "checkpoint.pt")):
        raise BatchError(f"{style}: no D_T.pt in this folder; fine-tune one with "
                         f"`mi-lego finetune --style NAME --out {style}`")
    if not p.exists():
        shipped = sorted(q.name for q in STYLE_ASSETS.iterdir() if q.is_dir()) if STYLE_ASSETS.is_dir() else []
        raise BatchError(f"{style}: no such style run or checkpoint"
                         + (f" (shipped styles: {', '.join(shipped)})" if shipped else ""))
    return p.resolve()


def stylize_tasks(meshes: Sequence[str | os.PathLike], style: str | os.PathLike, template: str = "head",
                  frame: str = "model", neutral: bool = False, encode: str = "auto",
                  mage: str | None = None) -> list[Task]:
    """One ``mi-lego stylize`` per mesh: ``<key>.obj``."""
    style_path = resolve_style(style)
    if frame not in ("model", "target"):
        raise BatchError(f"frame must be 'model' or 'target', got {frame!r}")
    tmpl = str(Path(template).resolve()) if Path(template).is_file() else template
    mage_path = str(Path(mage).resolve()) if mage else None
    ckpt = style_path if style_path.is_file() else next(
        style_path / n for n in ("D_T.pt", "checkpoint.pt") if (style_path / n).is_file())
    shared = [file_digest(ckpt), file_digest(tmpl) if Path(tmpl).is_file() else None,
              file_digest(mage_path) if mage_path else None]
    return [Task(key, _HERE + "stylize_one",
                 {"target": str(path), "style": str(style_path), "out": f"{key}.obj", "template": tmpl,
                  "frame": frame, "neutral": bool(neutral), "encode": encode, "mage": mage_path,
                  "inputs_sha256": [file_digest(path), *shared]},
                 (f"{key}.obj",))
            for key, path in keyed(meshes)]


def stylize_one(config: dict, out_dir: Path, dep_outputs: dict) -> None:
    """Task function: ``mi-lego stylize TARGET --style S --out OUT/<key>.obj ...`` (:func:`mi_lego.cli.lego.stylize`)."""
    from ..cli.lego import stylize

    _limit_threads()
    args = _cli_args(["stylize", config["target"], "--style", config["style"], "--out",
                      str(Path(out_dir) / config["out"])], template=config["template"], frame=config["frame"],
                     neutral=config["neutral"], encode=config["encode"], mage=config["mage"])
    with _quiet():
        stylize(args)


# ----------------------------------------------------------------------------- score

EXEMPLAR_KEY = "_exemplar"


def score_tasks(meshes: Sequence[str | os.PathLike], exemplar: str | os.PathLike,
                targets: Sequence[str | os.PathLike] | None = None, encoder: str = "embedded",
                rig: str | os.PathLike = "scenes/eval.xml", res: int = 224, spp: int = 8) -> list[Task]:
    """SP (and IP) of each mesh, as ``mi-lego score`` computes them, one task per mesh.

    ``targets``: deformation targets, matched to ``meshes`` by key (file stem); without them
    only SP is computed. The exemplar's embeddings are computed once (task ``_exemplar``).
    """
    rig_path = _rig_path(rig)
    ex = Path(exemplar)
    if not ex.is_file():
        raise BatchError(f"{exemplar}: no such exemplar mesh")
    pairs = keyed(meshes)
    if any(k == EXEMPLAR_KEY for k, _ in pairs):
        raise BatchError(f"a mesh named {EXEMPLAR_KEY} clashes with the exemplar task: rename it")
    tgt: dict[str, Path] = {}
    if targets:
        tgt = dict(keyed(targets))
        missing = [k for k, _ in pairs if k not in tgt]
        if missing:
            raise BatchError(f"no target for {', '.join(missing[:5])}{' ...' if len(missing) > 5 else ''} "
                             "(targets are matched to meshes by file stem)")
    common = {"encoder": encoder, "rig": str(rig_path), "res": int(res), "spp": int(spp)}
    rig_sha = file_digest(rig_path)
    tasks = [Task(EXEMPLAR_KEY, _HERE + "embed_exemplar",
                  {**common, "mesh": str(ex.resolve()), "out": f"{EXEMPLAR_KEY}/embedding.npy",
                   "inputs_sha256": [file_digest(ex), rig_sha]},
                  (f"{EXEMPLAR_KEY}/embedding.npy",))]
    for key, path in pairs:
        cfg = {**common, "mesh": str(path), "target": str(tgt[key]) if key in tgt else None,
               "out": f"{key}.scores.json",
               "inputs_sha256": [file_digest(path), file_digest(tgt[key]) if key in tgt else None, rig_sha,
                                 file_digest(ex)]}
        tasks.append(Task(key, _HERE + "score_one", cfg, (f"{key}.scores.json",), (EXEMPLAR_KEY,)))
    return tasks


@functools.lru_cache(maxsize=2)
def _encoder(spec: str):
    """One encoder per spec per worker process (tasks on the same worker share it)."""
    from ..image_encoders import get_encoder

    return get_encoder(spec)


def _embed(config: dict, path: str):
    """View embeddings (n_views, D) of one mesh, as ``mi-lego score`` renders and embeds them."""
    import torch

    from ..eval.scores import embed_views
    from ..mesh import MeshError, load_mesh
    from ..render import Renderer

    m = load_mesh(path)
    if m.is_point_cloud:
        raise MeshError(f"{path}: a point cloud cannot be rendered for scoring")
    enc = _encoder(config["encoder"])
    r = Renderer(config["rig"], m.faces, res=config["res"], spp=config["spp"])
    return enc, r, embed_views(enc, r, torch.from_numpy(m.verts)[None])[0]


def embed_exemplar(config: dict, out_dir: Path, dep_outputs: dict) -> None:
    """Task function: the exemplar's view embeddings -> ``OUT/_exemplar/embedding.npy`` (float32 (n_views, D))."""
    import numpy as np

    from ..io import atomic_path

    _limit_threads()
    _, _, e = _embed(config, config["mesh"])
    with atomic_path(Path(out_dir) / config["out"]) as tmp:
        np.save(tmp, e.numpy().astype(np.float32))


def score_one(config: dict, out_dir: Path, dep_outputs: dict) -> None:
    """Task function: SP / IP of one mesh -> ``OUT/<key>.scores.json``."""
    import numpy as np
    import torch

    from ..eval.scores import cosine_scores, score_name
    from ..io import atomic_write_text

    _limit_threads()
    enc, r, e_out = _embed(config, config["mesh"])
    e_ex = torch.from_numpy(np.load(dep_outputs[EXEMPLAR_KEY][0]))
    sp = cosine_scores(e_out[None], e_ex)[0]
    doc = {"mesh": config["mesh"], "target": config["target"], "encoder": enc.name, "rig": config["rig"],
           "res": config["res"], "spp": config["spp"], "views": list(r.view_ids),
           score_name("SP", enc.name): float(sp.mean()), "SP_per_view": sp.tolist()}
    if config["target"]:
        _, _, e_tg = _embed(config, config["target"])
        ip = cosine_scores(e_out[None], e_tg)[0]
        doc.update({score_name("IP", enc.name): float(ip.mean()), "IP_per_view": ip.tolist()})
    atomic_write_text(Path(out_dir) / config["out"], json.dumps(doc, indent=1) + "\n")


def write_score_table(manifest: Manifest, tasks: Sequence[Task], out_dir: str | os.PathLike) -> dict:
    """Gather the per-mesh scores of a score job into ``OUT/scores.json`` + ``OUT/scores.csv``.

    One row per mesh (failed and skipped ones with their error, scores empty); means over
    the meshes that were scored. Returns the JSON document.
    """
    import csv

    from ..io import atomic_path, atomic_write_text

    out = Path(out_dir)
    rows, names = [], []
    for t in tasks:
        if t.key == EXEMPLAR_KEY:
            continue
        r = manifest.tasks[t.key]
        row = {"key": t.key, "mesh": t.config["mesh"], "target": t.config["target"], "status": r.status,
               "error": r.error}
        if r.status in ("done", "cached"):
            doc = json.loads((out / t.outputs[0]).read_text())
            for k, v in doc.items():
                if k.startswith(("SP[", "IP[")):
                    row[k] = v
                    names = names if k in names else names + [k]
        rows.append(row)
    means = {}
    for n in names:
        vals = [row[n] for row in rows if n in row]
        means[n] = sum(vals) / len(vals) if vals else None
    ex = manifest.tasks.get(EXEMPLAR_KEY)
    summary = {"exemplar": next((t.config["mesh"] for t in tasks if t.key == EXEMPLAR_KEY), None),
               "exemplar_status": ex.status if ex else None, "exemplar_error": ex.error if ex else None,
               **means, "n_scored": sum(row["status"] in ("done", "cached") for row in rows), "rows": rows}
    atomic_write_text(out / "scores.json", json.dumps(summary, indent=1) + "\n")
    with atomic_path(out / "scores.csv") as tmp, open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, ["key", "mesh", "target", "status", *names, "error"], extrasaction="ignore")
        w.writeheader()
        for row in rows:
            w.writerow({k: ("" if v is None else (f"{v:.6f}" if isinstance(v, float) else v)) for k, v in row.items()})
    return summary


__all__ = ["MESH_SUFFIXES", "collect_meshes", "embed_exemplar", "keyed", "mesh_key", "render_one", "render_tasks",
           "resolve_style", "score_one", "score_tasks", "stylize_one", "stylize_tasks", "write_score_table"]
