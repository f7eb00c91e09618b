#!/usr/bin/env python
"""LeGO quality checks for fine-tuned styles -> results/lego_quality.md (+ .json).

For every style run ``RUNS/<style>/D_T.pt`` (and its ablation runs ``ABLATIONS/<style>_<ablation>/``
or ``RUNS/<style>_<ablation>/``, ablation in no-style, direct-style, single-view, when present):

1. SP: mean cosine similarity of eval-rig embeddings of stylized held-out targets and of
   the style exemplar M_T; must beat the SP of the unstylized targets themselves.
2. IP: each stylized target's IP with its own target must be the highest among all
   targets in >= 90% of the comparisons.
3. Animation: the inner-lip gap of D_T(identity, jawOpen = 0..1) must increase monotonically.
4. Baseline: naive offset transfer ``target + (M_T - M_S)`` (same topology), scored alike.
5. ID[dlib] (when dlib-bin is installed; ``--no-dlib`` skips it): dlib descriptor distance of
   output vs target (front view) and cross-view retrieval (output front -> targets at +25 deg),
   ``scenes/encoder.xml`` at 160 px (:func:`mi_lego.eval.dlib_id.id_scores`).

    python scripts/lego_quality.py --styles big_eyes wide_jaw --n-targets 10
    python scripts/lego_quality.py --n-targets 3 --res 64          # small run
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("MI_LEGO_DATA", "/work/shared/ict_facekit")

from mi_lego.io import atomic_write_text  # noqa: E402

ABLATIONS = ("no-style", "direct-style", "single-view")
#: Why this page stays next to results/table1.md (written at the top of every page).
SUPERSEDED = ("**Not evidence that a style transfers.** SP / IP below use the embedded encoder that also drives "
              "the fine-tune, so they reward what the fine-tune does to that encoder; their pass verdicts are "
              "contradicted by the ground-truth judges of `results/table1.md` (`mi-lego evaluate`). This page "
              "stays as the record of the paper's encoder scores and of the encoder-selection runs.")


def ip_rank_share(emb_out: torch.Tensor, emb_tg: torch.Tensor) -> float:
    """Share of (output i, other target j != i) comparisons where IP(i, own) > IP(i, j).

    ``emb_out``, ``emb_tg``: (N, n_views, D). Cosine per view, averaged over views."""
    a = torch.nn.functional.normalize(emb_out, dim=-1)
    b = torch.nn.functional.normalize(emb_tg, dim=-1)
    sim = torch.einsum("ivd,jvd->ijv", a, b).mean(-1)  # (N, N)
    n = sim.shape[0]
    if n < 2:
        return float("nan")
    own = sim.diag()[:, None]
    mask = ~torch.eye(n, dtype=torch.bool)
    # a count ratio in float64: a float32 mean makes 81 / 90 = 0.8999999762 and fails ">= 0.9"
    return int((own > sim)[mask].sum()) / int(mask.sum())


def score(encoder, renderer, outputs, exemplar, targets, dlib=None) -> dict:
    """SP, IP, IP own-best share (and ID[dlib] when ``dlib = (DlibIdentity, renderer, target descriptors)``)."""
    from mi_lego.eval.scores import cosine_scores, embed_views

    e_out = embed_views(encoder, renderer, outputs)
    e_ex = embed_views(encoder, renderer, exemplar[None])[0]
    e_tg = embed_views(encoder, renderer, targets)
    out = {"SP": float(cosine_scores(e_out, e_ex).mean()), "IP": float(cosine_scores(e_out, e_tg).mean()),
           "IP_own_best_share": ip_rank_share(e_out, e_tg)}
    if dlib is not None:
        from mi_lego.eval.dlib_id import id_scores

        out.update(id_scores(dlib[0], dlib[1], outputs, targets, target_desc=dlib[2]))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", default=str(REPO / "runs"))
    ap.add_argument("--styles", nargs="*", help="style names (default: every RUNS/<name>/D_T.pt of a shipped style); "
                    "NAME=RUN_DIR to score another run folder")
    ap.add_argument("--n-targets", type=int, default=10)
    ap.add_argument("--seed", type=int, default=5000, help="held-out identities' seed")
    ap.add_argument("--encoder", default="embedded")
    ap.add_argument("--ablations", default=str(REPO / "runs" / "abl"),
                    help="folder of ablation runs named <style>_<ablation> (e.g. big_eyes_no-style)")
    ap.add_argument("--ds", default=None, help="D_S for the unstylized reference row (default: the shipped one)")
    ap.add_argument("--res", type=int, default=128)
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--out", default=str(REPO / "results" / "lego_quality.md"))
    ap.add_argument("--note", default="", help="a line added under the title (run provenance)")
    ap.add_argument("--no-dlib", action="store_true", help="skip the ID[dlib] columns")
    args = ap.parse_args()
    torch.set_num_threads(1)

    from mi_lego.image_encoders import get_encoder
    from mi_lego.face import FaceModel
    from mi_lego.render import Renderer
    from mi_lego.lego.exemplars import ensure_style, list_styles
    from mi_lego.lego.stylize import expression_sweep, load_style, mouth_opening, stylize

    face = FaceModel("head")
    runs = Path(args.runs)
    specs = args.styles or [s for s in list_styles() if (runs / s / "D_T.pt").is_file()]
    run_of = {s.partition("=")[0]: Path(s.partition("=")[2]) if "=" in s else runs / s for s in specs}
    names = list(run_of)
    if not names:
        print(f"no style runs in {runs} (fine-tune with `mi-lego finetune --style NAME --out runs/NAME`)")
        return 1
    enc = get_encoder(args.encoder)
    rend = Renderer(REPO / "scenes" / "eval.xml", face.faces, res=args.res, spp=args.spp, sppc=1,
                    groups=face.vertex_groups)
    dlib = None
    if not args.no_dlib:
        from mi_lego.eval.dlib_id import DlibIdentity, DlibUnavailable

        try:
            dlib = (DlibIdentity(), Renderer(REPO / "scenes" / "encoder.xml", face.faces, res=160, spp=args.spp,
                                             sppc=1, groups=face.vertex_groups))
        except DlibUnavailable as e:  # dlib-bin not installed: the table has no ID[dlib] columns
            print(f"ID[dlib] skipped: {e}")
    ids = face.sample_identity(args.n_targets, seed=args.seed, sigma=0.8)
    zero = torch.zeros(1, face.n_expression)
    with torch.no_grad():
        targets = face(ids, zero)
    if dlib is not None:  # the targets' descriptors, once for every row of every style
        from mi_lego.eval.dlib_id import view_descriptors

        dlib = (*dlib, view_descriptors(dlib[0], dlib[1], targets)[0])
    results = {}
    for name in names:
        ex = ensure_style(name, face)
        st = load_style(run_of[name])
        row = {}
        out = stylize(st.net, ids, zero, face.neutral)
        row["LeGO"] = score(enc, rend, out, ex.mt, targets, dlib)
        row["unstylized targets"] = score(enc, rend, targets, ex.mt, targets, dlib)
        ds_path = args.ds or st.meta.get("ds")
        if ds_path and Path(ds_path).is_file():
            from mi_lego.nets import load_checkpoint

            row["D_S output (unstylized)"] = score(enc, rend, stylize(load_checkpoint(ds_path)[0], ids, zero, face.neutral),
                                                   ex.mt, targets, dlib)
        row["offset baseline (M_T - M_S)"] = score(enc, rend, targets + (ex.mt - ex.ms)[None], ex.mt, targets, dlib)
        for ab in ABLATIONS:
            cands = [Path(args.ablations) / f"{name}_{ab}", run_of[name].parent / f"{run_of[name].name}_{ab}"]
            p = next((c for c in cands if (c / "D_T.pt").is_file()), None)
            if p is not None:
                row[f"LeGO {ab}"] = score(enc, rend, stylize(load_style(p).net, ids, zero, face.neutral), ex.mt, targets,
                                            dlib)
        sweep = expression_sweep(face, {"jawOpen": (0.0, 1.0)}, 11)
        gap = mouth_opening(stylize(st.net, ids[:1].expand(11, -1), sweep, face.neutral), face).numpy()
        row["jawOpen_mouth_gap"] = gap.round(5).tolist()
        row["jawOpen_monotonic"] = bool((np.diff(gap) > 0).all())
        row["SP_beats_unstylized"] = row["LeGO"]["SP"] > row["unstylized targets"]["SP"]
        row["IP_own_best_ge_90pct"] = row["LeGO"]["IP_own_best_share"] >= 0.9
        results[name] = row
    command = "python scripts/lego_quality.py " + " ".join(
        str(Path(a).relative_to(REPO)) if Path(a).is_absolute() and Path(a).is_relative_to(REPO) else a
        for a in sys.argv[1:])
    lines = ["# LeGO quality checks", "", SUPERSEDED, "",
             f"Encoder `{enc.name}` (weights {enc.fingerprint or '-'}), eval rig {args.res} px / {args.spp} spp, {args.n_targets} held-out identities "
             f"(seed {args.seed}, sigma 0.8), neutral expression. Regenerate: `{command}`.", ""]
    if args.note:
        lines += [args.note, ""]
    if dlib is not None:
        lines += ["ID[dlib]: dlib face-descriptor distance, output vs its target (front view; dlib's same-person "
                  "threshold is 0.6), and cross-view retrieval (output front view -> targets at +25 degrees), "
                  "`scenes/encoder.xml` at 160 px.", ""]
    for name, row in results.items():
        head, rule = "| method | SP | IP | IP own-best share |", "|---|---|---|---|"
        if dlib is not None:
            head, rule = head + " ID[dlib] dist | ID[dlib] retrieval |", rule + "---|---|"
        lines += [f"## {name}", "", head, rule]
        for k, v in row.items():
            if isinstance(v, dict):
                cells = f"| {k} | {v['SP']:.4f} | {v['IP']:.4f} | {v['IP_own_best_share']:.2f} |"
                if "ID[dlib]_dist" in v:
                    cells += f" {v['ID[dlib]_dist']:.3f} | {v['ID[dlib]_retrieval']:.2f} |"
                lines.append(cells)
        lines += ["", f"- SP(stylized) > SP(unstylized): **{row['SP_beats_unstylized']}**",
                  f"- IP highest with own target in >= 90%: **{row['IP_own_best_ge_90pct']}**",
                  f"- mouth gap monotonic in jawOpen 0..1: **{row['jawOpen_monotonic']}** "
                  f"({row['jawOpen_mouth_gap'][0]:.4f} -> {row['jawOpen_mouth_gap'][-1]:.4f})", ""]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out, "\n".join(lines) + "\n")
    atomic_write_text(Path(args.out).with_suffix(".json"), json.dumps(results, indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
