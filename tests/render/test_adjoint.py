"""render_backward_fused: Mitsuba's projective gradients without the primal kernels."""

from pathlib import Path

import drjit as dr
import numpy as np
import pytest
import torch

from mi_lego.render import Renderer
from mi_lego.render.adjoint import fusable, render_backward_fused

SCENES = Path(__file__).resolve().parents[2] / "scenes"


def _grads(r: Renderer, view: int, g_img: np.ndarray, fused: bool, integrator=None, compact: bool = False,
           seed: int = 77):
    """d(<g_img, image>)/d(verts) float32 (V, 3) for one view, by either backward (the fused
    one with Mitsuba's random numbers unless ``compact``)."""
    import mitsuba as mi

    integ = integrator or r.integrator
    st = r.plan(torch.from_numpy(r._test_verts)[None], seed=3, jitter_seed=3)[0]
    v = mi.Float(st.verts.reshape(-1))
    dr.enable_grad(v)
    r._write_mesh(v)
    r._write_cameras(st)
    r.params.update()
    g = mi.TensorXf(g_img)
    if fused:
        render_backward_fused(integ, r.scene, r.params, g, r.sensors[view], seed, compact=compact)
    else:
        integ.render_backward(r.scene, r.params, g, sensor=r.sensors[view], seed=seed, spp=0)
    out = np.array(dr.grad(v)).reshape(-1, 3)
    dr.disable_grad(v)
    return out


@pytest.fixture(scope="module")
def face_renderer(narrow_face):
    r = Renderer(SCENES / "lego_hierarchical.xml", narrow_face.faces, res=32, spp=4, sppc=4, sppp=4,
                 groups=narrow_face.vertex_groups)
    r._test_verts = narrow_face.neutral.numpy()
    return r


@pytest.mark.parametrize("terms", [dict(sppc=4, sppp=0), dict(sppc=0, sppp=4), dict(sppc=4, sppp=4)])
def test_fused_backward_equals_mitsuba(face_renderer, terms):
    """Continuous term, primary-silhouette term and both: the fused gradients equal Mitsuba's
    ``render_backward`` for the same seed to 1e-5 of their largest entry (2 threads reorder
    float atomics), in a wide view and a close-up."""
    import mitsuba as mi

    r = face_renderer
    integ = mi.load_dict({"type": "direct_projective", "sppi": 0, **terms})
    from mi_lego.render.silhouette import patch_integrator

    patch_integrator(integ, r.mesh, r.faces)
    assert fusable(integ)
    rng = np.random.default_rng(0)
    for view in (0, 7):
        g = rng.standard_normal((32, 32, 3)).astype(np.float32)
        want = _grads(r, view, g, fused=False, integrator=integ)
        got = _grads(r, view, g, fused=True, integrator=integ)
        scale = np.abs(want).max()
        assert scale > 0, "no gradient at all: the test view does not see the face"
        err = np.abs(got - want).max()
        assert err <= 1e-5 * scale, (view, terms, err, scale)


@pytest.mark.parametrize("box", [True, False])
def test_fused_backward_skips_the_primal_kernels(face_renderer, box, monkeypatch):
    """Stock render_backward launches two big kernels per term (the unused primal image, then
    the adjoint); the fused one launches only the adjoints. Here sppc = sppp = 4 (and no
    compaction), so both terms' kernels are res^2 * 4 wide: with the closed-form box-filter
    adjoint nothing is evaluated between the two terms' traversals and Dr.Jit runs both
    adjoints in one kernel; through the film's own splat (``box`` False), that splat's
    evaluation separates them."""
    from mi_lego.render import adjoint

    monkeypatch.setattr(adjoint, "BOX_ADJOINT", box)
    r = face_renderer
    n_samples = 32 * 32 * 4
    g = np.ones((32, 32, 3), np.float32)
    counts = {}
    for fused in (False, True):
        _grads(r, 0, g, fused=fused)  # warm-up
        dr.kernel_history()  # clears
        dr.set_flag(dr.JitFlag.KernelHistory, True)
        try:
            _grads(r, 0, g, fused=fused)
            hist = dr.kernel_history()
        finally:
            dr.set_flag(dr.JitFlag.KernelHistory, False)
        counts[fused] = sum(1 for k in hist if str(k["type"]).endswith("JIT") and k["size"] == n_samples
                            and k["operation_count"] > 500)
    assert counts == {False: 4, True: 1 if box else 2}, counts


def test_non_fusable_integrators_fall_back(small_sphere):
    """Integrators the fused path does not cover (shading-only, radiative backpropagation)
    go through their own render_backward: identical gradients."""
    v, f = small_sphere
    for name in ("direct", "prb_projective"):
        r = Renderer(SCENES / "lego_hierarchical.xml", f, res=16, spp=2, integrator=name)
        r._test_verts = v[0].numpy()
        if name == "prb_projective":
            assert not fusable(r.integrator)  # radiative backprop for the continuous term
        g = np.random.default_rng(1).standard_normal((16, 16, 3)).astype(np.float32)
        a = _grads(r, 0, g, fused=False)
        b = _grads(r, 0, g, fused=True)
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-4 * np.abs(a).max() + 1e-9)


def test_renderer_paths_agree(narrow_face):
    """Through the torch bridge: Renderer(fused_backward=True) == the stock backward."""
    m = narrow_face
    r = Renderer(SCENES / "lego_hierarchical.xml", m.faces, res=24, spp=2, groups=m.vertex_groups)
    r.compact_silhouette = False  # Mitsuba's random numbers (the compacted path: tests below)
    grads = []
    for fused in (True, False):
        r.fused_backward = fused
        v = m.neutral[None].clone().requires_grad_(True)
        img = r(v, seed=5, jitter_seed=5)
        (img * torch.linspace(0, 1, img.shape[1])[None, :, None, None, None]).sum().backward()
        grads.append(v.grad)
    scale = grads[1].abs().max()
    assert (grads[0] - grads[1]).abs().max() <= 1e-4 * scale


def test_renderer_prepares_every_view_first_with_the_same_gradient(narrow_face):
    """The Renderer samples every view's silhouette (prepare_backward) before it queues any
    view's adjoint (finish_backward); its gradient equals render_backward_fused called one view
    at a time with the same seeds, compacted silhouette included (float reordering only)."""
    import mitsuba as mi

    m = narrow_face
    r = Renderer(SCENES / "lego_hierarchical.xml", m.faces, res=24, spp=2, groups=m.vertex_groups)
    assert r.compact_silhouette
    w = torch.linspace(0.2, 1, r.n_views)
    v = m.neutral[None].clone().requires_grad_(True)
    img = r(v, seed=5, jitter_seed=5)
    (img * w[None, :, None, None, None]).sum().backward()
    st = r.plan(m.neutral[None], seed=5, jitter_seed=5)[0]
    want = np.zeros((r.n_verts, 3))
    for i in range(r.n_views):
        vd = mi.Float(st.verts.reshape(-1))
        dr.enable_grad(vd)
        r._write_mesh(vd)  # normals attached: a fresh graph for each view
        r._write_cameras(st)
        r.params.update()
        g = mi.TensorXf(np.full((r.res, r.res, 3), float(w[i]), np.float32))
        render_backward_fused(r.integrator, r.scene, r.params, g, r.sensors[i],
                              int(mi.sample_tea_32(st.seeds[i], 1)[0]))
        want += np.array(dr.grad(vd)).reshape(-1, 3)
        dr.disable_grad(vd)
    got = v.grad[0].numpy()
    assert np.abs(want).max() > 0
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5 * np.abs(want).max())


def test_untested_mitsuba_version_falls_back(face_renderer, monkeypatch):
    """On a Mitsuba version this module was not checked against, the fused path is off (one
    warning) and the stock render_backward runs."""
    import mitsuba as mi

    from mi_lego.render import adjoint

    monkeypatch.setattr(mi, "__version__", "9.0.0")
    monkeypatch.setattr(adjoint, "_warned", False)
    with pytest.warns(RuntimeWarning, match="render_backward"):
        assert not fusable(face_renderer.integrator)


def _silhouette_integrator(r: Renderer):
    import mitsuba as mi

    from mi_lego.render.silhouette import patch_integrator

    integ = mi.load_dict({"type": "direct_projective", "sppi": 0, "sppc": 0, "sppp": 4})
    patch_integrator(integ, r.mesh, r.faces)
    return integ


def test_compacted_silhouette_is_exact_when_shading_is_deterministic(face_renderer):
    """With the ambient light off, a silhouette sample's radiance difference does not depend on
    random numbers (one directional light), so dropping the samples that are out of view or
    occluded must leave the gradient unchanged, up to float summation order."""
    r = face_renderer
    integ = _silhouette_integrator(r)
    key = next(k for k in r.params.keys() if k.startswith("ambient.") and "radiance" in k)
    saved = type(r.params[key])(r.params[key])
    r.params[key] = type(saved)(0.0)
    r.params.update()
    try:
        rng = np.random.default_rng(2)
        for view in (0, 7):
            g = rng.standard_normal((32, 32, 3)).astype(np.float32)
            want = _grads(r, view, g, fused=True, integrator=integ, compact=False)
            got = _grads(r, view, g, fused=True, integrator=integ, compact=True)
            scale = np.abs(want).max()
            assert scale > 0, view
            assert np.abs(got - want).max() <= 1e-5 * scale, (view, np.abs(got - want).max(), scale)
    finally:
        r.params[key] = saved
        r.params.update()


def test_compacted_silhouette_has_mitsubas_mean(face_renderer):
    """With the ambient light on, the compacted silhouette term draws other random numbers:
    over 10 seeds its mean gradient agrees with Mitsuba's render_backward's within their
    standard errors (2.5 sigma of the norm of the difference), in a wide view and a close-up."""
    r = face_renderer
    integ = _silhouette_integrator(r)
    g = np.random.default_rng(3).standard_normal((32, 32, 3)).astype(np.float32)
    n = 10
    for view in (0, 7):
        A = np.stack([_grads(r, view, g, fused=False, integrator=integ, seed=s) for s in range(n)])
        B = np.stack([_grads(r, view, g, fused=True, integrator=integ, compact=True, seed=s) for s in range(n)])
        var = (((A - A.mean(0)) ** 2).sum() + ((B - B.mean(0)) ** 2).sum()) / (n - 1)
        sigma = np.sqrt(var / n)  # expected norm of the difference of the two means
        diff = np.linalg.norm(A.mean(0) - B.mean(0))
        assert sigma < 0.5 * np.linalg.norm(A.mean(0)), "too noisy to tell"  # the check has power
        assert diff <= 2.5 * sigma, (view, diff, sigma)


def test_compacted_silhouette_shades_fewer_samples(face_renderer):
    """The silhouette shading kernel runs over the kept samples only: narrower than the
    res^2 * sppp wavefront, in a close-up much narrower."""
    r = face_renderer
    integ = _silhouette_integrator(r)
    g = np.ones((32, 32, 3), np.float32)
    n_samples = 32 * 32 * 4
    _grads(r, 7, g, fused=True, integrator=integ, compact=True)  # warm-up
    dr.kernel_history()
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        _grads(r, 7, g, fused=True, integrator=integ, compact=True)
        hist = dr.kernel_history()
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    big = [k for k in hist if str(k["type"]).endswith("JIT") and k["operation_count"] > 1000]
    assert big and all(k["size"] < 0.5 * n_samples for k in big), [(k["size"], k["operation_count"]) for k in big]



def test_kept_silhouette_samples_are_the_same_set_in_tile_order(face_renderer, monkeypatch):
    """Sorting the kept samples by 8 x 8 pixel tile (SIMD-coherent rays) permutes them and
    nothing else: the same samples as in sampling order, their tile keys non-decreasing."""
    import mitsuba as mi

    import mi_lego.render.adjoint as adjoint

    r = face_renderer
    integ = _silhouette_integrator(r)
    st = r.plan(torch.from_numpy(r._test_verts)[None], seed=3, jitter_seed=3)[0]
    v = mi.Float(st.verts.reshape(-1))
    dr.enable_grad(v)  # a silhouette shape is one with a differentiable parameter
    r._write_mesh(v)
    r._write_cameras(st)
    r.params.update()
    for view in (0, 7):
        sensor = r.sensors[view]
        integ.proj_detail.init_primarily_visible_silhouette(r.scene, sensor)
        out = {}
        for tile in (None, 8):
            monkeypatch.setattr(adjoint, "SORT_TILE", tile)
            sampler, _ = integ.prepare(sensor, 0xFFFFFFFF ^ 5, 4, [])
            center = sensor.world_transform() @ mi.Point3f(0)
            ss = integ.proj_detail.sample_primarily_visible_silhouette(r.scene, center, sampler.next_2d(), True)
            valid = ss.is_valid() & (ss.pdf > 0)
            kept, _, live = adjoint._visible_silhouette(r.scene, sensor, center, ss, valid, 1)
            p = np.array(kept.p).T[np.array(live)]
            it = dr.zeros(mi.Interaction3f)
            it.p = kept.p
            uv = sensor.sample_direction(it, mi.Point2f(0))[0].uv
            out[tile] = p, np.array(adjoint._tile_key(uv, sensor.film().crop_size(), 8))[np.array(live)]
        (p0, _), (p8, k8) = out[None], out[8]
        assert len(p0) > 10, view
        assert np.all(np.diff(k8.astype(np.int64)) >= 0), view
        np.testing.assert_array_equal(np.unique(p0, axis=0), np.unique(p8, axis=0))
    dr.disable_grad(v)


@pytest.mark.parametrize("spp", [4, 3])
def test_box_film_adjoint_equals_the_films_own(face_renderer, spp):
    """The continuous term's film adjoint in closed form (box filter: sample k -> pixel k // spp,
    weight sum spp) gives the same values as splatting through the film and developing it."""
    import mitsuba as mi

    from mi_lego.render.adjoint import _box_film_adjoint, _film_adjoint

    r = face_renderer
    integ, sensor = r.integrator, r.sensors[0]
    film = sensor.film()
    assert film.rfilter().is_box_filter()
    g = mi.TensorXf(np.random.default_rng(spp).normal(size=(r.res, r.res, 3)).astype(np.float32))
    sampler, _ = integ.prepare(sensor, 5, spp, [])
    ray, _, pos = integ.sample_rays(r.scene, sensor, sampler)

    def splat(x):
        block = film.create_block()
        type(integ)._splat_to_block(block, film, pos, value=x, weight=1.0, alpha=mi.Float(1), aovs=[],
                                     wavelengths=ray.wavelengths)
        return block

    want = np.array(_film_adjoint(film, splat, g, dr.width(pos), mi.Color3f))
    got = np.array(_box_film_adjoint(film, g, spp, mi.Color3f))
    assert got.shape == want.shape == (3, r.res * r.res * spp)
    assert np.abs(want).max() > 0.1
    np.testing.assert_array_equal(got, want)


def test_box_film_adjoint_declines_other_filters():
    import mitsuba as mi

    from mi_lego.render.adjoint import _box_film_adjoint

    film = mi.load_dict({"type": "hdrfilm", "width": 8, "height": 8, "rfilter": {"type": "gaussian"}})
    assert _box_film_adjoint(film, mi.TensorXf(np.zeros((8, 8, 3), np.float32)), 4, mi.Color3f) is None
    box = mi.load_dict({"type": "hdrfilm", "width": 8, "height": 8, "rfilter": {"type": "box"}})
    assert _box_film_adjoint(box, mi.TensorXf(np.zeros((4, 8, 3), np.float32)), 4, mi.Color3f) is None  # wrong shape


@pytest.mark.parametrize("sample_border", [True, False])
def test_box_silhouette_adjoint_equals_the_films_own(sample_border):
    """The primary-silhouette term's film adjoint in closed form (box filter: the whole weight on
    pixel floor(uv), nothing outside the image) gives the same values as splatting through the
    film and developing it: random positions in and around the image, positions exactly on
    pixel edges and corners, and masked samples."""
    import mitsuba as mi

    from mi_lego.render.adjoint import _box_silhouette_adjoint, _film_adjoint

    w, h = 24, 16
    film = mi.load_dict({"type": "hdrfilm", "width": w, "height": h, "sample_border": sample_border,
                         "rfilter": {"type": "box"}})
    rng = np.random.default_rng(3)
    edges = np.array([0.0, 1.0, 5.0, 5.5, 15.0, 16.0, 23.0, 24.0, 1e-7, -1e-7, 11.999999, 12.000001], np.float32)
    ex, ey = (a.ravel() for a in np.meshgrid(edges, edges))
    ux = np.concatenate([rng.uniform(-2, w + 2, 3000).astype(np.float32), ex])
    uy = np.concatenate([rng.uniform(-2, h + 2, 3000).astype(np.float32), ey])
    n = len(ux)
    uv = mi.Point2f(mi.Float(ux), mi.Float(uy))
    valid = mi.Bool(rng.uniform(size=n) < 0.8)
    g = mi.TensorXf(rng.normal(size=(h, w, 3)).astype(np.float32))

    def splat(x):
        film.prepare([])
        block = film.create_block(normalize=True)
        block.put(pos=uv, wavelengths=[], value=x, weight=0, alpha=1, active=valid)
        return block

    want = np.array(_film_adjoint(film, splat, g, n, mi.Color3f))
    got = np.array(_box_silhouette_adjoint(film, g, uv, valid, mi.Color3f))
    assert got.shape == want.shape == (3, n)
    assert np.count_nonzero(want) > 1000
    np.testing.assert_array_equal(got, want)


def test_box_silhouette_adjoint_declines_what_it_does_not_cover():
    import mitsuba as mi

    from mi_lego.render.adjoint import _box_silhouette_adjoint

    uv, valid = mi.Point2f(1.5, 2.5), mi.Bool(True)
    g = mi.TensorXf(np.zeros((8, 8, 3), np.float32))
    gauss = mi.load_dict({"type": "hdrfilm", "width": 8, "height": 8, "rfilter": {"type": "gaussian"}})
    assert _box_silhouette_adjoint(gauss, g, uv, valid, mi.Color3f) is None
    crop = mi.load_dict({"type": "hdrfilm", "width": 16, "height": 16, "crop_width": 8, "crop_height": 8,
                         "crop_offset_x": 4, "crop_offset_y": 4, "rfilter": {"type": "box"}})
    assert _box_silhouette_adjoint(crop, g, uv, valid, mi.Color3f) is None  # a crop window
    box = mi.load_dict({"type": "hdrfilm", "width": 8, "height": 8, "rfilter": {"type": "box"}})
    assert _box_silhouette_adjoint(box, mi.TensorXf(np.zeros((4, 8, 3), np.float32)), uv, valid, mi.Color3f) is None
