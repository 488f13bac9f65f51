"""Point-cloud files are checked against their own headers before Open3D reads them: a truncated
or malformed file is an `InvalidInputError` naming the argument, the file and what is wrong,
where Open3D would return zeros, uninitialised memory or a cloud with lines dropped."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from conftest import require_data
from rmbp_rs._core import InvalidInputError

o3d = pytest.importorskip("open3d")

from rmbp_rs._cloud_files import check_cloud_file  # noqa: E402
from rmbp_rs.pipeline.clouds import load_cloud  # noqa: E402

N = 200
XYZ_FLOAT = "property float x\nproperty float y\nproperty float z\n"


def make_cloud(colors: bool = False, normals: bool = False, n: int = N):
    rng = np.random.default_rng(7)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(rng.normal(size=(n, 3))))
    if colors:
        cloud.colors = o3d.utility.Vector3dVector(rng.uniform(size=(n, 3)))
    if normals:
        cloud.normals = o3d.utility.Vector3dVector(rng.normal(size=(n, 3)))
    return cloud


def write(tmp_path: Path, file_name: str, cloud, **options) -> Path:
    path = tmp_path / file_name
    assert o3d.io.write_point_cloud(str(path), cloud, **options)
    return path


# Every format and encoding Open3D writes, with and without the attributes each can hold.
ROUND_TRIPS = [
    ("a.ply", {"write_ascii": True}, False, False),
    ("a.ply", {"write_ascii": True}, True, True),
    ("b.ply", {"write_ascii": False}, False, False),
    ("b.ply", {"write_ascii": False}, True, True),
    ("a.pcd", {"write_ascii": True}, False, False),
    ("a.pcd", {"write_ascii": True}, True, True),
    ("b.pcd", {"write_ascii": False}, False, False),
    ("b.pcd", {"write_ascii": False}, True, True),
    ("z.pcd", {"write_ascii": False, "compressed": True}, False, False),
    ("z.pcd", {"write_ascii": False, "compressed": True}, True, True),
    ("c.xyz", {}, False, False),
    ("c.pts", {}, False, False),
    ("c.pts", {}, True, False),
    ("c.xyzn", {}, False, True),
    ("c.xyzrgb", {}, True, False),
]


@pytest.mark.parametrize("file_name,options,colors,normals", ROUND_TRIPS)
def test_files_open3d_writes_pass(tmp_path, file_name, options, colors, normals):
    cloud = make_cloud(colors, normals)
    path = write(tmp_path, file_name, cloud, **options)
    assert check_cloud_file(path, "source") == N
    loaded = load_cloud(path, name="source")
    # Text formats round to 10 significant digits, PCD to float32.
    np.testing.assert_allclose(np.asarray(loaded.points), np.asarray(cloud.points), atol=1e-5)


@pytest.mark.parametrize("ascii", [True, False])
def test_mesh_ply_with_faces_passes(tmp_path, ascii):
    mesh = o3d.geometry.TriangleMesh.create_box()
    path = tmp_path / "mesh.ply"
    assert o3d.io.write_triangle_mesh(str(path), mesh, write_ascii=ascii)
    assert b"property list" in path.read_bytes()[:1000]
    assert len(load_cloud(path, name="target").points) == len(mesh.vertices)


def test_big_endian_ply_passes_and_reads_the_same_points(tmp_path):
    points = np.random.default_rng(3).normal(size=(N, 3))
    header = f"ply\nformat binary_big_endian 1.0\nelement vertex {N}\n{XYZ_FLOAT}end_header\n"
    path = tmp_path / "be.ply"
    path.write_bytes(header.encode() + points.astype(">f4").tobytes())
    assert check_cloud_file(path, "source") == N
    np.testing.assert_allclose(np.asarray(load_cloud(path, name="source").points), points, atol=1e-6)


def test_files_the_project_writes_pass(tmp_path):
    from rmbp_rs.fragments import Fragment, load_fragment, save_fragment
    from rmbp_rs.render import write_aligned_ply

    points = np.asarray(make_cloud().points)
    aligned = tmp_path / "aligned.ply"
    write_aligned_ply(aligned, points, points + 1.0, np.eye(4))
    assert len(load_cloud(aligned, name="source").points) == 2 * N

    fragment = Fragment(
        points=points,
        colors=np.full((N, 3), 0.5),
        sequence_dir=tmp_path / "sequence",
        frame_ids=(0,),
        intrinsics=np.array([[585.0, 0, 320], [0, 585, 240], [0, 0, 1]]),
        T_first_camera=np.eye(4)[None],
        T_world_fragment=np.eye(4),
        voxel_size=0.01,
        depth_scale=1000.0,
        depth_max=3.0,
    )
    ply = save_fragment(fragment, tmp_path / "fragment")
    assert len(load_cloud(ply, name="source").points) == N
    np.testing.assert_array_equal(load_fragment(ply).points, points)
    # A truncated fragment PLY is named as such, before its digest is compared.
    ply.write_bytes(ply.read_bytes()[:-100])
    with pytest.raises(InvalidInputError, match=r"path: .*fragment\.ply.* is truncated"):
        load_fragment(ply)


# --- truncated and malformed files ---------------------------------------------------------------


def test_truncated_binary_ply(tmp_path):
    path = write(tmp_path, "cut.ply", make_cloud(), write_ascii=False)
    header = path.read_bytes().index(b"end_header\n") + len(b"end_header\n")
    for keep in (header + 1000, path.stat().st_size - 5):
        (tmp_path / "short.ply").write_bytes(path.read_bytes()[:keep])
        message = (
            rf"source: .*short\.ply.* is truncated: its header declares {N} vertices of 24 bytes "
            rf"\({24 * N:,} bytes after the header\), the file holds {keep - header:,}$"
        )
        with pytest.raises(InvalidInputError, match=message):
            load_cloud(tmp_path / "short.ply", name="source")


def test_binary_ply_longer_than_its_header(tmp_path):
    path = write(tmp_path, "long.ply", make_cloud(), write_ascii=False)
    path.write_bytes(path.read_bytes() + bytes(24))
    with pytest.raises(InvalidInputError, match=rf"target: .*long\.ply.* holds {24 * N + 24:,} bytes after its header"):
        load_cloud(path, name="target")


def test_truncated_binary_mesh_ply_in_its_vertices(tmp_path):
    mesh = o3d.geometry.TriangleMesh.create_sphere(resolution=20)
    path = tmp_path / "mesh.ply"
    assert o3d.io.write_triangle_mesh(str(path), mesh, write_ascii=False)
    data = path.read_bytes()
    path.write_bytes(data[: data.index(b"end_header\n") + 100])
    message = r"is truncated: its header declares .* vertices of .* and .* faces of at least 1 bytes \(at least"
    with pytest.raises(InvalidInputError, match=message):
        load_cloud(path, name="source")


def test_truncated_ascii_ply(tmp_path):
    path = write(tmp_path, "cut.ply", make_cloud(), write_ascii=True)
    lines = path.read_text().splitlines(keepends=True)
    header = lines.index("end_header\n") + 1
    # Cut between lines: fewer lines than vertices.
    (tmp_path / "lines.ply").write_text("".join(lines[: header + 50]))
    message = rf"source: .*lines\.ply.* is truncated: its header declares {N} vertices .* the file holds 50 data lines"
    with pytest.raises(InvalidInputError, match=message):
        load_cloud(tmp_path / "lines.ply", name="source")
    # Cut inside the last vertex line: as many lines, the last one short.
    last = lines[-1].split()
    (tmp_path / "mid.ply").write_text("".join(lines[:-1]) + last[0] + " " + last[1][:2])
    with pytest.raises(InvalidInputError, match=rf"mid\.ply.* has a malformed line {len(lines)}: 2 values, expected 3"):
        load_cloud(tmp_path / "mid.ply", name="source")


@pytest.mark.parametrize("encoding", ["ascii", "binary_little_endian"])
def test_header_only_ply(tmp_path, encoding):
    path = tmp_path / "header.ply"
    path.write_text(f"ply\nformat {encoding} 1.0\nelement vertex 1000\n{XYZ_FLOAT}end_header\n")
    size = r" \(1,000 lines\)" if encoding == "ascii" else r" of 12 bytes \(12,000 bytes after the header\), the file holds 0$"
    message = r"target: .*header\.ply.* is truncated: its header declares 1,000 vertices" + size
    with pytest.raises(InvalidInputError, match=message):
        load_cloud(path, name="target")


@pytest.mark.parametrize(
    "content,match",
    [
        (b"", r"is empty"),
        (b"PLY\n", r"is not a PLY file"),
        (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n", r"has no 'end_header' line"),
        (b"ply\nformat ascii 1.0\nelement vertex three\nend_header\n", r"malformed PLY header: line 3 is 'element vertex three'"),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float128 x\nend_header\n", r"malformed PLY header: line 4"),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n0 0\n",
         r"no 'element vertex' with properties x, y, z"),
        (f"ply\nelement vertex 1\n{XYZ_FLOAT}end_header\n0 0 0\n".encode(), r"without a 'format' line"),
        (f"ply\nformat ascii 1.0\nelement vertex 1\n{XYZ_FLOAT}end_header\n0 0 0\n1 1 1\n".encode(),
         r"holds 2 data lines, more than the 1"),
    ],
)  # fmt: skip
def test_malformed_ply(tmp_path, content, match):
    path = tmp_path / "bad.ply"
    path.write_bytes(content)
    with pytest.raises(InvalidInputError, match=r"source: .*bad\.ply.* " + match):
        load_cloud(path, name="source")


def test_garbage_xyz_line(tmp_path):
    path = tmp_path / "garbage.xyz"
    path.write_text("0 0 0\n1 1 1\n\nfoo bar baz\n2 2 2\n")
    message = r"source: .*garbage\.xyz.* has a malformed line 4: 'foo' is not a number, in 'foo bar baz'"
    with pytest.raises(InvalidInputError, match=message):
        load_cloud(path, name="source")


@pytest.mark.parametrize(
    "file_name,content,match",
    [
        ("short.xyz", "0 0 0\n1 1\n", r"malformed line 2: 2 values, expected 3"),
        ("two.xyz", "0 0\n1 1\n", r"malformed line 1: 2 values, expected at least 3"),
        ("comma.xyz", "0 0 0\n1,1,1\n", r"malformed line 2: 1 values"),
        ("five.xyzn", "0 0 0 0 0 1\n1 1 1 0 0\n", r"malformed line 2: 5 values, expected 6"),
        ("short.pts", "3\n0 0 0\n1 1 1\n", r"is truncated: its first line declares 3 points, 2 lines follow"),
        ("long.pts", "1\n0 0 0\n1 1 1\n", r"holds 2 point lines, its first line declares 1"),
        ("blank.pts", "3\n0 0 0\n\n1 1 1\n2 2 2\n", r"has a blank line 3"),
        ("count.pts", "0 0 0\n1 1 1\n", r"first line '0 0 0' is not a point count"),
        ("five.pts", "2\n0 0 0 1 2\n1 1 1 1 2\n", r"malformed line 2: 5 values, expected 3, 4, 6 or 7"),
        ("colour.pts", "2\n0 0 0 0.5 10 20 30\n1 1 1 0.5 10 20.5 30\n", r"malformed line 3: colour '20.5' is not an integer"),
    ],
)
def test_malformed_text_files(tmp_path, file_name, content, match):
    path = tmp_path / file_name
    path.write_text(content)
    with pytest.raises(InvalidInputError, match=rf"source: .*{file_name}.* " + match):
        load_cloud(path, name="source")


def test_truncated_pcd(tmp_path):
    binary = write(tmp_path, "b.pcd", make_cloud(), write_ascii=False)
    data = binary.read_bytes()
    binary.write_bytes(data[:-7])
    header = data.index(b"DATA binary\n") + len(b"DATA binary\n")
    message = (
        rf"b\.pcd.* is truncated: its header declares {N} points of 12 bytes \({12 * N:,} bytes after the header\), "
        rf"the file holds {len(data) - 7 - header:,}$"
    )
    with pytest.raises(InvalidInputError, match=message):
        load_cloud(binary, name="source")

    compressed = write(tmp_path, "z.pcd", make_cloud(), write_ascii=False, compressed=True)
    data = compressed.read_bytes()
    compressed.write_bytes(data[:-7])
    with pytest.raises(InvalidInputError, match=r"z\.pcd.* is truncated: its compressed block is"):
        load_cloud(compressed, name="source")
    compressed.write_bytes(data[: data.index(b"binary_compressed\n") + len(b"binary_compressed\n") + 4])
    with pytest.raises(InvalidInputError, match=r"z\.pcd.* lacks the 8-byte size prefix"):
        load_cloud(compressed, name="source")

    ascii = write(tmp_path, "a.pcd", make_cloud(), write_ascii=True)
    lines = ascii.read_text().splitlines(keepends=True)
    ascii.write_text("".join(lines[:-10]))
    message = rf"a\.pcd.* is truncated: its header declares POINTS {N}, the file holds {N - 10} data lines"
    with pytest.raises(InvalidInputError, match=message):
        load_cloud(ascii, name="source")
    ascii.write_text("".join(lines[:-1]) + "1 2\n")
    with pytest.raises(InvalidInputError, match=rf"a\.pcd.* has a malformed line {len(lines)}: 2 values, expected 3"):
        load_cloud(ascii, name="source")


def test_malformed_pcd_header(tmp_path):
    path = tmp_path / "bad.pcd"
    path.write_text("FIELDS x y\nSIZE 4 4\nPOINTS 1\nDATA ascii\n0 0\n")
    with pytest.raises(InvalidInputError, match=r"no fields x, y, z"):
        load_cloud(path, name="source")
    path.write_text("FIELDS x y z\nSIZE 4 4\nPOINTS 1\nDATA ascii\n0 0 0\n")
    with pytest.raises(InvalidInputError, match=r"malformed PCD header: SIZE '4 4' for 3 fields"):
        load_cloud(path, name="source")
    path.write_text("FIELDS x y z\nPOINTS 1\nDATA lzma\n0 0 0\n")
    with pytest.raises(InvalidInputError, match=r"DATA 'lzma'"):
        load_cloud(path, name="source")
    path.write_bytes(b"FIELDS x y z\nPOINTS 1\n" + struct.pack("<3f", 0, 0, 0))
    with pytest.raises(InvalidInputError, match=r"has no 'DATA' line"):
        load_cloud(path, name="source")


def test_non_finite_point_in_a_file(tmp_path):
    path = tmp_path / "nan.xyz"
    path.write_text("0 0 0\n1 nan 1\n2 2 inf\n")
    message = r"source: .*nan\.xyz.* holds 2 points with a non-finite coordinate, the first point 1"
    with pytest.raises(InvalidInputError, match=message):
        load_cloud(path, name="source")


def test_cli_register_exits_2_on_a_truncated_file(tmp_path, capsys):
    from rmbp_rs.cli import main

    good = write(tmp_path, "good.ply", make_cloud(), write_ascii=False)
    cut = tmp_path / "cut.ply"
    cut.write_bytes(good.read_bytes()[:1000])
    assert main(["register", str(cut), str(good)]) == 2
    assert "source: " in (err := capsys.readouterr().err) and "cut.ply" in err and "is truncated" in err, err


def test_bench_reader_shares_the_check(tmp_path):
    from rmbp_rs.bench.cases import _read_cloud

    good = write(tmp_path, "cloud_bin_0.ply", make_cloud(), write_ascii=False)
    good.write_bytes(good.read_bytes()[:-1])
    with pytest.raises(InvalidInputError, match=r"--data: .*cloud_bin_0\.ply.* is truncated"):
        _read_cloud(good)


def test_real_3dmatch_fragment_passes_and_its_truncation_is_caught(tmp_path):
    real = require_data("3dmatch-redkitchen/cloud_bin_0.ply")
    declared = check_cloud_file(real, "source")
    assert declared > 0
    cut = tmp_path / "trunc.ply"
    cut.write_bytes(real.read_bytes()[:300_000])
    message = rf"source: .*trunc\.ply.* is truncated: its header declares {declared:,} vertices"
    with pytest.raises(InvalidInputError, match=message):
        load_cloud(cut, name="source")
