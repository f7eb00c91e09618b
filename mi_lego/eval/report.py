"""Table 1 as Markdown and figures, from :func:`mi_lego.eval.table1.assemble`'s dict.

- :func:`table1_markdown`: the paper's column grouping (original / Loop / simplified /
  other) for every judge, per-style columns, expression, identity and the encoder scores'
  rank correlation with the GT error;
- :func:`plot_errors`: GT error and style fraction per style and method (bars);
- :func:`grid_figure`: styles x methods, two targets, front and three-quarter views.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

GROUP_TITLES = {"original": "original", "loop": "Loop-1", "simplified": "simplified 1/4",
                "other": "other (isotropic, points)", "all": "all forms"}
METHOD_TITLES = {"lego": "LeGO (shipped, geometric terms only: D_T + the target's surface, landmark-warp read-out)",
                 "lego_vertex": "LeGO, the style read at each vertex's own template point",
                 "lego_readback": "LeGO, read back at the true vertex positions (as Deformation Transfer is)",
                 "lego_no-detail": "LeGO, D_T(c) output (no target surface)",
                 "lego_paper": "LeGO, the paper's losses (vertex + render terms)",
                 "lego_paper-224": "the paper's losses, renders at 224 px (not 64)",
                 "lego_no-style": "paper's losses, no L_style", "lego_direct-style": "paper's losses, direct L_style",
                 "lego_single-view": "paper's losses, single view", "lego_render-only": "LeGO, render terms only",
                 "dt": "Deformation Transfer",
                 "offset_encoded": "offset on encoded face", "offset_true": "offset, true correspondence (oracle)",
                 "span": "face-model span"}


def _f(x, nd: int = 3) -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{nd}f}"


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return out + ["| " + " | ".join(r) + " |" for r in rows]


def table1_markdown(res: dict, provenance: list[str]) -> str:
    """The Markdown page of Table 1 (``results/table1.md``)."""
    cfg, groups, summary, cells = res["config"], res["groups"], res["summary"], res["cells"]
    methods = [m for m in cfg["methods"] if m in summary]
    g_names = list(groups)
    lines = ["# Table 1: stylization judged against ground-truth styles", ""] + provenance + [""]
    lines += ["Every number is a mean over the styles in the row's `styles` count, the held-out faces "
              "and the input forms of the column. *Style fraction* = `1 - mean|d_method - d_GT| / mean|d_GT|` "
              "over the head surface (1 exact, 0 nothing, < 0 away from the style); *GT error*: per-vertex "
              "distance to `GT(T) = sculpt(T, recipe)`, % of the bounding-box diagonal, encoding included. "
              "`-`: the method does not apply to that input (offset_true needs the face model's topology, "
              "Deformation Transfer needs triangles).", ""]
    for title, key, nd in (("Style fraction (higher is better)", "style_fraction", 3),
                           ("GT error, face region, mean % diag (lower is better)", "face_mean", 3),
                           ("GT surface error: face vertices to the GT surface, mean % diag (lower is better)",
                            "surface_mean", 3),
                           ("GT error, face region, 95th percentile % diag", "face_p95", 3),
                           ("GT error, moved region, mean % diag", "moved_mean", 3),
                           ("Normal angular error against GT, face region, degrees", "normal_deg", 2)):
        lines += [f"## {title}", ""]
        rows = [[METHOD_TITLES.get(m, m), str(len(summary[m]["styles"]))]
                + [_f(summary[m].get(g, {}).get(key), nd) for g in g_names] for m in methods]
        lines += _table(["method", "styles"] + [GROUP_TITLES[g] for g in g_names], rows) + [""]
    styles = [s for s in cfg["styles"] if s in cells]
    if res.get("encoding"):
        lines += [f"## The encoding (`{cfg.get('encode', 'mage')}`): encoded face `face(c)` against the true target, "
                  "per-vertex, mean % diag", "",
                  "How far every row's correspondence is off before any style is applied (on remeshed "
                  "inputs mostly sliding along the surface).", ""]
        forms = list(res["encoding"])
        lines += _table(["region"] + forms, [[r] + [_f(res["encoding"][f][k]) for f in forms]
                                             for r, k in (("face", "face_mean"), ("head", "head_mean"))]) + [""]
    if methods and methods[0] == "lego":
        lines += ["## LeGO against each other row: styles where LeGO's style fraction is higher", ""]
        rows = []
        for m in methods[1:]:
            row = [METHOD_TITLES.get(m, m)]
            for g in g_names:
                have = [s for s in styles if g in cells[s].get(m, {}) and g in cells[s].get("lego", {})]
                won = sum(cells[s]["lego"][g]["style_fraction"] > cells[s][m][g]["style_fraction"] for s in have)
                row.append(f"{won} / {len(have)}" if have else "-")
            rows.append(row)
        lines += _table(["against"] + [GROUP_TITLES[g] for g in g_names], rows) + [""]
    lines += ["## Style fraction per style (all forms)", ""]
    rows = [[METHOD_TITLES.get(m, m)] + [_f(cells[s].get(m, {}).get("all", {}).get("style_fraction")) for s in styles]
            for m in methods]
    lines += _table(["method"] + styles, rows) + [""]
    lines += ["## GT error per style (face mean % diag, all forms)", ""]
    rows = [[METHOD_TITLES.get(m, m)] + [_f(cells[s].get(m, {}).get("all", {}).get("face_mean")) for s in styles]
            for m in methods]
    lines += _table(["method"] + styles, rows) + [""]
    lines += ["## Sign: (style, target, form) cells whose style fraction is negative", ""]
    rows = []
    for m in methods:
        neg = sum(res["sign"][s][m]["n_negative"] for s in styles if m in res["sign"].get(s, {}))
        tot = sum(cells[s][m]["all"]["n"] for s in styles if m in cells[s])
        worst = min((res["sign"][s][m]["min_style_fraction"] for s in styles if m in res["sign"].get(s, {})),
                    default=float("nan"))
        rows.append([METHOD_TITLES.get(m, m), f"{neg} / {tot}", _f(worst)])
    lines += _table(["method", "negative cells", "lowest style fraction"], rows) + [""]
    regions = ("eyes", "nose", "mouth", "jaw", "cranium")
    lines += ["## GT error per region (mean % diag, all forms and styles)", ""]
    rows = [[METHOD_TITLES.get(m, m)] + [_f(np.nanmean([cells[s][m]["all"].get(f"{r}_mean", np.nan) for s in styles
                                                        if m in cells[s]])) for r in regions] for m in methods]
    lines += _table(["method"] + list(regions), rows) + [""]
    if res["expression"]:
        lines += ["## Expression preservation (LeGO rows; true coefficients of the first held-out identities)", "",
                  "Displacement ratio `|D_T(c, e_k) - D_T(c, 0)| / |D_S(c, e_k) - D_S(c, 0)|` summed over the "
                  "face region, min / max over the mouth, jaw and eye blend shapes (eyeLook* excluded: they "
                  "hardly move the surface); inner-lip gap at jawOpen 0.3 / 0.6 / 1.0 against D_S's.", ""]
        rows = []
        for s, per in res["expression"].items():
            for m, e in per.items():
                rows.append([s, METHOD_TITLES.get(m, m), _f(e["ratio_min"], 2), _f(e["ratio_max"], 2), e["worst"],
                             " / ".join(_f(x) for x in e["lip_gap"]), " / ".join(_f(x) for x in e["lip_gap_ds"]),
                             _f(e["lip_gap_ratio_0.6"], 2)])
        lines += _table(["style", "method", "ratio min", "ratio max", "worst shape", "lip gap D_T",
                         "lip gap D_S", "gap ratio @0.6"], rows) + [""]
    if res["identity"]:
        keys = sorted({k for s in res["identity"].values() for m in s.values() for k in m})
        lines += ["## Identity and encoder scores (original topology, neutral faces)", "",
                  "ID[dlib]: descriptor distance of the output to its target (front view; dlib's same-person "
                  "threshold 0.6) and cross-view retrieval among the targets; a faithful stylization changes "
                  "identity as much as GT does, no more. SP / IP: the paper's encoder scores with the encoder "
                  "named in brackets (the embedded encoder also drives the fine-tune).", ""]
        row_names = ["gt"] + methods
        rows = []
        for m in row_names:
            have = [s for s in res["identity"] if m in res["identity"][s]]
            if not have:
                continue
            vals = [np.nanmean([res["identity"][s][m].get(k, np.nan) for s in have]) for k in keys]
            rows.append([("GT-stylized" if m == "gt" else METHOD_TITLES.get(m, m)), str(len(have))]
                        + [_f(v) for v in vals])
        lines += _table(["row", "styles"] + keys, rows) + [""]
    if res["rank_correlation"]:
        lines += ["## Can the scores be trusted? Spearman correlation with the GT judges across (style, method) rows",
                  "", "A trustworthy style score correlates negatively with the GT error and positively with the "
                  "style fraction.", ""]
        rows = [[k, _f(v)] for k, v in res["rank_correlation"].items()]
        lines += _table(["score vs judge", "Spearman"], rows) + [""]
    if res.get("residuals"):
        lines += ["## The styles: distance of M_T from the identity span (% of the diagonal; bar: max >= 0.5)", ""]
        rows = [[s, _f(r["rms_pct"]), _f(r["max_pct"]), "yes" if r["max_pct"] >= 0.5 else "NO"]
                for s, r in res["residuals"].items()]
        lines += _table(["style", "residual RMS", "residual max", "outside the span"], rows) + [""]
    return "\n".join(lines)


def plot_errors(res: dict, path: str | Path) -> None:
    """Bars of GT error (face mean, all forms) and style fraction per style and method -> PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cfg, cells = res["config"], res["cells"]
    styles = [s for s in cfg["styles"] if s in cells]
    methods = [m for m in cfg["methods"] if any(m in cells[s] for s in styles)]
    fig, axes = plt.subplots(2, 1, figsize=(max(8, 1.2 * len(styles) + 2), 7), sharex=True)
    w = 0.8 / max(len(methods), 1)
    x = np.arange(len(styles))
    for j, m in enumerate(methods):
        for ax, key in zip(axes, ("face_mean", "style_fraction")):
            v = [cells[s].get(m, {}).get("all", {}).get(key, np.nan) for s in styles]
            ax.bar(x + (j - len(methods) / 2 + 0.5) * w, v, w, label=METHOD_TITLES.get(m, m))
    axes[0].set_ylabel("GT error, face mean (% diag)")
    axes[1].set_ylabel("style fraction")
    axes[1].axhline(0, color="k", lw=0.8)
    axes[1].axhline(0.8, color="grey", lw=0.8, ls="--")
    axes[1].set_ylim(max(-1.5, axes[1].get_ylim()[0]), 1.05)
    axes[1].set_xticks(x, styles, rotation=20)
    axes[0].legend(fontsize=7, ncol=2)
    axes[0].set_title("Table 1: GT error and style fraction per style (all input forms; held-out faces)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def grid_figure(rows: list[tuple[str, list[tuple[str, np.ndarray]]]], faces, path: str | Path, res: int = 112,
                spp: int = 8, views: tuple[str, str] = ("front", "az_p50")) -> None:
    """A labelled grid: one row per (style, target), one column per mesh, each cell the front and
    three-quarter view side by side.

    ``rows``: ``[(row label, [(column label, verts float32 (V, 3)), ...]), ...]`` (same columns
    in every row); ``faces``: int64 (F, 3) of every mesh. Renders ``scenes/encoder.xml``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from ..render import Renderer

    from ..resources import scene

    rend = Renderer(scene("encoder"), torch.as_tensor(faces), res=res, spp=spp, sppc=1)
    ids = list(rend.view_ids)
    cols = [c for c, _ in rows[0][1]]
    fig, axes = plt.subplots(len(rows), len(cols), figsize=(1.9 * len(cols), 1.05 * len(rows) + 0.4), squeeze=False)
    for i, (label, meshes) in enumerate(rows):
        verts = torch.from_numpy(np.stack([np.asarray(v, np.float32) for _, v in meshes]))
        with torch.no_grad():
            img = rend(verts).numpy()  # (n, views, H, W, 3) linear
        for j in range(len(meshes)):
            pair = np.concatenate([img[j, ids.index(v)] for v in views], axis=1)
            ax = axes[i, j]
            ax.imshow(np.clip(pair, 0, 1) ** (1 / 2.2))
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(cols[j], fontsize=7)
            if j == 0:
                ax.set_ylabel(label, fontsize=7)
    fig.tight_layout(pad=0.2)
    fig.savefig(path, dpi=110)
    plt.close(fig)
