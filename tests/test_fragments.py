"""RGB-D sequence reading and TSDF fragments, on the real 7-Scenes redkitchen sequence.

Bad-input cases run on a temporary copy of a few frames; /work/shared is never written. The two
50-frame fragments (about 10 s each to fuse) are built once per session into a temporary cache.
"""

from __future__ import annotations

import logging
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import require_data

from rmbp_rs._core import InvalidInputError
from rmbp_rs.fragments import (
    Fragment,
    build_fragment,
    build_fragments,
    fragment_cache_path,
    fragment_ground_truth,
    fragment_overlap,
    load_fragment,
    save_fragment,
)
from rmbp_rs.sequence import RGBDSequence

SCENE = "7scenes-redkitchen"


@pytest.fixture(scope="session")
def kitchen() -> RGBDSequence:
    return RGBDSequence.open(require_data(SCENE))


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("fragment-cache")


@pytest.fixture(scope="session")
def first_build(kitchen: RGBDSequence, cache_dir: Path) -> tuple[Fragment, float]:
    started = time.perf_counter()
    fragment = build_fragment(kitchen, (600, 650), cache_dir=cache_dir)
    return fragment, time.perf_counter() - started


@pytest.fixture(scope="session")
def fragment_600(first_build: tuple[Fragment, float]) -> Fragment:
    return first_build[0]


@pytest.fixture(scope="session")
def fragment_650(kitchen: RGBDSequence, cache_dir: Path) -> Fragment:
    return build_fragment(kitchen, range(650, 700), cache_dir=cache_dir)


def copy_frames(tmp_path: Path, frames: range = range(600, 603)) -> Path:
    """A sequence folder in tmp_path holding a copy of a few kitchen frames."""
    source = require_data(SCENE)
    target = tmp_path / "seq"
    target.mkdir()
    shutil.copy(source / "camera-intrinsics.txt", target)
    for frame_id in frames:
        for suffix in (".color.jpg", ".depth.png", ".pose.txt"):
            shutil.copy(source / f"frame-{frame_id:06d}{suffix}", target)
    return target


# --- sequence ---------------------------------------------------------------------------------


def test_sequence_layout(kitchen: RGBDSequence) -> None:
    assert kitchen.frame_ids == list(range(1000))
    assert len(kitchen) == 1000
    K = kitchen.intrinsics
    assert K.shape == (3, 3) and K.dtype == np.float64
    np.testing.assert_array_equal(K, [[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])
    assert kitchen.depth_scale == 1000.0
    assert kitchen.folder.is_absolute()


def test_depth_color_pose(kitchen: RGBDSequence) -> None:
    depth = kitchen.depth(600)
    assert depth.shape == (480, 640) and depth.dtype == np.float32
    valid = depth[depth > 0]
    # Indoor Kinect depths, metres: well inside (0.3, 10); most pixels measured.
    assert valid.size > 0.5 * depth.size
    assert 0.3 < float(np.median(valid)) < 5.0 and float(valid.max()) < 10.0
    raw = kitchen.depth_raw(600)
    np.testing.assert_allclose(depth, raw / 1000.0, rtol=1e-6)

    color = kitchen.color(600)
    assert color.shape == (480, 640, 3) and color.dtype == np.uint8
    gray = kitchen.gray(600)
    assert gray.shape == (480, 640) and gray.dtype == np.uint8
    assert 0 < int(gray.mean()) < 255

    for frame_id in (0, 600, 999):
        T = kitchen.pose(frame_id)
        assert T.shape == (4, 4) and T.dtype == np.float64
        np.testing.assert_allclose(T[3], [0, 0, 0, 1])
        np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-3)
        assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0, abs=1e-3)
    # A copy: callers may edit it without changing the sequence.
    kitchen.pose(600)[0, 0] = 99.0
    assert kitchen.pose(600)[0, 0] != 99.0


def test_invalid_kinect_depth_reads_as_missing(tmp_path: Path) -> None:
    import open3d as o3d

    folder = copy_frames(tmp_path, range(600, 601))
    raw = np.asarray(o3d.io.read_image(str(folder / "frame-000600.depth.png"))).copy()
    raw[:10, :10] = 65535
    o3d.io.write_image(str(folder / "frame-000600.depth.png"), o3d.geometry.Image(raw))
    depth = RGBDSequence.open(folder).depth(600)
    assert (depth[:10, :10] == 0).all()


def test_select_frames(kitchen: RGBDSequence) -> None:
    assert kitchen.select((600, 603)) == (600, 601, 602)
    assert kitchen.select(range(0, 10, 5)) == (0, 5)
    with pytest.raises(InvalidInputError, match=r"frames: .*990, 1010.*frames 0\.\.999"):
        kitchen.select((990, 1010))
    with pytest.raises(InvalidInputError, match="frames: .*empty"):
        kitchen.select((5, 5))
    with pytest.raises(InvalidInputError, match="frames: expected a range"):
        kitchen.select([1, 2])  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match="frame_id: 1000 is not in the sequence"):
        kitchen.depth(1000)


def test_bad_folders(tmp_path: Path) -> None:
    with pytest.raises(InvalidInputError, match="folder: no such directory"):
        RGBDSequence.open(tmp_path / "nowhere")
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    with pytest.raises(InvalidInputError, match="folder: .* is not a directory"):
        RGBDSequence.open(a_file)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InvalidInputError, match="folder: no frames"):
        RGBDSequence.open(empty)
    assert issubclass(InvalidInputError, ValueError)


def test_missing_frame_files(tmp_path: Path) -> None:
    folder = copy_frames(tmp_path)
    (folder / "frame-000601.depth.png").unlink()
    with pytest.raises(InvalidInputError, match=r"frame 601 has no depth file .*frame-000601\.depth\.png"):
        RGBDSequence.open(folder)
    shutil.copy(require_data(SCENE) / "frame-000601.depth.png", folder)
    (folder / "frame-000602.pose.txt").unlink()
    with pytest.raises(InvalidInputError, match=r"frame 602 has no pose file .*frame-000602\.pose\.txt"):
        RGBDSequence.open(folder)


def test_missing_color_is_reported_when_read(tmp_path: Path) -> None:
    folder = copy_frames(tmp_path)
    (folder / "frame-000600.color.jpg").unlink()
    sequence = RGBDSequence.open(folder)
    assert sequence.color_path(600) is None
    with pytest.raises(InvalidInputError, match=r"color: frame 600 has no colour file .*frame-000600\.color\.jpg"):
        sequence.color(600)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (None, "intrinsics: no such file"),
        ("585 0 320\n0 585 240\n", "must hold a 3x3 matrix"),
        ("585 0 320\n0 585 240\n0 0 1 0\n", "must hold a 3x3 matrix"),
        ("585 0 320\n0 nan 240\n0 0 1\n", "non-finite"),
        ("585 0 320\n0 -585 240\n0 0 1\n", r"focal lengths must be positive, got fx = 585\.0, fy = -585\.0"),
        ("585 0 320\n0 585 two\n0 0 1\n", "not a numeric matrix"),
        ("585 0 320\n0 585 240\n1 0 1\n", "not a pinhole K"),
    ],
)
def test_bad_intrinsics(tmp_path: Path, content: str | None, message: str) -> None:
    folder = copy_frames(tmp_path)
    path = folder / "camera-intrinsics.txt"
    if content is None:
        path.unlink()
    else:
        path.write_text(content)
    with pytest.raises(InvalidInputError, match=message):
        RGBDSequence.open(folder)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("1 0 0 0\n0 1 0 0\n0 0 1 0\n", "must hold a 4x4 matrix"),
        ("2 0 0 0\n0 2 0 0\n0 0 2 0\n0 0 0 1\n", "not a rotation"),
        ("-1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "not a rotation"),
        ("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 1 1\n", "last row must be"),
        ("1 0 0 inf\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "non-finite"),
    ],
)
def test_bad_pose(tmp_path: Path, content: str, message: str) -> None:
    folder = copy_frames(tmp_path)
    (folder / "frame-000601.pose.txt").write_text(content)
    sequence = RGBDSequence.open(folder)
    sequence.pose(600)
    with pytest.raises(InvalidInputError, match=rf"pose: .*frame-000601\.pose\.txt.*{message}"):
        sequence.pose(601)
    # A fragment reads every pose before fusing, so it fails at once.
    with pytest.raises(InvalidInputError, match=r"frame-000601\.pose\.txt"):
        build_fragment(sequence, (600, 603), cache=False)


def test_unreadable_images(tmp_path: Path) -> None:
    folder = copy_frames(tmp_path)
    (folder / "frame-000601.depth.png").write_bytes(b"not a png at all")
    (folder / "frame-000602.color.jpg").write_bytes(b"\xff\xd8 truncated")
    sequence = RGBDSequence.open(folder)
    with pytest.raises(InvalidInputError, match=r"depth: cannot read image .*frame-000601\.depth\.png"):
        sequence.depth(601)
    with pytest.raises(InvalidInputError, match=r"color: .*frame-000602\.color\.jpg' is a truncated JPEG"):
        sequence.color(602)
    # Cut copies: Open3D would decode what is there and return the rest as zeros, with no error.
    for name, what in (("frame-000600.depth.png", "depth"), ("frame-000600.color.jpg", "color")):
        data = (folder / name).read_bytes()
        (folder / name).write_bytes(data[: len(data) // 2])
        with pytest.raises(InvalidInputError, match=rf"{what}: .*{name.replace('.', '[.]')}' is a truncated (PNG|JPEG)"):
            sequence.depth(600) if what == "depth" else sequence.color(600)
        (folder / name).write_bytes(data)
    # An 8-bit image where 16-bit depth is expected.
    shutil.copy(folder / "frame-000600.color.jpg", tmp_path / "c.jpg")
    import open3d as o3d

    gray = np.asarray(o3d.io.read_image(str(tmp_path / "c.jpg")))[:, :, 0].copy()
    o3d.io.write_image(str(folder / "frame-000601.depth.png"), o3d.geometry.Image(gray))
    with pytest.raises(InvalidInputError, match="must be a single-channel 16-bit PNG, got dtype uint8"):
        sequence.depth(601)


# --- fragments ------------------------------------------------------------------------------------


def test_fragment_geometry(fragment_600: Fragment, kitchen: RGBDSequence) -> None:
    f = fragment_600
    assert f.frame_ids == tuple(range(600, 650))
    assert f.points.shape[0] > 20_000 and f.points.dtype == np.float64
    assert f.colors is None
    assert f.T_first_camera.shape == (50, 4, 4)
    np.testing.assert_array_equal(f.T_first_camera[0], np.eye(4))
    np.testing.assert_allclose(f.T_world_fragment, kitchen.pose(600))
    np.testing.assert_allclose(f.T_world_camera[17], kitchen.pose(617), atol=1e-9)
    np.testing.assert_array_equal(f.intrinsics, kitchen.intrinsics)
    assert f.sequence_dir == kitchen.folder
    assert not f.points.flags.writeable

    # In the first camera's frame: in front of it and within reach of the sensor (depth_max plus
    # the TSDF truncation band).
    z = f.points[:, 2]
    assert np.mean(z > 0) > 0.99
    assert np.mean(z < f.depth_max + 0.1) > 0.99

    # Project into frame 600: where the depth image has a value, most fused points agree with it
    # (the rest are surfaces the first frame sees occluded, fused from later frames).
    K = f.intrinsics
    depth = kitchen.depth(600)
    front = z > 0.1
    u = np.rint(K[0, 0] * f.points[front, 0] / z[front] + K[0, 2]).astype(int)
    v = np.rint(K[1, 1] * f.points[front, 1] / z[front] + K[1, 2]).astype(int)
    inside = (u >= 0) & (u < depth.shape[1]) & (v >= 0) & (v < depth.shape[0])
    measured = depth[v[inside], u[inside]]
    error = z[front][inside][measured > 0] - measured[measured > 0]
    assert np.mean(inside) > 0.6
    assert np.mean(np.abs(error) < 0.03) > 0.6
    assert abs(float(np.median(error))) < 0.01

    # The other way: nearly every pixel of frame 600 back-projects onto the fused surface.
    import open3d as o3d

    rows, cols = np.nonzero((depth > 0) & (depth < f.depth_max))
    d = depth[rows, cols].astype(np.float64)
    pixels = np.stack([(cols - K[0, 2]) * d / K[0, 0], (rows - K[1, 2]) * d / K[1, 1], d], axis=1)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pixels))
    nearest = np.asarray(cloud.compute_point_cloud_distance(f.to_open3d()))
    assert np.mean(nearest < 0.02) > 0.9


def test_fragment_cache_hit(
    first_build: tuple[Fragment, float], kitchen: RGBDSequence, cache_dir: Path, caplog: pytest.LogCaptureFixture
) -> None:
    fragment, first_seconds = first_build
    cached = fragment_cache_path(kitchen, (600, 650), cache_dir=cache_dir)
    assert cached.is_file() and cached.with_suffix(".json").is_file()
    stamp = cached.stat().st_mtime_ns
    with caplog.at_level(logging.INFO, logger="rmbp_rs.fragments"):
        started = time.perf_counter()
        again = build_fragment(require_data(SCENE), range(600, 650), cache_dir=cache_dir)
        seconds = time.perf_counter() - started
    assert any("cache hit" in record.getMessage() for record in caplog.records)
    assert cached.stat().st_mtime_ns == stamp
    np.testing.assert_array_equal(again.points, fragment.points)
    np.testing.assert_array_equal(again.T_first_camera, fragment.T_first_camera)
    print(f"first build {first_seconds:.1f} s, cache hit {seconds:.2f} s")
    # Other parameters are another cache entry.
    assert fragment_cache_path(kitchen, (600, 650), voxel_size=0.02, cache_dir=cache_dir) != cached
    assert fragment_cache_path(kitchen, (600, 649), cache_dir=cache_dir) != cached


def test_cache_key_follows_file_changes(tmp_path: Path) -> None:
    folder = copy_frames(tmp_path)
    before = fragment_cache_path(folder, (600, 603), cache_dir=tmp_path / "cache")
    pose = folder / "frame-000602.pose.txt"
    pose.write_text(pose.read_text() + "\n")
    assert fragment_cache_path(folder, (600, 603), cache_dir=tmp_path / "cache") != before


def test_save_load_round_trip(fragment_600: Fragment, tmp_path: Path) -> None:
    ply = save_fragment(fragment_600, tmp_path / "frag")
    assert ply == tmp_path / "frag.ply"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frag.json", "frag.ply"]  # no temporaries left
    for name in ("frag", "frag.ply", "frag.json"):
        loaded = load_fragment(tmp_path / name)
        np.testing.assert_array_equal(loaded.points, fragment_600.points)
        np.testing.assert_array_equal(loaded.T_first_camera, fragment_600.T_first_camera)
        np.testing.assert_array_equal(loaded.T_world_fragment, fragment_600.T_world_fragment)
        np.testing.assert_array_equal(loaded.intrinsics, fragment_600.intrinsics)
        assert loaded.frame_ids == fragment_600.frame_ids
        assert loaded.sequence_dir == fragment_600.sequence_dir
        assert (loaded.voxel_size, loaded.depth_scale, loaded.depth_max) == (0.01, 1000.0, 3.0)
        assert loaded.colors is None


def test_fusion_gives_the_same_array_every_time(tmp_path: Path) -> None:
    # Open3D's hash map returns the surface points in a run-dependent order; the fragment sorts
    # them, so two builds (colours too) are equal element for element, not only as sets.
    folder = copy_frames(tmp_path, range(600, 605))
    builds = [build_fragment(folder, (600, 605), integrate_color=True, cache=False) for _ in range(3)]
    for other in builds[1:]:
        np.testing.assert_array_equal(other.points, builds[0].points)
        np.testing.assert_array_equal(other.colors, builds[0].colors)
    points = builds[0].points
    assert len(points) > 1000 and (np.diff(points[:, 0]) >= 0).all()


def test_a_frame_without_depth_in_range_adds_nothing(tmp_path: Path) -> None:
    # A sensor dropout (all-zero depth) is skipped, not an abort inside Open3D's fusion; when no
    # frame has depth in range the error says so.
    import open3d as o3d

    folder = copy_frames(tmp_path, range(600, 603))
    empty = np.zeros_like(np.asarray(o3d.io.read_image(str(folder / "frame-000601.depth.png"))))
    o3d.io.write_image(str(folder / "frame-000601.depth.png"), o3d.geometry.Image(empty))
    fragment = build_fragment(folder, (600, 603), cache=False)
    assert len(fragment.points) > 1000
    with pytest.raises(InvalidInputError, match="frames: fusing frames 600..602 .* gave no points .*depth_max 0.01"):
        build_fragment(folder, (600, 603), depth_max=0.01, cache=False)


def test_colour_fusion_round_trip(tmp_path: Path) -> None:
    folder = copy_frames(tmp_path, range(600, 605))
    fragment = build_fragment(folder, (600, 605), integrate_color=True, cache=False)
    assert fragment.colors is not None and fragment.colors.shape == fragment.points.shape
    assert 0.0 <= fragment.colors.min() and fragment.colors.max() <= 1.0 and fragment.colors.std() > 0.01
    loaded = load_fragment(save_fragment(fragment, tmp_path / "coloured"))
    assert loaded.colors is not None
    np.testing.assert_array_equal(loaded.colors, fragment.colors)


def test_load_errors(fragment_600: Fragment, tmp_path: Path) -> None:
    with pytest.raises(InvalidInputError, match=r"no fragment manifest .*absent\.json"):
        load_fragment(tmp_path / "absent")
    save_fragment(fragment_600, tmp_path / "frag")
    manifest = (tmp_path / "frag.json").read_text()

    (tmp_path / "frag.json").write_text(manifest[: len(manifest) // 2])
    with pytest.raises(InvalidInputError, match=r"frag\.json.* is not readable JSON"):
        load_fragment(tmp_path / "frag")
    (tmp_path / "frag.json").write_text('{"format": "something else"}')
    with pytest.raises(InvalidInputError, match=r"frag\.json.* is not a fragment manifest"):
        load_fragment(tmp_path / "frag")
    (tmp_path / "frag.json").write_text(manifest)

    ply = (tmp_path / "frag.ply").read_bytes()
    # Corrupted point data with an intact header (the point count still agrees): only the digest
    # can catch it. (A truncated file is caught too, by the count or the digest, depending on how
    # Open3D fills what is missing, which is why this test corrupts instead.)
    third = len(ply) // 3
    (tmp_path / "frag.ply").write_bytes(ply[: 2 * third] + bytes(len(ply) - 2 * third))
    with pytest.raises(InvalidInputError, match=r"frag\.ply.* does not match the points_sha256 of its manifest"):
        load_fragment(tmp_path / "frag")
    (tmp_path / "frag.ply").write_bytes(ply[:third])
    with pytest.raises(InvalidInputError, match=r"frag\.ply"):
        load_fragment(tmp_path / "frag")
    fewer = Fragment(**{**vars(fragment_600), "points": fragment_600.points[:100]})
    save_fragment(fewer, tmp_path / "fewer")
    (tmp_path / "fewer.ply").replace(tmp_path / "frag.ply")
    with pytest.raises(InvalidInputError, match=rf"frag\.ply.* holds 100 points, its manifest .* says {len(fragment_600)}"):
        load_fragment(tmp_path / "frag")
    (tmp_path / "frag.ply").unlink()
    with pytest.raises(InvalidInputError, match=r"point cloud .*frag\.ply.* is missing"):
        load_fragment(tmp_path / "frag")


def test_save_refuses_sequence_inputs(tmp_path: Path) -> None:
    folder = copy_frames(tmp_path, range(600, 603))
    fragment = build_fragment(folder, (600, 603), cache=False)
    out = tmp_path / "out"
    out.mkdir()
    # A link that would make the output replace one of the sequence's own files.
    (out / "frag.json").symlink_to(folder / "frame-000600.pose.txt")
    before = (folder / "frame-000600.pose.txt").read_bytes()
    with pytest.raises(InvalidInputError, match="input file of the sequence"):
        save_fragment(fragment, out / "frag")
    assert (folder / "frame-000600.pose.txt").read_bytes() == before
    with pytest.raises(InvalidInputError, match="path: directory .* does not exist"):
        save_fragment(fragment, tmp_path / "missing" / "frag")


def test_build_fragments_small(tmp_path: Path) -> None:
    folder = copy_frames(tmp_path, range(600, 607))
    paths = build_fragments(folder, tmp_path / "out", frames_per_fragment=3, cache_dir=tmp_path / "cache", progress=False)
    # 7 frames make two runs of 3; the short tail is left out.
    assert [p.name for p in paths] == ["fragment_000.ply", "fragment_001.ply"]
    fragments = [load_fragment(p) for p in paths]
    assert [f.frame_ids for f in fragments] == [(600, 601, 602), (603, 604, 605)]
    with pytest.raises(InvalidInputError, match="frames_per_fragment: 10 is more than the 7 frames"):
        build_fragments(folder, tmp_path / "out2", frames_per_fragment=10, progress=False)
    with pytest.raises(InvalidInputError, match=r"frames: .*reaches outside the sequence"):
        build_fragments(folder, tmp_path / "out3", start=590, progress=False, cache=False)
    # The output folder: never among the frames, never '' (the current folder), creatable.
    for bad, message in ((folder / "frags", "lies inside the sequence folder"), ("", "out_dir: expected a folder path, got ''"),
                         (None, "out_dir: expected a folder path, got None"), ("/proc/no-such/x", "out_dir: cannot create")):
        with pytest.raises(InvalidInputError, match=message):
            build_fragments(folder, bad, frames_per_fragment=3, cache=False, progress=False)  # type: ignore[arg-type]
    assert not (folder / "frags").exists()


def test_fragment_fields_are_checked_by_name(fragment_600: Fragment, tmp_path: Path) -> None:
    import dataclasses

    f = fragment_600
    for field, value, message in (
        ("frame_ids", "01234", "frame_ids: expected a sequence of frame numbers"),
        ("frame_ids", [0.5, 1.5], "frame_ids: expected whole frame numbers"),
        ("frame_ids", None, "frame_ids: expected a sequence of frame numbers"),
        ("points", np.zeros((0, 3)), "points: a fragment needs at least one point"),
        ("points", [["a", "b", "c"]], "points: expected numbers"),
        ("intrinsics", np.zeros((3, 3)), "intrinsics: focal lengths must be > 0"),
        ("sequence_dir", None, "sequence_dir: expected a folder path"),
    ):
        with pytest.raises(InvalidInputError, match=message):
            dataclasses.replace(f, **{field: value})
    # Any iterable of whole numbers stands, an iterator too (read once).
    assert dataclasses.replace(f, frame_ids=iter(f.frame_ids)).frame_ids == f.frame_ids
    assert dataclasses.replace(f, frame_ids=np.asarray(f.frame_ids, dtype=np.int32)).frame_ids == f.frame_ids
    for bad in (None, 3, ""):
        with pytest.raises(InvalidInputError, match="path: expected a fragment file path"):
            load_fragment(bad)  # type: ignore[arg-type]
        with pytest.raises(InvalidInputError, match="path: expected a fragment file path"):
            save_fragment(f, bad)  # type: ignore[arg-type]


def test_bad_build_arguments(kitchen: RGBDSequence) -> None:
    with pytest.raises(InvalidInputError, match="integrate_color: expected True or False, got 'no'"):
        build_fragment(kitchen, (600, 602), integrate_color="no", cache=False)  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match="cache_dir: expected a folder path, got 5"):
        build_fragment(kitchen, (600, 602), cache_dir=5)  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match="voxel_size: expected a positive number, got 0"):
        build_fragment(kitchen, (600, 610), voxel_size=0, cache=False)
    with pytest.raises(InvalidInputError, match="depth_max"):
        build_fragment(kitchen, (600, 610), depth_max=-1.0, cache=False)
    with pytest.raises(InvalidInputError, match="frames: .*1500"):
        build_fragment(kitchen, (990, 1500), cache=False)
    with pytest.raises(InvalidInputError, match="depth_scale: 5000"):
        build_fragment(kitchen, (600, 610), depth_scale=5000.0, cache=False)


def test_consecutive_fragments_overlap(fragment_600: Fragment, fragment_650: Fragment) -> None:
    overlap = fragment_overlap(fragment_600, fragment_650)
    b_in_a = fragment_overlap(fragment_600, fragment_650, direction="b_in_a")
    a_in_b = fragment_overlap(fragment_600, fragment_650, direction="a_in_b")
    assert overlap == max(a_in_b, b_in_a)
    assert fragment_overlap(fragment_600, fragment_650, direction="min") == min(a_in_b, b_in_a)
    with pytest.raises(InvalidInputError, match="direction: expected .* got 'both'"):
        fragment_overlap(fragment_600, fragment_650, direction="both")  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match="distance: expected a positive number of metres, got -1"):
        fragment_overlap(fragment_600, fragment_650, distance=-1)
    assert overlap > 0.3 and min(a_in_b, b_in_a) > 0.3
    # Under a wrong transform (a 1 m shift) the overlap collapses: the ground truth is what aligns them.
    T_a_b = fragment_ground_truth(fragment_600, fragment_650)
    np.testing.assert_allclose(T_a_b, np.linalg.inv(fragment_600.T_world_fragment) @ fragment_650.T_world_fragment, atol=1e-9)
    shifted = Fragment(
        points=fragment_650.points,
        colors=None,
        sequence_dir=fragment_650.sequence_dir,
        frame_ids=fragment_650.frame_ids,
        intrinsics=fragment_650.intrinsics,
        T_first_camera=fragment_650.T_first_camera,
        T_world_fragment=fragment_650.T_world_fragment @ np.array(
            [[1, 0, 0, 1.0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=np.float64
        ),
        voxel_size=0.01,
        depth_scale=1000.0,
        depth_max=3.0,
    )
    assert fragment_overlap(fragment_600, shifted) < overlap / 2
    assert fragment_overlap(fragment_600, fragment_600) == 1.0
