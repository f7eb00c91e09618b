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


def patch_escape_rays(integrator, scene) -> bool:
    """Make ``integrator`` (``direct_projective``) trace its BSDF rays with ``ray_test`` when
    :func:`applicable` holds for ``scene``. Returns whether it patched; changes nothing otherwise."""
    if not applicable(integrator, scene):
        return False
    integrator.sample = types.MethodType(_sample, integrator)
    integrator.escape_rays = True
    return True


def _sample(self, mode, scene, sampler, ray, depth, δL, state_in, active, project=False,
            si_shade=None, **kwargs):
    """``DirectProjectiveIntegrator.sample`` of Mitsuba 3.9 with the two changes of the module
    docstring; the rest is that code, kept line for line so that it can be compared."""
    import drjit as dr
    import mitsuba as mi
    from mitsuba.ad.integrators.common import mis_weight

    del depth, δL, state_in, kwargs
    primal = mode == dr.ADMode.Primal
    ignore_ray = si_shade is not None
    bsdf_ctx = mi.BSDFContext()
    L = mi.Spectrum(0)

    # ---------------------- Direct emission ----------------------
    if ignore_ray:
        si = si_shade
    else:
        with dr.resume_grad(when=not primal):
            si = scene.ray_intersect(ray, ray_flags=mi.RayFlags.All, coherent=True, active=active)
    if not self.hide_emitters:
        with dr.resume_grad(when=not primal):
            L += si.emitter(scene).eval(si, active)
    active_next = active & si.is_valid() & (self.max_depth > 1)
    bsdf = si.bsdf(ray)

    # ---------------------- Emitter sampling ----------------------
    active_em_ = active_next & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
    ds_em, emitter_val = scene.sample_emitter_direction(
        si, sampler.next_2d(active_em_), test_visibility=True, active=active_em_)
    active_em = active_em_ & (ds_em.pdf != 0.0)

    with dr.resume_grad(when=not primal):
        if dr.hint(not primal, mode='scalar'):
            is_infinite = mi.has_flag(ds_em.emitter.flags(), mi.EmitterFlags.Infinite)
            # Mitsuba intersects ray_em here for textured area lights only (none: applicable())
            # and then selects the zero direction sample for every other lane.
            ds_em_diff = dr.zeros(mi.DirectionSample3f)
            ds_em_diff.d = dr.normalize(ds_em.p - si.p)
            ds_em_diff.d = dr.select(~is_infinite, ds_em_diff.d, ds_em.d)
            ds_em = dr.replace_grad(ds_em, ds_em_diff)
            # no surface emitter: Mitsuba's solid-angle-to-area Jacobian is 1 on every lane
            spec_em = scene.eval_emitter_direction(si, ds_em, active_em)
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

        # through the emitter pointer as Mitsuba does (a virtual call): a direct call would
        # broadcast the emitter's parameters, and their adjoint would need reductions of its own
        L_bsdf = si_bsdf.emitter(scene, escaped).eval(si_bsdf, escaped)
        ds_bsdf = mi.DirectionSample3f(scene, si=si_bsdf, ref=si)
        pdf_emitter = scene.pdf_emitter_direction(ref=si, ds=ds_bsdf, active=escaped & ~delta_bsdf)
        mis_bsdf = dr.select(delta_bsdf, 1.0, mis_weight(sample_bsdf.pdf, pdf_emitter))
        L[escaped] += L_bsdf * weight_bsdf * mis_bsdf

    # ---------------------- Seed rays for projection ----------------------
    if project:
        raise NotImplementedError("escape-ray sampling does not make projection seed rays (sppi > 0)")
    return L, active, [], None
