"""A small differentiable Mitsuba scene for photometric fitting: one textured mesh in camera
space, a pinhole camera at the origin looking down -z, a constant (ambient) emitter and one
directional light; ``direct_projective`` (sppi = 0) for visibility-aware gradients.

:class:`PhotoScene` renders float32 (res, res, 3) linear radiance from torch tensors
(camera-space positions and normals of the UV-split mesh, the albedo texture, ambient RGB,
sun RGB) and carries gradients to all of them. Like :mod:`mi_lego.render.renderer`, it does
not use ``dr.wrap``: each forward call saves what it rendered and its backward writes it back
before the backward pass through the renderer's :func:`~mi_lego.render.adjoint.render_backward_fused`
(22 % faster per fitting step at 256 px than Mitsuba's ``render_backward``), so several renders
before one ``loss.backward()`` get their own gradients. The positions are written back only when
another write came in between: a differentiable forward leaves its own in the scene,
gradient-enabled, which saves one acceleration-structure rebuild per step (as the renderer does).
"""

from __future__ import annotations

import math
import os
import tempfile

import numpy as np
import torch

from ..render.adjoint import render_backward_fused
from ..render.backend import DEFAULT_VARIANT, use_variant
from ..render.escape import patch_escape_rays

#: The backward pass through :func:`~mi_lego.render.adjoint.render_backward_fused` (the renderer's: no primal
#: kernels, silhouette shading on the visible samples only; same gradients in distribution as
#: Mitsuba's ``render_backward``, which False selects).
USE_FUSED = True
#: A differentiable forward leaves its positions in the scene for its backward (one
#: acceleration-structure rebuild per step, not two; False: the backward writes them again, the
#: baseline of ``scripts/bench_reconstruct.py``).
REUSE_POSITIONS = True


def _look_at_dir(mi, d):
    d = np.asarray(d, dtype=np.float64)
    d = d / np.linalg.norm(d)
    up = [0.0, 1.0, 0.0] if abs(d[1]) < 0.99 else [1.0, 0.0, 0.0]
    return mi.ScalarTransform4f().look_at(origin=[0.0, 0.0, 0.0], target=d.tolist(), up=up)


class PhotoScene:
    """Args: ``faces`` int (F, 3) of the UV-split mesh, ``uv`` float32 (V', 2) in Mitsuba's
    convention (v down), ``tex_shape`` (H, W), ``res`` pixels, ``fov_x`` degrees, principal point
    offsets (fractions of the film, Mitsuba's ``principal_point_offset_x/y``), ``sun_dir``
    (3,) direction the light travels (camera space), spp / sppc / sppp. ``interior``: an
    :class:`.interior.Interior` (eyes, mouth) to render with the face, two-sided diffuse with a
    per-vertex albedo (:meth:`set_interior`; collapsed to a point, so invisible, until then)."""

    def __init__(self, faces, uv, tex_shape=(128, 256), res: int = 160, fov_x: float = 30.0,
                 ppo=(0.0, 0.0), sun_dir=(0.3, -0.4, -1.0), spp: int = 8, sppc: int = 4, sppp: int = 1,
                 background: float = 0.0, variant: str = DEFAULT_VARIANT, interior=None):
        self.mi = mi = use_variant(variant)
        faces = np.asarray(faces, dtype=np.uint32)
        uv = np.asarray(uv, dtype=np.float32)
        self.n_verts, self.res, self.spp = len(uv), int(res), int(spp)
        mesh = mi.Mesh("face", len(uv), len(faces), has_vertex_normals=True, has_vertex_texcoords=True)
        mp = mi.traverse(mesh)
        mp["vertex_positions"] = mi.Float(np.zeros(3 * len(uv), np.float32))
        mp["faces"] = mi.UInt32(faces.reshape(-1))
        mp["vertex_texcoords"] = mi.Float(uv.reshape(-1))
        mp.update()
        fd, self._ply = tempfile.mkstemp(suffix=".ply", prefix="mi_lego_recon_")
        os.close(fd)
        mesh.write_ply(self._ply)
        tex0 = np.full(tuple(tex_shape) + (3,), 0.5, np.float32)
        extra = {}
        self.interior = interior
        if interior is not None:
            im = mi.Mesh("interior", interior.n_verts, len(interior.faces), has_vertex_normals=True)
            ip = mi.traverse(im)
            ip["faces"] = mi.UInt32(np.asarray(interior.faces, np.uint32).reshape(-1))
            ip["vertex_positions"] = mi.Float(np.zeros(3 * interior.n_verts, np.float32))
            ip.update()
            im.add_attribute("vertex_color", 3, mi.Float(np.full(3 * interior.n_verts, 0.5, np.float32)))
            im.set_bsdf(mi.load_dict({"type": "twosided", "bsdf": {
                "type": "diffuse", "reflectance": {"type": "mesh_attribute", "name": "vertex_color"}}}))
            extra["interior"] = im
        self.scene = mi.load_dict({
            "type": "scene",
            "integrator": {"type": "direct_projective", "sppc": int(sppc), "sppp": int(sppp), "sppi": 0},
            "sensor": {"type": "perspective", "fov": float(fov_x), "fov_axis": "x", "near_clip": 0.05,
                       "far_clip": 100.0, "principal_point_offset_x": float(ppo[0]),
                       "principal_point_offset_y": float(ppo[1]),
                       "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 0], target=[0, 0, -1], up=[0, 1, 0]),
                       "sampler": {"type": "independent", "sample_count": int(spp)},
                       "film": {"type": "hdrfilm", "width": self.res, "height": self.res, "rfilter": {"type": "box"},
                                "sample_border": True, "pixel_format": "rgb"}},
            "ambient": {"type": "constant", "radiance": {"type": "rgb", "value": [0.5, 0.5, 0.5]},
                        "sampling_weight": 0.0},
            "sun": {"type": "directional", "irradiance": {"type": "rgb", "value": [2.0, 2.0, 2.0]},
                    "to_world": _look_at_dir(mi, sun_dir)},
            "face": {"type": "ply", "filename": self._ply, "face_normals": False,
                     "bsdf": {"type": "diffuse", "reflectance": {
                         "type": "bitmap", "bitmap": mi.Bitmap(tex0), "raw": True, "filter_type": "bilinear",
                         "wrap_mode": "clamp"}}},
            **extra,
        })
        self.params = mi.traverse(self.scene)
        self.k_pos, self.k_nrm = "face.vertex_positions", "face.vertex_normals"
        self.k_tex = "face.bsdf.reflectance.data"
        self.k_amb, self.k_sun = "ambient.radiance.value", "sun.irradiance.value"
        for k in (self.k_pos, self.k_nrm, self.k_tex, self.k_amb, self.k_sun):
            if k not in self.params:
                raise RuntimeError(f"PhotoScene: Mitsuba scene lacks parameter {k!r}: {list(self.params.keys())}")
        self.sensor = self.scene.sensors()[0]
        self.integrator = self.scene.integrator()
        # no surface emits: BSDF rays as occlusion tests, the same images (render.escape)
        patch_escape_rays(self.integrator, self.scene)
        self._hide_bg = background
        # (token, positions) of the last differentiable forward when they are still in the scene,
        # gradient-enabled: its backward reuses them instead of writing them again (as the rig's
        # renderer does, docs/render.md)
        self._resident = None

    def __del__(self):
        try:
            os.unlink(self._ply)
        except Exception:  # noqa: BLE001
            pass

    def set_camera(self, fov_x: float, ppo=(0.0, 0.0)) -> None:
        """Replace the sensor's field of view / principal point (reloads the sensor only)."""
        mi = self.mi
        self.sensor = mi.load_dict({
            "type": "perspective", "fov": float(fov_x), "fov_axis": "x", "near_clip": 0.05, "far_clip": 100.0,
            "principal_point_offset_x": float(ppo[0]), "principal_point_offset_y": float(ppo[1]),
            "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 0], target=[0, 0, -1], up=[0, 1, 0]),
            "sampler": {"type": "independent", "sample_count": self.spp},
            "film": {"type": "hdrfilm", "width": self.res, "height": self.res, "rfilter": {"type": "box"},
                     "sample_border": True, "pixel_format": "rgb"}})

    def set_interior(self, pos=None, albedo=None) -> None:
        """Place the interior: camera-space ``pos`` float (N, 3) and linear ``albedo`` (N, 3), or
        None to hide it (every vertex at one point: zero-area triangles, which no ray hits)."""
        import drjit as dr

        from ..mesh import vertex_normals_np

        if self.interior is None:
            raise ValueError("PhotoScene.set_interior: this scene was made without an interior")
        mi, N = self.mi, self.interior.n_verts
        p = np.zeros((N, 3)) if pos is None else np.asarray(pos, np.float64)
        nrm = np.tile([0.0, 0.0, 1.0], (N, 1)) if pos is None else vertex_normals_np(p, self.interior.faces, degenerate="up")
        with dr.suspend_grad():
            self.params["interior.vertex_positions"] = mi.Float(p.astype(np.float32).reshape(-1))
            self.params["interior.vertex_normals"] = mi.Float(nrm.astype(np.float32).reshape(-1))
            if albedo is not None:
                self.params["interior.vertex_color"] = mi.Float(np.asarray(albedo, np.float32).reshape(-1))
            self.params.update()

    def set_sun(self, direction) -> None:
        """Direction the directional light travels, camera space (not differentiable)."""
        self.params["sun.to_world"] = _look_at_dir(self.mi, direction)
        self.params.update()

    # -- writing -----------------------------------------------------------------------
    def _write(self, pos, nrm, tex, amb, sun) -> None:
        """Write every input; ``pos`` None: the positions in the scene stay (no acceleration-structure
        rebuild, which a position write costs: about 30 ms of a 0.2 s fitting step at 160 px)."""
        if pos is not None:
            self._resident = None
            self.params[self.k_pos] = pos
            self.params.update()
        self.params[self.k_nrm] = nrm
        self.params[self.k_tex] = tex
        self.params[self.k_amb] = amb
        self.params[self.k_sun] = sun
        self.params.update()

    def _mi(self, state):
        mi = self.mi
        pos, nrm, tex, amb, sun = state
        return (mi.Float(pos.reshape(-1)), mi.Float(nrm.reshape(-1)), mi.TensorXf(tex),
                mi.Color3f(*[float(x) for x in amb]), mi.Color3f(*[float(x) for x in sun]))

    def render(self, pos, nrm, tex, amb, sun, seed: int = 0) -> torch.Tensor:
        """Differentiable render: torch ``pos``, ``nrm`` (V', 3), ``tex`` (H, W, 3), ``amb``, ``sun`` (3,)
        -> float32 (res, res, 3)."""
        return _PhotoRender.apply(pos, nrm, tex, amb, sun, self, int(seed))

    def render_np(self, pos, nrm, tex, amb, sun, seed: int = 0, spp: int | None = None) -> np.ndarray:
        import drjit as dr

        st = tuple(np.asarray(x.detach().cpu() if isinstance(x, torch.Tensor) else x, dtype=np.float32)
                   for x in (pos, nrm, tex, amb, sun))
        with dr.suspend_grad():
            self._write(*self._mi(st))
            img = self.mi.render(self.scene, sensor=self.sensor, seed=int(seed), spp=int(spp or self.spp))
        return np.array(img, dtype=np.float32)[..., :3]

    def mask_np(self, pos, spp: int = 4) -> np.ndarray:
        """Coverage (res, res) of the mesh at ``pos`` (0..1), no gradients."""
        import drjit as dr

        mi = self.mi
        if not hasattr(self, "_aov"):
            self._aov = mi.load_dict({"type": "aov", "aovs": "dd:depth"})
        p = np.asarray(pos.detach() if isinstance(pos, torch.Tensor) else pos, dtype=np.float32)
        with dr.suspend_grad():
            self._resident = None
            self.params[self.k_pos] = mi.Float(p.reshape(-1))
            self.params.update()
            img = np.array(mi.render(self.scene, sensor=self.sensor, integrator=self._aov, spp=spp), np.float32)
        return (img[..., 0] > 0).astype(np.float32)


class _PhotoRender(torch.autograd.Function):
    @staticmethod
    def forward(ctx, pos, nrm, tex, amb, sun, scene: PhotoScene, seed: int):
        import drjit as dr

        st = tuple(np.ascontiguousarray(x.detach().cpu().numpy(), dtype=np.float32) for x in (pos, nrm, tex, amb, sun))
        ctx.scene, ctx.state, ctx.seed = scene, st, seed
        ctx.token = object()
        state = scene._mi(st)
        if REUSE_POSITIONS and any(ctx.needs_input_grad[:5]):
            # a backward will follow: the positions go in gradient-enabled (outside suspend_grad,
            # where enable_grad is a no-op) and stay, so that it needs no second rebuild
            if ctx.needs_input_grad[0]:
                dr.enable_grad(state[0])
            scene._write(*state)
            scene._resident = (ctx.token, state[0])
        else:
            with dr.suspend_grad():
                scene._write(*state)
        with dr.suspend_grad():
            img = scene.mi.render(scene.scene, sensor=scene.sensor, integrator=scene.integrator, seed=seed, spp=scene.spp)
        return torch.from_numpy(np.array(img, dtype=np.float32)[..., :3].copy())

    @staticmethod
    def backward(ctx, grad):
        import drjit as dr

        sc = ctx.scene
        mi = sc.mi
        pos, nrm, tex, amb, sun = sc._mi(ctx.state)
        # only what torch asks for: with the geometry held (the albedo polish) no silhouette work
        need = ctx.needs_input_grad[:5]
        resident = sc._resident is not None and sc._resident[0] is ctx.token
        if resident:
            pos = sc._resident[1]  # this forward's positions, still in the scene: no rebuild
            if need[0]:
                dr.clear_grad(pos)
        for v, nd in zip((pos, nrm, tex, amb, sun), need):
            if nd:
                dr.enable_grad(v)
        sc._write(None if resident else pos, nrm, tex, amb, sun)
        g = np.ascontiguousarray(grad.detach().cpu().numpy(), dtype=np.float32)
        seed_grad = int(mi.sample_tea_32(ctx.seed, 1)[0])
        if USE_FUSED:
            render_backward_fused(sc.integrator, sc.scene, sc.params, mi.TensorXf(g), sc.sensor, seed_grad)
        else:
            sc.integrator.render_backward(sc.scene, sc.params, mi.TensorXf(g), sensor=sc.sensor, seed=seed_grad,
                                          spp=0)
        outs = []
        for v, ref, nd in zip((pos, nrm, tex, amb, sun), ctx.state, need):
            if not nd:
                outs.append(None)
                continue
            gv = dr.grad(v)
            a = np.array(gv, dtype=np.float32)
            outs.append(torch.from_numpy(a.reshape(ref.shape).copy()))
            dr.disable_grad(v)
        return outs[0], outs[1], outs[2], outs[3], outs[4], None, None
