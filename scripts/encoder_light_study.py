#!/usr/bin/env python
"""Light invariance against edit sensitivity for the embedded encoder -> results/encoder_light_study.md.

    python scripts/encoder_light_study.py [--variants ctl Ls30 ...] [--out results/encoder_light_study]

Validation check 3 (nose edit >= 3x the light-jitter distance) is the one the v2 encoder
missed. Each variant trains with ``configs/render_encoder_v2.toml`` plus its overrides and
the light / edit-pair / view terms of ``mi_lego.image_encoders.training.encoder_loss``, either from
a random init (about 50 min) or on from other weights (v2, the encoder shipped before v3, or
an earlier variant), then runs the four checks of ``mi_lego.image_encoders.validation`` on the same
held-out set as ``scripts/validate_encoders.py``. A variant already trained with the same
recipe from the same start weights (``runs/encoder_light/<name>/config.json``, ``train.json``)
is not trained again; the checks are always recomputed.
"""

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from mi_lego.config import from_dict, load_config, to_dict  # noqa: E402
from mi_lego.image_encoders import get_encoder  # noqa: E402
from mi_lego.image_encoders.training import EncoderTrainConfig, train_render_encoder  # noqa: E402
from mi_lego.image_encoders.validation import BARS, _normed, embed_fn, make_validation_set, passes, run_checks  # noqa: E402,E501
from mi_lego.face import FaceModel  # noqa: E402
from mi_lego.io import atomic_write_text, machine_info, package_versions  # noqa: E402

#: Start of the warm variants: the v2 encoder (shipped before v3), trained from this config
#: into ``<runs>/v2`` when that folder does not hold it yet (42 min).
BASE_CONFIG = REPO / "configs" / "render_encoder_v2.toml"
WARM = {"steps": 150, "lr": 2e-4}
#: name: (start: "v2" | "" (random init) | another variant's name, overrides of BASE_CONFIG, what)
VARIANTS = {
    "ctl": ("v2", {"light_pairs": 2}, "control: 150 more steps, light pairs as plain extra data"),
    "Ls30": ("v2", {"light_pairs": 2, "light_weight": 30}, "light consistency, weight 30"),
    "Ls100": ("v2", {"light_pairs": 2, "light_weight": 100}, "light consistency, weight 100"),
    "Ls30P1s": ("v2", {"light_pairs": 2, "light_weight": 30, "pair_weight": 1, "pair_noise": "shared"},
                "+ edit-pair displacement term (pairs share their noise)"),
    "Ls30_600": ("v2", {"light_pairs": 2, "light_weight": 30, "steps": 600, "lr": 3e-4},
                 "light consistency, weight 30, 600 steps at lr 3e-4"),
    "scratch_Ls30": ("", {"steps": 2000, "lr": 1e-3, "light_pairs": 2, "light_weight": 30},
                     "from scratch, 2000 steps at v2's lr, light consistency 30"),
    "Ls30V10": ("scratch_Ls30", {"steps": 200, "light_pairs": 2, "light_weight": 30, "view_weight": 10},
                "200 steps on from scratch_Ls30, + view consistency 10"),
    "Ls30V30": ("scratch_Ls30", {"steps": 200, "light_pairs": 2, "light_weight": 30, "view_weight": 30},
                "200 steps on from scratch_Ls30, + view consistency 30"),
    "scratch_L30V10": ("", {"light_pairs": 2, "light_weight": 30, "view_weight": 10},
                       "from scratch, v2's 3000 steps, light consistency 30 + view consistency 10 (v3)"),
}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--variants", nargs="*", default=list(VARIANTS))
    p.add_argument("--runs", default=str(REPO / "runs" / "encoder_light"))
    p.add_argument("--out", default=str(REPO / "results" / "encoder_light_study"))
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args()
    t0 = time.time()
    runs = Path(a.runs)
    runs.mkdir(parents=True, exist_ok=True)
    model = FaceModel("head")
    vs = make_validation_set(model, str(REPO / "scenes" / "encoder.xml"), res=96, threads=a.threads)

    # the same faces again with another sampler seed: how far Monte Carlo noise alone moves an embedding
    from mi_lego.render import Renderer

    r = Renderer(REPO / "scenes" / "encoder.xml", model.faces, res=96, spp=4, groups=model.vertex_groups,
                 threads=a.threads)
    with torch.no_grad():
        reseeded = r(vs.verts, seed=2)[:, list(r.view_ids).index("front")]

    def checks(spec):
        enc = get_encoder(spec)
        torch.set_num_threads(a.threads)
        fn = embed_fn(enc)
        out = run_checks(fn, vs)
        with torch.no_grad():
            e1, e2 = fn(vs.front, None).double().numpy(), fn(reseeded, None).double().numpy()
        c = np.concatenate([e1, e2]).mean(0)
        out["median_noise_distance"] = float(np.median(np.linalg.norm(_normed(e1, c) - _normed(e2, c), axis=1)))
        return out

    def fingerprint(folder: Path) -> str:
        return get_encoder(f"embedded:{folder}").fingerprint

    def recipe(cfg: EncoderTrainConfig) -> dict:
        # what makes two runs the same; thread counts and the start path (its weights are keyed) do not
        return {k: v for k, v in to_dict(cfg).items()
                if k not in ("torch_threads", "drjit_threads", "checkpoint_every", "init_from")}

    def train(name: str, cfg: EncoderTrainConfig, init: str) -> dict:
        # reuse a finished run of the same recipe from the same start weights; checks are always recomputed
        meta_path, cfg_path = runs / name / "train.json", runs / name / "config.json"
        meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
        done = json.loads(cfg_path.read_text())["train"] if cfg_path.is_file() else None
        if (meta.get("init_weights") != init or done is None
                or recipe(from_dict(EncoderTrainConfig, done)) != recipe(cfg)):
            s = train_render_encoder(cfg, runs / name, log=print)
            meta = {"train_seconds": s["wall_seconds"], "init_weights": init}
            atomic_write_text(meta_path, json.dumps(meta, indent=1))
        return meta

    base = {**train("v2", load_config(EncoderTrainConfig, BASE_CONFIG), "random"), **checks(f"embedded:{runs / 'v2'}")}
    rows = {"v2": ("", {}, "v2, the start of the warm variants (`configs/render_encoder_v2.toml`)", base)}
    for name in a.variants:
        start, over, what = VARIANTS[name]
        if start and start not in rows:
            raise SystemExit(f"variant {name} starts from {start}: list {start} before it")
        init = fingerprint(runs / start) if start else "random"
        extra = {**WARM, "init_from": str(runs / start / "encoder.pt")} if start else {"init_from": ""}
        meta = train(name, load_config(EncoderTrainConfig, BASE_CONFIG, {**extra, **over}), init)
        res = {**checks(f"embedded:{runs / name}"), **meta}
        rows[name] = (start, over, what, res)
        print(name, {k: round(v, 4) if isinstance(v, float) else v for k, v in res.items()})
    shipped = get_encoder("embedded")
    same = [n for n in rows if fingerprint(runs / n) == shipped.fingerprint]
    rows["shipped"] = ("", {}, "the shipped encoder" + (f" (the same weights as {same[0]})" if same else
                                                       " (`configs/render_encoder.toml`)"), checks("embedded"))

    lines = ["# Embedded encoder: light invariance, view invariance and edit sensitivity", "",
             "Generated by `scripts/encoder_light_study.py`: each variant trains with `configs/render_encoder_v2.toml` "
             "+ the overrides shown, from the start shown (a warm start adds "
             f"{json.dumps(WARM)} unless overridden); checks of `mi_lego/encoders/validation.py`, 96 px.", "",
             "| variant | start | overrides | 1. Spearman | 1'. unnormalised | 2. light / face | 3. nose / light (>= 3) "
             "| 4. retrieval (>= 0.9) | light dist | nose dist | noise dist |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, (start, over, what, r) in rows.items():
        ok = passes(r)
        mark = lambda k, fmt: (fmt % r[k]) + (" ✓" if ok[k] else " ✗")
        lines.append(f"| {name}: {what} | {start or '-'} | `{json.dumps(over) if over else '-'}` | "
                     f"{mark('spearman', '%.3f')} | "
                     f"{r['spearman_unnormalised']:.3f} | {mark('light_ratio', '%.4f')} | "
                     f"{mark('edit_over_light', '%.2f')} | {mark('cross_view_retrieval', '%.2f')} | "
                     f"{r['median_light_distance']:.4f} | {r['median_nose_distance']:.4f} | "
                     f"{r['median_noise_distance']:.4f} |")
    lines += ["", f"Bars: {json.dumps(BARS)}. Distances are medians in the checks' centred, L2-normalised "
              "embedding: light = one face under two light draws (same sampler seed), nose = the nose edit, "
              "noise = one face rendered with two sampler seeds (same light; the checks use one seed, so "
              "this noise cancels there). Weights (first 12 hex digits of their SHA-256): "
              + ", ".join(f"{n} `{fingerprint(runs / n)}`" for n in rows if n != "shipped")
              + f", shipped `{shipped.fingerprint}`.", "",
              f"Wall time {time.time() - t0:.0f} s (variants already in `{Path(a.runs).relative_to(REPO) if Path(a.runs).is_relative_to(REPO) else a.runs}` "
              "are reused). Versions: " + json.dumps(package_versions()) + ".",
              f"Machine: {json.dumps(machine_info())}."]
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out.with_suffix(".md"), "\n".join(lines) + "\n")
    atomic_write_text(out.with_suffix(".json"), json.dumps({"script": "scripts/encoder_light_study.py", "warm": WARM,
                                                            "base_config": str(BASE_CONFIG.relative_to(REPO)),
                                                            "rows": {k: {"start": st, "overrides": o, "what": w,
                                                                         "checks": r}
                                                                     for k, (st, o, w, r) in rows.items()}},
                                                           indent=1))
    print(f"wrote {out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
