"""The differentiable multi-view renderer: torch vertices in, torch images out.

One :class:`Renderer` per (rig, topology). The Mitsuba scene is loaded once; each call
writes the vertex positions, camera and light transforms through
``mi.traverse(scene)`` and renders every view with Mitsuba's integrator.

Why not ``dr.wrap``: a wrapped ``mi.render`` replays its backward pass against whatever
the scene holds *when torch calls backward*. With a batch of meshes, or with two renderer
calls before one ``loss.backward()`` (LeGO's L_in / L_across render M_T and M_T^samp),
that is the last mesh written, and the gradients of the others come out silently wrong.
:class:`_RenderFunction` therefore saves each mesh's vertices, cameras and light, and its
backward writes them back before running the integrator's backward pass, one (mesh, view)
at a time: :func:`~mi_lego.render.adjoint.render_backward_fused` (the gradients of
``render_backward``, the call ``mi.render``'s custom op makes, without its primal kernels).
Speed notes and measurements: docs/render.md ("Renderer", "Benchmark").
"""

from __future__ import annotations

import os
import time
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch

from ..mesh import MeshError
from .adjoint import finish_backward, prepare_backward
from .aov import aov_integrator
from .backend import DEFAULT_VARIANT, owned, use_variant
from .errors import RenderError
from .escape import patch_escape_rays
from .silhouette import patch_integrator
from .rig import Jitter, Rig, draw_jitter, group_targets, light_direction, place_view, read_rig

#: Integrators whose gradients include visibility (silhouette) terms.
PROJECTIVE = ("direct_projective", "prb_projective")
#: Shading-only differentiable integrators (no silhouette gradients).
SHADING_ONLY = ("direct", "prb", "prb_basic", "path")


@dataclass(frozen=True)
class CallState:
    """What one forward call rendered, so backward can put the scene back (one per mesh).

    ``verts``: float32 np (V, 3); ``cams``: per view (origin, target, up) float64 (3,);
    ``light``: float64 (3,) direction or None; ``seeds``: per view int sampler seed;
    ``topology``: the renderer's topology version when it was planned.
    """

    verts: np.ndarray
    cams: tuple
    light: np.ndarray | None
    seeds: tuple[int, ...]
    topology: int = 0


def _mix_seed(seed: int, b: int, v: int) -> int:
    """A 32-bit sampler seed per (call seed, mesh, view): decorrelated, reproducible."""
    x = (int(seed) * 0x9E3779B1 + b * 0x85EBCA77 + v * 0xC2B2AE3D + 0x27D4EB2F) & 0xFFFFFFFF
    x ^= x >> 15
    x = (x * 0x2C1B3C6D) & 0xFFFFFFFF
    return (x ^ (x >> 12)) & 0x7FFFFFFF


class Renderer:
    """Multi-view differentiable renderer of one mesh topology through one rig.

    Args:
        rig: path of a rig scene (``scenes/*.xml``).
        faces: int (F, 3) torch or numpy, 0-based triangles (fixed for this renderer;
            :meth:`set_topology` changes it without reloading the scene).
        res: image width = height (pixels). spp: samples per pixel of the primal render.
        sppc, sppp: projective integrators' continuous / primary-visibility samples per
            pixel in the backward pass (None: ``spp``); ``sppi`` is always 0. Defaults 4 / 1
            had the best gradient quality per second (docs/render.md).
        integrator: None (the rig's, ``direct_projective``), a plugin name (see
            :data:`PROJECTIVE`, :data:`SHADING_ONLY`), a dict for ``mi.load_dict``, or an
            ``mi.Integrator``.
        variant: Mitsuba variant (``"llvm_ad_rgb"``; ``"cuda_ad_rgb"`` on a GPU).
        groups: vertex groups for aimed views (name -> int indices, e.g.
            ``FaceModel.vertex_groups``); None: aimed views are placed from the bounding box.
        threads: Dr.Jit worker threads (None: leave as is).
        escape_rays: a ``direct_projective`` integrator the renderer creates traces its BSDF
            rays as occlusion tests when no surface emits, and calls the BSDF and emitters
            directly where one object is all a lane can reach (:mod:`~mi_lego.render.escape`:
            the same images, fewer ray costs, no virtual calls); False: Mitsuba's own ``sample``.

    Call: ``renderer(verts)`` with ``verts`` float32 (B, V, 3) (or (V, 3)), normalised frame
    -> images float32 (B, n_views, H, W, 3), linear radiance, differentiable w.r.t. ``verts``.
    """

    def __init__(self, rig: str | os.PathLike, faces, *, res: int = 224, spp: int = 4,
                 sppc: int | None = 4, sppp: int | None = 1, integrator=None,
                 variant: str = DEFAULT_VARIANT, groups: dict | None = None, threads: int | None = None,
                 escape_rays: bool = True):
        self.mi = mi = use_variant(variant, threads)
        # rig.place_view rotates cameras with scipy's Rotation; importing scipy.spatial takes
        # 0.3-0.9 s, which belongs to construction rather than to the first render.
        import scipy.spatial.transform  # noqa: F401
        self.variant = variant
        self.rig: Rig = read_rig(rig)
        if int(res) < 1 or int(spp) < 1:
            raise RenderError(f"res and spp must be >= 1, got res={res}, spp={spp}")
        self.res, self.spp = int(res), int(spp)
        self.sppc, self.sppp = int(sppc or spp), int(sppp if sppp is not None else spp)
        try:
            self.scene = mi.load_file(str(self.rig.path), res=self.res, spp=self.spp,
                                      sppc=self.sppc, sppp=self.sppp)
        except Exception as e:  # Mitsuba raises RuntimeError with its parser's message
            raise RenderError(f"{self.rig.path}: Mitsuba could not load the scene: {e}") from None
        self.params = mi.traverse(self.scene)
        m = self.rig.mesh_id
        self._kpos, self._kfaces = f"{m}.vertex_positions", f"{m}.faces"
        self._knrm = f"{m}.vertex_normals" if f"{m}.vertex_normals" in self.params else None
        if self._kpos not in self.params or self._kfaces not in self.params:
            raise RenderError(f"{self.rig.path}: no mesh shape with id {m!r} (set <default name=\"rig_mesh\">)")
        self.mesh = next(s for s in self.scene.shapes() if s.id() == m)
        sensors = {s.id(): s for s in self.scene.sensors()}
        self.sensors = [sensors[v.id] for v in self.rig.views]
        self.integrator = self._make_integrator(integrator)
        self.integrator_name = self._integrator_name(integrator)
        # only integrators this renderer made: a caller's mi.Integrator is not modified
        #: whether the integrator traces BSDF rays as occlusion tests (mi_lego.render.escape)
        self.escape_rays = bool(escape_rays and not isinstance(integrator, mi.Integrator)
                                and patch_escape_rays(self.integrator, self.scene, direct=True))
        self._light_key = f"{self.rig.light_id}.to_world" if self.rig.light_id else None
        if self._light_key and self._light_key not in self.params:
            self._light_key = None
        self._light_base = None
        if self._light_key:
            mat = np.array(self.params[self._light_key].matrix, dtype=np.float64).reshape(4, 4)
            self._light_base = mat[:3, 2] / np.linalg.norm(mat[:3, 2])
        self.groups = None if groups is None else {k: np.asarray(v, dtype=np.int64) for k, v in groups.items()}
        self._aov = None
        #: Backward through :func:`~mi_lego.render.adjoint.render_backward_fused` (no primal
        #: kernels); False: Mitsuba's own ``render_backward`` (same gradients, slower).
        self.fused_backward = True
        #: Fused backward only: shade just the silhouette samples that are in view and visible
        #: (same gradient in distribution, a quarter less silhouette kernel time at 224 px;
        #: False: Mitsuba's random numbers, for exact comparisons with ``render_backward``).
        self.compact_silhouette = True
        #: Fused backward only: sample every view's primary silhouette before any view's adjoint
        #: is queued (:func:`~mi_lego.render.adjoint.prepare_backward`: its compactions wait for
        #: the queued kernels); False: each view prepared just before its adjoint (the order until
        #: 24 December, same gradients, kept for scripts/bench_render.py).
        self.prepare_first = True
        #: None, or a dict that accumulates wall seconds per phase (``"bvh"``, ``"normals"``,
        #: ``"cameras"``, ``"plan"``, ``"render"``, ``"backward"``, ``"interop"``); each phase
        #: ends with ``dr.sync_thread()`` so that its kernels count for it (slower: for profiles).
        self.profile: dict | None = None
        self._resident = None  # (CallState, gradient-enabled mi.Float) the scene holds; see _forward
        self.set_topology(faces)

    # -- configuration -----------------------------------------------------------------
    @property
    def escape_direct(self) -> bool:
        """Whether the integrator also calls the BSDF and the emitters directly
        (:func:`~mi_lego.render.escape.direct_targets`)."""
        return self.escape_rays and getattr(self.integrator, "escape_direct", None) is not None

    def _make_integrator(self, integrator):
        mi = self.mi
        if integrator is None:
            return self.scene.integrator()
        if isinstance(integrator, mi.Integrator):
            return integrator
        if isinstance(integrator, str):
            d = {"type": integrator}
            if integrator in PROJECTIVE:
                d.update(sppc=self.sppc, sppp=self.sppp, sppi=0)
            integrator = d
        try:
            return mi.load_dict(dict(integrator))
        except Exception as e:
            raise RenderError(f"cannot create integrator {integrator!r}: {e}") from None

    def _integrator_name(self, integrator) -> str:
        if integrator is None:
            return self.rig.integrator
        if isinstance(integrator, str):
            return integrator
        if isinstance(integrator, dict):
            return str(integrator.get("type"))
        return type(integrator).__name__

    @property
    def view_ids(self) -> tuple[str, ...]:
        return self.rig.view_ids

    @property
    def n_views(self) -> int:
        return len(self.rig.views)

    def set_topology(self, faces) -> None:
        """Use triangle list ``faces`` int (F, 3) from now on (scene is not reloaded)."""
        f = faces.detach().cpu().numpy() if isinstance(faces, torch.Tensor) else np.asarray(faces)
        if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0:
            raise MeshError(f"renderer: faces must be a non-empty int (F, 3) array, got shape {f.shape}")
        if not np.issubdtype(f.dtype, np.integer) or f.min() < 0:
            raise MeshError("renderer: faces must be non-negative integer vertex indices")
        self.faces = f.astype(np.int64)
        self.n_verts = int(self.faces.max()) + 1
        self._topology = getattr(self, "_topology", 0) + 1
        self._resident = None
        self._faces_dirty = True
        self._incident = _incident_faces(self.faces, self.n_verts)
        # Opaque-viewpoint silhouette precomputation: moving cameras must not recompile.
        self.patched_silhouette = patch_integrator(self.integrator, self.mesh, self.faces)

    @contextmanager
    def _phase(self, name: str):
        if self.profile is None:
            yield
            return
        import drjit as dr

        t = time.perf_counter()
        try:
            yield
        finally:
            dr.sync_thread()
            self.profile[name] = self.profile.get(name, 0.0) + time.perf_counter() - t

    # -- scene updates -----------------------------------------------------------------
    def _write_mesh(self, verts, normals: bool = True) -> None:
        """Write positions (mi.Float of 3V, may carry AD), our normals (unless ``normals`` is
        False: the caller writes them) and, once, the faces; then ``params.update()`` (rebuilds
        the acceleration structure)."""
        mi = self.mi
        self._resident = None
        if self._faces_dirty:
            self._faces_dr = owned(mi.UInt32, self.faces.reshape(-1).astype(np.uint32))
            self.params[self._kfaces] = self._faces_dr  # one buffer for the scene and the normals
            self._faces_dirty = False
            self._inc_dr = [owned(mi.UInt32, c) for c in self._incident]
        with self._phase("bvh"):
            self.params[self._kpos] = verts
            self.params.update()
        if normals:
            with self._phase("normals"):
                self._write_normals(verts)

    def _write_normals(self, verts, leaf: bool = False):
        """Set smooth vertex normals computed from ``verts`` (:meth:`_normals`); with ``leaf``,
        detached and gradient-enabled of their own (the backward pass collects every view's
        normal gradient in them and carries the sum to the positions once,
        :meth:`_normals_backward`). Returns the normals written (mi.Float 3V) or None when the
        rig's mesh has no vertex normals."""
        import drjit as dr

        if self._knrm is None:
            return None
        if leaf:
            with dr.suspend_grad():
                n = self._normals(verts)
            dr.enable_grad(n)
        else:
            n = self._normals(verts)
        self.params[self._knrm] = n
        self.params.update()  # normals only: cheap, no rebuild
        return n

    def _normals(self, verts):
        """Smooth vertex normals (mi.Float 3V) of ``verts`` (mi.Float 3V), differentiable, by
        gathers in a fixed order: Mitsuba's own recomputation scatters with atomics, whose
        summation order varies between runs on 2+ threads and broke bit-identical renders."""
        import drjit as dr

        mi = self.mi
        f = self._faces_dr
        i0 = dr.arange(mi.UInt32, dr.width(f) // 3) * 3
        a, b, c = (dr.gather(mi.Point3f, verts, dr.gather(mi.UInt32, f, i0 + k)) for k in range(3))
        fn = dr.cross(b - a, c - a)  # area-weighted face normals
        fn = dr.ravel(fn)
        n = dr.zeros(mi.Vector3f, self.n_verts)
        nf = dr.width(f) // 3
        for col in self._inc_dr:
            n += dr.gather(mi.Vector3f, fn, col, active=col < nf)
        return dr.ravel(dr.normalize(n))

    def _normals_backward(self, verts, leaf) -> None:
        """Add to ``verts``' gradient what the gradient accumulated in the normals ``leaf``
        (:meth:`_write_normals` with ``leaf``) says: one traversal of the normals for all views."""
        import drjit as dr

        g = dr.grad(leaf)
        dr.disable_grad(leaf)
        n = self._normals(verts)
        dr.set_grad(n, g)
        dr.enqueue(dr.ADMode.Backward, n)
        dr.traverse(dr.ADMode.Backward)

    def _write_cameras(self, state: CallState) -> None:
        with self._phase("cameras"):
            self._write_cameras_now(state)

    def _write_cameras_now(self, state: CallState) -> None:
        mi = self.mi
        for view, (o, t, u) in zip(self.rig.views, state.cams):
            self.params[f"{view.id}.to_world"] = mi.ScalarTransform4f().look_at(
                origin=o.tolist(), target=t.tolist(), up=u.tolist())
        if self._light_key is not None and state.light is not None:
            d = state.light
            up = [0.0, 1.0, 0.0] if abs(d[1]) < 0.99 else [1.0, 0.0, 0.0]
            self.params[self._light_key] = mi.ScalarTransform4f().look_at(
                origin=[0.0, 0.0, 0.0], target=d.tolist(), up=up)

    def _check_verts(self, verts) -> torch.Tensor:
        if not isinstance(verts, torch.Tensor):
            raise TypeError(f"verts must be a torch tensor (B, V, 3), got {type(verts).__name__}")
        if verts.ndim == 2:
            verts = verts[None]
        if verts.ndim != 3 or verts.shape[-1] != 3:
            raise MeshError(f"renderer: verts must have shape (B, V, 3), got {tuple(verts.shape)}")
        if verts.shape[0] == 0 or verts.shape[1] == 0:
            raise MeshError(f"renderer: empty input, verts shape {tuple(verts.shape)}")
        if verts.shape[1] != self.n_verts:
            raise MeshError(f"renderer: verts have {verts.shape[1]} vertices, this renderer's topology "
                            f"uses {self.n_verts} (make a new Renderer or call set_topology)")
        if not verts.is_floating_point():
            raise MeshError(f"renderer: verts must be floating point, got {verts.dtype}")
        bad = ~torch.isfinite(verts.detach()).all(dim=-1)
        if bad.any():
            b, v = (int(i) for i in torch.nonzero(bad)[0])
            raise MeshError(f"renderer: {int(bad.sum())} vertices are NaN or inf (first: mesh {b}, vertex {v})")
        return verts

    def plan(self, verts: torch.Tensor, seed: int = 0, jitter_seed: int | None = None) -> list[CallState]:
        """Cameras, light and sampler seeds for each mesh of ``verts`` (B, V, 3); no rendering."""
        jit: Jitter = draw_jitter(self.rig, jitter_seed)
        light = None if self._light_base is None else light_direction(self._light_base, jit.light)
        out = []
        vnp = verts.detach().to("cpu", torch.float32).contiguous().numpy()
        for b in range(vnp.shape[0]):
            targets = group_targets(vnp[b], self.groups, self.rig)
            cams = tuple(place_view(view, jit.cams[i], targets) for i, view in enumerate(self.rig.views))
            seeds = tuple(_mix_seed(seed, b, i) for i in range(self.n_views))
            out.append(CallState(vnp[b].copy(), cams, light, seeds, self._topology))
        return out

    # -- rendering ---------------------------------------------------------------------
    def __call__(self, verts: torch.Tensor, seed: int = 0, jitter_seed: int | None = None) -> torch.Tensor:
        """Render every view of every mesh.

        Args:
            verts: float32 (B, V, 3) or (V, 3), normalised frame; gradients flow to it.
            seed: sampler seed (same seed -> bit-identical forward images).
            jitter_seed: None for the rig's cameras as drawn; an int draws the rig's training
                jitter (same for all meshes of the batch).
        Returns: float32 (B, n_views, res, res, 3) linear radiance, on ``verts.device``.
        """
        verts = self._check_verts(verts)
        with self._phase("plan"):
            states = self.plan(verts, seed, jitter_seed)
        attach = verts.requires_grad and torch.is_grad_enabled()
        out = _RenderFunction.apply(verts, self, states, attach)
        return out

    def _forward(self, states: list[CallState], attach: bool = False) -> torch.Tensor:
        """Images float32 (B, n_views, H, W, 3). ``attach``: a backward will follow; the last
        mesh's positions are written gradient-enabled and stay in the scene, so that its
        backward needs no second acceleration-structure rebuild (about 35 ms at 11k vertices)."""
        import drjit as dr

        mi = self.mi
        imgs = []
        with dr.suspend_grad():
            for b, st in enumerate(states):
                v = owned(mi.Float, st.verts.reshape(-1))
                last = attach and b == len(states) - 1
                if last:
                    # outside suspend_grad: there enable_grad is a no-op and the scene would
                    # store detached positions (silhouette gradients read them)
                    with dr.resume_grad():
                        dr.enable_grad(v)
                        self._write_mesh(v)
                    self._resident = (st, v)
                else:
                    self._write_mesh(v)
                self._write_cameras(st)
                self.params.update()
                with self._phase("render"):
                    # all views queued before any is read: reading one (DLPack) waits for its
                    # kernel, and the next view is traced while the previous one runs
                    views = [mi.render(self.scene, sensor=sensor, integrator=self.integrator, seed=s, spp=0)
                             for s, sensor in zip(st.seeds, self.sensors)]
                with self._phase("interop"):
                    # DLPack views of Dr.Jit's buffers (no copy); torch.stack below copies once
                    imgs += [img.torch()[..., :3] for img in views]
        with self._phase("interop"):
            return torch.stack(imgs).reshape(len(states), self.n_views, self.res, self.res, 3)

    def _backward(self, states: list[CallState], grad: torch.Tensor) -> torch.Tensor:
        """d(loss)/d(verts) float32 (B, V, 3) from d(loss)/d(images) (B, n_views, H, W, 3)."""
        import drjit as dr

        mi = self.mi
        if any(st.topology != self._topology for st in states):
            raise RenderError("renderer: set_topology() was called between this render and its backward; "
                              "the saved meshes no longer fit the scene. Render again after changing topology.")
        grad = grad.detach().to("cpu", torch.float32).contiguous()
        out = torch.zeros((len(states), self.n_verts, 3), dtype=torch.float32)
        resident = self._resident
        self._resident = None
        order = list(range(len(states)))
        if resident is not None and any(st is resident[0] for st in states):
            # the mesh the forward left in the scene goes first, before others overwrite it
            rb = next(b for b, st in enumerate(states) if st is resident[0])
            order = [rb] + [b for b in order if b != rb]
        for b in order:
            st = states[b]
            live = [i for i in range(self.n_views) if bool(grad[b, i].abs().max() > 0)]
            if not live:
                continue
            if resident is not None and st is resident[0]:
                v = resident[1]  # already in the scene, gradient-enabled: no rebuild
                dr.clear_grad(v)
            else:
                v = owned(mi.Float, st.verts.reshape(-1))
                dr.enable_grad(v)
                self._write_mesh(v, normals=False)
            # The normals as a leaf of their own: each view's traversal frees the AD edges it
            # used, so normals attached to the positions would have to be rebuilt before every
            # view; the leaf collects all views' normal gradients instead, and one traversal of
            # the normals carries their sum to the positions (_normals_backward).
            with self._phase("normals"):
                n_leaf = self._write_normals(v, leaf=True)
            self._write_cameras(st)
            self.params.update()
            seeds_grad = {i: int(mi.sample_tea_32(st.seeds[i], 1)[0]) for i in live}
            plans = {}
            if self.fused_backward and self.prepare_first:
                # Every view's silhouette sampling first: its sizes depend on the data, so each
                # waits for all queued kernels; after it the views' adjoints queue without waiting,
                # each traced while the previous one runs (docs/render.md, "Renderer").
                with self._phase("backward"):
                    plans = {i: prepare_backward(self.integrator, self.scene, self.sensors[i], seeds_grad[i],
                                                 compact=self.compact_silhouette) for i in live}
            for i in live:
                with self._phase("interop"):
                    g = grad[b, i]
                    if self.integrator_channels() > 3:
                        g = torch.cat([g, g.new_zeros(g.shape[:2] + (self.integrator_channels() - 3,))], -1)
                    g = mi.TensorXf(g.contiguous())  # DLPack, no numpy round trip
                with self._phase("backward"):
                    if self.fused_backward:
                        plan = plans.pop(i, None) or prepare_backward(
                            self.integrator, self.scene, self.sensors[i], seeds_grad[i], compact=self.compact_silhouette)
                        finish_backward(plan, self.params, g)
                    else:
                        self.integrator.render_backward(self.scene, self.params, g,
                                                        sensor=self.sensors[i], seed=seeds_grad[i], spp=0)
            if n_leaf is not None:
                with self._phase("normals"):
                    self._normals_backward(v, n_leaf)
            with self._phase("interop"):
                out[b] = dr.grad(v).torch().reshape(-1, 3)
            # The scene keeps the AD-attached positions until the next call writes new ones
            # (forward renders run under suspend_grad); restoring them here would cost one
            # more acceleration-structure rebuild per mesh.
            dr.disable_grad(v)
        return out

    def integrator_channels(self) -> int:
        """Channels of the integrator's image (3 for RGB films without AOVs)."""
        return 3 + len(self.integrator.aov_names())

    def render_with(self, verts: torch.Tensor, integrator, spp: int, seed: int = 0,
                    jitter_seed: int | None = None) -> np.ndarray:
        """Render every view with another ``integrator`` (an ``mi.Integrator``), no gradients.

        Returns float32 numpy (B, n_views, H, W, C) with the integrator's raw channels
        (e.g. 6 for ``moment``: mean RGB, second moment RGB)."""
        import drjit as dr

        mi = self.mi
        verts = self._check_verts(verts)
        out = []
        with dr.suspend_grad():
            for st in self.plan(verts, seed, jitter_seed):
                self._write_mesh(owned(mi.Float, st.verts.reshape(-1)))
                self._write_cameras(st)
                self.params.update()
                for s, sensor in zip(st.seeds, self.sensors):
                    out.append(np.array(mi.render(self.scene, sensor=sensor, integrator=integrator,
                                                  seed=s, spp=int(spp)), dtype=np.float32))
        a = np.stack(out)
        return a.reshape((verts.shape[0], self.n_views) + a.shape[1:])

    def render_aovs(self, verts: torch.Tensor, seed: int = 0, jitter_seed: int | None = None,
                    spp: int | None = None) -> torch.Tensor:
        """AOVs float32 (B, n_views, H, W, 5): mask (coverage 0..1), depth (distance along
        the camera ray, normalised units, 0 off the mesh), world-space shading normal xyz
        (0 off the mesh). Silhouette pixels hold the mean over the samples that hit. No gradients."""
        if self._aov is None:
            self._aov = aov_integrator()
        verts = self._check_verts(verts)
        a = self.render_with(verts, self._aov, spp or max(self.spp, 4), seed, jitter_seed)
        plans = self.plan(verts, seed, jitter_seed)
        mask = a[..., 0:1]
        inv = np.where(mask > 0, 1.0 / np.maximum(mask, 1e-8), 0.0)
        pos, nrm = a[..., 3:6] * inv, a[..., 6:9] * inv
        origins = np.array([[c[0] for c in st.cams] for st in plans], dtype=np.float64)  # (B, n_views, 3)
        depth = np.linalg.norm(pos - origins[:, :, None, None, :], axis=-1, keepdims=True) * (mask > 0)
        return torch.from_numpy(np.concatenate([mask, depth, nrm], -1).astype(np.float32))

    def __repr__(self) -> str:
        return (f"Renderer(rig={self.rig.path.name!r}, views={self.n_views}, verts={self.n_verts}, "
                f"res={self.res}, spp={self.spp}, sppc={self.sppc}, sppp={self.sppp}, "
                f"integrator={self.integrator_name!r}, variant={self.variant!r})")


def _incident_faces(faces: np.ndarray, n_verts: int) -> list[np.ndarray]:
    """Columns of a padded vertex -> incident-face table: K arrays uint32 (V,), K = max
    valence; entry ``F`` (one past the last face) pads."""
    F = len(faces)
    vid = faces.reshape(-1)
    fid = np.repeat(np.arange(F), 3)
    order = np.argsort(vid, kind="stable")
    vid, fid = vid[order], fid[order]
    counts = np.bincount(vid, minlength=n_verts)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rank = np.arange(len(vid)) - start[vid]
    table = np.full((max(int(counts.max()), 1), n_verts), F, dtype=np.uint32)
    table[rank, vid] = fid
    return list(table)


class _RenderFunction(torch.autograd.Function):
    """torch op: verts (B, V, 3) -> images (B, n_views, H, W, 3); see the module docstring."""

    @staticmethod
    def forward(ctx, verts, renderer: Renderer, states, attach=False):
        ctx.renderer, ctx.states = renderer, states
        ctx.in_dtype, ctx.in_device = verts.dtype, verts.device
        return renderer._forward(states, attach).to(verts.device)

    @staticmethod
    def backward(ctx, grad):
        g = ctx.renderer._backward(ctx.states, grad)
        return g.to(ctx.in_device, ctx.in_dtype), None, None, None
