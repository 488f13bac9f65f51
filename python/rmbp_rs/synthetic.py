"""A synthetic RGB-D sequence the project renders itself: a room of textured boxes.

The room (4 m x 5 m x 2.6 m: floor, four walls, ceiling) holds 6-10 boxes of varied sizes, some
rotated about the vertical axis and some stacked. Every planar face carries its own procedural
texture (checkerboards, stripes, value noise, dots, rings, all with a fine noise overlay), computed
per ray hit from the hit's position on the face, then shaded (Lambert, one point light plus
ambient). Open3D's CPU `RaycastingScene` casts one ray per pixel along a smooth camera path; the
frames are written in the 3DMatch / 7-Scenes layout (``frame-000000.color.png``,
``frame-000000.depth.png`` in millimetres, ``frame-000000.pose.txt`` camera-to-world,
``camera-intrinsics.txt``) so that the code that reads real sequences reads this one unchanged.

Conventions:
- World: metres, z up, the room spans [0, 4] x [0, 5] x [0, 2.6].
- Camera: OpenCV / 7-Scenes (x right, y down, z forward); poses are T_world_camera.
- Pixel (u, v) = (column, row) looks through u = column, v = row exactly (pixel centres on integer
  coordinates, as cx = 319.5 for a 640-wide image implies).
- Depth is z-depth along the optical axis, 0 where nothing is hit or the hit is beyond `max_depth`.

Everything is deterministic given the seed. open3d is imported only when something is rendered.

Cost (2-core machine shared with other jobs, load ~7): 100 frames at the default 320 x 240 take
7.5 s wall / 5.2 s CPU including PNG writing; at 640 x 480, 35 s wall / 17 s CPU. About a third
is Open3D's ray casting, a third the NumPy texture and shading, a third PNG encoding.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:  # pragma: no cover - typing only, keeps `import rmbp_rs.synthetic` light
    import open3d as o3d

__all__ = [
    "ROOM_SIZE",
    "MARKER_NAME",
    "Room",
    "build_room",
    "make_room",
    "intrinsic_matrix",
    "camera_path",
    "render_frame",
    "render_sequence",
    "read_frame",
]

ROOM_SIZE: tuple[float, float, float] = (4.0, 5.0, 2.6)
"""Room extent in metres along world x, y, z (z up)."""

DEFAULT_WIDTH, DEFAULT_HEIGHT = 320, 240
"""Default image size: half the 7-Scenes 640 x 480, which costs ~4x more CPU time (see module doc)."""

MARKER_NAME = "rmbp-synthetic.json"
"""File written into every rendered folder; marks it as ours so a re-render may replace it."""

_FRAME_NAME = re.compile(r"^frame-\d{6}\.(color\.png|depth\.png|pose\.txt)$")
_OUR_NAMES = re.compile(r"^(frame-\d{6}\.(color\.png|depth\.png|pose\.txt)|camera-intrinsics\.txt|" + re.escape(MARKER_NAME) + r")$")
_GENERATOR = "rmbp_rs.synthetic"
_FORMAT_VERSION = 1

# Texture kinds (one per face).
_CHECKER, _STRIPES, _NOISE, _DOTS, _RINGS = range(5)
_LIGHT_POSITION = np.array([2.1, 2.4, 2.45])
_AMBIENT = 0.35


@dataclass(frozen=True)
class Room:
    """The scene: one triangle mesh plus, per planar face, the parameters of its texture.

    `triangle_face[t]` is the face (texture surface) of triangle t; the face arrays are indexed by
    face id. Faces 0-5 are floor, ceiling and the four walls; boxes follow, five faces each (the
    bottom is never visible and is left out).
    """

    seed: int
    vertices: NDArray[np.float64]  # (V, 3)
    triangles: NDArray[np.int32]  # (T, 3), counter-clockwise seen from the side the normal faces
    triangle_face: NDArray[np.int32]  # (T,)
    face_origin: NDArray[np.float64]  # (F, 3) texture origin on the face's plane
    face_u: NDArray[np.float64]  # (F, 3) in-plane unit axis of texture coordinate a
    face_v: NDArray[np.float64]  # (F, 3) in-plane unit axis of texture coordinate b
    face_normal: NDArray[np.float64]  # (F, 3) unit normal (orientation irrelevant: shading flips it)
    face_kind: NDArray[np.int32]  # (F,) one of the texture kinds
    face_frequency: NDArray[np.float64]  # (F,) cycles per metre of the main pattern
    face_angle: NDArray[np.float64]  # (F,) pattern rotation in the face plane (radians)
    face_color_a: NDArray[np.float64]  # (F, 3) bright colour, RGB in [0, 1]
    face_color_b: NDArray[np.float64]  # (F, 3) dark colour
    boxes: tuple[tuple[float, float, float, float, float, float, float], ...]
    """Per box: centre x, centre y, base z, size x, size y, height, yaw (radians)."""
    _scene: list[Any] = field(default_factory=list, repr=False, compare=False)

    def legacy_mesh(self) -> o3d.geometry.TriangleMesh:
        """The room as a legacy Open3D triangle mesh (no colours: texture is computed per hit)."""
        import open3d as o3d

        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(self.vertices), o3d.utility.Vector3iVector(self.triangles))
        mesh.compute_triangle_normals()
        return mesh

    def raycasting_scene(self) -> o3d.t.geometry.RaycastingScene:
        """A cached RaycastingScene holding the mesh; geometry id 0, primitive id = triangle index."""
        if not self._scene:
            import open3d as o3d

            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(
                o3d.core.Tensor.from_numpy(np.ascontiguousarray(self.vertices, dtype=np.float32)),
                o3d.core.Tensor.from_numpy(np.ascontiguousarray(self.triangles, dtype=np.uint32)),
            )
            self._scene.append(scene)
        return self._scene[0]


# --------------------------------------------------------------------------------------------
# Scene construction


def _hsv_to_rgb(h: float, s: float, v: float) -> NDArray[np.float64]:
    i = int(h * 6.0) % 6
    f = h * 6.0 - math.floor(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    return np.array([(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i])


class _Builder:
    """Accumulates quads (two triangles each) with one texture face per quad."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.vertices: list[NDArray[np.float64]] = []
        self.triangles: list[tuple[int, int, int]] = []
        self.triangle_face: list[int] = []
        self.faces: list[dict[str, Any]] = []

    def quad(self, corners: NDArray[np.float64], kind: int | None = None, frequency: float | None = None) -> None:
        """Corners in order around the quad; texture axes follow its first two edges."""
        base = len(self.vertices)
        self.vertices.extend(corners)
        face = len(self.faces)
        self.triangles += [(base, base + 1, base + 2), (base, base + 2, base + 3)]
        self.triangle_face += [face, face]
        u = corners[1] - corners[0]
        v = corners[3] - corners[0]
        normal = np.cross(u, v)
        u = u / np.linalg.norm(u)
        # Gram-Schmidt so that (a, b) is an orthonormal frame even if the quad is not a rectangle.
        v = v - (v @ u) * u
        v = v / np.linalg.norm(v)
        rng = self.rng
        kind = int(rng.integers(0, 5)) if kind is None else kind
        if frequency is None:
            frequency = float({_CHECKER: rng.uniform(2.0, 7.0), _STRIPES: rng.uniform(3.0, 9.0), _NOISE: rng.uniform(2.0, 6.0),
                               _DOTS: rng.uniform(3.0, 7.0), _RINGS: rng.uniform(2.0, 6.0)}[kind])
        hue = rng.uniform()
        # Bright and dark colours of unrelated hues and well separated values: strong intensity
        # contrast for the grayscale patches MVDesc will cut, distinct colours per surface.
        color_a = _hsv_to_rgb(hue, rng.uniform(0.2, 0.7), rng.uniform(0.7, 0.95))
        color_b = _hsv_to_rgb((hue + rng.uniform(0.25, 0.75)) % 1.0, rng.uniform(0.2, 0.8), rng.uniform(0.1, 0.4))
        self.faces.append(dict(origin=corners[0], u=u, v=v, normal=normal / np.linalg.norm(normal), kind=kind,
                               frequency=frequency, angle=rng.uniform(0, np.pi), color_a=color_a, color_b=color_b))

    def box(self, cx: float, cy: float, z0: float, sx: float, sy: float, sz: float, yaw: float) -> None:
        c, s = math.cos(yaw), math.sin(yaw)
        local = np.array([[-sx / 2, -sy / 2], [sx / 2, -sy / 2], [sx / 2, sy / 2], [-sx / 2, sy / 2]])
        xy = local @ np.array([[c, s], [-s, c]]) + np.array([cx, cy])
        bottom = np.column_stack([xy, np.full(4, z0)])
        top = np.column_stack([xy, np.full(4, z0 + sz)])
        self.quad(top)  # counter-clockwise seen from above: normal +z
        for i in range(4):
            j = (i + 1) % 4
            self.quad(np.array([bottom[i], bottom[j], top[j], top[i]]))  # outward normals


def _footprint(cx: float, cy: float, sx: float, sy: float, yaw: float) -> NDArray[np.float64]:
    c, s = math.cos(yaw), math.sin(yaw)
    local = np.array([[-sx / 2, -sy / 2], [sx / 2, -sy / 2], [sx / 2, sy / 2], [-sx / 2, sy / 2]])
    return np.asarray(local @ np.array([[c, s], [-s, c]]) + np.array([cx, cy]))


def build_room(seed: int = 0) -> Room:
    """The room for `seed`: its mesh and per-face texture parameters (see `Room`).

    Boxes are placed by rejection sampling in the part of the room the default camera path looks
    at, apart from each other and at least 0.45 m from every camera position (so no camera is ever
    inside or right against a box); a few smaller boxes are stacked on top of others.
    """
    rng = np.random.default_rng(seed)
    X, Y, Z = ROOM_SIZE
    b = _Builder(rng)
    # Room shell, normals facing inwards. Floor and walls get the kinds that read well from afar.
    b.quad(np.array([[0, 0, 0], [X, 0, 0], [X, Y, 0], [0, Y, 0]], float), kind=_CHECKER, frequency=rng.uniform(1.5, 3.0))
    b.quad(np.array([[0, 0, Z], [0, Y, Z], [X, Y, Z], [X, 0, Z]], float), kind=_NOISE, frequency=rng.uniform(1.0, 2.0))
    wall_kinds = rng.permutation([_STRIPES, _NOISE, _RINGS, _DOTS])
    b.quad(np.array([[0, 0, 0], [0, Y, 0], [0, Y, Z], [0, 0, Z]], float), kind=int(wall_kinds[0]))  # x = 0
    b.quad(np.array([[X, Y, 0], [X, 0, 0], [X, 0, Z], [X, Y, Z]], float), kind=int(wall_kinds[1]))  # x = X
    b.quad(np.array([[X, 0, 0], [0, 0, 0], [0, 0, Z], [X, 0, Z]], float), kind=int(wall_kinds[2]))  # y = 0
    b.quad(np.array([[0, Y, 0], [X, Y, 0], [X, Y, Z], [0, Y, Z]], float), kind=int(wall_kinds[3]))  # y = Y

    cameras = np.concatenate([camera_path(64, path=p)[:, :2, 3] for p in _PATHS])
    placed: list[tuple[float, float, float, float, float, float, float]] = []
    target = int(rng.integers(5, 8))
    for _ in range(2000):
        if len(placed) >= target:
            break
        sx, sy = rng.uniform(0.3, 1.0, 2)
        sz = float(rng.uniform(0.25, 1.1))
        yaw = 0.0 if rng.uniform() < 0.4 else float(rng.uniform(-np.pi / 4, np.pi / 4))
        cx, cy = float(rng.uniform(1.4, X - 0.1)), float(rng.uniform(0.1, Y - 0.1))
        corners = _footprint(cx, cy, sx, sy, yaw)
        if corners.min() < 0.03 or (corners[:, 0] > X - 0.03).any() or (corners[:, 1] > Y - 0.03).any():
            continue
        radius = 0.5 * math.hypot(sx, sy)
        if np.min(np.linalg.norm(cameras - [cx, cy], axis=1)) < radius + 0.45:
            continue
        if any(math.hypot(cx - p[0], cy - p[1]) < radius + 0.5 * math.hypot(p[3], p[4]) + 0.08 for p in placed):
            continue
        placed.append((cx, cy, 0.0, float(sx), float(sy), sz, yaw))
    # Stack 1-3 smaller boxes (enough for 6 boxes in all), centred near the top of random base boxes
    # low enough that every top stays below the camera height, turned against their base.
    stacked: list[tuple[float, float, float, float, float, float, float]] = []
    low = [i for i, box in enumerate(placed) if box[5] <= 0.9]
    count = min(len(low), max(int(rng.integers(1, 4)), 6 - len(placed)))
    for index in rng.permutation(low)[:count]:
        cx, cy, _, sx, sy, sz, yaw = placed[index]
        scale = rng.uniform(0.45, 0.7)
        stacked.append((cx + rng.uniform(-0.05, 0.05), cy + rng.uniform(-0.05, 0.05), sz, sx * scale, sy * scale,
                        float(rng.uniform(0.15, 0.45)), yaw + float(rng.uniform(-0.5, 0.5))))
    boxes = tuple(placed + stacked)
    for box in boxes:
        b.box(*box)

    faces = b.faces
    return Room(
        seed=seed,
        vertices=np.array(b.vertices, dtype=np.float64),
        triangles=np.array(b.triangles, dtype=np.int32),
        triangle_face=np.array(b.triangle_face, dtype=np.int32),
        face_origin=np.array([f["origin"] for f in faces]),
        face_u=np.array([f["u"] for f in faces]),
        face_v=np.array([f["v"] for f in faces]),
        face_normal=np.array([f["normal"] for f in faces]),
        face_kind=np.array([f["kind"] for f in faces], dtype=np.int32),
        face_frequency=np.array([f["frequency"] for f in faces]),
        face_angle=np.array([f["angle"] for f in faces]),
        face_color_a=np.array([f["color_a"] for f in faces]),
        face_color_b=np.array([f["color_b"] for f in faces]),
        boxes=boxes,
    )


def make_room(seed: int = 0) -> o3d.geometry.TriangleMesh:
    """The room for `seed` as one legacy Open3D TriangleMesh (walls, floor, ceiling, boxes)."""
    return build_room(seed).legacy_mesh()


# --------------------------------------------------------------------------------------------
# Procedural texture

F32 = NDArray[np.float32]


_TABLE_BITS = 8
_TABLE_MASK = (1 << _TABLE_BITS) - 1
# A fixed table of uniform random values on a 256 x 256 lattice, the source of all noise: a table
# lookup is several times cheaper in NumPy than hashing lattice coordinates. Faces differ by a
# salt-derived offset into the table; the period (256 cells, >= 3.9 m at the finest frequency
# used) is longer than any single face's pattern needs.
_TABLE: F32 = np.random.default_rng(0x7AB1E).random(1 << (2 * _TABLE_BITS), dtype=np.float32)


def _salt_offsets(salt: int) -> tuple[int, int]:
    h = (salt * 0x9E3779B1 + 0x7F4A7C15) & 0xFFFFFFFF
    h ^= h >> 15
    h = (h * 0x2C1B3C6D) & 0xFFFFFFFF
    return h & _TABLE_MASK, (h >> 16) & _TABLE_MASK


def _hash01(ia: NDArray[np.int32], ib: NDArray[np.int32], salt: int) -> F32:
    """A deterministic pseudo-random value in [0, 1) per integer lattice point (and salt)."""
    oa, ob = _salt_offsets(salt)
    return _TABLE[(((ib + ob) & _TABLE_MASK) << _TABLE_BITS) | ((ia + oa) & _TABLE_MASK)]


def _value_noise(a: F32, b: F32, salt: int) -> F32:
    """Smooth lattice value noise in [0, 1] with unit cells."""
    oa, ob = _salt_offsets(salt)
    fa, fb = np.floor(a), np.floor(b)
    ta, tb = a - fa, b - fb
    ta, tb = ta * ta * (3 - 2 * ta), tb * tb * (3 - 2 * tb)
    i0 = (fa.astype(np.int32) + oa) & _TABLE_MASK
    i1 = (i0 + 1) & _TABLE_MASK
    j0 = ((fb.astype(np.int32) + ob) & _TABLE_MASK) << _TABLE_BITS
    j1 = (j0 + (1 << _TABLE_BITS)) & (_TABLE_MASK << _TABLE_BITS)
    n00, n10, n01, n11 = _TABLE[j0 | i0], _TABLE[j0 | i1], _TABLE[j1 | i0], _TABLE[j1 | i1]
    top = n00 + ta * (n10 - n00)
    return np.asarray(top + tb * (n01 + ta * (n11 - n01) - top), dtype=np.float32)


def _pattern(kind: int, ra: F32, rb: F32, freq: float, salt: int) -> F32:
    """Mixing weight in [0, 1] between a face's dark and bright colour, at pattern coordinates."""
    if kind == _CHECKER:
        return ((np.floor(ra * freq) + np.floor(rb * freq)) % 2) * np.float32(0.8) + np.float32(0.1)
    if kind == _STRIPES:
        # Stripes of varying width: the phase wanders with low-frequency noise so no two look alike.
        phase = ra * freq + 0.8 * _value_noise(ra * 0.7, rb * 0.7, salt + 3)
        return np.clip(0.5 + 1.5 * np.sin(np.float32(2 * np.pi) * phase), 0.0, 1.0)
    if kind == _NOISE:
        n = 0.55 * _value_noise(ra * freq, rb * freq, salt) + 0.3 * _value_noise(ra * (2.3 * freq), rb * (2.3 * freq), salt + 1)
        return np.clip(1.6 * (n + 0.15 * _value_noise(ra * (5.1 * freq), rb * (5.1 * freq), salt + 2)) - 0.3, 0.0, 1.0)
    if kind == _DOTS:
        # Dots on a jittered grid with random radii: rich, non-repeating blobs.
        ga, gb = ra * freq, rb * freq
        fa, fb = np.floor(ga), np.floor(gb)
        ia, ib = fa.astype(np.int32), fb.astype(np.int32)
        da = ga - fa - (_hash01(ia, ib, salt + 4) * 0.4 + 0.3)
        db = gb - fb - (_hash01(ia, ib, salt + 5) * 0.4 + 0.3)
        radius = 0.15 + 0.2 * _hash01(ia, ib, salt + 6)
        return (da * da + db * db < radius * radius).astype(np.float32) * np.float32(0.85) + np.float32(0.05)
    # Rings, wobbling with noise (a wood-grain-like pattern).
    r = np.sqrt((ra - 0.5) ** 2 + (rb - 0.5) ** 2) * freq + 0.6 * _value_noise(ra * 2.0, rb * 2.0, salt + 7)
    return np.asarray(0.5 + 0.5 * np.sin(np.float32(2 * np.pi) * r), dtype=np.float32)


def _shade_face(room: Room, face: int, x: F32, y: F32, z: F32, eye: NDArray[np.float64]) -> tuple[F32, F32, F32]:
    """Linear R, G, B in [0, 1] of hits (x, y, z) (1-D arrays) on planar `face`, seen from `eye`."""
    # Structure of arrays throughout: 1-D contiguous float32 operations are several times faster
    # in NumPy than (n, 3) row operations and fancy indexing.
    f32 = np.float32
    origin = room.face_origin[face]
    u, v = room.face_u[face], room.face_v[face]
    a = f32(u[0]) * x + f32(u[1]) * y + f32(u[2]) * z - f32(origin @ u)
    b = f32(v[0]) * x + f32(v[1]) * y + f32(v[2]) * z - f32(origin @ v)
    angle = room.face_angle[face]
    ca, sa = f32(math.cos(angle)), f32(math.sin(angle))
    salt = face * 7919 + room.seed * 104729
    mix = _pattern(int(room.face_kind[face]), ca * a - sa * b, sa * a + ca * b, float(room.face_frequency[face]), salt)
    # Every surface gets fine noise (4 cm and 1.5 cm cells) on top, so that even the flat parts of a
    # pattern have gradients and no two patches of a repeating pattern are identical.
    detail = f32(0.75) + f32(0.3) * _value_noise(a * f32(25.0), b * f32(25.0), salt + 11)
    detail += f32(0.15) * _value_noise(a * f32(65.0), b * f32(65.0), salt + 12)
    normal = room.face_normal[face]
    # A face is a plane: the camera sees one side of it, so orient its normal towards the camera
    # once (box and wall winding then does not matter).
    if (eye - origin) @ normal < 0:
        normal = -normal
    lx, ly, lz = (f32(c) for c in _LIGHT_POSITION)
    dx, dy, dz = lx - x, ly - y, lz - z
    lambert = np.maximum(f32(normal[0]) * dx + f32(normal[1]) * dy + f32(normal[2]) * dz, f32(0.0))
    lambert /= np.sqrt(dx * dx + dy * dy + dz * dz)
    shade = detail * (f32(_AMBIENT) + f32(1 - _AMBIENT) * lambert)
    weight = mix * shade
    dark, bright = room.face_color_b[face], room.face_color_a[face]
    r, g, bl = (f32(dark[c]) * shade + f32(bright[c] - dark[c]) * weight for c in range(3))
    return r, g, bl


# --------------------------------------------------------------------------------------------
# Camera


def intrinsic_matrix(
    width: int = DEFAULT_WIDTH,
    height: int = DEFAULT_HEIGHT,
    fx: float | None = None,
    fy: float | None = None,
    cx: float | None = None,
    cy: float | None = None,
) -> NDArray[np.float64]:
    """The 3x3 pinhole matrix K (pixel centres on integer coordinates, OpenCV convention).

    Unset values follow the 7-Scenes / 3DMatch camera scaled to the image: fx = fy = 525 at 640
    pixels wide (so 262.5 at 320), cx = (width - 1) / 2, cy = (height - 1) / 2; the field of view
    is the same at every resolution.
    """
    scale = width / 640.0
    return np.array([
        [525.0 * scale if fx is None else fx, 0.0, (width - 1) / 2.0 if cx is None else cx],
        [0.0, 525.0 * scale if fy is None else fy, (height - 1) / 2.0 if cy is None else cy],
        [0.0, 0.0, 1.0],
    ])


def _look_at(eye: NDArray[np.float64], target: NDArray[np.float64]) -> NDArray[np.float64]:
    """T_world_camera for an OpenCV camera at `eye` looking at `target`, world z up."""
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)  # points down in the image
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def _orbit(t: NDArray[np.float64]) -> NDArray[np.float64]:
    # Camera on a 40-degree arc of radius 1.9 m around a point near the middle of the room
    # (1.33 m walked), 1.45 m high with a gentle bob, looking about 24 degrees down. Looking
    # straight at the centre would keep the middle of the room in every view (halves overlapping
    # ~80%), so the gaze also pans 20 degrees past it: 60 degrees turned in all, halves of the
    # sequence overlapping ~70%.
    centre = np.array([2.5, 2.5, 0.6])
    poses = []
    for ti in t:
        theta = np.radians(180.0 - 20.0 + 40.0 * ti)
        eye = np.array([centre[0] + 1.9 * np.cos(theta), centre[1] + 1.9 * np.sin(theta), 1.45 + 0.06 * np.sin(2 * np.pi * ti)])
        pan = np.radians(20.0 * (ti - 0.5))
        gaze = centre - eye
        gaze[:2] = [np.cos(pan) * gaze[0] - np.sin(pan) * gaze[1], np.sin(pan) * gaze[0] + np.cos(pan) * gaze[1]]
        poses.append(_look_at(eye, eye + gaze + [0.0, 0.0, 0.1 * np.sin(np.pi * ti)]))
    return np.array(poses)


def _line(t: NDArray[np.float64]) -> NDArray[np.float64]:
    # Camera walks 1.6 m along the room (y) near the x = 0 wall while panning 40 degrees.
    poses = []
    for ti in t:
        eye = np.array([0.7, 1.7 + 1.6 * ti, 1.4])
        yaw = np.radians(-20.0 + 40.0 * ti)
        target = eye + [2.0 * np.cos(yaw), 2.0 * np.sin(yaw), -0.85]
        poses.append(_look_at(eye, target))
    return np.array(poses)


_PATHS = {"orbit": _orbit, "line": _line}


def camera_path(num_frames: int = 100, *, path: str = "orbit") -> NDArray[np.float64]:
    """(num_frames, 4, 4) camera-to-world poses along a named smooth path ("orbit" or "line").

    The path does not depend on the seed (the boxes are placed around it) and always spans the
    same motion, sampled at constant speed: more frames means smaller steps.
    """
    if path not in _PATHS:
        raise ValueError(f"unknown path {path!r}; expected one of {sorted(_PATHS)}")
    if num_frames < 1:
        raise ValueError(f"num_frames must be >= 1, got {num_frames}")
    t = np.linspace(0.0, 1.0, num_frames) if num_frames > 1 else np.zeros(1)
    return _PATHS[path](t)


# --------------------------------------------------------------------------------------------
# Rendering


def render_view(
    room: Room,
    T_world_camera: NDArray[np.float64],
    *,
    width: int = DEFAULT_WIDTH,
    height: int = DEFAULT_HEIGHT,
    K: NDArray[np.float64] | None = None,
    max_depth: float = 4.0,
) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
    """Noise-free colour (H, W, 3) uint8 and z-depth (H, W) float32 metres of `room` from a pose.

    Depth is 0 where no surface is hit or the hit lies beyond `max_depth`; colour is rendered for
    every hit (as an RGB camera sees far walls that a depth sensor misses).
    """
    import open3d as o3d

    K = intrinsic_matrix(width, height) if K is None else np.asarray(K, dtype=np.float64)
    T_world_camera = np.asarray(T_world_camera, dtype=np.float64)
    # create_rays_pinhole puts pixel (i, j) at (i + 0.5, j + 0.5); shifting the principal point by
    # half a pixel makes pixel (u, v) look through (u, v), the convention of cx = 319.5.
    K_rays = K.copy()
    K_rays[0, 2] += 0.5
    K_rays[1, 2] += 0.5
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
        o3d.core.Tensor.from_numpy(K_rays), o3d.core.Tensor.from_numpy(np.linalg.inv(T_world_camera)), width, height
    )
    hits = room.raycasting_scene().cast_rays(rays)
    t_hit = hits["t_hit"].numpy().reshape(-1)
    primitive = hits["primitive_ids"].numpy().reshape(-1)
    # Directions are unnormalised (unit z in the camera frame); origin + t * direction is the hit,
    # and the direction's component along the optical axis turns t into z-depth whatever the
    # scaling. float32 rays and t cost well under a micrometre at room scale.
    rays_np = rays.numpy().reshape(-1, 6)
    directions = [rays_np[:, 3 + k] for k in range(3)]
    axis = T_world_camera[:3, 2].astype(np.float32)
    hit = np.isfinite(t_hit)
    depth = np.where(hit, t_hit * (directions[0] * axis[0] + directions[1] * axis[1] + directions[2] * axis[2]), np.float32(0.0))
    depth[depth > max_depth] = 0.0

    # Shade face by face: sorting pixels by face (a radix sort on uint8 ids) gives contiguous runs
    # in which every texture parameter is a scalar, much cheaper than per-pixel gathers.
    no_face = 255
    if len(room.face_kind) >= no_face:
        raise ValueError("too many faces for uint8 face ids")
    faces = np.full(t_hit.shape, no_face, dtype=np.uint8)
    faces[hit] = room.triangle_face[primitive[hit]]
    order = np.argsort(faces, kind="stable")
    bounds = np.searchsorted(np.take(faces, order), np.arange(no_face + 1))
    eye = T_world_camera[:3, 3]
    t_sorted = np.take(np.where(hit, t_hit, np.float32(0.0)), order)
    points = [np.float32(eye[k]) + t_sorted * np.take(directions[k], order) for k in range(3)]
    shaded = np.zeros((3, t_hit.size), dtype=np.float32)
    for face in np.flatnonzero(np.diff(bounds[: len(room.face_kind) + 1])):
        s, e = bounds[face], bounds[face + 1]
        shaded[:, s:e] = _shade_face(room, int(face), points[0][s:e], points[1][s:e], points[2][s:e], eye)
    inverse = np.empty_like(order)
    inverse[order] = np.arange(order.size, dtype=order.dtype)
    channels = [(np.clip(np.take(shaded[c], inverse), 0.0, 1.0) * np.float32(255.0) + np.float32(0.5)).astype(np.uint8) for c in range(3)]
    rgb = np.stack(channels, axis=-1).reshape(height, width, 3)
    return rgb, depth.astype(np.float32).reshape(height, width)


def _add_depth_noise(depth: NDArray[np.float32], seed: int, index: int, sigma: float, max_depth: float) -> None:
    """In place: Gaussian noise on valid depths, from a generator seeded by (seed, frame index)."""
    if sigma <= 0:
        return
    rng = np.random.default_rng([seed, index, 0x5EED])
    valid = depth > 0
    noisy = depth[valid] + rng.normal(0.0, sigma, int(valid.sum())).astype(np.float32)
    # Noise must not turn a measurement into "no measurement" (0) or push it past the range.
    depth[valid] = np.clip(noisy, 1e-3, max_depth)


def render_frame(
    index: int,
    *,
    num_frames: int = 100,
    seed: int = 0,
    width: int = DEFAULT_WIDTH,
    height: int = DEFAULT_HEIGHT,
    fx: float | None = None,
    fy: float | None = None,
    cx: float | None = None,
    cy: float | None = None,
    depth_noise: float = 0.002,
    max_depth: float = 4.0,
    path: str = "orbit",
    room: Room | None = None,
) -> tuple[NDArray[np.uint8], NDArray[np.float32], NDArray[np.float64]]:
    """Frame `index` of the sequence `render_sequence` writes: (colour, depth, T_world_camera).

    colour: (H, W, 3) uint8 RGB; depth: (H, W) float32 z-depth in metres, 0 = no measurement;
    T_world_camera: (4, 4). `depth_noise` is the standard deviation (metres) of Gaussian noise
    added to valid depths, drawn from a generator seeded by (seed, index): the same frame gets the
    same noise whatever else is rendered. Pass `room` to reuse a `build_room(seed)` result.
    """
    if not 0 <= index < num_frames:
        raise IndexError(f"frame {index} outside 0..{num_frames - 1}")
    if room is None:
        room = build_room(seed)
    elif room.seed != seed:
        raise ValueError(f"room was built for seed {room.seed}, not {seed}")
    T = camera_path(num_frames, path=path)[index]
    colour, depth = render_view(room, T, width=width, height=height, K=intrinsic_matrix(width, height, fx, fy, cx, cy), max_depth=max_depth)
    _add_depth_noise(depth, seed, index, depth_noise, max_depth)
    return colour, depth, T


# --------------------------------------------------------------------------------------------
# Writing and reading


def _check_output_folder(folder: Path) -> None:
    """Refuse anything but a missing folder, an empty one, or a complete-or-partial render of ours."""
    if not folder.exists():
        return
    if not folder.is_dir():
        raise NotADirectoryError(f"{folder} exists and is not a folder")
    names = [p.name for p in folder.iterdir()]
    if not names:
        return
    marker = folder / MARKER_NAME
    foreign = [n for n in names if not _OUR_NAMES.match(n)]
    ours = False
    if marker.is_file() and not foreign:
        try:
            ours = json.loads(marker.read_text()).get("generator") == _GENERATOR
        except (OSError, ValueError, AttributeError):
            ours = False
    if not ours:
        shown = ", ".join(sorted(foreign)[:5]) or MARKER_NAME + " missing or not ours"
        raise FileExistsError(f"{folder} is not empty and is not a render of {_GENERATOR} ({shown}); refusing to overwrite it")


def _write_png(path: Path, array: NDArray[Any]) -> None:
    import open3d as o3d

    # quality 1 = fast zlib level: the default level is ~5x slower on noisy textures for ~15% less.
    image = o3d.geometry.Image(np.ascontiguousarray(array))  # type: ignore[call-overload]  # stubs lack ndarray
    if not o3d.io.write_image(path, image, 1):
        raise OSError(f"could not write {path}")


def _matrix_text(M: NDArray[np.float64], digits: int) -> str:
    return "".join(" ".join(f"{value:.{digits}f}" for value in row) + "\n" for row in M)


def render_sequence(
    out_dir: str | Path,
    *,
    num_frames: int = 100,
    seed: int = 0,
    width: int = DEFAULT_WIDTH,
    height: int = DEFAULT_HEIGHT,
    fx: float | None = None,
    fy: float | None = None,
    cx: float | None = None,
    cy: float | None = None,
    depth_noise: float = 0.002,
    max_depth: float = 4.0,
    path: str = "orbit",
) -> Path:
    """Render `num_frames` frames of the room for `seed` into `out_dir`, 7-Scenes / 3DMatch layout.

    Writes ``frame-%06d.color.png`` (RGB uint8), ``frame-%06d.depth.png`` (uint16 millimetres,
    depth scale 1000, 0 = no measurement), ``frame-%06d.pose.txt`` (4x4 camera-to-world),
    ``camera-intrinsics.txt`` (3x3) and the marker ``rmbp-synthetic.json`` (the parameters, and
    whether the render completed). `out_dir` must be missing, empty, or an earlier render of this
    function (whose files are then replaced); anything else raises FileExistsError. Returns the
    folder.
    """
    folder = Path(out_dir)
    _check_output_folder(folder)
    if num_frames < 1:
        raise ValueError(f"num_frames must be >= 1, got {num_frames}")
    if path not in _PATHS:
        raise ValueError(f"unknown path {path!r}; expected one of {sorted(_PATHS)}")
    if max_depth * 1000.0 > 65535:
        raise ValueError("max_depth above 65.535 m does not fit 16-bit millimetres")
    folder.mkdir(parents=True, exist_ok=True)
    marker = folder / MARKER_NAME
    K = intrinsic_matrix(width, height, fx, fy, cx, cy)
    params = dict(num_frames=num_frames, seed=seed, width=width, height=height, fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2],
                  depth_noise=depth_noise, max_depth=max_depth, path=path, depth_scale=1000.0)
    # The marker goes first (complete: false), so an interrupted render is still recognised as ours
    # and can be re-rendered over; old frames go so a shorter re-render leaves no stale ones.
    marker.write_text(json.dumps(dict(generator=_GENERATOR, version=_FORMAT_VERSION, complete=False, **params), indent=2) + "\n")
    for old in folder.iterdir():
        if _FRAME_NAME.match(old.name) or old.name == "camera-intrinsics.txt":
            old.unlink()

    room = build_room(seed)
    (folder / "camera-intrinsics.txt").write_text(_matrix_text(K, 6))
    for index, T in enumerate(camera_path(num_frames, path=path)):
        # Same steps as render_frame, without recomputing the path for every frame.
        colour, depth = render_view(room, T, width=width, height=height, K=K, max_depth=max_depth)
        _add_depth_noise(depth, seed, index, depth_noise, max_depth)
        stem = folder / f"frame-{index:06d}"
        _write_png(stem.with_name(stem.name + ".color.png"), colour)
        _write_png(stem.with_name(stem.name + ".depth.png"), np.rint(depth * 1000.0).astype(np.uint16))
        stem.with_name(stem.name + ".pose.txt").write_text(_matrix_text(T, 8))
    marker.write_text(json.dumps(dict(generator=_GENERATOR, version=_FORMAT_VERSION, complete=True, **params), indent=2) + "\n")
    return folder


def read_frame(folder: str | Path, index: int) -> tuple[NDArray[np.uint8], NDArray[np.float32], NDArray[np.float64]]:
    """Read frame `index` of a folder in the 7-Scenes layout: (RGB uint8, depth metres, T_world_camera)."""
    import open3d as o3d

    stem = Path(folder) / f"frame-{index:06d}"
    colour = np.asarray(o3d.io.read_image(stem.with_name(stem.name + ".color.png")))
    depth = np.asarray(o3d.io.read_image(stem.with_name(stem.name + ".depth.png"))).astype(np.float32) / 1000.0
    pose = np.loadtxt(stem.with_name(stem.name + ".pose.txt"))
    return colour, depth, pose
