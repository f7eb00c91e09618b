"""Table 1: every method on the ground-truth style benchmark, judged by measures the
fine-tune never optimises (:mod:`mi_lego.eval.judges`), as a task graph for
:mod:`mi_lego.batch` (a local Dask cluster, any scheduler, or in-process).

Rows (:data:`METHODS`), each turning a target (any input form) into a stylized face of the
``head`` topology, and the same pipeline's unstylized face, both in the target's frame:

- ``lego``: the shipped method, as ``mi-lego stylize`` runs it: the shipped D_T (geometric terms
  only, the default ``configs/finetune.toml``), ``c`` the target's encoding
  (``Table1Config.encode``: ``mage+fit`` as ``mi-lego stylize`` does by default, or ``mage`` /
  ``fit``), the encoded face carried onto the target's own surface
  (:func:`mi_lego.lego.transport.with_detail`), and the style
  read where that surface lands on the exemplar (:class:`mi_lego.lego.warp.LandmarkWarp`):
  ``S(c) + s(x*)`` against ``S(c)``, ``s = D_T - D_S``;
- ``lego_vertex``: the same, the style read at each vertex's own template point:
  ``S(c) + D_T(c) - D_S(c)`` against ``S(c)``;
- ``lego_readback``: ``lego``'s output read back at the target's true head-topology positions
  (closest points on ``S(c)``), exactly as ``dt`` is read back on remeshed inputs: the per-vertex
  GT error of the two rows then measures the same thing (on the original topology it is ``lego``);
- ``lego_no-detail``: the same D_T, the paper's output ``D_T(c)`` against ``D_S(c)``;
- ``lego_paper``: the paper's losses (L_vert + CLIP / in / across / style through the 64 px
  rig; the styles shipped before the method issue), ``D_T(c)``;
- ``lego_no-style`` / ``lego_direct-style`` / ``lego_single-view``: the paper's ablations of it;
- ``lego_render-only``: render terms only (the paper's losses without L_vert);
- ``lego_paper-224``: ``lego_paper`` with the rig rendered at the paper's 224 px instead of 64;
- ``dt``: Deformation Transfer of ``M_S -> M_T`` onto the target mesh itself
  (:mod:`mi_lego.eval.deformation_transfer`; correspondence: the topology's own for the
  original form, else the encoded face; meshes only), against the input;
- ``offset_encoded``: ``face(c) + (M_T - M_S)``, the naive baseline for any topology;
- ``offset_true``: ``T + (M_T - M_S)`` (original topology only: the same-topology oracle);
- ``span``: ``face(c + dc)`` with ``dc`` the identity coefficients of M_T minus those of M_S.

Tasks (keys): ``target.<face>`` (the target's five forms), ``encode.<face>.<form>``,
``gt.<style>.<face>``, ``finetune.<style>.<variant>`` (cached D_T), ``method.<style>.<method>``
(outputs + GT judges for every face and form), ``expr.<style>.<method>`` (expression
preservation), ``identity.<style>`` (ID[dlib] and SP / IP on the original neutral faces).
:func:`assemble` turns their files into ``table1.json`` and ``table1.md``.
"""

from __future__ import annotations

import functools
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..errors import MiLegoError
from ..io import atomic_path, atomic_write_text
from ..lego.fit import ENCODE_METHODS
from ..resources import config, scene
from .benchmark import FORM_GROUPS, FORMS, HELD_OUT_SEED, STYLES

#: The shipped method's fine-tune (geometric terms only, no renders): the default config.
SHIPPED_CONFIG = config("finetune")
METHODS = ("lego", "lego_vertex", "lego_readback", "lego_no-detail", "lego_paper", "lego_paper-224", "lego_no-style", "lego_direct-style",
           "lego_single-view", "lego_render-only", "dt", "offset_encoded", "offset_true", "span")
#: The D_T each LeGO row uses (:func:`style_run`): ``shipped`` = mi_lego/assets/styles (the
#: default config), the others fine-tuned with the paper's losses + an ablation.
LEGO_VARIANT = {"lego": "shipped", "lego_vertex": "shipped", "lego_readback": "shipped", "lego_no-detail": "shipped", "lego_paper": "none", "lego_paper-224": "paper-224",
                "lego_no-style": "no-style", "lego_direct-style": "direct-style",
                "lego_single-view": "single-view", "lego_render-only": "render-only"}
#: w_style of the shipped styles (mi_lego/assets/styles/README.md); new styles take 0.0015.
STYLE_WEIGHT = {"big_cranium": 0.0005, "caricature": 0.001, "short_nose": 0.00025}
FINETUNE_OVERRIDES = {"iterations": 100, "lr": 1e-5, "w_vert": 20000.0, "embedding_loss": "direction",
                      "grad_smoothing": 300.0, "progress": False, "force": True}  # force: as measured, guard or not
ABLATION = {"none": {}, "no-style": {"style_loss": "none"}, "direct-style": {"style_loss": "direct"},
            "single-view": {"single_view": True}, "render-only": {"w_vert": 0.0},
            "paper-224": {"res": 224}}  # the paper's render size (issue 18: does it help?)


#: Target encodings a table can use (:data:`mi_lego.lego.fit.ENCODE_METHODS` without ``auto``, so
#: a table names the encoding it used); ``mage+fit`` is what ``mi-lego stylize`` does by default.
ENCODINGS = tuple(m for m in ENCODE_METHODS if m != "auto")

#: Bumped when :func:`_judge` gains a judge, so cached method rows are recomputed (2: surface error).
JUDGES_VERSION = 2


class Table1Error(MiLegoError, ValueError):
    """A Table 1 request that cannot run (unknown style or method); one line."""


@dataclass
class Table1Config:
    """What Table 1 computes. ``quick``: 2 styles, 3 identities, 2 forms, no fine-tunes."""

    styles: list[str] = field(default_factory=lambda: list(STYLES))
    methods: list[str] = field(default_factory=lambda: list(METHODS))
    forms: list[str] = field(default_factory=lambda: list(FORMS))
    n_identities: int = 10
    seed: int = HELD_OUT_SEED
    expressive: bool = True
    dlib: bool = True
    encoder_scores: bool = True
    encoder: str = "embedded"
    clip: str = ""                      # a CLIP spec with a local checkpoint (e.g. clip:ViT-B-32@/path.pt)
    res: int = 128                      # SP / IP render size (eval rig)
    finetune_dir: str = ""              # cached fine-tunes (default: OUT/finetunes)
    lego_dir: str = ""                  # the full method's D_T per style from LEGO_DIR/<style> (default: shipped)
    expression_identities: int = 5      # identities of the expression judge (53 blend shapes each)
    cached_only: bool = False           # leave out (style, LeGO variant) cells whose D_T is not cached
    encode: str = "mage+fit"            # how every row encodes its targets (mi_lego.lego.fit.fit_coefficients)

    @classmethod
    def quick(cls) -> "Table1Config":
        return cls(styles=["big_eyes", "wide_jaw"], methods=["lego", "dt", "offset_encoded", "offset_true", "span"],
                   forms=["original", "simplified"], n_identities=3, expressive=False, dlib=False,
                   encoder_scores=False, expression_identities=2)

    def validate(self) -> None:
        for kind, got, known in (("style", self.styles, STYLES), ("method", self.methods, METHODS),
                                 ("form", self.forms, FORMS)):
            bad = [x for x in got if x not in known]
            if bad:
                raise Table1Error(f"unknown {kind} {bad[0]!r}; choose from {', '.join(known)}")
        if self.encode not in ENCODINGS:
            raise Table1Error(f"unknown encoding {self.encode!r}; choose from {', '.join(ENCODINGS)}")
        if self.n_identities < 1 or self.expression_identities < 1:
            raise Table1Error("n_identities and expression_identities must be >= 1")


# -- cached per-process resources ------------------------------------------------------------
@functools.lru_cache(maxsize=1)
def _model():
    from ..face import FaceModel

    return FaceModel("head")


@functools.lru_cache(maxsize=1)
def _masks():
    from .judges import region_masks

    return region_masks(_model())


@functools.lru_cache(maxsize=1)
def _ds():
    from ..nets import load_checkpoint
    from ..lego.finetune import DS_ASSET, resolve_ds_path

    return load_checkpoint(resolve_ds_path(DS_ASSET))[0].eval()


@functools.lru_cache(maxsize=16)
def _style(path: str):
    from ..lego.stylize import load_style

    return load_style(path)


def _net(path: str):
    return _style(path).net


@functools.lru_cache(maxsize=8)
def _exemplar(style: str):
    from ..lego.exemplars import ensure_style

    return ensure_style(style, _model())


def _faces(cfg: dict) -> list[dict]:
    from .benchmark import benchmark_faces

    return benchmark_faces(_model(), cfg["n_identities"], cfg["seed"], cfg["expressive"])


def _load(path) -> dict:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _save_npz(path: Path, **arrays) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)


def _write_json(path: Path, obj) -> None:
    atomic_write_text(path, json.dumps(obj, indent=1, default=float))


# -- task functions: fn(config, out_dir, dep_outputs) ------------------------------------------
def _one_thread(fn):
    """Run a task with one torch thread: float sums then do not depend on the worker's thread
    count, so a local cluster, a remote scheduler and ``sync`` write the same numbers."""
    @functools.wraps(fn)
    def run(*args, **kw):
        n = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            return fn(*args, **kw)
        finally:
            torch.set_num_threads(n)
    return run


@_one_thread
def task_target(cfg: dict, out: Path, deps: dict) -> None:
    """``targets/<face>.npz``: ``verts`` (head topology) and every form's ``<form>_v`` / ``<form>_f``."""
    from .benchmark import make_form

    model = _model()
    face = next(f for f in _faces(cfg) if f["name"] == cfg["face"])
    with torch.no_grad():
        v = model(face["identity"][None], face["expression"][None])[0].numpy()
    arrays = {"verts": v, "identity": face["identity"].numpy(), "expression": face["expression"].numpy()}
    for i, form in enumerate(cfg["forms"]):
        fv, ff = make_form(v, model.faces.numpy(), form, seed=cfg["seed"] + i)
        arrays[f"{form}_v"] = fv
        arrays[f"{form}_f"] = np.zeros((0, 3), np.int64) if ff is None else ff
    _save_npz(out / f"targets/{cfg['face']}.npz", **arrays)


@_one_thread
def task_encode(cfg: dict, out: Path, deps: dict) -> None:
    """``encoded/<face>.<form>.npz``: the encoding's (``cfg["encode"]``, default ``mage``) identity,
    expression and target->model similarity."""
    from ..lego.fit import fit_coefficients

    t = _load(deps[f"target.{cfg['face']}"][0])
    v, f = t[f"{cfg['form']}_v"], t[f"{cfg['form']}_f"]
    path = out / f"encoded/{cfg['face']}.{cfg['form']}.npz"
    try:
        fit = fit_coefficients((v, f if len(f) else None), _model(), method=cfg.get("encode", "mage"))
    except (MiLegoError, ValueError, RuntimeError) as e:  # one target lost, not the rows of the others
        _save_npz(path, error=np.asarray(f"encoding failed: {type(e).__name__}: {e}"))
        return
    R, tr, s = fit.transform
    _save_npz(path, identity=fit.identity[0].numpy(), expression=fit.expression[0].numpy(), R=np.asarray(R),
              t=np.asarray(tr), s=np.float64(s), rms=np.float64(fit.rms))


@_one_thread
def task_gt(cfg: dict, out: Path, deps: dict) -> None:
    """``gt/<style>.<face>.npz``: ``GT(T)`` (head topology)."""
    from .benchmark import ground_truth

    t = _load(deps[f"target.{cfg['face']}"][0])
    _save_npz(out / f"gt/{cfg['style']}.{cfg['face']}.npz", gt=ground_truth(cfg["style"], t["verts"], _model()))


def finetune_config(style: str, variant: str) -> dict:
    """The fine-tune settings of a Table 1 D_T: (``shipped``) :data:`SHIPPED_CONFIG`, the
    default; otherwise the paper's losses as the styles shipped before issue 16 used them, plus
    the ablation."""
    if variant in ("shipped", "geometric"):
        import tomllib

        return {**tomllib.loads(SHIPPED_CONFIG.read_text()), "style": style, "progress": False}
    import tomllib

    paper = tomllib.loads(config("finetune_paper").read_text())
    return {**paper, "style": style, **FINETUNE_OVERRIDES, "w_style": STYLE_WEIGHT.get(style, 0.0015),
            **ABLATION[variant]}


def task_finetune(cfg: dict, out: Path, deps: dict) -> None:
    """``<finetune_dir>/<style>_<variant>/D_T.pt``: fine-tuned when missing (kept across runs)."""
    from ..lego.finetune import FinetuneConfig, finetune

    run = Path(cfg["run"])
    if not (run / "D_T.pt").is_file():
        finetune(FinetuneConfig(**cfg["finetune"]), run, resume=(run / "checkpoint.pt").is_file())
    link = out / f"finetunes/{cfg['style']}_{cfg['variant']}.json"
    _write_json(link, {"run": str(run), "config": cfg["finetune"]})


def style_run(style: str, variant: str, finetune_dir: Path, lego_dir: str = "") -> Path:
    """The D_T of a style and LeGO variant: for the shipped method ``lego_dir/<style>`` when
    given, else the shipped asset, else the fine-tune cache (``<style>_geometric``, fine-tuned
    with the default config); every other variant from the fine-tune cache."""
    from ..lego.stylize import STYLE_ASSETS

    if variant == "shipped":
        if lego_dir:
            return Path(lego_dir) / style
        if (STYLE_ASSETS / style / "D_T.pt").is_file():
            return STYLE_ASSETS / style
        return finetune_dir / f"{style}_geometric"
    return finetune_dir / f"{style}_{variant}"


class _Encoded:
    """An encoding read back: coefficients and the target<->model similarity."""

    def __init__(self, e: dict):
        self.identity = torch.from_numpy(e["identity"])[None]
        self.expression = torch.from_numpy(e["expression"])[None]
        self.R, self.t, self.s = e["R"], e["t"], float(e["s"])

    def to_target(self, v) -> np.ndarray:
        v = v.numpy() if torch.is_tensor(v) else v
        return (((np.asarray(v, np.float64) - self.t) / self.s) @ self.R).astype(np.float32)

    def to_model(self, v) -> np.ndarray:
        return (self.s * (np.asarray(v, np.float64) @ self.R.T) + self.t).astype(np.float32)


def _method_outputs(method: str, cfg: dict, t: dict, form: str, enc: _Encoded):
    """(stylized, unstylized) float32 (V, 3) of ``method`` for one target form, head topology,
    target frame; None where the method does not apply (offset_true / dt on other inputs)."""
    from ..lego.stylize import stylize

    model, ex = _model(), _exemplar(cfg["style"])
    offset = (ex.mt - ex.ms).numpy()
    if method.startswith("lego"):
        pts = model.neutral
        with torch.no_grad():
            a = stylize(_net(cfg["run"]), enc.identity, enc.expression, pts)[0]
            b = stylize(_ds(), enc.identity, enc.expression, pts)[0]
        if method in ("lego", "lego_vertex", "lego_readback"):  # the shipped pipeline (stylize_target)
            from ..lego.stylize import encoded_face
            from ..lego.transport import with_detail

            f = t[f"{form}_f"]
            fc = encoded_face(model, enc, pts, b)                      # face(c) on the head template
            surf, _ = with_detail(fc, fc, model.faces, enc.to_model(t[f"{form}_v"]), f if len(f) else None,
                                  _skin())                             # S(c)
            out = surf + (a - b)
            if method != "lego_vertex":                                # S(c) + s(x*) against S(c)
                from ..lego.warp import style_field

                xs = _style(cfg["run"]).warp("head", pts, model.faces, model)(surf)
                with torch.no_grad():
                    out = surf + style_field(_net(cfg["run"]), _ds(), enc.identity, enc.expression, xs)[0]
            a, b = out, surf                                           # lego_vertex: S(c) + D_T(c) - D_S(c)
        if method == "lego_readback" and form != "original":
            from ..mesh.registration import closest_points

            A, B = enc.to_target(a), enc.to_target(b)
            fm = model.faces.numpy()
            _, fi, bary = closest_points(t["verts"], B, fm)    # the true positions on LeGO's unstylized surface
            back = lambda x: np.einsum("nk,nkd->nd", bary, x[fm[fi]]).astype(np.float32)  # noqa: E731
            return back(A), back(B)
        return enc.to_target(a), enc.to_target(b)
    with torch.no_grad():
        face = model(enc.identity, enc.expression)[0].numpy()
    if method == "offset_encoded":
        return enc.to_target(face + offset), enc.to_target(face)
    if method == "span":
        dc = _span_offset(cfg["style"])
        with torch.no_grad():
            styl = model(enc.identity + dc[None], enc.expression)[0].numpy()
        return enc.to_target(styl), enc.to_target(face)
    if method == "offset_true":
        return (t["verts"] + offset, t["verts"]) if form == "original" else None
    if method == "dt":
        return _dt_outputs(cfg["style"], t, form, enc, face)
    raise Table1Error(f"unknown method {method!r}")


@functools.lru_cache(maxsize=1)
def _skin() -> np.ndarray:
    from ..lego.transport import skin_mask

    return skin_mask(_model().neutral, _model())


@functools.lru_cache(maxsize=8)
def _span_offset(style: str) -> torch.Tensor:
    """Identity coefficients of M_T (least squares on the identity basis) minus those of M_S."""
    model, ex = _model(), _exemplar(style)
    A = model.identity_basis.double().T
    base = model.neutral.double().reshape(-1) + (ex.expression.double() @ model.expression_basis.double())[0]
    c = torch.linalg.lstsq(A, (ex.mt.double().reshape(-1) - base)[:, None]).solution[:, 0]
    return (c - ex.identity[0].double()).float()


def _dt_outputs(style: str, t: dict, form: str, enc: _Encoded, face_model: np.ndarray):
    """Deformation Transfer onto the target form's own mesh, read back at the head topology."""
    from ..mesh.registration import closest_points
    from .deformation_transfer import deformation_transfer, dt_markers

    f = t[f"{form}_f"]
    if len(f) == 0:  # a point cloud: DT needs triangles
        return None
    model, ex = _model(), _exemplar(style)
    v = t[f"{form}_v"]
    mk = dt_markers(model)
    src_f = model.faces.numpy()
    if form == "original":
        out = deformation_transfer(ex.ms.numpy(), src_f, ex.mt.numpy(), v, f, mk, mk)
        return out, v
    reg = enc.to_target(face_model)  # the encoded face, registered onto the target
    _, tm = _nearest_vertices(reg[mk], v)
    out = deformation_transfer(ex.ms.numpy(), src_f, ex.mt.numpy(), v, f, mk, tm, registered_src=reg)
    # read both meshes back at the head-topology positions of the target (its true surface)
    _, fi, bary = closest_points(t["verts"], v, f)
    back = lambda x: np.einsum("nk,nkd->nd", bary, x[f[fi]]).astype(np.float32)  # noqa: E731
    return back(out), back(v)


def _nearest_vertices(pts: np.ndarray, verts: np.ndarray):
    from scipy.spatial import cKDTree

    d, i = cKDTree(verts).query(pts)
    return d, i.astype(np.int64)


def _judge(out: np.ndarray, base: np.ndarray, gt: np.ndarray, target: np.ndarray) -> dict:
    from .judges import diagonal, gt_error, moved_mask, normal_error, style_fraction, surface_error

    masks = _masks()
    d_gt = gt - target
    moved = moved_mask(d_gt, masks["surface"])
    diag = diagonal(target)
    sel = {"face": masks["face"], "moved": moved,
           **{k: masks[k] for k in ("eyes", "nose", "mouth", "jaw", "cranium")}}
    res = gt_error(out, gt, sel, diag)
    res["style_fraction"] = style_fraction(out - base, d_gt, masks["surface"])
    res["style_fraction_moved"] = style_fraction(out - base, d_gt, moved)
    res["normal_deg"] = normal_error(out, gt, _model().faces, masks["face"])
    surf = surface_error(out, gt, _model().faces, masks["face"], diag)
    res["surface_mean"], res["surface_p95"] = surf["mean"], surf["p95"]
    return res


@_one_thread
def task_method(cfg: dict, out: Path, deps: dict) -> None:
    """``rows/<style>.<method>.json`` (judges per face and form) and ``rows/<style>.<method>.npz``
    (stylized / unstylized original-form outputs, float32 (N, V, 3), for identity and figures)."""
    rows, keep_out, keep_base = [], [], []
    for face in cfg["faces"]:
        t = _load(deps[f"target.{face}"][0])
        gt = _load(deps[f"gt.{cfg['style']}.{face}"][0])["gt"]
        for form in cfg["forms"]:
            e = _load(deps[f"encode.{face}.{form}"][0])
            if "error" in e:
                rows.append({"face": face, "form": form, "applies": False, "error": str(e["error"])})
                continue
            enc = _Encoded(e)
            res = _method_outputs(cfg["method"], cfg, t, form, enc)
            if res is None:
                rows.append({"face": face, "form": form, "applies": False})
                continue
            o, b = res
            rows.append({"face": face, "form": form, "applies": True, **_judge(o, b, gt, t["verts"])})
            if form == "original":
                keep_out.append(o)
                keep_base.append(b)
    key = f"{cfg['style']}.{cfg['method']}"
    _save_npz(out / f"rows/{key}.npz", out=np.stack(keep_out) if keep_out else np.zeros((0, 0, 3), np.float32),
              base=np.stack(keep_base) if keep_base else np.zeros((0, 0, 3), np.float32),
              faces=np.asarray([f for f in cfg["faces"] if "original" in cfg["forms"]]))
    _write_json(out / f"rows/{key}.json", {"style": cfg["style"], "method": cfg["method"], "rows": rows})


@_one_thread
def task_expression(cfg: dict, out: Path, deps: dict) -> None:
    """``expr/<style>.<method>.json``: per blend shape displacement ratio D_T / D_S and the
    inner-lip gap at jawOpen 0.3 / 0.6 / 1.0 (D_T and D_S), on the identities' true coefficients."""
    from .judges import expression_ratios, lip_gaps

    model = _model()
    n = min(cfg["expression_identities"], cfg["n_identities"])
    ids = model.sample_identity(cfg["n_identities"], cfg["seed"], 0.8)[:n]
    net, pts = _net(cfg["run"]), _face_points()
    ratios = expression_ratios(net, _ds(), ids, pts, model.n_expression, _ds_amplitude(cfg["n_identities"], cfg["seed"], n))
    _write_json(out / f"expr/{cfg['style']}.{cfg['method']}.json",
                {"names": list(model.expression_names), "ratio": ratios.tolist(), "identities": len(ids),
                 "lip_gap": lip_gaps(net, ids, pts, model).tolist(),
                 "lip_gap_ds": lip_gaps(_ds(), ids, pts, model).tolist(), "jaw_open": [0.3, 0.6, 1.0]})


def _face_points() -> torch.Tensor:
    """The face region of the template (a prefix of ``head``, so landmarks keep their indices)."""
    from .judges import FACE_VERTS

    return _model().neutral[:FACE_VERTS]


@functools.lru_cache(maxsize=2)
def _ds_amplitude(n_identities: int, seed: int, n: int) -> np.ndarray:
    from .judges import expression_amplitude

    model = _model()
    ids = model.sample_identity(n_identities, seed, 0.8)[:n]
    return expression_amplitude(_ds(), ids, _face_points(), model.n_expression)


@_one_thread
def task_identity(cfg: dict, out: Path, deps: dict) -> None:
    """``identity/<style>.json``: ID[dlib] (descriptor distance to the target, cross-view
    retrieval among the targets) and SP / IP of every method's original-form neutral outputs and of
    the GT-stylized faces."""
    from ..render import Renderer

    model = _model()
    faces = [f for f in cfg["faces"] if f.endswith("_neutral")]
    targets = torch.from_numpy(np.stack([_load(deps[f"target.{f}"][0])["verts"] for f in faces]))
    rows = {"gt": torch.from_numpy(np.stack([_load(deps[f"gt.{cfg['style']}.{f}"][0])["gt"] for f in faces]))}
    for m in cfg["methods"]:
        r = _load(next(p for p in deps[f"method.{cfg['style']}.{m}"] if str(p).endswith(".npz")))
        names = list(r["faces"])
        if len(names):
            rows[m] = torch.from_numpy(np.stack([r["out"][names.index(f)] for f in faces]))
    res: dict = {m: {} for m in rows}
    if cfg["dlib"]:
        from .dlib_id import DlibIdentity, id_scores, view_descriptors

        finder = DlibIdentity()
        rend = Renderer(scene("encoder"), model.faces, res=160, spp=4, sppc=1,
                        groups=model.vertex_groups)
        tdesc = view_descriptors(finder, rend, targets)[0]
        for m, v in rows.items():
            s = id_scores(finder, rend, v, targets, target_desc=tdesc)
            res[m].update({k: s[k] for k in ("ID[dlib]_dist", "ID[dlib]_retrieval", "ID[dlib]_found")})
    if cfg["encoder_scores"]:
        from ..image_encoders import get_encoder
        from .scores import sp_ip

        rend = Renderer(scene("eval"), model.faces, res=cfg["res"], spp=4, sppc=1,
                        groups=model.vertex_groups)
        mt = _exemplar(cfg["style"]).mt
        for spec in [cfg["encoder"]] + ([cfg["clip"]] if cfg.get("clip") else []):
            enc = get_encoder(spec)
            for m, v in rows.items():
                s = sp_ip(enc, rend, v, mt, targets)
                res[m].update({k: s[k] for k in s if k.startswith(("SP[", "IP["))})
    _write_json(out / f"identity/{cfg['style']}.json", res)


# -- the task graph ------------------------------------------------------------------------------
#: Rows without identity / encoder scores (their renders cost more than the row itself; this
#: session's measurement of the candidate did not include them).
IDENTITY_SKIP = ("lego_render-only",)


def _sha256(path: Path) -> str:
    """Content hash of a file ("" when missing): part of a task's config, so its rows follow the file."""
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()[:16] if path.is_file() else ""


def build_tasks(cfg: Table1Config, out: Path):
    """The list of :class:`mi_lego.batch.Task` for ``cfg`` (outputs relative to ``out``)."""
    from ..batch import Task

    cfg.validate()
    base = {"n_identities": cfg.n_identities, "seed": cfg.seed, "expressive": cfg.expressive}
    faces = [f["name"] for f in _faces(base)]
    ft_dir = Path(cfg.finetune_dir) if cfg.finetune_dir else out / "finetunes"
    fn = "mi_lego.eval.table1:"
    tasks = []
    # tasks that read the encodings name a non-MAGE one in their config, so their fingerprints
    # change with it (a MAGE table's cached tasks keep the fingerprints they were recorded with)
    from ..lego import transport
    from ..lego.fit import FIT_VERSION

    enc = {} if cfg.encode == "mage" else {"encode": cfg.encode, "fit_version": FIT_VERSION}
    for face in faces:
        tasks.append(Task(f"target.{face}", fn + "task_target", {**base, "face": face, "forms": cfg.forms},
                          (f"targets/{face}.npz",)))
        for form in cfg.forms:
            tasks.append(Task(f"encode.{face}.{form}", fn + "task_encode", {"face": face, "form": form, **enc},
                              (f"encoded/{face}.{form}.npz",), (f"target.{face}",)))
    for style in cfg.styles:
        for face in faces:
            tasks.append(Task(f"gt.{style}.{face}", fn + "task_gt", {"style": style, "face": face},
                              (f"gt/{style}.{face}.npz",), (f"target.{face}",)))
        for method in cfg.methods:
            mcfg = {"style": style, "method": method, "faces": faces, "forms": cfg.forms, "judges": JUDGES_VERSION,
                    **enc}
            deps = [f"target.{f}" for f in faces] + [f"gt.{style}.{f}" for f in faces]
            deps += [f"encode.{f}.{form}" for f in faces for form in cfg.forms]
            if method.startswith("lego"):
                variant = LEGO_VARIANT[method]
                run = style_run(style, variant, ft_dir, cfg.lego_dir)
                if cfg.cached_only and not (run / "D_T.pt").is_file():
                    continue
                mcfg["run"] = str(run)
                mcfg["run_sha256"] = _sha256(run / "D_T.pt")  # a re-fine-tuned D_T reruns its rows
                if method == "lego":  # the surface carry's settings: changing them reruns the row
                    mcfg["detail"] = {"near": transport.NEAR, "far": transport.FAR, "k": transport.PLANE_K}
                if method in ("lego", "lego_vertex", "lego_readback"):
                    mcfg["surface_base"] = "face"  # S(c) from the encoded face (was D_S(c)); reruns old rows
                    # S(c) from the target's vertices (was its facets, docs/lego.md section 7)
                    mcfg["carry"] = {"source": "vertices", "reach": transport.VERTEX_REACH, "k": transport.VERTEX_K}
                if run.parent == ft_dir and f"finetune.{style}.{variant}" not in {t.key for t in tasks}:
                    # not shipped: fine-tuned once, cached in ft_dir (one task for rows sharing a D_T)
                    tasks.append(Task(f"finetune.{style}.{variant}", fn + "task_finetune",
                                      {"style": style, "variant": variant, "run": str(run),
                                       "finetune": finetune_config(style, variant)},
                                      (f"finetunes/{style}_{variant}.json",)))
                if run.parent == ft_dir:
                    deps.append(f"finetune.{style}.{variant}")
                tasks.append(Task(f"expr.{style}.{method}", fn + "task_expression",
                                  {**base, "style": style, "method": method, "run": str(run),
                                   "run_sha256": mcfg["run_sha256"],
                                   "expression_identities": cfg.expression_identities},
                                  (f"expr/{style}.{method}.json",),
                                  tuple(d for d in deps if d.startswith("finetune."))))
            tasks.append(Task(f"method.{style}.{method}", fn + "task_method", mcfg,
                              (f"rows/{style}.{method}.json", f"rows/{style}.{method}.npz"), tuple(deps)))
        if (cfg.dlib or cfg.encoder_scores) and "original" in cfg.forms:
            deps = [f"target.{f}" for f in faces] + [f"gt.{style}.{f}" for f in faces]
            mtasks = {t.key.rpartition(".")[2]: t for t in tasks if t.key.startswith(f"method.{style}.")}
            have = [m for m in cfg.methods if m in mtasks and m not in IDENTITY_SKIP]
            deps += [f"method.{style}.{m}" for m in have]
            tasks.append(Task(f"identity.{style}", fn + "task_identity",
                              {"style": style, "faces": faces, "methods": have, "dlib": cfg.dlib,
                               "encoder_scores": cfg.encoder_scores, "encoder": cfg.encoder, "clip": cfg.clip,
                               "res": cfg.res, **enc},
                              (f"identity/{style}.json",), tuple(deps)))
    return tasks


# -- assembly --------------------------------------------------------------------------------------
def _mean(xs) -> float:
    xs = [x for x in xs if x is not None and np.isfinite(x)]
    return float(np.mean(xs)) if xs else float("nan")


def assemble(cfg: Table1Config, out: Path) -> dict:
    """Read the task files under ``out`` into one dict (the content of ``table1.json``).

    ``cells[style][method][group]``: mean of every judge over the faces of the forms in
    ``FORM_GROUPS[group]`` (plus ``all``); ``per_form`` likewise per form; ``expression``,
    ``identity``; ``summary[method]``: averages over styles; ``rank_correlation``: Spearman
    between each encoder / identity score and the GT error across (style, method) rows.
    Missing task files (a failed task) leave their cells out.
    """
    groups = {g: [f for f in fs if f in cfg.forms] for g, fs in FORM_GROUPS.items()}
    groups = {g: fs for g, fs in groups.items() if fs}
    groups["all"] = list(cfg.forms)
    cells: dict = {}
    per_form: dict = {}
    sign: dict = {}
    for style in cfg.styles:
        for m in cfg.methods:
            p = out / f"rows/{style}.{m}.json"
            if not p.is_file():
                continue
            rows = [r for r in json.loads(p.read_text())["rows"] if r.get("applies")]
            keys = [k for k in rows[0] if k not in ("face", "form", "applies")] if rows else []
            cell = {}
            for g, fs in groups.items():
                sel = [r for r in rows if r["form"] in fs]
                if sel:
                    cell[g] = {k: _mean(r[k] for r in sel) for k in keys} | {"n": len(sel)}
            cells.setdefault(style, {})[m] = cell
            per_form.setdefault(style, {})[m] = {
                f: {k: _mean(r[k] for r in rows if r["form"] == f) for k in keys} for f in cfg.forms
                if any(r["form"] == f for r in rows)}
            sign.setdefault(style, {})[m] = {"min_style_fraction": min((r["style_fraction"] for r in rows),
                                                                       default=float("nan")),
                                             "n_negative": sum(r["style_fraction"] < 0 for r in rows)}
    expression, identity = {}, {}
    for style in cfg.styles:
        for m in cfg.methods:
            p = out / f"expr/{style}.{m}.json"
            if p.is_file():
                expression.setdefault(style, {})[m] = _expression_summary(json.loads(p.read_text()))
        p = out / f"identity/{style}.json"
        if p.is_file():
            identity[style] = json.loads(p.read_text())
    summary, corr = _summaries(cfg, groups, cells, identity)
    encoding = _encoding_errors(cfg, out)
    errors = sorted({f"{r['face']}.{r['form']}: {r['error']}" for s in cfg.styles for m in cfg.methods
                     if (out / f"rows/{s}.{m}.json").is_file()
                     for r in json.loads((out / f"rows/{s}.{m}.json").read_text())["rows"] if "error" in r})
    return {"config": asdict(cfg), "groups": groups, "cells": cells, "per_form": per_form, "sign": sign,
            "target_errors": errors, "encoding": encoding,
            "expression": expression, "identity": identity, "summary": summary, "rank_correlation": corr}


def _encoding_errors(cfg: Table1Config, out: Path) -> dict:
    """``{form: {"face_mean", "head_mean"}}``: per-vertex distance of the encoded face ``face(c)``
    (target frame) to the true target, mean over the faces, % of the diagonal: how far the
    encoding's correspondence is off before any method runs (tangential sliding included)."""
    from .judges import diagonal

    faces = [f["name"] for f in _faces({"n_identities": cfg.n_identities, "seed": cfg.seed,
                                        "expressive": cfg.expressive})]
    res = {}
    for form in cfg.forms:
        face_m, head_m = [], []
        for name in faces:
            pe, pt = out / f"encoded/{name}.{form}.npz", out / f"targets/{name}.npz"
            if not (pe.is_file() and pt.is_file()):
                continue
            e = _load(pe)
            if "error" in e:
                continue
            enc, truth = _Encoded(e), _load(pt)["verts"]
            with torch.no_grad():
                d = np.linalg.norm(enc.to_target(_model()(enc.identity, enc.expression)[0]) - truth, axis=1)
            d = 100 * d / diagonal(truth)
            face_m.append(float(d[_masks()["face"]].mean()))
            head_m.append(float(d.mean()))
        if face_m:
            res[form] = {"face_mean": float(np.mean(face_m)), "head_mean": float(np.mean(head_m)), "n": len(face_m)}
    return res


def _summaries(cfg: Table1Config, groups: dict, cells: dict, identity: dict) -> tuple[dict, dict]:
    """``summary[method]`` (averages over styles) and ``rank_correlation`` (Spearman between each
    encoder / identity score and the GT error across (style, method) rows)."""
    from .judges import spearman

    summary = {}
    for m in cfg.methods:
        have = [s for s in cfg.styles if m in cells.get(s, {}) and "all" in cells[s][m]]
        if not have:
            continue
        summary[m] = {g: {k: _mean(cells[s][m][g][k] for s in have if g in cells[s][m])
                          for k in ("style_fraction", "face_mean", "face_p95", "moved_mean", "normal_deg", "surface_mean")}
                      for g in groups}
        summary[m]["styles"] = have
    corr = {}
    pairs = [(s, m) for s in identity for m in identity[s] if m != "gt" and m in cells.get(s, {})]
    score_keys = sorted({k for s, m in pairs for k in identity[s][m] if not k.endswith("_found")})
    for k in score_keys:
        xs = [identity[s][m].get(k, float("nan")) for s, m in pairs]
        for judge in ("face_mean", "style_fraction"):
            ys = [cells[s][m]["original"][judge] if "original" in cells[s][m] else float("nan") for s, m in pairs]
            corr[f"{k} vs {judge}"] = spearman(xs, ys)
    return summary, corr


#: The facts of a Table 1 run that must match for a row to be carried from an earlier one.
CARRY_KEYS = ("seed", "n_identities", "expressive", "forms", "expression_identities", "res", "encoder", "clip")


def carry_rows(res: dict, cfg: Table1Config, previous: str | Path) -> list[str]:
    """Fill the (style, method) cells this run left out (fine-tune not cached) from an earlier
    ``table1.json`` of the same benchmark (same held-out faces, forms and judges), in place; the
    summaries are recomputed. Returns the ``style/method`` cells carried. A different benchmark
    raises :class:`Table1Error` (carrying would mix two tables)."""
    prev_path = Path(previous)
    try:
        prev = json.loads(prev_path.read_text())
        pc = prev["config"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise Table1Error(f"--carry {previous}: not a readable table1.json ({type(e).__name__}: {e})") from None
    for k in CARRY_KEYS:
        if pc.get(k) != getattr(cfg, k):
            raise Table1Error(f"--carry {previous}: its {k} is {pc.get(k)!r}, this run's {getattr(cfg, k)!r}; rows "
                              "of two different benchmarks cannot share a table")
    judge_keys = {k for s in res["cells"].values() for c in s.values() for g in c.values() for k in g}
    carried = []
    for style in cfg.styles:
        for m in cfg.methods:
            if m in res["cells"].get(style, {}) or m not in prev.get("cells", {}).get(style, {}):
                continue
            cell = prev["cells"][style][m]
            keys = {k for g in cell.values() for k in g}
            if judge_keys and keys != judge_keys:
                raise Table1Error(f"--carry {previous}: {style}/{m} has other judges ({sorted(keys ^ judge_keys)}); "
                                  "recompute it instead")
            res["cells"].setdefault(style, {})[m] = cell
            for part in ("per_form", "sign", "expression"):
                if m in prev.get(part, {}).get(style, {}):
                    res.setdefault(part, {}).setdefault(style, {})[m] = prev[part][style][m]
            if m in prev.get("identity", {}).get(style, {}) and style in res.get("identity", {}):
                res["identity"][style][m] = prev["identity"][style][m]
            carried.append(f"{style}/{m}")
    res["summary"], res["rank_correlation"] = _summaries(cfg, res["groups"], res["cells"], res.get("identity", {}))
    # where each cell was computed: a cell the previous table carried itself keeps that table's
    # origin (tables before the encode setting were encoded by MAGE)
    own = {"finished": prev.get("provenance", {}).get("finished"), "encode": pc.get("encode", "mage")}
    pcar = prev.get("carried") or {}
    legacy = {"finished": pcar.get("finished"), "encode": pcar.get("encode", "mage")}  # before "origin"
    origin = {c: (pcar.get("origin", {}).get(c, legacy) if c in pcar.get("cells", []) else own) for c in carried}
    res["carried"] = {"from": str(previous), "command": prev.get("provenance", {}).get("command"), "cells": carried,
                      "origin": origin}
    res["left_out"] = [c for c in res.get("left_out", []) if c not in carried]
    return carried


#: Mouth and eye blend shapes, whose displacement ratio the method issue bounds.
def _mouth_eye(name: str) -> bool:
    return name.startswith(("mouth", "jaw", "eye")) and not name.startswith("eyeLook")


def _expression_summary(e: dict) -> dict:
    r = np.asarray(e["ratio"])
    sel = np.asarray([_mouth_eye(n) for n in e["names"]])
    return {"ratio_min": float(r[sel].min()), "ratio_max": float(r[sel].max()), "ratio_mean": float(r[sel].mean()),
            "ratio_all_mean": float(r.mean()), "worst": e["names"][int(np.argmax(np.abs(np.log(r) * sel)))],
            "lip_gap": e["lip_gap"], "lip_gap_ds": e["lip_gap_ds"],
            "lip_gap_ratio_0.6": e["lip_gap"][1] / e["lip_gap_ds"][1]}


# -- the whole job -------------------------------------------------------------------------------
FIGURE_METHODS = ("lego", "lego_paper", "dt", "offset_encoded", "span")


def _uncached(cfg: Table1Config, ft_dir: Path) -> list[str]:
    """``style/method`` cells of LeGO variants whose D_T is neither shipped nor cached."""
    return [f"{s}/{m}" for m in cfg.methods if m.startswith("lego") for s in cfg.styles
            if not (style_run(s, LEGO_VARIANT[m], ft_dir, cfg.lego_dir) / "D_T.pt").is_file()]


def run_table1(cfg: Table1Config, out: str | Path, results: str | Path | None = None, *, scheduler: str | None = None,
               workers: int | None = None, progress: bool = True, cached_only: bool = False,
               figures: bool = True, command: str = "", carry: str | Path | None = None) -> dict:
    """Compute Table 1 into ``out`` (task files, resumable) and write ``table1.json`` / ``.md``
    (+ ``table1_grid.png``, ``table1_errors.png`` when ``figures``) into ``results`` (default ``out``).

    ``scheduler`` / ``workers``: see :func:`mi_lego.batch.run_tasks` (``None``: a local cluster
    sized to the machine). ``cached_only``: leave out the (style, LeGO variant) cells whose
    fine-tune is not cached yet instead of fine-tuning them; ``carry``: an earlier ``table1.json``
    of the same benchmark whose cells fill those left out (:func:`carry_rows`; the page says which
    and from when). Returns the assembled dict (failed tasks listed under
    ``failed``; their cells are missing, the rest is reported).
    """
    import time

    from ..batch import run_tasks
    from ..face import FaceModel  # noqa: F401  (fail early on missing data)
    from ..io import machine_info, package_versions
    from .benchmark import span_residual
    from .report import plot_errors, table1_markdown

    out = Path(out)
    results = Path(results) if results is not None else out
    results.mkdir(parents=True, exist_ok=True)
    cfg.validate()
    ft_dir = Path(cfg.finetune_dir) if cfg.finetune_dir else out / "finetunes"
    cfg.cached_only = cfg.cached_only or cached_only
    dropped = _uncached(cfg, ft_dir) if cfg.cached_only else []
    t0 = time.time()
    man = run_tasks(build_tasks(cfg, out), out, scheduler=scheduler, n_workers=workers, progress=progress)
    res = assemble(cfg, out)
    res["residuals"] = {s: span_residual(_exemplar(s).mt, _model(), _exemplar(s).expression) for s in cfg.styles}
    res["failed"] = {k: r.error for k, r in man.failed.items()}
    res["left_out"] = dropped
    carried = carry_rows(res, cfg, carry) if carry else []
    res["judges_version"] = JUDGES_VERSION
    res["provenance"] = {"command": command, "seed": cfg.seed, "wall_s": time.time() - t0,
                         "task_seconds": sum(r.wall_s or 0 for r in man.tasks.values() if r.status == "done"),
                         "versions": package_versions(), "machine": machine_info(),
                         "scheduler": man.scheduler, "finished": man.finished}
    prov = [f"Generated by `{command or 'mi_lego.eval.table1.run_table1'}` ({man.finished}); held-out identities: "
            f"seed {cfg.seed}, {cfg.n_identities} identities x ({'neutral + one expression' if cfg.expressive else 'neutral'})"
            f" x forms {', '.join(cfg.forms)}; config in `table1.json` (`config`), versions and machine in "
            f"`provenance`; targets encoded by `{cfg.encode}` (`mi_lego.lego.fit.fit_coefficients`).",
            f"Wall time {res['provenance']['wall_s'] / 60:.1f} min on {man.scheduler}; task time this run "
            f"{res['provenance']['task_seconds'] / 60:.1f} min (cached tasks not counted)."]
    groups: dict = {}
    for c in carried:
        o = res["carried"]["origin"][c]
        groups.setdefault((o["finished"], o["encode"]), []).append(c)
    for (finished, encode), cells in groups.items():
        prov.append(f"Carried unchanged from `{carry}` (computed in the run that finished {finished}: same held-out "
                    f"faces, forms and judges; their D_T are not cached here and did not change"
                    + (f"; **their targets were encoded by `{encode}`, this run's by `{cfg.encode}`**"
                       if encode != cfg.encode else "") + f"): {', '.join(cells)}.")
    if res["left_out"]:
        prov.append(f"Left out (fine-tune not cached when this ran): {', '.join(res['left_out'])}.")
    if res["target_errors"]:
        prov.append("Targets left out: " + "; ".join(res["target_errors"]))
    if res["failed"]:
        prov.append("Failed tasks (their cells are missing): " + "; ".join(f"`{k}`: {e}" for k, e in res["failed"].items()))
    atomic_write_text(results / "table1.json", json.dumps(res, indent=1, default=float))
    atomic_write_text(results / "table1.md", table1_markdown(res, prov) + "\n")
    if figures and res["cells"]:
        plot_errors(res, results / "table1_errors.png")
        _grid(cfg, out, results / "table1_grid.png")
    return res


def _grid(cfg: Table1Config, out: Path, path: Path) -> None:
    """``table1_grid.png``: for each style, two targets (the first neutral and the first expressive
    face), columns target / GT / the figure methods, front and three-quarter views."""
    from .report import METHOD_TITLES, grid_figure

    faces = [f["name"] for f in _faces({"n_identities": cfg.n_identities, "seed": cfg.seed,
                                        "expressive": cfg.expressive})]
    picks = [faces[0]] + ([f for f in faces if f.endswith("_expr")][:1] or faces[1:2])
    methods = [m for m in FIGURE_METHODS if m in cfg.methods]
    rows = []
    for style in cfg.styles:
        outs = {m: _load(out / f"rows/{style}.{m}.npz") for m in methods if (out / f"rows/{style}.{m}.npz").is_file()}
        for face in picks:
            cols = [("target", _load(out / f"targets/{face}.npz")["verts"]),
                    ("GT", _load(out / f"gt/{style}.{face}.npz")["gt"])]
            for m, r in outs.items():
                names = list(r["faces"])
                if face in names:
                    cols.append((METHOD_TITLES.get(m, m), r["out"][names.index(face)]))
            rows.append((f"{style}\n{face}", cols))
    width = max(len(c) for _, c in rows)
    rows = [r for r in rows if len(r[1]) == width]
    if rows:
        grid_figure(rows, _model().faces.numpy(), path)
