"""``mi-lego view``: the offline page (files, data) and, in headless Chromium, that it loads
without console errors, draws the heads, and that the jawOpen slider moves the mouth."""

from __future__ import annotations

import io
import re
import shutil

import numpy as np
import pytest

from .conftest import chromium_or_skip


@pytest.fixture(scope="module")
def page_dir(exports, tmp_path_factory):
    from mi_lego.render import write_exr
    from mi_lego.viewer import build_view

    d = tmp_path_factory.mktemp("view")
    shutil.copy(exports["glb"], d / "big_eyes.glb")
    shutil.copy(exports["gltf"], d / "plain.gltf")
    shutil.copy(exports["gltf"].with_suffix(".bin"), d / "plain.bin")
    (d / "animation").mkdir()
    (d / "animation" / "frame_000.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")  # left out
    x = np.linspace(0, 4, 32 * 48 * 3, dtype=np.float32).reshape(32, 48, 3)
    write_exr(d / "render.exr", {"RGB": x})
    r = build_view(d)
    return d, r


def test_view_writes_an_offline_page(page_dir):
    d, r = page_dir
    v = d / "view"
    assert sorted(p.name for p in v.iterdir()) == ["data.js", "index.html", "three.min.js", "viewer.js"]
    assert r["heads"] == ["big_eyes.glb", "plain.gltf"] and r["exrs"] == ["render.exr"]
    assert r["styles"] == ["D_S", "big_eyes"]
    html = (v / "index.html").read_text()
    assert re.findall(r'<script src="([^"]+)"', html) == ["three.min.js", "data.js", "viewer.js"]
    assert "http" not in html and "http" not in (v / "viewer.js").read_text()  # nothing fetched at view time
    assert (v / "three.min.js").stat().st_size < 1.5e6
    assert "The MIT License" in (v / "three.min.js").read_text()[:2000]


def _shot(page) -> np.ndarray:
    from PIL import Image

    n = page.evaluate("window.miLego.frames")
    page.wait_for_function(f"window.miLego.frames > {n + 2}")
    return np.asarray(Image.open(io.BytesIO(page.screenshot())).convert("RGB")).astype(np.int32)


def _box(img, x, y, r):
    return img[max(0, int(y) - r):int(y) + r, max(0, int(x) - r):int(x) + r]


def test_view_in_headless_chromium(page_dir, model):
    exe = chromium_or_skip()
    from playwright.sync_api import sync_playwright

    d, _ = page_dir
    lm = model.landmarks.tolist()
    top = int(np.argmax(model.neutral[:9409, 1].numpy()))  # crown of the head
    msgs: list[tuple[str, str]] = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=exe, args=["--no-sandbox", "--use-angle=swiftshader",
                                                               "--enable-unsafe-swiftshader"])
        try:
            page = browser.new_page(viewport={"width": 1000, "height": 700})
            page.on("console", lambda m: msgs.append((m.type, m.text)))
            page.on("pageerror", lambda e: msgs.append(("pageerror", str(e))))
            page.goto((d / "view" / "index.html").as_uri())
            page.wait_for_function("window.miLego && (window.miLego.ready || window.miLego.error)", timeout=90_000)
            assert page.evaluate("window.miLego.error") is None
            heads = page.evaluate("window.miLego.heads")
            assert [h["style"] for h in heads] == ["big_eyes", "D_S"] and heads[0]["targets"] > 53
            assert page.evaluate("window.miLego.blend") == {"a": "big_eyes", "b": "D_S"}
            assert page.locator("input[data-shape]").count() == 53  # the ARKit shapes, not the bake targets
            before = _shot(page)
            # not blank: the head cell holds a shaded head, not just the background
            c = page.evaluate("window.miLego.project(0, %d)" % lm[30])  # nose tip
            cell = _box(before, c["x"], c["y"], 120)
            assert cell.std() > 20 and (np.abs(cell - cell[0, 0]).sum(-1) > 30).mean() > 0.2
            mouth = [page.evaluate(f"window.miLego.project(0, {lm[i]})") for i in (62, 66)]
            mx, my = np.mean([m["x"] for m in mouth]), np.mean([m["y"] for m in mouth])
            crown = page.evaluate(f"window.miLego.project(0, {top})")
            page.locator("#shape-jawOpen").fill("1")
            after = _shot(page)
            mouth_diff = np.abs(_box(after, mx, my, 18) - _box(before, mx, my, 18)).sum(-1)
            crown_diff = np.abs(_box(after, crown["x"], crown["y"] + 12, 10) - _box(before, crown["x"], crown["y"] + 12, 10)).sum(-1)
            assert (mouth_diff > 30).mean() > 0.1, "jawOpen did not change the mouth region"
            assert (crown_diff > 30).mean() < 0.02, "jawOpen changed the crown of the head"
            # style interpolation: the blend cell follows the alpha slider
            b = page.evaluate(f"window.miLego.project(2, {lm[30]})")
            page.locator("#alpha").fill("0")
            a0 = _box(_shot(page), b["x"], b["y"], 100)
            page.locator("#alpha").fill("1")
            a1 = _box(_shot(page), b["x"], b["y"], 100)
            assert (np.abs(a1 - a0).sum(-1) > 30).mean() > 0.01
            # EXR exposure: -2 EV darkens the render
            px = "(() => { const c = document.querySelector('#exrs canvas'); " \
                 "return Array.from(c.getContext('2d').getImageData(0, 0, c.width, c.height).data); })()"
            e0 = np.array(page.evaluate(px)).reshape(-1, 4)[:, :3].mean()
            page.locator("#exposure").fill("-2")
            e1 = np.array(page.evaluate(px)).reshape(-1, 4)[:, :3].mean()
            assert e1 < e0 - 20
        finally:
            browser.close()
    bad = [m for m in msgs if m[0] in ("error", "pageerror")]
    assert not bad, bad
