"""Backward pass of Mitsuba's projective integrators without evaluating the unused primal image.

``PSIntegrator.render_backward`` (Mitsuba 3.9) builds the AD-attached image with
``render_ad`` -- the primary-silhouette term and the continuous term, each splatted into a
film block and developed -- then sets the image's gradient and traverses. The splats are
side effects, so the primal values of both terms are evaluated in kernels of their own
before the traversal; the traversal's adjoint kernels then recompute every one of those
values. On the 10-view rig at 224 px that is 45 % of the backward pass spent on an image
nobody reads (docs/render.md has the kernel table).

:func:`render_backward_fused` computes the same gradients with no primal kernels: the film's
adjoint (the gradient of the developed image with respect to each sample's splatted value)
is obtained by splatting a zero-valued, gradient-enabled stand-in through the very same
block / develop code -- cheap, and exact for any reconstruction filter -- and is then set
as the gradient of each sample's (still unevaluated) value before one traversal. Sample
positions, masks and random numbers are those of ``render_backward``, drawn in the same
order from the same seeds -- except that by default (``compact=True``) the primary-silhouette
term shades only its visible samples, in pixel-tile order (:data:`SORT_TILE`), with random
numbers of their own (same distribution).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

#: Mitsuba versions whose ``PSIntegrator.render_ad`` this module mirrors (checked by
#: tests/render/test_adjoint.py against ``render_backward``); others use ``render_backward``.
TESTED_MITSUBA = ("3.9.",)
_warned = False


def fusable(integrator) -> bool:
    """True when :func:`render_backward_fused` reproduces ``integrator.render_backward``:
    a projective integrator (``PSIntegrator``) without radiative backpropagation, without
    indirect-visibility samples (``sppi = 0``) and without AOVs, on a tested Mitsuba."""
    import mitsuba as mi

    global _warned
    if not mi.__version__.startswith(TESTED_MITSUBA):
        if not _warned:
            _warned = True
            warnings.warn(f"mi_lego.render.adjoint mirrors Mitsuba {', '.join(TESTED_MITSUBA)}x; on Mitsuba "
                          f"{mi.__version__} the renderer uses Mitsuba's own render_backward (slower, same "
                          "gradients)", RuntimeWarning, stacklevel=2)
        return False
    # By class name: Mitsuba's Python integrators are importable under two module paths
    # (mitsuba.ad... and mitsuba.python.ad...), which give distinct class objects.
    names = {c.__name__ for c in type(integrator).__mro__}
    return ("PSIntegrator" in names and not integrator.radiative_backprop
            and int(getattr(integrator, "sppi", 1)) == 0 and not integrator.aov_names())


def _film_adjoint(film, splat, grad_in, n: int, spectrum_type):
    """Gradient of the developed ``film`` image w.r.t. each of ``n`` splatted values.

    ``splat(block, value)`` must put ``value`` (``spectrum_type`` of width ``n``) into
    ``block`` exactly as the real pass does; ``grad_in``: mi.TensorXf (H, W, C), the
    image's gradient. Returns ``spectrum_type`` of width n (evaluated)."""
    import drjit as dr

    x = dr.zeros(spectrum_type, n)
    dr.enable_grad(x)
    block = splat(x)
    film.put_block(block)
    img = film.develop()
    dr.set_grad(img, grad_in)
    dr.enqueue(dr.ADMode.Backward, img)
    dr.traverse(dr.ADMode.Backward)
    g = dr.grad(x)
    dr.disable_grad(x)
    dr.eval(g)
    return g


def _box_film_adjoint(film, grad_in, spp: int, spectrum_type):
    """:func:`_film_adjoint` of the continuous term's splat for a box-filtered RGB film, in closed
    form; None where that does not apply (then use :func:`_film_adjoint`).

    ``sample_rays`` puts sample ``k`` at the integer position of pixel ``k // spp`` when the film's
    filter is a box, and every sample is splatted with weight 1, so each developed pixel is the sum
    of its ``spp`` values over their weight sum ``spp``: the gradient of sample ``k`` is
    ``grad_in[k // spp] / spp``, read with one gather instead of a block, a develop and their
    traversal (three of a view's backward kernels and their tracing). Same values as
    :func:`_film_adjoint` (``tests/render/test_adjoint.py``)."""
    import drjit as dr
    import mitsuba as mi

    if not (mi.is_rgb and film.rfilter().is_box_filter() and spectrum_type is mi.Color3f):
        return None
    h, w = int(film.crop_size()[1]), int(film.crop_size()[0])
    if tuple(grad_in.shape) != (h, w, 3):
        return None
    pix = dr.arange(mi.UInt32, h * w * int(spp)) // int(spp)
    return dr.gather(mi.Color3f, grad_in.array, pix) * dr.rcp(mi.Float(int(spp)))


def _box_silhouette_adjoint(film, grad_in, uv, valid, spectrum_type):
    """:func:`_film_adjoint` of the primary-silhouette term's splat for a box-filtered RGB film,
    in closed form; None where that does not apply (then use :func:`_film_adjoint`).

    The term splats each sample at its film position ``uv`` (mi.Point2f, pixels) into a block
    with normalised filter weights, and the box filter gives the whole weight to pixel
    ``floor(uv)`` (also for positions exactly on a pixel edge); positions outside the image
    land in the border, which the develop crops. So the gradient of sample ``k`` is
    ``grad_in[floor(uv_k)]`` inside the image and ``valid``, else 0: one gather instead of a
    block, a develop and their traversal (whose develop adjoint alone is a 150,528-wide
    kernel per view at 224 px). Same values as :func:`_film_adjoint`
    (``tests/render/test_adjoint.py``). A film with a crop window falls back."""
    import drjit as dr
    import mitsuba as mi

    if not (mi.is_rgb and film.rfilter().is_box_filter() and spectrum_type is mi.Color3f):
        return None
    size, crop = film.size(), film.crop_size()
    if tuple(film.crop_offset()) != (0, 0) or tuple(crop) != tuple(size):
        return None
    h, w = int(crop[1]), int(crop[0])
    if tuple(grad_in.shape) != (h, w, 3):
        return None
    ix, iy = mi.Int32(dr.floor(uv.x)), mi.Int32(dr.floor(uv.y))
    inside = valid & (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
    return dr.gather(mi.Color3f, grad_in.array, mi.UInt32(iy * w + ix), inside)


#: Both terms' film adjoints in closed form for box-filtered RGB films (:func:`_box_film_adjoint`,
#: :func:`_box_silhouette_adjoint`); False: always through the film's own splat and develop.
BOX_ADJOINT = True

#: Kept silhouette samples are shaded in the order of the 8 x 8 pixel tile they land in (None:
#: in sampling order). Their edge points are drawn at random over the whole silhouette, so in
#: sampling order the SIMD packets of rays traced together point all over the image.
SORT_TILE: int | None = 8


def _tile_key(uv, film_size, tile: int):
    """Sort key (mi.UInt32) of film positions ``uv`` (mi.Point2f, pixels): ``tile`` x ``tile``
    pixel tiles in raster order, raster order within a tile."""
    import drjit as dr
    import mitsuba as mi

    w, h = int(film_size[0]), int(film_size[1])
    x = mi.UInt32(dr.clip(uv.x, 0, w))
    y = mi.UInt32(dr.clip(uv.y, 0, h))
    tiles_x = (w + 1) // tile + 1
    return ((y // tile) * tiles_x + x // tile) * (tile * tile) + (y % tile) * tile + x % tile


def _dense(idx):
    """(idx, live, n) for compressed indices ``idx`` (mi.UInt32, width n >= 1), made opaque.

    Dr.Jit compiles width-1 arrays as scalars, i.e. into kernels of their own (a recompile
    mid-training); a single index is therefore padded with an inactive copy (``live`` False)."""
    import drjit as dr
    import mitsuba as mi

    n = dr.width(idx)
    if n == 1:
        i0 = int(idx[0])
        idx, live, n = mi.UInt32(i0, i0), mi.Bool(True, False), 2
    else:
        live = dr.full(mi.Bool, True, n)
    # in memory in both cases, so that both run the same (cached) kernels
    dr.make_opaque(idx, live)
    return idx, live, n


def _visible_silhouette(scene, sensor, sensor_center, ss, valid, seed: int):
    """The silhouette samples of ``ss`` (mi.SilhouetteSample3f, width n) that can contribute:
    valid, inside ``sensor``'s frustum, and not occluded from ``sensor_center`` -- the two
    tests ``ProjectiveDetail.eval_primary_silhouette_radiance_difference`` applies before it
    shades, done here on every sample and once. With :data:`SORT_TILE`, the samples in the
    frustum are put in tile order (:func:`_tile_key`) before the visibility rays are traced,
    and stay in it. Returns (the kept samples gathered into a dense array, an independent
    sampler of that width seeded with ``seed``, the mask of real (not padding) entries), or
    (None, None, None) when none is kept."""
    import drjit as dr
    import mitsuba as mi

    it = dr.zeros(mi.Interaction3f)
    it.p = ss.p
    ds, _ = sensor.sample_direction(it, mi.Point2f(0), valid)
    keep = valid & (ds.pdf != 0)
    order = None  # kept samples -> their index in ``ss`` (None: the same positions)
    if SORT_TILE:
        dr.eval(ss, keep, ds.uv)  # one kernel: the sampling and the frustum test
        idx = dr.compress(keep)
        if dr.width(idx) == 0:
            return None, None, None
        if dr.width(idx) > 1:
            # a stable sort in Dr.Jit (deterministic, and no host round trip: an index array
            # made from numpy memory would specialise kernels on its alignment)
            key = _tile_key(dr.gather(mi.Point2f, ds.uv, idx), sensor.film().crop_size(), SORT_TILE)
            idx = dr.gather(mi.UInt32, idx, dr.argsort(key))
        order, keep, n = _dense(idx)
        # only what spawn_ray reads (p, n, d, offset), so that the visibility kernel neither
        # gathers nor writes the other fields; the kept samples are gathered once, below
        vis = dr.zeros(mi.SilhouetteSample3f, n)
        vis.p = dr.gather(mi.Point3f, ss.p, order)
        vis.n = dr.gather(mi.Normal3f, ss.n, order)
        vis.d = -dr.gather(mi.Vector3f, ss.d, order)
        vis.offset = dr.gather(mi.Float, ss.offset, order)
        # sorted by pixel tile and all aimed at the camera: coherent rays (Embree's hint)
        coherent = mi.Bool(True)
    else:
        vis = mi.SilhouetteSample3f(ss)
        vis.d = -vis.d
        coherent = mi.Bool(False)
    ray = vis.spawn_ray()
    ray.maxt = dr.norm(sensor_center - ray.o) * (1 - mi.math.ShadowEpsilon)
    keep &= ~scene.ray_test(ray, coherent, keep)
    if order is None:
        dr.eval(ss, keep)  # the sampling, the frustum and the visibility test in one kernel
    else:
        dr.eval(keep)  # the visibility test
    idx = dr.compress(keep)
    if dr.width(idx) == 0:
        return None, None, None
    if order is not None:
        idx = dr.gather(mi.UInt32, order, idx)
    idx, live, n = _dense(idx)
    ss = dr.gather(mi.SilhouetteSample3f, ss, idx)
    sampler = sensor.sampler().clone()
    sampler.set_sample_count(1)
    sampler.set_samples_per_wavefront(1)
    sampler.seed(seed & 0xFFFFFFFF, n)
    return ss, sampler, live


@dataclass(slots=True)
class BackwardPlan:
    """What :func:`prepare_backward` leaves for :func:`finish_backward`: one view's sampled (and,
    with ``compact``, compacted) primary-silhouette samples and its samplers. Holds Dr.Jit arrays
    of the scene as it was when prepared: finish before the geometry or the camera changes."""

    integrator: Any
    scene: Any
    sensor: Any
    seed: int
    spp: int
    compact: bool
    stock: bool = False  #: not fusable: finish_backward calls the integrator's render_backward
    sppc: int = 0
    silhouette: bool = False  #: a primary-silhouette term with samples in view
    ss: Any = None  #: mi.SilhouetteSample3f, the (kept) samples
    sampler: Any = None
    valid: Any = None  #: mi.Bool, the samples' mask
    spp_p: int = 0


def prepare_backward(integrator, scene, sensor, seed: int, spp: int = 0, compact: bool = True) -> BackwardPlan:
    """First half of :func:`render_backward_fused`: sample the primary silhouette (and, with
    ``compact``, keep the visible samples). Its array sizes depend on the data, so it waits for
    every kernel queued before it (``dr.compress``); doing it for all views before any view's
    :func:`finish_backward` lets the adjoint kernels, which wait for nothing, run while the next
    view is traced (``Renderer`` does; ``docs/render.md``). Arguments as for
    :func:`render_backward_fused`."""
    import drjit as dr
    import mitsuba as mi

    integ = integrator
    film = sensor.film()
    plan = BackwardPlan(integrator=integ, scene=scene, sensor=sensor, seed=seed, spp=spp, compact=compact)
    if not fusable(integ) or mi.has_flag(film.flags(), mi.FilmFlags.Alpha) \
            or mi.has_flag(film.flags(), mi.FilmFlags.Special):
        plan.stock = True
        return plan
    sampler_spp = sensor.sampler().sample_count()
    plan.sppc = integ.override_spp(integ.sppc, spp, sampler_spp)
    sppp = integ.override_spp(integ.sppp, spp, sampler_spp)

    # -- primarily visible silhouettes (PSIntegrator.render_primarily_visible_silhouette) --
    # no silhouette shape with a differentiable parameter (e.g. only the texture needs a gradient):
    # the boundary term is exactly zero, so skip its sampling and its five rays per sample
    if not (sppp > 0 and any(s.parameters_grad_enabled() for s in scene.silhouette_shapes())):
        return plan
    with dr.suspend_grad():
        integ.proj_detail.init_primarily_visible_silhouette(scene, sensor)
    sampler, plan.spp_p = integ.prepare(sensor, 0xffffffff ^ seed, sppp, [])
    with dr.suspend_grad():
        sensor_center = sensor.world_transform() @ mi.Point3f(0)
        ss = integ.proj_detail.sample_primarily_visible_silhouette(
            scene, sensor_center, sampler.next_2d(), True)
        valid = ss.is_valid() & (ss.pdf > 0)
        if compact:
            ss, sampler, live = _visible_silhouette(scene, sensor, sensor_center, ss, valid,
                                                    0x9E3779B9 ^ seed)
            if ss is None:  # none in view: the term is zero
                return plan
            valid = live & ss.is_valid() & (ss.pdf > 0)
    plan.silhouette, plan.ss, plan.sampler, plan.valid = True, ss, sampler, valid
    return plan


def finish_backward(plan: BackwardPlan, params, grad_in) -> None:
    """Second half of :func:`render_backward_fused`: the primary-silhouette term of the samples
    ``plan`` holds and the continuous term, their adjoints queued without waiting for them.
    ``params``, ``grad_in``: as for :func:`render_backward_fused`."""
    import drjit as dr
    import mitsuba as mi

    integ, scene, sensor, film = plan.integrator, plan.scene, plan.sensor, plan.sensor.film()
    if plan.stock:
        integ.render_backward(scene, params, grad_in, sensor=sensor, seed=plan.seed, spp=plan.spp)
        return
    if plan.silhouette:
        ss, sampler, valid, spp_p = plan.ss, plan.sampler, plan.valid, plan.spp_p
        with dr.suspend_grad():
            J = integ.proj_detail.sensor_jacobian(sensor, ss)
            if plan.compact:
                # eval_primary_silhouette_radiance_difference without its visibility and
                # frustum tests, which _visible_silhouette already applied
                wavelengths, w_wl = sensor.sample_wavelengths(
                    dr.zeros(mi.SurfaceInteraction3f), sampler.next_1d() if mi.is_spectral else 0, valid)
                dL, _ = integ.sample_radiance_difference(scene, ss, 0, sampler, wavelengths, valid)
                dL = dL * w_wl
            else:
                dL, wavelengths = integ.proj_detail.eval_primary_silhouette_radiance_difference(
                    scene, sampler, ss, sensor, active=valid)
            active = valid & dr.any(dL != 0)
        si = dr.zeros(mi.SurfaceInteraction3f)
        si.p, si.prim_index, si.uv = ss.p, ss.prim_index, ss.uv
        direct = getattr(integ, "escape_direct", None)  # the only mesh called directly, no virtual call
        motion = dr.dot(ss.shape.differential_motion(dr.detach(si), active) if direct is None
                        else direct.differential_motion(ss, dr.detach(si), active), ss.n)
        value = dL * motion * dr.rcp(ss.pdf) * J * dr.rcp(mi.ScalarFloat(spp_p))
        with dr.suspend_grad():
            it = dr.zeros(mi.Interaction3f)
            it.p = ss.p
            sensor_ds, _ = sensor.sample_direction(it, mi.Point2f(0))
            uv = sensor_ds.uv

        def splat_sil(x):
            film.prepare([])
            block = film.create_block(normalize=True)
            block.set_coalesce(block.coalesce() and spp_p >= 4)
            # ``valid`` instead of ``active``: the cheap part of the mask; the rest
            # (dL != 0) is applied below, inside the adjoint kernel that computes dL anyway.
            block.put(pos=uv, wavelengths=wavelengths, value=x, weight=0, alpha=1, active=valid)
            return block

        w = _box_silhouette_adjoint(film, grad_in, uv, valid, type(value)) if BOX_ADJOINT else None
        if w is None:
            w = _film_adjoint(film, splat_sil, grad_in, dr.width(uv), type(value))
        dr.set_grad(value, dr.select(active, w, 0))
        dr.enqueue(dr.ADMode.Backward, value)
        dr.traverse(dr.ADMode.Backward)

    # -- continuous derivative (PSIntegrator.render_ad, non-RB branch) --
    sppc = plan.sppc
    if sppc > 0:
        with dr.suspend_grad():
            sampler, _ = integ.prepare(sensor, plan.seed, sppc, [])
            ray, weight, pos = integ.sample_rays(scene, sensor, sampler)
            L, _, _, _ = integ.sample(mode=dr.ADMode.Backward, scene=scene, sampler=sampler,
                                            ray=ray, depth=0, δL=None, state_in=None,
                                            active=mi.Bool(True), project=False, si_shade=None)
        value = L * weight

        def splat_cont(x):
            block = film.create_block()
            block.set_coalesce(block.coalesce() and sppc >= 4)
            # alpha is only read by films with an alpha channel (handled by the stock path
            # above); weight 1 as in render_ad.
            type(integ)._splat_to_block(block, film, pos, value=x, weight=1.0, alpha=mi.Float(1),
                                         aovs=[], wavelengths=ray.wavelengths)
            return block

        w = _box_film_adjoint(film, grad_in, sppc, type(value)) if BOX_ADJOINT else None
        if w is None or dr.width(w) != dr.width(pos):
            w = _film_adjoint(film, splat_cont, grad_in, dr.width(pos), type(value))
        dr.set_grad(value, w)
        dr.enqueue(dr.ADMode.Backward, value)
        dr.traverse(dr.ADMode.Backward)
    dr.eval()


def render_backward_fused(integrator, scene, params, grad_in, sensor, seed: int, spp: int = 0,
                          compact: bool = True) -> None:
    """Same effect as ``integrator.render_backward(scene, params, grad_in, sensor, seed, spp)``
    (gradients accumulated into the scene's AD-enabled parameters); differs only in float
    summation order (with ``compact=False``; see below). Integrators or films where
    :func:`fusable` does not hold go through ``render_backward`` itself.

    ``params``: ``mi.traverse(scene)`` (only the fallback reads it); ``grad_in``: mi.TensorXf
    (H, W, 3), d(loss)/d(image); ``seed``: the gradient pass's sampler seed; ``spp``: 0 to use
    the integrator's ``sppc`` / ``sppp``.

    ``compact``: evaluate the primary-silhouette radiance difference only for the silhouette
    samples that lie in the view frustum and are visible from the camera (see
    :func:`_visible_silhouette`). The others contribute exactly zero; they are 60 % of the
    samples in a whole-face view and 97 % in a close-up, and each costs five rays. The kept
    samples draw their shading random numbers from a sampler of their own, so the gradient
    equals Mitsuba's in distribution, not bit for bit; ``compact=False`` reproduces
    ``render_backward``'s random numbers.

    The same as :func:`prepare_backward` followed by :func:`finish_backward`; for several views,
    prepare all of them first."""
    finish_backward(prepare_backward(integrator, scene, sensor, seed, spp, compact), params, grad_in)
