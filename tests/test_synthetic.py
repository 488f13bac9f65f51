"""The synthetic RGB-D room (rmbp_rs.synthetic): determinism, z-depth that lands on the mesh,
texture, rigid smooth poses, overlap along the path, the 7-Scenes folder layout, and refusal to
overwrite folders that are not ours."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

o3d = pytest.importorskip("open3d")

from rmbp_rs import synthetic as S  # noqa: E402  (after the importorskip on purpose)

FRAME_FILE = re.compile(r"^frame-(\d{6})\.(color\.png|depth\.png|pose\.txt)$")


def backproject(depth: np.ndarray, K: np.ndarray, T: np.ndarray, *, as_range: bool = False) -> np.ndarray:
    """World points of all valid pixels; `as_range` reads depth as distance along the ray instead."""
    v, u = np.nonzero(depth > 0)
    rays = np.column_stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(len(u))])
    if as_range:
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    points = rays * depth[v, u, None].astype(np.float64)
    return points @ T[:3, :3].T + T[:3, 3]


@pytest.fixture(scope="module")
def room() -> S.Room:
    return S.build_room(0)


@pytest.fixture(scope="module")
def mesh_scene(room: S.Room):
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(S.make_room(0)))
    return scene


def distance_to_mesh(scene, points: np.ndarray) -> np.ndarray:
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def test_room_layout(room: S.Room) -> None:
    for seed in range(5):
        r = S.build_room(seed)
        assert 6 <= len(r.boxes) <= 10
        assert any(abs(box[6]) > 0.1 for box in r.boxes), "some boxes are rotated about z"
        assert any(box[2] > 0 for box in r.boxes), "some boxes are stacked"
        assert len({(round(b[3], 3), round(b[4], 3), round(b[5], 3)) for b in r.boxes}) == len(r.boxes)
        lo, hi = r.vertices.min(0), r.vertices.max(0)
        np.testing.assert_allclose(lo, 0.0, atol=1e-12)
        np.testing.assert_allclose(hi, S.ROOM_SIZE, atol=1e-12)
    mesh = S.make_room(0)
    assert isinstance(mesh, o3d.geometry.TriangleMesh)
    assert len(mesh.triangles) == len(room.triangles) == 2 * len(room.face_kind)
    # Two different seeds give different rooms; one seed always the same.
    assert S.build_room(1).boxes != room.boxes
    assert S.build_room(0).boxes == room.boxes


def test_rendering_is_deterministic(room: S.Room) -> None:
    c1, d1, T1 = S.render_frame(10, seed=0, room=room)
    c2, d2, T2 = S.render_frame(10, seed=0)  # fresh room, same seed
    np.testing.assert_array_equal(c1, c2)
    np.testing.assert_array_equal(d1, d2)
    np.testing.assert_array_equal(T1, T2)
    c3, d3, _ = S.render_frame(10, seed=1)
    assert not np.array_equal(c1, c3) and not np.array_equal(d1, d3)
    assert c1.shape == (S.DEFAULT_HEIGHT, S.DEFAULT_WIDTH, 3) and c1.dtype == np.uint8
    assert d1.shape == (S.DEFAULT_HEIGHT, S.DEFAULT_WIDTH) and d1.dtype == np.float32


@pytest.mark.parametrize("index", [0, 49, 99])
def test_depth_is_z_depth_on_the_mesh(room: S.Room, mesh_scene, index: int) -> None:
    _, depth, T = S.render_frame(index, seed=0, room=room, depth_noise=0.0)
    K = S.intrinsic_matrix()
    valid = depth > 0
    assert valid.mean() > 0.9 and depth.max() <= 4.0
    dist = distance_to_mesh(mesh_scene, backproject(depth, K, T))
    assert dist.max() < 1e-3 and np.median(dist) < 1e-4
    # The check has teeth: reading the same depth as ray length puts points centimetres off.
    assert distance_to_mesh(mesh_scene, backproject(depth, K, T, as_range=True)).max() > 0.02


def test_depth_at_full_resolution_and_custom_intrinsics(room: S.Room, mesh_scene) -> None:
    # The 7-Scenes camera itself, and an off-centre principal point with fx != fy.
    cameras: list[tuple[int, int, float, float, float, float]] = [(640, 480, 525.0, 525.0, 319.5, 239.5), (200, 150, 180.0, 170.0, 90.0, 80.0)]
    for width, height, fx, fy, cx, cy in cameras:
        _, depth, T = S.render_frame(30, seed=0, room=room, depth_noise=0.0, width=width, height=height, fx=fx, fy=fy, cx=cx, cy=cy)
        assert depth.shape == (height, width)
        K = S.intrinsic_matrix(width, height, fx, fy, cx, cy)
        assert distance_to_mesh(mesh_scene, backproject(depth, K, T)).max() < 1e-3
    np.testing.assert_allclose(S.intrinsic_matrix(640, 480), np.array([[525, 0, 319.5], [0, 525, 239.5], [0, 0, 1.0]]))


def test_depth_noise(room: S.Room) -> None:
    _, clean, _ = S.render_frame(5, seed=0, room=room, depth_noise=0.0)
    _, noisy, _ = S.render_frame(5, seed=0, room=room, depth_noise=0.002)
    np.testing.assert_array_equal(clean > 0, noisy > 0)
    diff = (noisy - clean)[clean > 0]
    assert abs(diff.mean()) < 2e-4 and 0.0017 < diff.std() < 0.0023


def test_colour_has_texture(room: S.Room) -> None:
    for index in (0, 50, 99):
        colour, _, _ = S.render_frame(index, seed=0, room=room)
        gray = colour.astype(np.float64) @ [0.299, 0.587, 0.114]
        assert gray.std() > 25
        gx, gy = np.abs(np.diff(gray, axis=1)), np.abs(np.diff(gray, axis=0))
        assert gx.mean() > 5 and gy.mean() > 5
        # Gradients everywhere, not only at a few edges: most 16x16 blocks have intensity spread.
        blocks = gray[: 240 // 16 * 16, : 320 // 16 * 16].reshape(15, 16, 20, 16).swapaxes(1, 2).reshape(300, -1)
        assert (blocks.std(axis=1) > 5).mean() > 0.9
        assert np.abs(colour[..., 0].astype(int) - colour[..., 2]).mean() > 5, "colour, not grey"


def test_poses_rigid_and_smooth() -> None:
    for path in ("orbit", "line"):
        poses = S.camera_path(100, path=path)
        assert poses.shape == (100, 4, 4)
        R = poses[:, :3, :3]
        np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
        np.testing.assert_array_equal(poses[:, 3], np.broadcast_to([0, 0, 0, 1], (100, 4)))
        steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
        assert steps.max() < 0.03 and 1.0 < steps.sum() < 2.0
        forward = R[:, :, 2]
        turn = np.degrees(np.arccos(np.clip(np.sum(forward[1:] * forward[:-1], axis=1), -1, 1)))
        assert turn.max() < 1.0
        heading = np.degrees(np.arctan2(forward[:, 1], forward[:, 0]))
        assert 30 <= abs(heading[-1] - heading[0]) <= 65
        assert (forward[:, 2] < -0.1).all(), "looks slightly down"
        # OpenCV convention: image y points down in the world (z up).
        assert (R[:, 2, 1] < 0).all()
    with pytest.raises(ValueError):
        S.camera_path(10, path="spiral")


def visible_fraction(room: S.Room, source: int, target: int, K: np.ndarray) -> float:
    """Fraction of frame `source`'s points that frame `target` sees (in image, depth agrees to 5 cm)."""
    _, d_s, T_s = S.render_frame(source, seed=0, room=room, depth_noise=0.0)
    _, d_t, T_t = S.render_frame(target, seed=0, room=room, depth_noise=0.0)
    points = backproject(d_s, K, T_s)
    cam = (points - T_t[:3, 3]) @ T_t[:3, :3]
    z = cam[:, 2]
    u = np.rint(K[0, 0] * cam[:, 0] / z + K[0, 2]).astype(int)
    v = np.rint(K[1, 1] * cam[:, 1] / z + K[1, 2]).astype(int)
    inside = (z > 0) & (u >= 0) & (u < d_t.shape[1]) & (v >= 0) & (v < d_t.shape[0])
    ok = np.zeros(len(points), bool)
    ok[inside] = np.abs(d_t[v[inside], u[inside]] - z[inside]) < 0.05
    return float(ok.mean())


def test_frames_overlap(room: S.Room) -> None:
    K = S.intrinsic_matrix()
    assert visible_fraction(room, 40, 41, K) > 0.95
    # Frames a half-sequence apart overlap substantially but not fully.
    far = visible_fraction(room, 75, 25, K)
    assert 0.4 < far < 0.9, far


def test_render_sequence_layout(tmp_path: Path, room: S.Room, mesh_scene) -> None:
    out = S.render_sequence(tmp_path / "seq", num_frames=4, seed=0)
    names = sorted(p.name for p in out.iterdir())
    frames = [n for n in names if FRAME_FILE.match(n)]
    assert len(frames) == 12 and {FRAME_FILE.match(n).group(1) for n in frames} == {f"{i:06d}" for i in range(4)}  # type: ignore[union-attr]
    assert set(names) - set(frames) == {"camera-intrinsics.txt", S.MARKER_NAME}
    marker = json.loads((out / S.MARKER_NAME).read_text())
    assert marker["complete"] is True and marker["num_frames"] == 4 and marker["depth_scale"] == 1000.0

    K = np.loadtxt(out / "camera-intrinsics.txt")
    np.testing.assert_allclose(K, S.intrinsic_matrix())
    poses = S.camera_path(4)
    for i in range(4):
        colour, depth, T = S.render_frame(i, num_frames=4, seed=0, room=room)  # default noise, as written
        raw_colour = np.asarray(o3d.io.read_image(str(out / f"frame-{i:06d}.color.png")))
        raw_depth = np.asarray(o3d.io.read_image(str(out / f"frame-{i:06d}.depth.png")))
        assert raw_colour.dtype == np.uint8 and raw_colour.shape == colour.shape
        assert raw_depth.dtype == np.uint16 and raw_depth.shape == depth.shape
        np.testing.assert_array_equal(raw_colour, colour)
        np.testing.assert_array_equal(raw_depth, np.rint(depth * 1000).astype(np.uint16))
        pose_text = (out / f"frame-{i:06d}.pose.txt").read_text().splitlines()
        assert len(pose_text) == 4 and all(len(line.split()) == 4 for line in pose_text)
        assert all(len(value.split(".")[1]) >= 6 for line in pose_text for value in line.split())
        np.testing.assert_allclose(np.loadtxt(out / f"frame-{i:06d}.pose.txt"), poses[i], atol=1e-8)
        np.testing.assert_array_equal(T, poses[i])
        c2, d2, T2 = S.read_frame(out, i)
        np.testing.assert_array_equal(c2, colour)
        assert np.abs(d2 - depth).max() <= 0.0005 + 1e-6

    # Millimetre PNG depth of a noise-free render still lands on the mesh within a millimetre.
    clean = S.render_sequence(tmp_path / "clean", num_frames=2, depth_noise=0.0)
    _, d, T = S.read_frame(clean, 1)
    assert distance_to_mesh(mesh_scene, backproject(d, K, T)).max() < 1e-3


def test_refuses_foreign_folders_and_replaces_its_own(tmp_path: Path) -> None:
    foreign = tmp_path / "user"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError):
        S.render_sequence(foreign, num_frames=1)
    assert [p.name for p in foreign.iterdir()] == ["notes.txt"]

    # Frames that merely look like ours, without our marker: still refused.
    lookalike = tmp_path / "lookalike"
    lookalike.mkdir()
    (lookalike / "frame-000000.pose.txt").write_text("1 0 0 0\n")
    with pytest.raises(FileExistsError):
        S.render_sequence(lookalike, num_frames=1)
    assert (lookalike / "frame-000000.pose.txt").read_text() == "1 0 0 0\n"

    a_file = tmp_path / "file"
    a_file.write_text("x")
    with pytest.raises(NotADirectoryError):
        S.render_sequence(a_file, num_frames=1)

    # An empty folder is fine; an earlier render of ours is replaced without stale frames.
    ours = tmp_path / "ours"
    ours.mkdir()
    S.render_sequence(ours, num_frames=3, width=64, height=48)
    S.render_sequence(ours, num_frames=1, width=64, height=48)
    assert sorted(p.name for p in ours.iterdir()) == sorted(
        ["camera-intrinsics.txt", S.MARKER_NAME, "frame-000000.color.png", "frame-000000.depth.png", "frame-000000.pose.txt"])
    # A user file added to our folder makes it foreign again.
    (ours / "extra.txt").write_text("user data")
    with pytest.raises(FileExistsError):
        S.render_sequence(ours, num_frames=1, width=64, height=48)
    assert (ours / "extra.txt").exists() and (ours / "frame-000000.color.png").exists()
