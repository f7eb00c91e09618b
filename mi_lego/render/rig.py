"""Camera rigs: Mitsuba XML scenes with named perspective sensors, plus the geometry that
places them on a given mesh (landmark-following close-ups, seeded jitter).

A rig file is an ordinary Mitsuba 3 scene (``scenes/*.xml``). Besides what Mitsuba reads,
:func:`read_rig` takes from it, with the standard library's XML parser:

- every ``<sensor type="perspective" id=...>`` with its ``fov`` and ``<lookat>``
  (origin, target, up) -- the camera as drawn for the neutral face;
- ``<default>`` entries (ignored by Mitsuba unless referenced):
  ``aim_<sensor id>`` (vertex group the sensor follows), ``jitter_azimuth``,
  ``jitter_elevation``, ``jitter_light`` (U(-a, a) radians), ``rig_light`` (emitter id),
  ``rig_mesh`` (placeholder shape id), ``rig_bbox_min`` / ``rig_bbox_max``.

All positions are in the normalised frame of ``docs/conventions.md`` (y up, face toward
+z). Placement math is numpy float64 and independent of Mitsuba.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..resources import scenes_dir
from .errors import RenderError


@dataclass(frozen=True)
class View:
    """One named camera of a rig, as written in the XML (neutral-face placement).

    ``origin``, ``target``, ``up``: float64 (3,), normalised frame. ``fov``: degrees along x.
    ``aim``: vertex-group name the camera follows, or None (fixed in the frame).
    """

    id: str
    fov: float
    origin: np.ndarray
    target: np.ndarray
    up: np.ndarray
    aim: str | None = None

    @property
    def distance(self) -> float:
        """Camera-to-target distance (normalised units)."""
        return float(np.linalg.norm(self.origin - self.target))


@dataclass(frozen=True)
class Rig:
    """The camera rig of one scene file. See the module docstring for the XML fields."""

    path: Path
    views: tuple[View, ...]
    mesh_id: str = "face"
    light_id: str | None = "key"
    jitter_azimuth: float = 0.0
    jitter_elevation: float = 0.0
    jitter_light: float = 0.0
    bbox_min: np.ndarray = field(default_factory=lambda: -np.ones(3))
    bbox_max: np.ndarray = field(default_factory=lambda: np.ones(3))
    integrator: str = "path"

    @property
    def view_ids(self) -> tuple[str, ...]:
        return tuple(v.id for v in self.views)

    @property
    def has_jitter(self) -> bool:
        return max(self.jitter_azimuth, self.jitter_elevation, self.jitter_light) > 0


def _vec(text: str | None, what: str, path: Path) -> np.ndarray:
    try:
        v = np.array([float(x) for x in str(text).replace(",", " ").split()], dtype=np.float64)
    except ValueError:
        v = np.zeros(0)
    if v.shape != (3,) or not np.isfinite(v).all():
        raise RenderError(f"{path}: {what} must be three numbers, got {text!r}")
    return v


#: The project's own rigs (:func:`mi_lego.resources.scenes_dir`).
SCENES_DIR = scenes_dir()


def resolve_rig_path(path: str | Path) -> Path:
    """A rig file: the path as given, else the project's ``scenes/`` folder
    (``"eval"``, ``"eval.xml"`` and ``"scenes/eval.xml"`` all name ``scenes/eval.xml``
    from any working directory). Raises :class:`RenderError` if neither exists."""
    p = Path(path)
    if p.is_file():
        return p
    if not p.is_absolute():
        name = p.name if p.suffix else p.name + ".xml"
        if (SCENES_DIR / name).is_file():
            return SCENES_DIR / name
    raise RenderError(f"{p}: rig file not found (rigs shipped with mi-lego: "
                      f"{', '.join(sorted(q.stem for q in SCENES_DIR.glob('*.xml')))})")


def read_rig(path: str | Path) -> Rig:
    """Parse the rig information of a Mitsuba scene file; raises :class:`RenderError`.

    Errors: file missing or not XML, no perspective sensor, a sensor without ``id`` or
    without ``<lookat>``, duplicate ids, malformed numbers.
    """
    path = resolve_rig_path(path)
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise RenderError(f"{path}: not a parsable XML scene ({e})") from None
    if root.tag != "scene":
        raise RenderError(f"{path}: the root element is <{root.tag}>, a Mitsuba scene needs <scene>")
    defaults = {d.get("name"): d.get("value") for d in root.findall("default")}
    views: list[View] = []
    for s in root.findall("sensor"):
        sid = s.get("id")
        if s.get("type") != "perspective":
            raise RenderError(f"{path}: sensor {sid!r} is of type {s.get('type')!r}; rigs use 'perspective' sensors")
        if not sid:
            raise RenderError(f"{path}: every sensor needs an id (views are named by it)")
        fov_el = next((e for e in s.findall("float") if e.get("name") == "fov"), None)
        fov = float(fov_el.get("value")) if fov_el is not None else 45.0
        if s.find("string[@name='fov_axis']") is not None and s.find("string[@name='fov_axis']").get("value") != "x":
            raise RenderError(f"{path}: sensor {sid!r}: use fov_axis 'x' (square films; fov is along x)")
        look = s.find("transform[@name='to_world']/lookat")
        if look is None:
            raise RenderError(f"{path}: sensor {sid!r} needs <transform name=\"to_world\"><lookat .../></transform> "
                              "(the rig places cameras from their lookat target)")
        views.append(View(sid, fov, _vec(look.get("origin"), f"sensor {sid!r} origin", path),
                          _vec(look.get("target"), f"sensor {sid!r} target", path),
                          _vec(look.get("up", "0 1 0"), f"sensor {sid!r} up", path),
                          defaults.get(f"aim_{sid}")))
    if not views:
        raise RenderError(f"{path}: the scene has no <sensor type=\"perspective\"> (a rig needs at least one view)")
    ids = [v.id for v in views]
    if len(set(ids)) != len(ids):
        raise RenderError(f"{path}: duplicate sensor ids {sorted({i for i in ids if ids.count(i) > 1})}")

    def num(name: str, default: float) -> float:
        try:
            x = float(defaults.get(name, default))
        except ValueError:
            raise RenderError(f"{path}: <default name={name!r}> must be a number") from None
        if not math.isfinite(x) or x < 0:
            raise RenderError(f"{path}: <default name={name!r}> must be a finite number >= 0")
        return x

    integ = root.find("integrator")
    return Rig(path=path, views=tuple(views), integrator=integ.get("type", "path") if integ is not None else "path",
               mesh_id=defaults.get("rig_mesh", "face"),
               light_id=defaults.get("rig_light") or None,
               jitter_azimuth=num("jitter_azimuth", 0), jitter_elevation=num("jitter_elevation", 0),
               jitter_light=num("jitter_light", 0),
               bbox_min=_vec(defaults.get("rig_bbox_min", "-1 -1 -1"), "rig_bbox_min", path),
               bbox_max=_vec(defaults.get("rig_bbox_max", "1 1 1"), "rig_bbox_max", path))


# -- placement -------------------------------------------------------------------------

def _rotate(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation of vector ``v`` about ``axis`` (normalised here) by ``angle`` radians (scipy's ``Rotation``)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.asarray(axis, np.float64) / np.linalg.norm(axis) * angle).apply(v)


def orbit(offset: np.ndarray, up: np.ndarray, azimuth: float, elevation: float) -> np.ndarray:
    """Turn a target->camera ``offset`` (3,) by ``azimuth`` about ``up``, then by ``elevation``
    (radians, positive = camera moves up) about the horizontal axis. Length is kept."""
    o = _rotate(offset, up, azimuth)
    side = np.cross(up, o)
    if np.linalg.norm(side) < 1e-9:  # looking straight along up: elevation is undefined
        return o
    return _rotate(o, side / np.linalg.norm(side), -elevation)


@dataclass(frozen=True)
class Jitter:
    """Per-call random offsets (radians): ``cams`` float64 (n_views, 2) azimuth/elevation,
    ``light`` float64 (2,) azimuth/elevation. Shared by every mesh of a batch so that paired
    renders (M_S, M_T) see the same cameras."""

    cams: np.ndarray
    light: np.ndarray

    @staticmethod
    def none(n_views: int) -> "Jitter":
        return Jitter(np.zeros((n_views, 2)), np.zeros(2))


def draw_jitter(rig: Rig, seed: int | None) -> Jitter:
    """Seeded training-time jitter for ``rig``; ``seed=None`` (or a rig without jitter) gives none.

    Azimuth ~ U(-jitter_azimuth, +), elevation ~ U(-jitter_elevation, +) per view; the light's
    azimuth and elevation ~ U(-jitter_light, +). numpy ``default_rng(seed)``: same seed, same jitter.
    """
    n = len(rig.views)
    if seed is None or not rig.has_jitter:
        return Jitter.none(n)
    rng = np.random.default_rng(int(seed))
    u = rng.uniform(-1.0, 1.0, size=(n + 1, 2))
    cams = u[:n] * np.array([rig.jitter_azimuth, rig.jitter_elevation])
    return Jitter(cams, u[n] * rig.jitter_light)


def group_targets(verts: np.ndarray, groups: dict[str, np.ndarray] | None, rig: Rig) -> dict[str, np.ndarray]:
    """Centroid (3,) of each vertex group that a view of ``rig`` aims at.

    ``verts``: float (V, 3), normalised frame. ``groups``: name -> int vertex indices
    (e.g. ``FaceModel.vertex_groups``), or None for a mesh of another topology: then each
    aimed view's XML target is mapped from the rig's bounding box (``rig_bbox_*``) to the
    mesh's own axis-aligned bounding box.
    """
    out: dict[str, np.ndarray] = {}
    lo, hi = verts.min(axis=0).astype(np.float64), verts.max(axis=0).astype(np.float64)
    for v in rig.views:
        if v.aim is None or v.aim in out:
            continue
        if groups is not None and v.aim in groups and len(groups[v.aim]):
            out[v.aim] = verts[np.asarray(groups[v.aim])].astype(np.float64).mean(axis=0)
        else:
            rel = (v.target - rig.bbox_min) / np.maximum(rig.bbox_max - rig.bbox_min, 1e-12)
            out[v.aim] = lo + rel * (hi - lo)
    return out


def place_view(view: View, jitter_az_el: np.ndarray, targets: dict[str, np.ndarray]):
    """Camera (origin, target, up), float64 (3,) each, for ``view`` on a mesh.

    The camera keeps its XML distance and direction to its target; an aimed view's target
    moves to the mesh's group centroid (``targets``); jitter orbits the camera about it.
    """
    target = targets.get(view.aim, view.target) if view.aim else view.target
    offset = orbit(view.origin - view.target, view.up, float(jitter_az_el[0]), float(jitter_az_el[1]))
    return target + offset, target, view.up


def light_direction(base_dir: np.ndarray, jitter_az_el: np.ndarray) -> np.ndarray:
    """Jittered direction (3,) of a directional light whose XML direction is ``base_dir``."""
    up = np.array([0.0, 1.0, 0.0])
    return orbit(base_dir, up, float(jitter_az_el[0]), float(jitter_az_el[1]))
