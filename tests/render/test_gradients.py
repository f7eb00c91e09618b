"""Gradients: finite differences, the torch bridge against plain Mitsuba AD, batches and
repeated calls, the opaque-viewpoint silhouette patch, and an end-to-end Adam fit."""

from pathlib import Path

import numpy as np
import torch

from mi_lego.render import Renderer
from mi_lego.render import renderer as renderer_mod

SCENES = Path(__file__).resolve().parents[2] / "scenes"
CENTER = torch.tensor([0.0, 0.09, 0.25])


def _directional(r, v0, u, W, seeds):
    out = []
    for s in seeds:
        v = v0.clone().requires_grad_(True)
        (r(v, seed=s) * W).sum().backward()
        out.append(float((v.grad * u).sum()))
    return float(np.mean(out))


def _fd(r, v0, u, W, eps=1e-2, seed=5):
    return float(((r(v0 + eps * u, seed=seed) * W).sum() - (r(v0 - eps * u, seed=seed) * W).sum()) / (2 * eps))


def test_visibility_gradients_match_finite_differences(small_sphere):
    """Directional derivatives of L = sum(W * image) for a dilation and a move toward the
    camera: both change the image mostly at the silhouette. FD: central, eps 0.01
    (0.15 px), 256 spp with one seed (deterministic, precise to ~2%); AD: mean of 3 seeds at
    sppc = sppp = 64, whose noise is ~10%. Tolerance 20%. The shading-only ``direct``
    integrator gets the sign of the dilation wrong: it has no silhouette term."""
    v0, f = small_sphere
    n = (v0 - CENTER) / (v0 - CENTER).norm(dim=-1, keepdim=True)
    W = torch.rand(1, 1, 32, 32, 3, generator=torch.Generator().manual_seed(0))
    r = Renderer(SCENES / "single_front.xml", f, res=32, spp=256, sppc=64, sppp=64)
    for u in (n, torch.tensor([0.0, 0.0, 1.0]).expand_as(v0)):
        fd, ad = _fd(r, v0, u, W), _directional(r, v0, u, W, (3, 4, 5))
        assert abs(ad - fd) <= 0.2 * abs(fd), (ad, fd)
    shading = Renderer(SCENES / "single_front.xml", f, res=32, spp=256, sppc=64, integrator="direct")
    fd = _fd(shading, v0, n, W)
    assert fd < 0 < _directional(shading, v0, n, W, (3,))


def _mitsuba_grad(r: Renderer, verts: np.ndarray, W: np.ndarray, view: int, seed: int) -> np.ndarray:
    """Plain Mitsuba AD: params + mi.render's custom op + dr.backward (no torch)."""
    import drjit as dr
    import mitsuba as mi

    st = r.plan(torch.from_numpy(verts)[None], seed)[0]
    x = mi.Float(verts.reshape(-1))
    dr.enable_grad(x)
    r._write_mesh(x)
    r._write_cameras(st)
    r.params.update()
    img = mi.render(r.scene, r.params, sensor=r.sensors[view], integrator=r.integrator, seed=st.seeds[view], spp=0)
    dr.backward(dr.sum(img * mi.TensorXf(W), axis=None))
    return np.array(dr.grad(x)).reshape(-1, 3)


def test_bridge_matches_plain_mitsuba_ad(narrow_face):
    """gradcheck-style: the torch op's gradient equals Mitsuba's own AD for the same seeds
    (to 1e-4 relative: 2 threads reorder float atomics), for a batch of 2 meshes and when
    two forward calls precede one backward (where a dr.wrap'ed render would replay the
    last mesh written to the scene)."""
    m = narrow_face
    r = Renderer(SCENES / "lego_hierarchical.xml", m.faces, res=24, spp=4, groups=m.vertex_groups)
    r.compact_silhouette = False  # Mitsuba's random numbers; the compacted term: test_adjoint.py
    vs = torch.stack([m.neutral, m.neutral * 1.03 + torch.tensor([0.01, 0.0, 0.0])])
    W = torch.rand(2, 10, 24, 24, 3, generator=torch.Generator().manual_seed(1))
    W[:, :8] = 0  # only two views carry loss (also exercises skipping zero-gradient views)
    a = vs[0:1].clone().requires_grad_(True)
    b = vs[1:2].clone().requires_grad_(True)
    la = (r(a, seed=11) * W[0:1]).sum()  # seed 11, mesh index 0 ...
    lb = (r(b, seed=12) * W[1:2]).sum()  # ... a second call before any backward
    (la + lb).backward()
    for grad, verts, w, seed in ((a.grad, vs[0], W[0], 11), (b.grad, vs[1], W[1], 12)):
        want = sum(_mitsuba_grad(r, verts.numpy(), w[i].numpy(), i, seed) for i in (8, 9))
        got = grad[0].numpy()
        assert np.abs(got - want).max() <= 1e-4 * np.abs(want).max() + 1e-7
    # the batched call gives the same as single calls (mesh b's views use per-mesh seeds);
    # float atomics on 2 threads reorder sums, so the tolerance scales with the largest entry
    # (an elementwise rtol failed once at 3.8e-6 absolute on an entry 4000x below the largest)
    vb = vs.clone().requires_grad_(True)
    (r(vb, seed=11) * W).sum().backward()
    want = a.grad[0].numpy()
    assert np.abs(vb.grad[0].numpy() - want).max() <= 1e-4 * np.abs(want).max() + 1e-7


def test_gradient_dtype_and_requires_grad(small_sphere):
    v0, f = small_sphere
    r = Renderer(SCENES / "single_front.xml", f, res=16, spp=2)
    v = v0.double().requires_grad_(True)
    r(v).mean().backward()
    assert v.grad.dtype == torch.float64 and torch.isfinite(v.grad).all()
    out = r(v0)  # no grad required: plain forward
    assert not out.requires_grad


def test_opaque_silhouette_matches_mitsuba(narrow_face):
    """The patched precomputation returns Mitsuba's own silhouette edges and weights, and
    gradients are bit-identical with and without the patch."""
    import drjit as dr
    import mitsuba as mi

    from mi_lego.render.silhouette import opposite_dedges, precompute_mesh_silhouette

    m = narrow_face
    r = Renderer(SCENES / "single_front.xml", m.faces, res=16, spp=2)
    x = mi.Float(m.neutral.numpy().reshape(-1))
    dr.enable_grad(x)
    r._write_mesh(x)
    r.params.update()
    ff = mi.UInt32(m.faces.numpy().astype(np.uint32).reshape(-1))
    op = mi.UInt32(opposite_dedges(m.faces.numpy()))
    np.testing.assert_array_equal(np.array(op), np.array(r.mesh.opposite_dedge(dr.arange(mi.UInt32, len(op)))))
    for vp in ([0.1, 0.2, 1.4], [1.0, 0.1, 0.5], [-0.7, 0.6, 0.9]):
        i0, w0 = map(np.array, r.mesh.precompute_silhouette(mi.ScalarPoint3f(vp)))
        vp_opaque = mi.Point3f(*[dr.opaque(mi.Float, c) for c in vp])
        i1, w1 = map(np.array, precompute_mesh_silhouette(r.mesh, ff, op, vp_opaque))
        np.testing.assert_array_equal(np.sort(i0), np.sort(i1))
        np.testing.assert_allclose(w0[np.argsort(i0)], w1[np.argsort(i1)], atol=1e-6)


def test_patch_gives_identical_gradients(small_sphere, monkeypatch):
    v0, f = small_sphere
    W = torch.rand(1, 1, 24, 24, 3, generator=torch.Generator().manual_seed(2))
    grads = []
    for patched in (True, False):
        if not patched:
            monkeypatch.setattr(renderer_mod, "patch_integrator", lambda *a: False)
        r = Renderer(SCENES / "single_front.xml", f, res=24, spp=4)
        assert r.patched_silhouette == patched
        v = v0.clone().requires_grad_(True)
        (r(v, seed=4, jitter_seed=2) * W).sum().backward()
        grads.append(v.grad)
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-4, atol=1e-6)


def _smoother(faces: np.ndarray, n_verts: int, steps: int = 4):
    """x (V, 3) -> x after ``steps`` rounds of averaging with the 1-ring mean (a low-pass
    preconditioner: raw per-vertex offsets under noisy gradients turn jagged)."""
    F = torch.from_numpy(np.asarray(faces, np.int64))
    i = torch.cat([F[:, 0], F[:, 1], F[:, 2], F[:, 1], F[:, 2], F[:, 0]])
    j = torch.cat([F[:, 1], F[:, 2], F[:, 0], F[:, 0], F[:, 1], F[:, 2]])
    idx = torch.sparse_coo_tensor(torch.stack([i, j]), torch.ones(len(i)), (n_verts, n_verts)).coalesce().indices()
    A = torch.sparse_coo_tensor(idx, torch.ones(idx.shape[1]), (n_verts, n_verts))
    deg = torch.sparse.sum(A, 1).to_dense()[:, None]

    def smooth(x):
        for _ in range(steps):
            x = 0.5 * x + 0.5 * torch.sparse.mm(A, x) / deg
        return x

    return smooth


def test_adam_on_vertex_offsets_reaches_target(small_sphere):
    """End-to-end: Adam (lr 5e-3) on per-vertex offsets (162 x 3 parameters, low-passed by
    4 averaging steps) of a sphere toward a shifted, 15% larger sphere; image MSE through
    the front view at 32 x 32, 4 spp. The loss must halve in 30 steps (measured: to ~15%)
    and the mean vertex error drop by 15% or more (measured: ~27%; depth is unobserved)."""
    v0, f = small_sphere
    target_v = (v0 - CENTER) * 1.15 + CENTER + torch.tensor([0.04, -0.03, 0.0])
    r = Renderer(SCENES / "single_front.xml", f, res=32, spp=4, sppc=4, sppp=4)
    # a converged target keeps the loss's noise floor low
    target = Renderer(SCENES / "single_front.xml", f, res=32, spp=128)(target_v, seed=999)
    smooth = _smoother(f, v0.shape[1])
    off = torch.zeros(v0.shape[1], 3, requires_grad=True)
    opt = torch.optim.Adam([off], lr=5e-3)
    losses = []
    for it in range(30):
        opt.zero_grad()
        loss = ((r(v0 + smooth(off)[None], seed=it) - target) ** 2).mean()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    err0 = float((v0 - target_v).norm(dim=-1).mean())
    err1 = float((v0 + smooth(off).detach()[None] - target_v).norm(dim=-1).mean())
    assert np.mean(losses[-3:]) < 0.5 * losses[0], losses
    assert err1 < 0.85 * err0, (err0, err1)
