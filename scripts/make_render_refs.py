#!/usr/bin/env python
"""Regenerate the reference EXRs of tests/render/refs/ (one command, about a minute):

    MI_LEGO_DATA=/work/shared/ict_facekit python scripts/make_render_refs.py

Each reference is rendered through :class:`mi_lego.render.Renderer` (same scene, cameras
and mesh update path as the tests) with Mitsuba's ``moment`` integrator around ``direct``
at REF_SPP samples per pixel, and stores RGB (the mean) and ``variance.R/G/B`` (per-sample
variance = second moment - mean^2) for the Z-test of :func:`mi_lego.testing.assert_render_matches`.

Cases (RES x RES pixels):
- ``sphere_<view>.exr``: a 642-vertex icosphere (radius 0.3, at the level-0 target) through
  ``scenes/single_front.xml``.
- ``face_<view>.exr``: the neutral 6,706-vertex ICT face through all 10 views of
  ``scenes/lego_hierarchical.xml``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

REF_DIR = ROOT / "tests" / "render" / "refs"
RES = 32
REF_SPP = 2048


def cases():
    """(name, rig path, faces, verts (1, V, 3), groups) of every reference case."""
    from mi_lego.face import FaceModel
    from mi_lego.testing import icosphere

    sv, sf = icosphere()
    m = FaceModel("narrow")
    return [("sphere", ROOT / "scenes" / "single_front.xml", sf, torch.from_numpy(sv)[None], None),
            ("face", ROOT / "scenes" / "lego_hierarchical.xml", m.faces, m.neutral[None].clone(), m.vertex_groups)]


def main() -> int:
    import mitsuba as mi

    from mi_lego.render import Renderer, write_exr

    REF_DIR.mkdir(parents=True, exist_ok=True)
    for name, rig, faces, verts, groups in cases():
        r = Renderer(rig, faces, res=RES, spp=4, groups=groups, threads=2)
        moment = mi.load_dict({"type": "moment", "nested": {"type": "direct"}})
        raw = r.render_with(verts, moment, spp=REF_SPP, seed=12345)[0]
        # The moment AOVs hold XYZ and the square of XYZ per sample. Our scenes are grey (white
        # light, grey material, white background), where Y equals each RGB channel: the
        # variance of Y is the variance of every channel.
        for view, a in zip(r.view_ids, raw):
            mean = a[..., 0:3]
            y, y2 = a[..., -5], a[..., -2]
            var = np.repeat(np.maximum(y2 - y * y, 0.0)[..., None], 3, axis=-1)
            p = write_exr(REF_DIR / f"{name}_{view}.exr", {"RGB": mean, "variance": var},
                          {"rig": rig.name, "view": view, "spp": REF_SPP, "integrator": "moment(direct)",
                           "res": RES, "mitsuba": mi.__version__})
            print(p.relative_to(ROOT))
    return 0


if __name__ == "__main__":
    sys.exit(main())
