"""render.escape: direct_projective with occlusion-only BSDF rays gives Mitsuba's images and gradients."""

from pathlib import Path

import drjit as dr
import numpy as np
import pytest
import torch

from mi_lego.render import Renderer
from mi_lego.render.escape import applicable, direct_targets, patch_escape_rays

SCENES = Path(__file__).resolve().parents[2] / "scenes"


def _scene(emitters: dict, textured: bool = False, shared_bsdf: bool = False):
    """A lit sphere on a plane (occluded and escaping BSDF rays both occur); ``shared_bsdf``:
    both made of one BSDF object (what escape.direct_targets needs)."""
    import mitsuba as mi

    refl = ({"type": "checkerboard", "to_uv": mi.ScalarTransform4f().scale([4, 4, 1])} if textured
            else {"type": "rgb", "value": [0.6, 0.5, 0.4]})
    ball_bsdf = {"type": "diffuse", "reflectance": refl}
    floor_bsdf = {"type": "diffuse"}
    shared = {}
    if shared_bsdf:
        shared = {"mat": dict(ball_bsdf, id="mat")}
        ball_bsdf = floor_bsdf = {"type": "ref", "id": "mat"}
    return mi.load_dict({
        **shared,
        "type": "scene",
        "integrator": {"type": "direct_projective", "sppc": 4, "sppp": 4, "sppi": 0},
        "sensor": {"type": "perspective", "fov": 40,
                   "to_world": mi.ScalarTransform4f().look_at(origin=[0, 1.5, 4], target=[0, 0, 0], up=[0, 1, 0]),
                   "sampler": {"type": "independent", "sample_count": 4},
                   "film": {"type": "hdrfilm", "width": 40, "height": 32, "rfilter": {"type": "box"}}},
        "ball": {"type": "sphere", "radius": 0.7, "bsdf": ball_bsdf},
        "floor": {"type": "rectangle", "to_world": mi.ScalarTransform4f().translate([0, -0.7, 0]).rotate([1, 0, 0], -90)
                  .scale(3), "bsdf": floor_bsdf},
        **emitters,
    })


_AMBIENT = {"type": "constant", "radiance": {"type": "rgb", "value": [0.5, 0.6, 0.7]}, "sampling_weight": 0.0}
_SUN = {"type": "directional", "direction": [-0.3, -1, -0.4], "irradiance": {"type": "rgb", "value": [2.0, 1.8, 1.5]}}


def _envmap():
    import mitsuba as mi

    h, w = 16, 32
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    img = np.stack([0.2 + xx / w, 0.3 + yy / h, np.full_like(xx, 0.5)], -1).astype(np.float32)
    return {"type": "envmap", "bitmap": mi.Bitmap(img)}


@pytest.mark.parametrize("direct", [False, True], ids=["virtual calls", "direct calls"])
@pytest.mark.parametrize("lights", ["ambient+sun", "envmap+sun", "envmap (sampled)", "sun alone"])
def test_forward_bit_identical_to_mitsuba(lights, direct):
    """Same random numbers, same arithmetic on every lane that can reach an emitter: the primal
    image equals Mitsuba's bit for bit, also under a direction-dependent environment map
    (which checks the escaped ray's interaction) and when the environment is emitter-sampled;
    with ``direct``, BSDF and emitters called directly (one BSDF shared by both shapes; not
    possible when the environment is the sampled emitter)."""
    import mitsuba as mi

    em = {"ambient+sun": {"amb": _AMBIENT, "sun": _SUN},
          "envmap+sun": {"env": dict(_envmap(), sampling_weight=0.0), "sun": _SUN},
          "envmap (sampled)": {"env": _envmap()},
          "sun alone": {"sun": _SUN}}[lights]
    scene = _scene(em, textured=True, shared_bsdf=direct)
    stock = scene.integrator()
    fast = mi.load_dict({"type": "direct_projective", "sppc": 4, "sppp": 4, "sppi": 0})
    assert patch_escape_rays(fast, scene, direct=direct) and getattr(fast, "escape_rays", False)
    assert (fast.escape_direct is not None) == (direct and lights != "envmap (sampled)")
    for seed in (0, 5):
        a = np.array(mi.render(scene, integrator=stock, seed=seed))
        b = np.array(mi.render(scene, integrator=fast, seed=seed))
        assert a.std() > 0.02  # a real image: lit, shadowed, and background (black without an environment)
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("direct", [False, True], ids=["virtual calls", "direct calls"])
def test_gradients_equal_mitsuba_for_lights_and_albedo(direct):
    """render_backward of the patched integrator equals Mitsuba's (same seed) for both light
    radiances (the ambient one reaches the image through escaped BSDF rays only) and the
    albedo, to 1e-5 of the largest entry (2 threads reorder float atomics), with virtual and
    with direct calls. Vertex gradients: the renderer test below."""
    import mitsuba as mi

    scene = _scene({"amb": _AMBIENT, "sun": _SUN}, shared_bsdf=direct)
    params = mi.traverse(scene)
    keys = ["amb.radiance.value", "sun.irradiance.value", ("mat" if direct else "ball.bsdf") + ".reflectance.value"]
    stock = scene.integrator()
    fast = mi.load_dict({"type": "direct_projective", "sppc": 4, "sppp": 4, "sppi": 0})
    assert patch_escape_rays(fast, scene, direct=direct) and (fast.escape_direct is not None) == direct
    g_img = mi.TensorXf(np.random.default_rng(1).normal(size=(32, 40, 3)).astype(np.float32))
    out = []
    for integ in (stock, fast):
        for k in keys:
            dr.enable_grad(params[k])
        integ.render_backward(scene, params, g_img, seed=9)
        out.append([np.array(dr.grad(params[k])) for k in keys])
        for k in keys:
            dr.disable_grad(params[k])
    for a, b, k in zip(*out, keys):
        assert np.abs(a).max() > 0, k
        np.testing.assert_allclose(b, a, atol=1e-5 * np.abs(a).max(), err_msg=k)


def test_renderer_uses_it_same_images_and_vertex_gradients(narrow_face):
    """The training rig (jitter on, two meshes in a batch): images bit-identical with and
    without escape rays (and direct calls: one BSDF, one sampled emitter), vertex gradients
    through the fused backward equal to 1e-5 of the largest entry."""
    rs = [Renderer(SCENES / "lego_hierarchical.xml", narrow_face.faces, res=24, spp=2, sppc=2, sppp=1,
                   groups=narrow_face.vertex_groups, escape_rays=e) for e in (False, True)]
    assert not rs[0].escape_rays and rs[1].escape_rays and rs[1].escape_direct
    v0 = narrow_face.neutral[None].repeat(2, 1, 1)
    v0[1] *= 1.05
    imgs, grads = [], []
    for r in rs:
        v = v0.clone().requires_grad_(True)
        img = r(v, seed=4, jitter_seed=4)
        ((img - 0.5) ** 2).mean().backward()
        imgs.append(img.detach())
        grads.append(v.grad)
    assert torch.equal(imgs[0], imgs[1])
    g0, g1 = grads
    assert g0.abs().max() > 0
    assert (g1 - g0).abs().max() <= 1e-5 * g0.abs().max()


def test_not_applied_where_a_surface_emits():
    """An area light needs the BSDF ray's nearest hit: the integrator is left as it is."""
    import mitsuba as mi

    scene = _scene({"amb": _AMBIENT, "lamp": {"type": "rectangle", "to_world": mi.ScalarTransform4f().translate([0, 2, 0])
                                              .rotate([1, 0, 0], 90), "emitter": {"type": "area"}}})
    integ = scene.integrator()
    assert not applicable(integ, scene)
    assert not patch_escape_rays(integ, scene)
    assert "sample" not in vars(integ)
    # nor with indirect-visibility samples (they need the nearest hit as a seed ray), and a
    # non-projective integrator is never patched
    assert not applicable(mi.load_dict({"type": "direct_projective", "sppi": 4}), _scene({"amb": _AMBIENT, "sun": _SUN}))
    assert not applicable(mi.load_dict({"type": "direct"}), _scene({"amb": _AMBIENT, "sun": _SUN}))


def test_direct_calls_only_where_one_object_is_reachable():
    """Two BSDFs, or two emitters that emitter sampling can pick, keep the virtual calls."""
    two_suns = {"amb": _AMBIENT, "sun": _SUN, "sun2": dict(_SUN, direction=[0.4, -1, -0.2])}
    assert direct_targets(_scene({"amb": _AMBIENT, "sun": _SUN}, shared_bsdf=False)) is None
    assert direct_targets(_scene(two_suns, shared_bsdf=True)) is None
    t = direct_targets(_scene({"amb": _AMBIENT, "sun": _SUN}, shared_bsdf=True))
    assert t is not None and t.emitter.id() == "sun" and t.env.id() == "amb" and t.emitter_infinite
    # no environment: escaped rays see nothing
    t = direct_targets(_scene({"sun": _SUN}, shared_bsdf=True))
    assert t is not None and t.env is None


def test_mesh_called_directly_only_in_a_scene_of_one_mesh(narrow_face):
    """The surface interaction goes to the mesh by a direct call only when the scene's one shape
    is a mesh (the rigs); two shapes, or one sphere, keep Mitsuba's virtual call over the shapes."""
    import mitsuba as mi

    assert direct_targets(_scene({"amb": _AMBIENT, "sun": _SUN}, shared_bsdf=True)).shape is None
    ball = mi.load_dict({"type": "scene", "ball": {"type": "sphere"}, "amb": _AMBIENT, "sun": _SUN})
    assert direct_targets(ball).shape is None
    r = Renderer(SCENES / "single_front.xml", narrow_face.faces, res=8, spp=1)
    assert r.integrator.escape_direct.shape is not None and r.integrator.escape_direct.shape.id() == r.mesh.id()
    assert "sample_radiance_difference" in vars(r.integrator)
    # re-patched without direct calls, the silhouette term is Mitsuba's again
    assert patch_escape_rays(r.integrator, r.scene, direct=False)
    assert "sample_radiance_difference" not in vars(r.integrator)


def test_mesh_called_directly_same_images_gradients_and_silhouette_differences(narrow_face):
    """The training rig with the mesh called directly against the same renderer with the mesh
    reached through Mitsuba's virtual call (``DirectTargets.shape = None``): images bit-identical,
    vertex gradients (fused backward: camera rays, silhouette foreground and motion) equal to
    1e-5 of the largest entry; and the primary-silhouette radiance differences of
    :func:`escape._radiance_difference` equal to Mitsuba's on the same samples and random numbers
    (the foreground interaction needs ``pi.valid``: without it every lane is a miss)."""
    import mitsuba as mi

    r = Renderer(SCENES / "lego_hierarchical.xml", narrow_face.faces, res=24, spp=2, sppc=2, sppp=1,
                 groups=narrow_face.vertex_groups)
    direct = r.integrator.escape_direct
    mesh = direct.shape
    assert mesh is not None
    imgs, grads = [], []
    try:
        for shape in (mesh, None):
            direct.shape = shape
            v = narrow_face.neutral[None].clone().requires_grad_(True)
            img = r(v, seed=4, jitter_seed=4)
            ((img - 0.5) ** 2).mean().backward()
            imgs.append(img.detach())
            grads.append(v.grad)
    finally:
        direct.shape = mesh
    assert torch.equal(imgs[0], imgs[1])
    assert grads[1].abs().max() > 0
    assert (grads[0] - grads[1]).abs().max() <= 1e-5 * grads[1].abs().max()

    integ, scene, sensor = r.integrator, r.scene, r.sensors[0]
    integ.proj_detail.init_primarily_visible_silhouette(scene, sensor)
    sampler, _ = integ.prepare(sensor, 7, 4, [])
    center = sensor.world_transform() @ mi.Point3f(0)
    ss = integ.proj_detail.sample_primarily_visible_silhouette(scene, center, sampler.next_2d(), True)
    valid = ss.is_valid() & (ss.pdf > 0)
    wavelengths, _ = sensor.sample_wavelengths(dr.zeros(mi.SurfaceInteraction3f), 0, valid)
    twin = sampler.clone()
    ref, ref_mask = type(integ).sample_radiance_difference(integ, scene, ss, 0, sampler, wavelengths, valid)
    ours, our_mask = integ.sample_radiance_difference(scene, ss, 0, twin, wavelengths, valid)
    ref, ours = np.array(ref), np.array(ours)
    assert np.count_nonzero(np.any(ref != 0, axis=0)) > 100
    np.testing.assert_array_equal(ours, ref)
    np.testing.assert_array_equal(np.array(our_mask), np.array(ref_mask))
