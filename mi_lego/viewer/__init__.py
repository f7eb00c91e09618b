"""``mi-lego view DIR``: a static, offline HTML page of a run's or a Table 1 batch's results.

The page (``DIR/view/index.html`` by default) needs no network and no server: three.js ships
with the package as one classic script (``three.min.js``, three.js r187, MIT, bundled by
``tools/gltf/build_three.mjs`` with GLTFLoader and OrbitControls, because a ``file://`` page
cannot load ES modules), and the data sits in ``data.js`` (a script, not fetched: browsers refuse
``fetch`` of ``file://`` URLs):

- heads: every ``*.glb`` / ``*.gltf`` under DIR (their ARKit morph targets get one slider each,
  their first animation a play button); then, up to ``max_heads``, OBJ meshes (not animation
  ``frame_*.obj``) and Table 1 task outputs (``rows/<style>.<method>.npz``, the first face of each)
  as static heads (no morph targets);
- a style-interpolation slider when heads of two styles with the same vertex count are loaded
  (a vertex-space blend ``(1 - a) A(w) + a B(w)`` of the two rigs; ``mi-lego interpolate`` gives
  LeGO's weight-space blend, eq. 10);
- EXR renders (``*.exr``, RGB) as float16 arrays, tonemapped in the page: display =
  sRGB(clamp(linear * 2^EV, 0, 1)) with an exposure slider (EV -6 .. +6).
"""

from __future__ import annotations

import base64
import json
import os
import re
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import MiLegoError
from ..io import atomic_path, atomic_write_text

HERE = Path(__file__).resolve().parent
PAGE_FILES = ("index.html", "viewer.js", "three.min.js")
#: The folder ``mi-lego view DIR`` writes by default.
DEFAULT_OUT = "view"
MAX_HEADS = 12
MAX_EXRS = 48
#: OBJ files of animation sequences (left out: the .glb carries the animation).
FRAME_OBJ = re.compile(r"^frame_\d+\.obj$", re.I)


class ViewError(MiLegoError):
    """A folder the viewer cannot show."""


def _label(p: Path, root: Path) -> str:
    return str(p.relative_to(root)) if p.is_relative_to(root) else p.name


def _static_glb(verts: np.ndarray, faces: np.ndarray, name: str) -> bytes:
    from ..export.gltf import MeshExport, build_gltf, glb_bytes, vertex_normals

    doc, data = build_gltf(MeshExport(positions=np.asarray(verts, np.float32), faces=np.asarray(faces),
                                      normals=vertex_normals(verts, faces), name=name))
    return glb_bytes(doc, data)


def _glb_meta(raw: bytes) -> dict[str, Any]:
    import struct

    jlen = struct.unpack_from("<I", raw, 12)[0]
    doc = json.loads(raw[20:20 + jlen])
    style = ((doc.get("asset") or {}).get("extras") or {}).get("mi_lego", {}).get("style")
    mesh = (doc.get("meshes") or [{}])[0]
    n = ((mesh.get("extras") or {}).get("mi_lego") or {}).get("blendshapes")
    return {"style": style, "blendshapes": n, "targets": len((mesh.get("extras") or {}).get("targetNames") or [])}


def collect(folder: Path, out: Path, max_heads: int = MAX_HEADS, max_exrs: int = MAX_EXRS) -> dict[str, Any]:
    """What the page shows: ``{"heads": [...], "exrs": [...], "notes": [...]}``."""
    from ..export.gltf import ExportError, to_glb
    from ..mesh import MeshError, load_mesh
    from ..render.exr import read_exr

    def files(pattern: str) -> list[Path]:
        return sorted(p for p in folder.rglob(pattern) if p.is_file() and not p.is_relative_to(out)
                      and not any(part.startswith(".") for part in p.relative_to(folder).parts))

    heads: list[dict[str, Any]] = []
    notes: list[str] = []
    found = {"glb": files("*.glb") + files("*.gltf")}
    for p in found["glb"]:
        if len(heads) >= max_heads:
            notes.append(f"{len(found['glb']) - len(heads)} more glTF files left out (--max-heads {max_heads})")
            break
        try:
            raw = to_glb(p)
            heads.append({"label": _label(p, folder), "glb": raw, **_glb_meta(raw)})
        except (ExportError, ValueError, KeyError, OSError) as e:
            notes.append(f"{_label(p, folder)}: skipped ({e})")
    objs = [p for p in files("*.obj") if not FRAME_OBJ.match(p.name)]
    rows = files("rows/*.npz")
    static = 0
    for p in objs:
        if len(heads) >= max_heads:
            break
        try:
            m = load_mesh(p, allow_degenerate=True)
        except MeshError as e:
            notes.append(f"{_label(p, folder)}: skipped ({e})")
            continue
        if m.faces is None:
            continue
        heads.append({"label": _label(p, folder), "glb": _static_glb(m.verts, m.faces, p.stem), "style": None,
                      "blendshapes": 0, "targets": 0})
        static += 1
    if rows and len(heads) < max_heads:
        from ..face import FaceModel

        faces = FaceModel("head").faces.numpy()
        for p in rows:
            if len(heads) >= max_heads:
                break
            try:
                with np.load(p, allow_pickle=False) as z:
                    if "out" not in z.files:
                        continue
                    v = z["out"][0] if z["out"].ndim == 3 else z["out"]
                    face = str(z["faces"][0]) if "faces" in z.files and len(z["faces"]) else ""
            except (OSError, ValueError) as e:
                notes.append(f"{_label(p, folder)}: skipped ({type(e).__name__})")
                continue
            if v.shape != (faces.max() + 1, 3):
                continue
            heads.append({"label": f"{p.stem} {face}".strip(), "glb": _static_glb(v, faces, p.stem), "style": None,
                          "blendshapes": 0, "targets": 0})
            static += 1
    if static:
        notes.append(f"{static} static heads (OBJ / Table 1 outputs: no blend shapes); `mi-lego export` writes rigs")
    exrs: list[dict[str, Any]] = []
    all_exr = files("*.exr")
    for p in all_exr[:max_exrs]:
        try:
            ch, _ = read_exr(p)
        except MiLegoError as e:
            notes.append(f"{_label(p, folder)}: skipped ({e})")
            continue
        if "RGB" not in ch:
            continue
        rgb = np.nan_to_num(ch["RGB"], nan=0.0, posinf=65504.0).clip(-65504, 65504).astype("<f2")
        exrs.append({"name": _label(p, folder), "width": int(rgb.shape[1]), "height": int(rgb.shape[0]),
                     "half": rgb.tobytes()})
    if len(all_exr) > max_exrs:
        notes.append(f"{len(all_exr) - max_exrs} more EXR renders left out")
    notes.append("EXR: float16 linear RGB, shown as sRGB(clamp(x * 2^EV))")
    return {"heads": heads, "exrs": exrs, "notes": notes}


def build_view(folder: str | os.PathLike, out: str | os.PathLike | None = None, max_heads: int = MAX_HEADS,
               title: str | None = None) -> dict[str, Any]:
    """Write the page for ``folder`` into ``out`` (default ``folder/view``). Returns a summary
    (``index``, ``heads``, ``exrs``, ``notes``). Raises :class:`ViewError` when there is nothing to show."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ViewError(f"{folder}: no such folder")
    out = Path(out) if out is not None else folder / DEFAULT_OUT
    if out.exists() and not out.is_dir():
        raise ViewError(f"--out {out}: is a file; give a folder")
    c = collect(folder.resolve(), out.resolve(), max_heads)
    if not c["heads"] and not c["exrs"]:
        raise ViewError(f"{folder}: nothing to show (no .glb / .gltf heads, OBJ meshes, Table 1 rows/*.npz or "
                        "EXR renders); write heads with `mi-lego export --out DIR/face.glb` first")
    doc = {"title": title or folder.resolve().name,
           "heads": [{**{k: v for k, v in h.items() if k != "glb"}, "glb": base64.b64encode(h["glb"]).decode()}
                     for h in c["heads"]],
           "exrs": [{**{k: v for k, v in x.items() if k != "half"}, "half": base64.b64encode(x["half"]).decode()}
                    for x in c["exrs"]],
           "notes": c["notes"]}
    out.mkdir(parents=True, exist_ok=True)
    for name in PAGE_FILES:
        with atomic_path(out / name) as tmp:
            shutil.copyfile(HERE / name, tmp)
    atomic_write_text(out / "data.js", "window.MI_LEGO_VIEW = " + json.dumps(doc, separators=(",", ":")) + ";\n")
    return {"index": str(out / "index.html"), "heads": [h["label"] for h in c["heads"]],
            "exrs": [x["name"] for x in c["exrs"]], "notes": c["notes"],
            "styles": sorted({h["style"] for h in c["heads"] if h.get("style")})}
