"""A stylized face as a glTF rig: the template mesh, 53 ARKit-named morph targets, a clip.

Morph target k is ``D_T(c, e_k) - D_T(c, 0)`` at the target's identity coefficients c (expression
0 is the rest pose). A glTF player blends targets linearly, ``D_T(c, 0) + sum_k w_k d_k``, while
D_T is a network: :func:`linearisation_errors` measures how far the linear blend is from
``D_T(c, w)`` (single shapes at 0.5 and 1.0, pairs used together, the clip's frames). With
``bake``, the clip gets one corrective target per key frame, ``D_T(c, e_f) - D_T(c, 0) - sum_k
e_f[k] d_k``, whose weight is 1 at its key and 0 at the others (LINEAR interpolation: a hat): at
every key the morphed mesh is then D_T's, between keys it is the linear blend of the two keys'
meshes. The ARKit weights keep their curves, so the clip stays readable as ARKit weights.

Errors: per-vertex Euclidean distance over the template's vertices, normalised units (the head
fits the unit sphere; its bounding-box diagonal is about 2, so 0.2 % of it is about 0.004).
"""

from __future__ import annotations

import io
import itertools
import json
import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch

from ..io import atomic_write_text
from .gltf import Animation, ExportError, MeshExport, check_output_path, vertex_normals, write_gltf

#: The demo's animation (``mi_lego.lego.demo.run_lego_demo``): jaw opening while smiling (left).
DEMO_CLIP = {"jawOpen": (0.0, 1.0), "mouthSmile_L": (0.0, 0.8)}
#: Blend shapes that are used together (their pairwise error is reported).
DEFAULT_PAIRS = (("jawOpen", "mouthSmile_L"), ("jawOpen", "mouthSmile_R"), ("mouthSmile_L", "mouthSmile_R"),
                 ("jawOpen", "mouthFunnel"), ("eyeBlink_L", "eyeBlink_R"), ("browInnerUp_L", "browInnerUp_R"))
#: Weights at which the linear blend is compared with D_T.
CHECK_WEIGHTS = (0.5, 1.0)
#: The error budget: this fraction of the template's bounding-box diagonal.
THRESHOLD_REL = 0.002
#: Key frames whose corrective is below this (normalised units) get none when baking.
BAKE_TOL = 1e-6
#: Prefix of the corrective (bake) targets' names.
BAKE_PREFIX = "bake_"


def _region_count(style) -> int:
    from ..face import REGIONS

    return REGIONS.get(str((style.meta or {}).get("region") or "head"), REGIONS["head"])


def resolve_style(style):
    """A :class:`mi_lego.lego.stylize.Style` from a name / run folder / checkpoint, or D_S for None."""
    from ..lego.stylize import Style, load_style

    if style is None:
        from ..nets import load_checkpoint
        from ..lego.finetune import DS_ASSET, resolve_ds_path

        net, _ = load_checkpoint(resolve_ds_path(DS_ASSET))
        return Style(net.eval(), "D_S", {"region": "head"})
    return style if isinstance(style, Style) else load_style(style)


def resolve_template(tmpl, style, model) -> tuple[torch.Tensor, torch.Tensor, str | None]:
    """``(points, faces, topology)``: topology ``head`` / ``narrow`` when the template's vertices
    are the face model's (UVs apply), else None. A mesh-file template must have the style's
    vertex count (its vertices correspond to the style's topology)."""
    from ..lego.stylize import StyleError, TEMPLATES, template

    kind = str(tmpl)
    if kind not in TEMPLATES:
        p = Path(kind)
        if not p.is_file():
            raise StyleError(f"template {kind!r}: no such file; choose one of {TEMPLATES} or give a mesh file")
    pts, faces = template(kind, model)
    if not len(faces):
        raise ExportError(f"template {kind!r} is a point cloud; a glTF export needs a triangle mesh")
    if kind in ("head", "narrow"):
        return pts, faces, kind
    if kind in TEMPLATES:
        return pts, faces, None
    n = _region_count(style)
    if pts.shape[0] != n:
        raise ExportError(f"template {kind}: {pts.shape[0]} vertices, but style {style.name!r} is on the "
                          f"{(style.meta or {}).get('region', 'head')} topology ({n} vertices); give a mesh with "
                          f"its vertices (e.g. one written by `mi-lego stylize`) or one of {TEMPLATES}")
    same = model.region == "head" and pts.shape[0] == model.n_verts and torch.equal(faces, model.faces)
    return pts, faces, "head" if same else None


def _require_target_file(target) -> None:
    """One MeshError, with the identity:SEED alternative, when a mesh target is not a file."""
    from ..mesh import MeshError

    if not Path(str(target)).is_file():
        raise MeshError(f"target {target}: no such mesh file (or give identity:SEED)")


def target_identity(target: str, model, encode: str = "auto", mage=None) -> tuple[torch.Tensor, str]:
    """``identity:N`` (sampled, sigma 0.8, as ``mi-lego animate``) or a mesh file (encoded as
    ``mi-lego stylize`` does). Returns ``(identity (1, n_id), how)``."""
    from ..lego.fit import fit_coefficients

    target = str(target)
    if target.startswith("identity:"):
        try:
            seed = int(target.split(":", 1)[1])
        except ValueError:
            raise ExportError(f"target {target!r}: expected identity:SEED (an integer)") from None
        return model.sample_identity(1, seed, 0.8), "sampled"
    _require_target_file(target)
    r = fit_coefficients(target, model, method=encode, mage=mage)
    return r.identity, f"{r.method} (RMS {r.rms:.5f})"


def _err(a: torch.Tensor, b: torch.Tensor) -> dict[str, float]:
    d = (a - b).double().norm(dim=-1)
    return {"max": float(d.max()), "mean": float(d.mean())}


def _pairs(names: Sequence[str], pairs, clip: Mapping | None) -> list[tuple[str, str]]:
    out = [tuple(p) for p in (DEFAULT_PAIRS if pairs is None else pairs)]
    if clip:
        out += [p for p in itertools.combinations(clip, 2)]
    seen, res = set(), []
    for a, b in out:
        if a in names and b in names and a != b and (a, b) not in seen and (b, a) not in seen:
            seen.add((a, b))
            res.append((a, b))
    return res


def build_rig(net, identity: torch.Tensor, pts: torch.Tensor, model, clip: Mapping[str, tuple[float, float]] | None,
              frames: int = 12, pairs=None, bake: bool = False, weights: Sequence[float] = CHECK_WEIGHTS) -> dict[str, Any]:
    """Evaluate D_T for the rig and its checks. Returns ``base`` (V, 3), ``targets`` (53, V, 3),
    ``names``, ``errors`` (the report's numbers), ``clip`` (weights per frame (K, 53)) and, with
    ``bake``, ``correctives`` (C, V, 3) with ``corrective_keys`` (their key frames)."""
    from ..lego.stylize import expression_sweep, stylize

    names = list(model.expression_names)
    n = len(names)
    eye = torch.eye(n)
    pair_list = _pairs(names, pairs, clip)
    lat = [torch.zeros(1, n), eye]  # rest, every shape at 1
    for w in weights:
        if w != 1.0:
            lat.append(w * eye)
    for w in weights:
        for a, b in pair_list:
            e = torch.zeros(1, n)
            e[0, names.index(a)] = e[0, names.index(b)] = w
            lat.append(e)
    clip_w = None
    if clip:
        clip_w = expression_sweep(model, clip, frames)
        lat.append(clip_w)
        if frames > 1:
            lat.append(0.5 * (clip_w[1:] + clip_w[:-1]))  # midway between keys
    E = torch.cat(lat)
    out = stylize(net, identity.reshape(1, -1).expand(E.shape[0], -1), E, pts)
    base, full = out[0], out[1:1 + n]
    d = full - base
    i = 1 + n
    shapes: dict[str, dict[str, dict[str, float]]] = {k: {} for k in names}
    for w in weights:
        got = full if w == 1.0 else out[i:i + n]
        if w != 1.0:
            i += n
        lin = base + w * d
        for k in range(n):
            shapes[names[k]][f"{w:g}"] = _err(lin[k], got[k])
    pr: dict[str, dict[str, dict[str, float]]] = {f"{a}+{b}": {} for a, b in pair_list}
    for w in weights:
        for a, b in pair_list:
            lin = base + w * (d[names.index(a)] + d[names.index(b)])
            pr[f"{a}+{b}"][f"{w:g}"] = _err(lin, out[i])
            i += 1
    res: dict[str, Any] = {"base": base, "targets": d, "names": names, "shapes": shapes, "pairs": pr}
    if clip_w is not None:
        keys = out[i:i + frames]
        i += frames
        mids = out[i:i + frames - 1] if frames > 1 else out[:0]
        lin_keys = base + torch.einsum("fk,kvc->fvc", clip_w, d)
        per = [_err(lin_keys[f], keys[f]) for f in range(frames)]
        clip_info: dict[str, Any] = {"frames": frames, "ranges": {k: list(v) for k, v in clip.items()},
                                     "linear": {"max": max(p["max"] for p in per),
                                                "mean": float(np.mean([p["mean"] for p in per])),
                                                "per_frame_max": [p["max"] for p in per]}}
        res["clip"] = clip_w
        if bake:
            corr = keys - lin_keys
            keep = [f for f in range(frames) if float(corr[f].norm(dim=-1).max()) > BAKE_TOL]
            res["correctives"], res["corrective_keys"] = corr[keep], keep
            baked = lin_keys.clone()
            baked[keep] += corr[keep]
            clip_info["baked"] = {"max": max(_err(baked[f], keys[f])["max"] for f in range(frames)),
                                  "correctives": len(keep)}
            if frames > 1:  # between keys the player blends the two keys' meshes
                between = 0.5 * (baked[1:] + baked[:-1])
                bt = [_err(between[f], mids[f]) for f in range(frames - 1)]
                clip_info["baked_between_keys"] = {"max": max(p["max"] for p in bt),
                                                   "mean": float(np.mean([p["mean"] for p in bt]))}
        if frames > 1:
            lin_mid = base + torch.einsum("fk,kvc->fvc", 0.5 * (clip_w[1:] + clip_w[:-1]), d)
            bt = [_err(lin_mid[f], mids[f]) for f in range(frames - 1)]
            clip_info["linear_between_keys"] = {"max": max(p["max"] for p in bt),
                                                "mean": float(np.mean([p["mean"] for p in bt]))}
        res["clip_errors"] = clip_info
    return res


def summarise(shapes: Mapping, pairs: Mapping, threshold: float) -> dict[str, Any]:
    """Worst / mean errors per group and weight, and what exceeds ``threshold``."""
    out: dict[str, Any] = {}
    for group, table in (("shapes", shapes), ("pairs", pairs)):
        if not table:
            continue
        for w in next(iter(table.values())):
            rows = {k: v[w] for k, v in table.items()}
            worst = max(rows, key=lambda k: rows[k]["max"])
            out[f"{group}@{w}"] = {"max": rows[worst]["max"], "worst": worst,
                                   "mean": float(np.mean([r["mean"] for r in rows.values()])),
                                   "over_threshold": sorted(k for k, r in rows.items() if r["max"] > threshold)}
    return out


def _albedo_png(path) -> bytes:
    from PIL import Image, UnidentifiedImageError

    p = Path(path)
    if not p.is_file():
        raise ExportError(f"--albedo {p}: no such image file")
    raw = p.read_bytes()
    try:
        with Image.open(io.BytesIO(raw)) as im:
            im.load()
            if im.format == "PNG" and im.mode in ("RGB", "RGBA", "L", "LA"):
                return raw
            buf = io.BytesIO()
            im.convert("RGBA" if "A" in im.getbands() else "RGB").save(buf, format="PNG")
            return buf.getvalue()
    except (UnidentifiedImageError, OSError) as e:
        raise ExportError(f"--albedo {p}: not a readable image ({e})") from None


def report_path(out: str | os.PathLike) -> Path:
    """The JSON next to an export: ``<out>.linearisation.json`` (``face.glb.linearisation.json``)."""
    out = Path(out)
    return out.with_name(out.name + ".linearisation.json")


def export_face(out: str | os.PathLike, style=None, target: str = "identity:0", tmpl: str | os.PathLike = "head",
                albedo: str | os.PathLike | None = None, clip: Mapping[str, tuple[float, float]] | None = DEMO_CLIP,
                frames: int = 12, fps: float = 12.0, bake: bool = False, pairs=None, uv: bool = True,
                encode: str = "auto", mage=None, model=None, identity: torch.Tensor | None = None,
                clip_name: str | None = None, detail: bool = True, offset: torch.Tensor | None = None) -> dict[str, Any]:
    """Write a stylized face (``style`` None: D_S) as .glb / .gltf with 53 ARKit morph targets and
    the animation ``clip`` (None: no animation); write the linearisation report next to it.

    A mesh ``target`` with ``detail`` (default) gives the face ``mi-lego stylize`` writes, the
    target's own surface under the style, as the rest pose: ``D_T(c) + offset``
    (:func:`mi_lego.lego.stylize.surface_offset`; the morph targets are D_T's, which that offset
    does not change). ``offset`` float32 (V, 3): given by the caller (with ``identity``) instead.
    ``detail=False`` or ``identity:SEED``: ``D_T(c)``, the paper's output.

    Returns the report (also in ``report_path(out)``) plus ``files``."""
    from ..face import FaceModel
    from .uv import UVError, ict_uvs

    out = check_output_path(out)
    if frames < 1:
        raise ExportError(f"frames must be >= 1, got {frames}")
    if fps <= 0:
        raise ExportError(f"fps must be > 0, got {fps}")
    model = model or FaceModel("head")
    png = _albedo_png(albedo) if albedo is not None else None
    if clip:
        bad = [k for k in clip if k not in model.expression_names]
        if bad:
            model.expression_vector({bad[0]: 1.0})  # raises with a did-you-mean hint
    st = resolve_style(style)
    pts, faces, topo = resolve_template(tmpl, st, model)
    coverage = None
    if identity is None and detail and not str(target).startswith("identity:") and len(faces):
        from ..lego.stylize import surface_offset

        _require_target_file(target)
        so = surface_offset(str(target), st, tmpl, model, encode, mage)
        identity, offset = so["fit"].identity, so["offset"]
        how, coverage = f"{so['fit'].method} (RMS {so['fit'].rms:.5f})", so["detail"].coverage
    elif identity is None:
        identity, how = target_identity(target, model, encode, mage)
    else:
        how = "given"
    rig = build_rig(st.net, identity, pts, model, clip, frames, pairs, bake)
    if offset is not None:  # the target's surface under the style; morph targets are deltas, unchanged
        if tuple(offset.shape) != tuple(rig["base"].shape):
            raise ExportError(f"offset has shape {tuple(offset.shape)}, the template {tuple(rig['base'].shape)}")
        rig["base"] = rig["base"] + offset.to(rig["base"].dtype)
    base, targets = rig["base"].numpy(), rig["targets"].numpy()
    lo, hi = base.min(0), base.max(0)
    diag = float(np.linalg.norm(hi - lo))
    threshold = THRESHOLD_REL * diag
    summary = summarise(rig["shapes"], rig["pairs"], threshold)
    faces_np = faces.numpy()
    split = None
    uv_note = None
    if uv and topo is not None:
        try:
            split = ict_uvs(faces_np, pts.shape[0])
        except UVError as e:
            if png is not None:
                raise
            uv_note = str(e)
    elif png is not None:
        raise ExportError(f"--albedo needs UVs: template {tmpl!r} has none (use --template head or narrow)")
    elif uv:
        uv_note = f"template {tmpl!r}: no UVs (only head / narrow carry ICT-FaceKit's UVs)"
    normals = vertex_normals(base, faces_np)
    src = split.source if split is not None else np.arange(len(base))
    all_targets = targets
    names = list(rig["names"])
    anims: list[Animation] = []
    clip_name = clip_name or ("_".join(clip) if clip else None)
    if clip:
        w = rig["clip"].numpy()
        K = len(w)
        extra = np.zeros((K, 0), dtype=np.float32)
        if bake and len(rig["corrective_keys"]):
            keys = rig["corrective_keys"]
            all_targets = np.concatenate([targets, rig["correctives"].numpy()])
            names += [f"{BAKE_PREFIX}{clip_name}_f{f:03d}" for f in keys]
            extra = np.zeros((K, len(keys)), dtype=np.float32)
            extra[keys, np.arange(len(keys))] = 1.0
        times = np.arange(K, dtype=np.float32) / np.float32(fps)
        if K == 1:
            times = np.zeros(1, dtype=np.float32)
        anims.append(Animation(clip_name, times, np.concatenate([w, extra], axis=1)))
    n_shapes = len(rig["names"])
    mesh = MeshExport(positions=base[src], faces=split.faces if split is not None else faces_np, normals=normals[src],
                      uv=split.uv if split is not None else None, targets=all_targets[:, src], target_names=names,
                      albedo_png=png, name=f"{st.name}_face", animations=anims,
                      mesh_extras={"mi_lego": {"blendshapes": n_shapes, "template_vertices": int(len(base)),
                                               "seam_vertices": src[len(base):].tolist()}},
                      asset_extras={"mi_lego": {"style": st.name, "target": str(target),
                                                "identity": identity.reshape(-1).tolist(), "template": str(tmpl),
                                                "units": "normalised frame (docs/conventions.md)"}})
    files = write_gltf(out, mesh)
    exceeds = {k: v["over_threshold"] for k, v in summary.items() if v["over_threshold"]}
    clip_err = rig.get("clip_errors")
    if clip_err:
        clip_err.update({"name": clip_name, "fps": fps, "baked_into_file": bool(bake)})
    report: dict[str, Any] = {
        "file": str(out), "style": st.name, "target": str(target), "encode": how, "template": str(tmpl),
        "template_vertices": int(len(base)), "gltf_vertices": int(len(src)), "faces": int(len(faces_np)),
        "uv": split is not None, "uv_note": uv_note, "albedo": str(albedo) if albedo else None,
        "blendshapes": n_shapes, "targets": len(names), "units": "normalised frame",
        "diagonal": diag, "threshold": threshold, "threshold_rel": THRESHOLD_REL,
        "error": "per-vertex distance |linear blend - D_T(c, w)| over the template's vertices",
        "summary": summary, "clip": clip_err, "exceeds": exceeds, "bake": bool(bake),
        "shapes": rig["shapes"], "pairs": rig["pairs"],
        "surface": "target" if offset is not None else "D_T(c)", "detail_coverage": coverage,
    }
    if exceeds and not bake:
        report["advice"] = ("the linear blend is off D_T by more than 0.2 % of the diagonal; --bake writes the "
                            "clip with in-between (corrective) targets that match D_T at every key frame")
    rp = report_path(out)
    atomic_write_text(rp, json.dumps(report, indent=1))
    report["files"] = [str(f) for f in files] + [str(rp)]
    return report


def format_report(r: Mapping[str, Any]) -> str:
    """The command's summary lines."""
    s = r["summary"]

    def pick(key: str) -> str:
        v = s.get(key)
        return "-" if v is None else f"max {v['max']:.5f} ({v['worst']}), mean {v['mean']:.6f}"

    lines = [f"export: wrote {r['file']} ({r['gltf_vertices']} vertices, {r['faces']} triangles, "
             f"{r['blendshapes']} blend shapes{', UVs' if r['uv'] else ''}{', albedo' if r['albedo'] else ''}; "
             f"style {r['style']}, target {r['target']}, template {r['template']})"]
    if r.get("surface") == "target":
        cov = r.get("detail_coverage")
        lines.append("  rest pose: the target's own surface under the style (as `mi-lego stylize`)"
                     + (f", on {100 * cov:.0f} % of the skin" if cov is not None else ""))
    lines.append(f"linearisation error (normalised units; 0.2 % of the diagonal = {r['threshold']:.4f}):")
    for w in ("0.5", "1"):
        lines.append(f"  single shapes at {w}: {pick('shapes@' + w)}")
    for w in ("0.5", "1"):
        lines.append(f"  pairs at {w}: {pick('pairs@' + w)}")
    c = r.get("clip")
    if c:
        line = (f"  clip {c['name']} ({c['frames']} frames): linear max {c['linear']['max']:.5f}, "
                f"mean {c['linear']['mean']:.6f}")
        if "baked" in c:
            line += (f"; baked ({c['baked']['correctives']} in-between targets): max {c['baked']['max']:.2e} at keys"
                     + (f", {c['baked_between_keys']['max']:.5f} between keys" if "baked_between_keys" in c else ""))
        lines.append(line)
    if r.get("uv_note"):
        lines.append(f"  note: {r['uv_note']}")
    if r["exceeds"]:
        n = sum(len(v) for v in r["exceeds"].values())
        lines.append(f"  {n} shape / pair checks exceed {r['threshold']:.4f}"
                     + ("" if r["bake"] else "; add --bake to write the clip exactly (in-between targets)"))
    lines.append(f"  report: {report_path(r['file'])}")
    return "\n".join(lines)
