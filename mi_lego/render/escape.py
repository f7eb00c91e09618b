"""``direct_projective`` with occlusion-only BSDF rays when no surface can emit.

Mitsuba's ``direct_projective`` traces each BSDF-sampled ray with a full
``scene.ray_intersect`` (nearest hit, then a surface interaction: position, frames, UVs)
only to ask whether it reached an emitter. In a scene whose emitters are all infinite
(``constant``, ``envmap``) or delta (``directional``, ``point``, ``spot``) -- the rigs in
``scenes/`` -- a hit on a surface never emits, so the answer is "did the ray escape", which
``scene.ray_test`` (any hit, no interaction) gives at 2-3x the throughput. The emitter
sample's extra ``ray_intersect`` (for textured area lights; always masked off here) is
skipped too.

:func:`patch_escape_rays` swaps that ``sample`` into an integrator instance. Same random
numbers, same values: forward images are bit-identical to Mitsuba's and gradients equal to
float reordering (``tests/render/test_escape.py``). Everything else (projective silhouette
terms, the fused backward) calls ``sample`` and so takes the cheaper rays too.

``direct=True`` (the :class:`~mi_lego.render.Renderer`'s rigs) also replaces the virtual calls
(through ``BSDFPtr`` / ``EmitterPtr`` arrays) with direct calls where every lane can only reach
one object: one BSDF for every shape, exactly one emitter with a positive sampling weight (the
only one emitter sampling can pick) and the environment for escaped rays (:func:`direct_targets`).
Dr.Jit compiles a virtual call as a dispatch over the instances present in each SIMD packet,
and its adjoint as another; a direct call is inlined. When the scene's only shape is a mesh
(the rigs' face), the surface interaction of a hit is computed by a direct call to that mesh
too: at the nearest hit of every traced ray, and for the primary-silhouette term's foreground and motion
(:meth:`DirectTargets.surface_interaction`, :func:`_radiance_difference`). The same values again
(bit-identical images). Not for scenes whose emitter parameters carry gradients (the photometric fit): there a
direct call broadcasts the parameters, and their adjoints need reductions of their own (its
256 px step took twice as long).
"""

from __future__ import annotations

import types

#: Mitsuba versions whose ``DirectProjectiveIntegrator.sample`` this module mirrors.
TESTED_MITSUBA = ("3.9.",)


def applicable(integrator, scene) -> bool:
    """True when :func:`patch_escape_rays` gives the same images as ``integrator`` on ``scene``:
    a ``direct_projective`` integrator with ``sppi = 0`` on a tested Mitsuba, and no emitter
    attached to a surface."""
    import mitsuba as mi

    if not mi.__version__.startswith(TESTED_MITSUBA):
        return False
    if "DirectProjectiveIntegrator" not in {c.__name__ for c in type(integrator).__mro__}:
        return False
    if int(getattr(integrator, "sppi", 1)) != 0:  # indirect visibility needs the projection seed rays
        return False
    if any(s.emitter() is not None for s in scene.shapes()):
        return False
    for e in scene.emitters():
        f = e.flags()
        if mi.has_flag(f, mi.EmitterFlags.Surface):
            return False
        if not (mi.has_flag(f, mi.EmitterFlags.Infinite) or mi.has_flag(f, mi.EmitterFlags.DeltaPosition)
                or mi.has_flag(f, mi.EmitterFlags.DeltaDirection)):
            return False
    return True


class DirectTargets:
    """The objects :func:`_sample` calls directly (see :func:`direct_targets`)."""

    def __init__(self, bsdf, emitter, emitter_index: int, env, env_index: int, shape=None):
        import mitsuba as mi

        self.bsdf, self.emitter, self.emitter_index = bsdf, emitter, emitter_index
        self.env, self.env_index = env, env_index
        self.emitter_infinite = mi.has_flag(emitter.flags(), mi.EmitterFlags.Infinite)
        #: the scene's only shape when it is a mesh (else None: the shape is reached through
        #: Mitsuba's virtual calls); set it to None to go back to them
        self.shape = shape

    def ray_intersect(self, scene, ray, ray_flags, coherent, active):
        """``scene.ray_intersect(ray, ray_flags, coherent, active)``: Embree's preliminary
        intersection, then :meth:`surface_interaction`."""
        if self.shape is None:
            return scene.ray_intersect(ray, ray_flags=ray_flags, coherent=coherent, active=active)
        pi = scene.ray_intersect_preliminary(ray, coherent=coherent, active=active)
        return self.surface_interaction(pi, ray, ray_flags, active)

    def surface_interaction(self, pi, ray, ray_flags, active):
        """``pi.compute_surface_interaction(ray, ray_flags, active)`` for a scene whose only shape
        is the mesh ``self.shape``: the mesh's ``compute_surface_interaction`` called directly
        (Mitsuba calls it through the shape pointer, a virtual call), then what Mitsuba 3.9's
        ``PreliminaryIntersection::compute_surface_interaction`` and
        ``SurfaceInteraction::finalize_surface_interaction`` do after it, in the same order.
        Lanes that are not ``active`` or miss get what the virtual call gives them (zeros, t = inf)."""
        import drjit as dr
        import mitsuba as mi

        if self.shape is None:
            return pi.compute_surface_interaction(ray, ray_flags, active)
        act = active & pi.is_valid()
        si = self.shape.compute_surface_interaction(ray, pi, ray_flags, act)
        # the mesh's masked gathers give zero vertex normals on inactive lanes, whose normalised
        # shading normal is NaN; a virtual call returns zeros there
        si.sh_frame.n = dr.select(act, si.sh_frame.n, 0.0)
        si.t = dr.select(act, si.t, dr.inf)
        act &= si.is_valid()
        si.shape = dr.select(act, pi.shape, dr.zeros(mi.ShapePtr))
        si.instance = dr.zeros(mi.ShapePtr)
        si.prim_index = pi.prim_index
        si.time = ray.time
        si.wavelengths = ray.wavelengths
        if ray_flags & mi.RayFlags.ShadingFrame:
            si.initialize_sh_frame()
        si.wi = dr.select(act, si.to_local(-ray.d), -ray.d)
        si.duv_dx = dr.zeros(mi.Vector2f)
        si.duv_dy = dr.zeros(mi.Vector2f)
        return si

    def differential_motion(self, ss, si, active):
        """``ss.shape.differential_motion(si, active)`` by a direct call to the only mesh."""
        if self.shape is None:
            return ss.shape.differential_motion(si, active)
        return self.shape.differential_motion(si, active)

    def sample_emitter_direction(self, scene, si, sample, active):
        """``scene.sample_emitter_direction(si, sample, test_visibility=True, active)`` for a scene
        where only ``self.emitter`` can be picked: the same selection arithmetic (index, weight,
        reused sample), then a direct call. Lanes that pick another emitter (weight 0: never)
        get nothing, as do inactive ones."""
        import drjit as dr
        import mitsuba as mi

        idx, weight, x_re = scene.sample_emitter(sample.x, active)
        active = active & (idx == self.emitter_index)
        ds, spec = self.emitter.sample_direction(si, mi.Point2f(x_re, sample.y), active)
        ds.pdf *= scene.pdf_emitter(idx, active)
        spec *= weight
        active &= ds.pdf != 0.0
        active &= ~scene.ray_test(si.spawn_ray_to(ds.p), active)
        ds.pdf = dr.select(active, ds.pdf, 0.0)
        return ds, dr.select(active, spec, 0.0)

    def env_eval(self, si, active):
        """Radiance of the environment for escaped / missed lanes ``active`` (0 elsewhere)."""
        import drjit as dr
        import mitsuba as mi

        if self.env is None:
            return mi.Spectrum(0.0)
        return dr.select(active, self.env.eval(si, active), 0.0)

    def env_pdf(self, scene, si, ds, active):
        """``scene.pdf_emitter_direction(si, ds, active)`` for an escaped ray (``ds`` towards the
        environment): the environment's density times its selection probability."""
        import drjit as dr
        import mitsuba as mi

        if self.env is None:
            return mi.Float(0.0)
        pdf = self.env.pdf_direction(si, ds, active) * scene.pdf_emitter(mi.UInt32(self.env_index), active)
        return dr.select(active, pdf, 0.0)


def direct_targets(scene) -> DirectTargets | None:
    """What :func:`_sample` may call directly in ``scene`` (on top of :func:`applicable`): one
    BSDF object shared by every shape, exactly one emitter with a positive sampling weight, and
    the environment emitter (or none) for escaped rays; and the shape, when the scene has only
    one and it is a mesh (``DirectTargets.shape``, else None). None when the BSDF and emitter
    conditions do not hold."""
    shapes = list(scene.shapes())
    if not shapes:
        return None
    bsdf = shapes[0].bsdf()
    if bsdf is None or any(s.bsdf() is not bsdf for s in shapes[1:]):
        return None
    emitters = list(scene.emitters())
    sampled = [i for i, e in enumerate(emitters) if float(e.sampling_weight()) > 0.0]
    if len(sampled) != 1:
        return None
    env = scene.environment()
    env_index = -1
    if env is not None:
        env_index = next((i for i, e in enumerate(emitters) if e is env), -1)
        if env_index < 0 or env_index == sampled[0]:
            return None
    shape = shapes[0] if len(shapes) == 1 and shapes[0].is_mesh() else None
    return DirectTargets(bsdf, emitters[sampled[0]], sampled[0], env, env_index, shape)


def patch_escape_rays(integrator, scene, direct: bool = False) -> bool:
    """Make ``integrator`` (``direct_projective``) trace its BSDF rays with ``ray_test`` when
    :func:`applicable` holds for ``scene``; with ``direct``, also call the BSDF and the emitters
    directly where :func:`direct_targets` allows it (``integrator.escape_direct``: the
    :class:`DirectTargets`, or None). Returns whether it patched; changes nothing otherwise."""
    if not applicable(integrator, scene):
        return False
    integrator.escape_direct = direct_targets(scene) if direct else None
    integrator.sample = types.MethodType(_sample, integrator)
    if integrator.escape_direct is not None and integrator.escape_direct.shape is not None:
        integrator.sample_radiance_difference = types.MethodType(_radiance_difference, integrator)
    else:
        vars(integrator).pop("sample_radiance_difference", None)
    integrator.escape_rays = True
    return True


def _sample(self, mode, scene, sampler, ray, depth, δL, state_in, active, project=False,
            si_shade=None, **kwargs):
    """``DirectProjectiveIntegrator.sample`` of Mitsuba 3.9 with the changes of the module
    docstring (escape rays; with ``self.escape_direct``, direct calls); the rest is that code,
    kept line for line so that it can be compared."""
    import drjit as dr
    import mitsuba as mi
    from mitsuba.ad.integrators.common import mis_weight

    del depth, δL, state_in, kwargs
    direct = getattr(self, "escape_direct", None)  # DirectTargets: no virtual calls
    primal = mode == dr.ADMode.Primal
    ignore_ray = si_shade is not None
    bsdf_ctx = mi.BSDFContext()
    L = mi.Spectrum(0)

    # ---------------------- Direct emission ----------------------
    if ignore_ray:
        si = si_shade
    else:
        with dr.resume_grad(when=not primal):
            if direct is None:
                si = scene.ray_intersect(ray, ray_flags=mi.RayFlags.All, coherent=True, active=active)
            else:
                si = direct.ray_intersect(scene, ray, mi.RayFlags.All, True, active)
    if not self.hide_emitters:
        with dr.resume_grad(when=not primal):
            if direct is None:
                L += si.emitter(scene).eval(si, active)
            else:  # no surface emits: only a miss sees an emitter, the environment
                L += direct.env_eval(si, active & ~si.is_valid())
    active_next = active & si.is_valid() & (self.max_depth > 1)
    bsdf = si.bsdf(ray)  # (also computes UV partials when the BSDF wants them)
    if direct is not None:
        bsdf = direct.bsdf

    # ---------------------- Emitter sampling ----------------------
    active_em_ = active_next & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
    if direct is None:
        ds_em, emitter_val = scene.sample_emitter_direction(
            si, sampler.next_2d(active_em_), test_visibility=True, active=active_em_)
    else:
        ds_em, emitter_val = direct.sample_emitter_direction(scene, si, sampler.next_2d(active_em_), active_em_)
    active_em = active_em_ & (ds_em.pdf != 0.0)

    with dr.resume_grad(when=not primal):
        if dr.hint(not primal, mode='scalar'):
            is_infinite = (mi.has_flag(ds_em.emitter.flags(), mi.EmitterFlags.Infinite) if direct is None
                           else mi.Bool(direct.emitter_infinite))
            # Mitsuba intersects ray_em here for textured area lights only (none: applicable())
            # and then selects the zero direction sample for every other lane.
            ds_em_diff = dr.zeros(mi.DirectionSample3f)
            ds_em_diff.d = dr.normalize(ds_em.p - si.p)
            ds_em_diff.d = dr.select(~is_infinite, ds_em_diff.d, ds_em.d)
            ds_em = dr.replace_grad(ds_em, ds_em_diff)
            # no surface emitter: Mitsuba's solid-angle-to-area Jacobian is 1 on every lane
            if direct is None:
                spec_em = scene.eval_emitter_direction(si, ds_em, active_em)
            else:
                spec_em = dr.select(active_em, direct.emitter.eval_direction(si, ds_em, active_em), 0.0)
            inv_ds_pdf = dr.select(ds_em.pdf != 0, dr.rcp(ds_em.pdf), 0)
            emitter_val = dr.replace_grad(emitter_val, spec_em * dr.detach(inv_ds_pdf))

        wo = si.to_local(ds_em.d)
        bsdf_val, bsdf_pdf = bsdf.eval_pdf(bsdf_ctx, si, wo, active_em)
        mis_em = dr.select(ds_em.delta, 1.0, mis_weight(ds_em.pdf, bsdf_pdf))
        L[active_em] += bsdf_val * emitter_val * mis_em

    # ---------------------- BSDF sampling ----------------------
    sample_bsdf, weight_bsdf = bsdf.sample(bsdf_ctx, si, sampler.next_1d(active_next),
                                           sampler.next_2d(active_next), active_next)
    active_bsdf = active_next & dr.any(mi.unpolarized_spectrum(weight_bsdf) != 0.0)
    delta_bsdf = mi.has_flag(sample_bsdf.sampled_type, mi.BSDFFlags.Delta)
    ray_bsdf = si.spawn_ray(si.to_world(sample_bsdf.wo))

    # Only escaping rays can reach an emitter: an occlusion test replaces the intersection,
    # and the escaped ray's interaction is the one Mitsuba builds for a miss.
    escaped = active_bsdf & ~scene.ray_test(ray_bsdf, active_bsdf)
    si_bsdf = dr.zeros(mi.SurfaceInteraction3f)
    si_bsdf.t = dr.inf
    si_bsdf.wi = -ray_bsdf.d
    si_bsdf.wavelengths = ray_bsdf.wavelengths
    si_bsdf.time = ray_bsdf.time

    with dr.resume_grad(when=not primal):
        if dr.hint(not primal, mode='scalar'):
            # a miss: Mitsuba's Jacobian is 1 and its direction is the ray's
            wo = si.to_local(ray_bsdf.d)
            bsdf_val, bsdf_pdf = bsdf.eval_pdf(bsdf_ctx, si, wo, active_bsdf)
            inv_bsdf_pdf = dr.select(bsdf_pdf != 0, dr.rcp(bsdf_pdf), 0)
            weight_bsdf = dr.replace_grad(weight_bsdf, bsdf_val * dr.detach(inv_bsdf_pdf))

        # by default through the emitter pointer as Mitsuba does (a virtual call): where the
        # emitter's parameters carry gradients, a direct call broadcasts them, and their adjoint
        # needs reductions of its own (the photometric fit; the rigs' lights have no gradients)
        ds_bsdf = mi.DirectionSample3f(scene, si=si_bsdf, ref=si)
        if direct is None:
            L_bsdf = si_bsdf.emitter(scene, escaped).eval(si_bsdf, escaped)
            pdf_emitter = scene.pdf_emitter_direction(ref=si, ds=ds_bsdf, active=escaped & ~delta_bsdf)
        else:
            L_bsdf = direct.env_eval(si_bsdf, escaped)
            pdf_emitter = direct.env_pdf(scene, si, ds_bsdf, escaped & ~delta_bsdf)
        mis_bsdf = dr.select(delta_bsdf, 1.0, mis_weight(sample_bsdf.pdf, pdf_emitter))
        L[escaped] += L_bsdf * weight_bsdf * mis_bsdf

    # ---------------------- Seed rays for projection ----------------------
    if project:
        raise NotImplementedError("escape-ray sampling does not make projection seed rays (sppi > 0)")
    return L, active, [], None


def _radiance_difference(self, scene, ss, curr_depth, sampler, wavelengths, active):
    """``DirectProjectiveIntegrator.sample_radiance_difference`` of Mitsuba 3.9 for ``curr_depth``
    0 with the foreground's surface interaction computed by a direct call to the scene's only mesh
    (:meth:`DirectTargets.surface_interaction`); the rest is that code, line for line. Other depths
    go to Mitsuba's."""
    import drjit as dr
    import mitsuba as mi

    direct = getattr(self, "escape_direct", None)
    if curr_depth != 0 or direct is None or direct.shape is None:
        return type(self).sample_radiance_difference(self, scene, ss, curr_depth, sampler, wavelengths, active)

    # background: the ray leaving the silhouette point away from the viewpoint
    ray_bg = ss.spawn_ray(wavelengths)
    radiance_bg, _, _, _ = self.sample(
        dr.ADMode.Primal, scene, sampler, ray_bg, curr_depth, None, None, active, False, None)

    # foreground: the surface at the silhouette point, shaded without a ray intersection
    pi_fg = dr.zeros(mi.PreliminaryIntersection3f)
    pi_fg.valid = active
    pi_fg.t = 1
    pi_fg.prim_index = ss.prim_index
    pi_fg.prim_uv = ss.uv
    pi_fg.shape = ss.shape
    dummy_ray = mi.Ray3f(ss.p - ss.d, ss.d)
    dummy_ray.wavelengths = wavelengths
    si_fg = direct.surface_interaction(pi_fg, dummy_ray, mi.RayFlags.All, active)

    # smooth normals can point away from the viewer near the silhouette: clamp to the visible side
    alpha = dr.dot(si_fg.sh_frame.n, ss.d)
    eps = dr.epsilon(alpha) * 100
    wrong_side = active & (alpha > -eps)
    new_sh_normal = dr.normalize(si_fg.sh_frame.n - (alpha + eps) * ss.d)
    si_fg.sh_frame[wrong_side] = mi.Frame3f(new_sh_normal)
    si_fg.wi[wrong_side] = si_fg.to_local(-ss.d)

    radiance_fg, _, _, _ = self.sample(
        dr.ADMode.Primal, scene, sampler, ray_bg, curr_depth, None, None, active, False, si_fg)

    radiance_diff = radiance_fg - radiance_bg
    active_diff = active & (dr.max(dr.abs(radiance_diff)) > 0)
    return radiance_diff, active_diff
