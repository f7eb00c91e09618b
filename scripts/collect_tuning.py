"""Collect tuning runs of `scripts/reconstruct_validation.py` into one results file.

Each run is one JSON that the validation script wrote (with its own settings, seeds, versions and
machine); this script only gathers them under variant names, with a per-variant note, the mean of
the headline measures, and the command that collects them, so that a tuning table in the docs
points at one file.

Run: `.venv/bin/python scripts/collect_tuning.py --what "..." --out results/NAME.json
name=path/to/run.json[:note] ...`
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mi_lego.io import atomic_write_text  # noqa: E402

#: per case: (name in the mean, how to read it from a case record)
MEASURES = {
    "vertex_pct": lambda c: c["vertex_pct"],
    "landmark_pct_eye": lambda c: c["landmark_pct_eye"],
    "landmark_pct_eye_contour": lambda c: c["landmark_pct_eye_contour"],
    "landmark_pct_eye_inner": lambda c: c["landmark_pct_eye_inner"],
    "expression_mae": lambda c: c["expression_mae"],
    "relit_psnr_db": lambda c: c["relit"]["psnr_db"],
    "relit_psnr_gain_db": lambda c: c["relit"]["psnr_gain_db"],
    "albedo_de2000": lambda c: c["albedo_de2000"],
    "time_s": lambda c: c["time_s"],
}


def collect(specs: list[str]) -> dict:
    """``specs``: ``name=path[:note]``; returns {name: {note, file, settings, mean, cases}}."""
    out = {}
    for spec in specs:
        name, _, rest = spec.partition("=")
        path, _, note = rest.partition(":")
        if not name or not path:
            raise SystemExit(f"collect_tuning: {spec!r} is not name=path[:note]")
        try:
            rec = json.loads(Path(path).read_text())
        except (OSError, ValueError) as e:
            raise SystemExit(f"collect_tuning: {path}: cannot read a validation JSON ({e})") from None
        ok = [c for c in rec.get("cases", []) if "error" not in c]
        if not ok:
            raise SystemExit(f"collect_tuning: {path}: no successful case")
        out[name] = {"note": note, "file": str(path), "settings": rec.get("settings"),
                     "versions": rec.get("versions"), "machine": rec.get("machine"),
                     "mean": {k: float(np.mean([f(c) for c in ok])) for k, f in MEASURES.items()},
                     "cases": ok}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--what", required=True, help="what was tuned, on which faces")
    ap.add_argument("--out", required=True, help="results file (JSON)")
    ap.add_argument("runs", nargs="+", help="name=path/to/validation.json[:note]")
    args = ap.parse_args()
    variants = collect(args.runs)
    rec = {"what": args.what,
           "script": "scripts/reconstruct_validation.py (each variant's command line: its settings); collected by "
                     "scripts/collect_tuning.py " + " ".join(shlex.quote(a) for a in sys.argv[1:]),
           "variants": variants}
    atomic_write_text(Path(args.out), json.dumps(rec, indent=1))
    for n, v in variants.items():
        m = v["mean"]
        print(f"{n:12s} vertex {m['vertex_pct']:.3f} %  landmarks {m['landmark_pct_eye']:.2f} %  expr {m['expression_mae']:.3f}  "
              f"relit {m['relit_psnr_db']:.2f} ({m['relit_psnr_gain_db']:.2f}) dB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
