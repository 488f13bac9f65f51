"""MVDesc: the model's shapes, the multi-view patches, a few training steps, the shipped weights,
and the descriptor in the registration pipeline (7-Scenes frames 600-999 only; 0-599 are training
data and appear here only in the training test)."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="MVDesc needs torch (pip install 'rmbp_rs[mvdesc]')")

import mvdesc  # noqa: E402
from mvdesc.model import MVDesc  # noqa: E402
from mvdesc.patches import PatchSettings, choose_views, multiview_patches, visibility  # noqa: E402

from conftest import require_data  # noqa: E402


@pytest.mark.parametrize("tower,size", [("light", 32), ("tfeat", 32), ("matchnet", 64)])
@pytest.mark.parametrize("dim", [32, 128])
@pytest.mark.parametrize("fusion,views", [("frn", 3), ("pool", 3), ("frn", 1)])
def test_model_gives_exactly_dim_unit_vectors(tower, size, dim, fusion, views):
    model = MVDesc(dim=dim, tower=tower, fusion=fusion, views=views).eval()
    out = model(torch.randn(5, views, size, size))
    assert out.shape == (5, dim)
    assert torch.allclose(out.norm(dim=1), torch.ones(5), atol=1e-5)
    with pytest.raises(ValueError, match="patches: expected"):
        model(torch.randn(5, views + 1, size, size))


def test_fuseption_is_what_separates_frn_from_pool():
    frn, pool = MVDesc(fusion="frn"), MVDesc(fusion="pool")
    assert hasattr(frn, "fuseption") and frn.fuseption is not None and pool.fuseption is None
    names = {n for n, _ in frn.fuseption.named_children()}
    assert names == {"conv3x3", "conv1x3", "conv3x1", "conv6"}
    assert frn.fuseption.conv6.out_channels == 64 and frn.fuseption.conv3x3.out_channels == 32


def test_bad_model_arguments_name_themselves():
    with pytest.raises(ValueError, match="tower"):
        MVDesc(tower="vgg")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="views"):
        MVDesc(views=0)


def _camera_scene():
    """A textured plane 2 m in front of three cameras that look at it from different sides."""
    height, width = 120, 160
    K = np.array([[100.0, 0, 80], [0, 100.0, 60], [0, 0, 1]])
    rng = np.random.default_rng(0)
    texture = rng.integers(0, 255, size=(height, width)).astype(np.uint8)
    poses, grays, depths = [], [], []
    for shift in (-0.2, 0.0, 0.2):
        T = np.eye(4)
        T[0, 3] = shift
        poses.append(T)
        # A fronto-parallel plane at z = 2: each camera sees the texture shifted by f * shift / z.
        grays.append(np.roll(texture, -int(round(100 * shift / 2.0)), axis=1))
        depths.append(np.full((height, width), 2.0, dtype=np.float32))
    return np.stack(grays), np.stack(depths), K, np.stack(poses)


def test_visibility_occlusion_and_view_choice():
    gray, depth, K, T = _camera_scene()
    points = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 1.0], [50.0, 0.0, 2.0]])  # on the plane, occluded, outside
    seen = visibility(points, depth, K, T, PatchSettings())
    assert seen.visible[0].all()
    assert not seen.visible[1].any(), "a point in front of the measured surface is not what the frame saw"
    assert not seen.visible[2].any()
    chosen = choose_views(seen.visible, seen.rays, 3, np.random.default_rng(0))
    assert sorted(chosen.frames[0].tolist()) == [0, 1, 2]
    assert chosen.num_distinct.tolist() == [3, 0, 0]
    assert (chosen.frames[1:] == -1).all()


def test_fewer_views_repeat_and_say_so():
    gray, depth, K, T = _camera_scene()
    depth[1:] = 0  # only the first frame has depth
    patches, selection = multiview_patches(np.array([[0.0, 0.0, 2.0]]), gray, depth, K, T, views=3, size=32)
    assert selection.num_distinct.tolist() == [1]
    assert selection.frames[0].tolist() == [0, 0, 0]
    assert torch.equal(patches[0, 0], patches[0, 1])


def test_patches_follow_the_metric_support():
    gray, depth, K, T = _camera_scene()
    small, _ = multiview_patches(np.array([[0.0, 0.0, 2.0]]), gray, depth, K, T, views=1, size=32, settings=PatchSettings(support_radius=0.05, orient=False))
    large, _ = multiview_patches(np.array([[0.0, 0.0, 2.0]]), gray, depth, K, T, views=1, size=32, settings=PatchSettings(support_radius=0.3, orient=False))
    # The plane's texture is white noise: a larger support averages more pixels per sample (the
    # pyramid), so its patch varies less.
    assert float(large.std()) < float(small.std())


@pytest.mark.parametrize("orient", [False, True])
def test_training_gather_cuts_the_patches_grid_sample_cuts(orient):
    # Training (and a GPU) cuts patches by one indexed read per pyramid level; descriptors use one
    # grid_sample per image and level. Same bilinear, edge-clamped samples: supports from 2 to 90
    # pixels (every pyramid level), centres up to and past the image's edge, any turn.
    from mvdesc.patches import _pyramid, extract_patches

    rng = np.random.default_rng(1)
    gray = rng.integers(0, 256, size=(7, 120, 160)).astype(np.uint8)
    n = 300
    frames = rng.integers(0, 7, size=n)
    pixels = (rng.uniform(-10, 1, size=(n, 2)) * [17, 13]).astype(np.float32) + [150, 110]
    depth = rng.uniform(0.3, 4.0, size=n).astype(np.float32)
    settings = PatchSettings(support_radius=0.2, orient=orient)
    kwargs = dict(size=32, settings=settings, extra_angle=rng.normal(0, 1, size=n).astype(np.float32))
    pyramid = _pyramid(torch.as_tensor(gray, dtype=torch.float32), 5)
    grid = extract_patches(None, frames, pixels, depth, 100.0, pyramid=pyramid, **kwargs)
    gather = extract_patches(None, frames, pixels, depth, 100.0, pyramid=pyramid, gather=True, **kwargs)
    assert grid.shape == gather.shape == (n, 32, 32)
    # Rounding of the coordinates (about 1e-5 px) shows as 0.01 grey levels on this white noise;
    # through the centroid's turn (orient) as up to 0.2. Half a pixel off would be tens of levels.
    assert float((grid - gather).abs().max()) < (0.5 if orient else 0.05), "the two paths differ by more than float rounding"


def test_training_frames_refuse_a_bad_camera(tmp_path):
    # The training reader checks what rmbp_rs.sequence checks: a non-rigid pose, NaN or zero focal
    # lengths, text in the intrinsics; each names its file.
    import shutil

    from mvdesc.frames import load_frames

    source = require_data("7scenes-redkitchen")
    folder = tmp_path / "seq"
    folder.mkdir()
    shutil.copy(source / "camera-intrinsics.txt", folder)
    for suffix in (".color.png", ".color.jpg", ".depth.png", ".pose.txt"):
        if (source / f"frame-000000{suffix}").is_file():
            shutil.copy(source / f"frame-000000{suffix}", folder)
    assert load_frames(folder, [0]).gray.shape[0] == 1
    pose = np.loadtxt(folder / "frame-000000.pose.txt")
    np.savetxt(folder / "frame-000000.pose.txt", pose * np.diag([2.0, 2.0, 2.0, 1.0]))
    with pytest.raises(ValueError, match="frame-000000.pose.txt' is not a rigid camera pose"):
        load_frames(folder, [0])
    np.savetxt(folder / "frame-000000.pose.txt", pose)
    K = np.loadtxt(folder / "camera-intrinsics.txt")
    for bad in (np.where(np.eye(3, dtype=bool), np.nan, K), K * 0):
        np.savetxt(folder / "camera-intrinsics.txt", bad)
        with pytest.raises(ValueError, match="camera-intrinsics.txt' is not a camera matrix"):
            load_frames(folder, [0])
    (folder / "camera-intrinsics.txt").write_text("abc 1 2\n")
    with pytest.raises(ValueError, match="camera-intrinsics.txt' is not a numeric matrix"):
        load_frames(folder, [0])


def test_training_frames_may_skip_frames():
    # --frames START:STOP:STEP: every STEP-th frame (a copy small enough to carry to a GPU machine).
    import argparse

    from mvdesc.cli import _frames
    from mvdesc.training import _range_text

    assert _frames("0:600") == range(0, 600) and _frames("0:600:2") == range(0, 600, 2)
    assert _range_text(range(0, 600, 2)) == "0:600:2" and _range_text(range(0, 600)) == "0:600"
    for bad in ("0:600:0", "5:5", "0", "a:b", "0:10:2:1", "-1:10"):
        with pytest.raises(argparse.ArgumentTypeError, match="--frames"):
            _frames(bad)


def test_blur_augmentation_blurs_each_view_by_its_own_sigma():
    from mvdesc.settings import TrainSettings
    from mvdesc.training import _blur

    rng = np.random.default_rng(0)
    patches = torch.as_tensor(rng.uniform(0, 255, size=(5, 32, 32)), dtype=torch.float32)
    out = _blur(patches, np.array([0.0, 0.1, 0.5, 1.0, 2.0]))
    assert torch.equal(out[:2], patches[:2]), "sigmas under 0.125 px leave the view as it is"
    spread = [float(out[i].std() / patches[i].std()) for i in range(2, 5)]
    assert spread[0] > spread[1] > spread[2] > 0.1, spread  # more blur, less white-noise contrast
    assert float((out.mean((1, 2)) - patches.mean((1, 2))).abs().max()) < 2.0, "blur keeps the mean grey"
    flat = torch.full((2, 32, 32), 77.0)
    assert float((_blur(flat, np.array([1.0, 3.0])) - 77).abs().max()) < 1e-3, "a flat view stays flat up to its edges"
    for bad in (-0.5, 5.0, float("nan")):
        with pytest.raises(ValueError, match="blur: expected"):
            TrainSettings(blur=bad)
    for bad in (-1.0, 25.0, float("inf")):
        with pytest.raises(ValueError, match="pixel_jitter: expected"):
            TrainSettings(pixel_jitter=bad)


def test_negative_radius_keeps_near_points_from_being_negatives():
    from mvdesc.settings import TrainSettings
    from mvdesc.training import contrastive_loss

    # Rows 0 and 1 are 8 cm apart and their descriptors near each other; row 2 is far from both.
    points = torch.tensor([[0.0, 0.0, 0.0], [0.08, 0.0, 0.0], [1.0, 0.0, 0.0]])
    a = torch.nn.functional.normalize(torch.tensor([[1.0, 0.0], [0.95, 0.3], [0.0, 1.0]]), dim=1)
    b = a.clone()
    near_loss, near = contrastive_loss(a, b, points)  # 6 cm: rows 0 and 1 are each other's hardest negatives
    far_loss, far = contrastive_loss(a, b, points, negative_radius=0.1)
    assert far["negative_distance"] > near["negative_distance"] + 0.5, (near, far)
    assert float(far_loss) == 0.0 < float(near_loss), "beyond the 0.6 margin, the far negatives cost nothing"
    # Every point within the radius of every other: no negatives at all, only the positive term.
    loss, stats = contrastive_loss(a, b, points * 0.01, negative_radius=0.1)
    assert float(loss) == 0.0 and np.isnan(stats["negative_distance"])
    for bad in (0.0, -0.1, 0.3, float("nan"), "0.1"):
        with pytest.raises(ValueError, match="negative_radius: expected"):
            TrainSettings(negative_radius=bad)


def test_learned_whitening_makes_positive_differences_white():
    # fit_whitening on a known distribution: positives differ along a few directions only, so
    # their difference covariance is far from isotropic; after the projection it is the identity.
    from mvdesc.training import fit_whitening

    rng = np.random.default_rng(0)
    mixing = torch.as_tensor(rng.normal(size=(6, 6)) * [3.0, 1.0, 0.3, 0.1, 0.1, 0.05], dtype=torch.float32)

    class Sampler:
        def batch(self, size, augment=True):
            assert augment is False, "the whitening is fitted on plain patches"
            base = torch.as_tensor(rng.normal(size=(size, 6)), dtype=torch.float32)
            noise = torch.as_tensor(rng.normal(size=(size, 6)), dtype=torch.float32) @ mixing
            return base + noise, base - noise, torch.zeros(size, 3)

    whitening = fit_whitening(torch.nn.Identity(), Sampler(), 4000, batch=256)
    assert whitening["pairs"] == 4000 and whitening["projection"].shape == (6, 6)
    p = whitening["projection"].double()
    covariance = (2 * mixing.T @ mixing).double() * 2  # of (a - b) = 2 noise
    white = p @ covariance @ p.T
    np.testing.assert_allclose(white.numpy(), np.eye(6), atol=0.15)
    with pytest.raises(ValueError, match="whiten_pairs: 5 pairs cannot fit"):
        fit_whitening(torch.nn.Identity(), Sampler(), 5)


def test_training_a_few_steps_lowers_the_loss(tmp_path):
    data = require_data("7scenes-redkitchen")
    from mvdesc.model import ModelSpec
    from mvdesc.settings import TrainSettings
    from mvdesc.training import train

    out = tmp_path / "tiny.pt"
    settings = TrainSettings(
        steps=24, batch=32, optimizer="adam", lr=2e-3, ref_stride=5, points_per_ref=40, checkpoint_every=12, threads=2, blur=1.0, pixel_jitter=3.0,
        whiten_pairs=256,
    )
    # Upright patches of a wider support: the weights carry the patch settings they were trained with.
    patch_settings = PatchSettings(support_radius=0.2, orient=False)
    meta = train(data, range(0, 40), out, ModelSpec(dim=32), settings, patch_settings, progress=False, log=lambda m: None)
    assert mvdesc.Describer(out).patch_settings == patch_settings
    state = torch.load(out.with_name(out.name + ".ckpt"), weights_only=False)
    losses = [h["loss"] for h in state["history"] if "loss" in h]
    assert losses[-1] < losses[0]
    assert meta["training"]["frames"] == [0, 40] and meta["training"]["frame_step"] == 1 and meta["training"]["steps"] == 24
    # The run ends with a learned whitening of its output, which the Describer applies.
    assert meta["whitening"] == {"pairs": 256, "frames": "0:40"}
    whitened = mvdesc.Describer(out)
    assert whitened.whitening is not None
    patches = torch.rand(6, 3, 32, 32) * 255
    raw = whitened.model(mvdesc.normalise(patches)).detach()
    mean, projection = whitened.whitening
    expected = torch.nn.functional.normalize((raw - mean) @ projection.T, dim=1).numpy()
    np.testing.assert_allclose(whitened.describe_patches(patches), expected, atol=1e-5)
    # --whiten-only: the same for an existing file, written beside it; the input is left as it was.
    from rmbp_rs.cli import main

    before = out.read_bytes()
    again = tmp_path / "again.pt"
    args = ["train-mvdesc", "--data", str(data), "--frames", "0:40", "--whiten-only", "--whiten-pairs", "128", "--quiet"]
    assert main([*args, "--init", str(out), "--out", str(again)]) == 0
    assert out.read_bytes() == before
    assert mvdesc.Describer(again).whitening is not None and mvdesc.Describer(again).training == whitened.training
    assert main([*args, "--init", str(out), "--out", str(again)]) == 2, "an existing --out is never overwritten"
    assert out.with_name("tiny.curve.png").is_file()
    # Resuming continues from the checkpoint's step, on the run's own frames and patch settings.
    longer = TrainSettings(**{**settings.__dict__, "steps": 30})
    more = train(data, range(0, 40), out, ModelSpec(dim=32), longer, patch_settings, resume=True, progress=False, log=lambda m: None)
    assert more["training"]["steps"] == 30
    # A session with nothing left to train (a finished run resumed) rewrites the same weights and
    # leaves a checkpoint that still resumes.
    for _ in range(2):
        again_meta = train(data, range(0, 40), out, ModelSpec(dim=32), longer, patch_settings, resume=True, progress=False, log=lambda m: None)
        assert again_meta["training"]["steps"] == 30
    # Other frames or patch settings are another run: the record would lie about the frames seen.
    with pytest.raises(ValueError, match=r"resume: the checkpoint's run has frames \[0, 40, 1\], this command \[0, 30, 1\]"):
        train(data, range(0, 30), out, ModelSpec(dim=32), longer, patch_settings, resume=True, progress=False, log=lambda m: None)
    with pytest.raises(ValueError, match="resume: the checkpoint's run has patch_settings"):
        train(data, range(0, 40), out, ModelSpec(dim=32), longer, resume=True, progress=False, log=lambda m: None)
    described = mvdesc.Describer(out).describe_patches(torch.rand(4, 3, 32, 32) * 255)
    assert described.shape == (4, 32)
    # --init: a run started from these weights starts from every one of them.
    from mvdesc.training import _init_weights

    started = MVDesc(dim=32)
    _init_weights(started, str(out), lambda m: None)
    trained = mvdesc.Describer(out).model.state_dict()
    assert all(torch.equal(v, trained[k]) for k, v in started.state_dict().items())
    with pytest.raises(ValueError, match="init_weights: .* is of model"):
        _init_weights(MVDesc(dim=128), str(out), lambda m: None)
    with pytest.raises(FileNotFoundError, match="init_weights: no such file"):
        _init_weights(started, str(tmp_path / "none.pt"), lambda m: None)
    with pytest.raises(ValueError, match="init_weights: give either"):
        TrainSettings(init_weights=str(out), init_tower="tfeat.params")


def test_tfeat_tower_starts_from_tfeat_and_ignores_exposure(tmp_path):
    path = require_data("tfeat") / "tfeat-liberty.params"
    from mvdesc.inference import TFeat
    from mvdesc.model import ModelSpec
    from mvdesc.settings import TrainSettings
    from mvdesc.training import _init_tower

    model = MVDesc(tower="tfeat").eval()
    _init_tower(model, str(path), lambda m: None)
    reference = TFeat()
    reference.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
    patches = torch.rand(6, 1, 32, 32) * 255
    # The tower is TFeat's feature network with TFeat's weights: the same maps on the same patches.
    assert torch.allclose(model.tower(patches), reference.features(patches), atol=1e-5)
    # Per-patch normalisation: a view's exposure and contrast change nothing.
    views = torch.rand(4, 3, 32, 32) * 100
    assert torch.allclose(model(views), model(views * 1.7 + 30), atol=1e-4)
    with pytest.raises(ValueError, match="init_tower: TFeat weights fit only tower='tfeat'"):
        _init_tower(MVDesc(tower="light"), str(path), lambda m: None)
    with pytest.raises(FileNotFoundError, match="init_tower: no such file"):
        _init_tower(model, str(tmp_path / "none.params"), lambda m: None)
    corrupt = tmp_path / "corrupt.params"
    torch.save({"conv.weight": torch.zeros(1)}, corrupt)
    with pytest.raises(ValueError, match="init_tower: .* is not a TFeat state dict"):
        _init_tower(model, str(corrupt), lambda m: None)
    with pytest.raises(ValueError, match="init_tower: expected a path"):
        TrainSettings(init_tower=3)  # type: ignore[arg-type]
    assert ModelSpec(tower="tfeat").patch_size == 32


def test_shipped_weights_load_and_are_small():
    from importlib import resources

    names = mvdesc.available_weights()
    assert mvdesc.default_weights() in names
    for name in names:
        path = resources.files("mvdesc") / "weights" / f"{name}.pt"
        assert path.stat().st_size <= 10 * 1024 * 1024, name
        describer = mvdesc.Describer(name)
        assert describer.training["frames"] == [0, 600], "shipped weights are trained on 7-Scenes frames 0-599 only"
    # The default carries its learned whitening (fitted on its training tracks); `-raw` is the same network without.
    default, raw = mvdesc.Describer(mvdesc.default_weights()), mvdesc.Describer("mvdesc-32-raw")
    assert default.whitening is not None and raw.whitening is None
    assert all(torch.equal(v, raw.model.state_dict()[k]) for k, v in default.model.state_dict().items())


def test_a_bad_whitening_in_a_weights_file_is_a_clear_error(tmp_path):
    blob = torch.load(mvdesc.weights_path("mvdesc-32"), weights_only=True)
    for name, whitening, message in (
        ("shape.pt", {**blob["whitening"], "projection": torch.eye(5)}, "does not fit a 32-d model"),
        ("nan.pt", {**blob["whitening"], "mean": torch.full((32,), float("nan"))}, "non-finite"),
        ("missing.pt", {"mean": blob["whitening"]["mean"]}, "does not fit a 32-d model"),
    ):
        torch.save({**blob, "whitening": whitening}, tmp_path / name)
        with pytest.raises(ValueError, match=message):
            mvdesc.Describer(tmp_path / name)


def test_bad_weights_are_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="neither a file nor a shipped model"):
        mvdesc.Describer("no-such-model")
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="not a readable MVDesc weights file"):
        mvdesc.Describer(corrupt)


def test_mvdesc_registers_7scenes_fragments_and_unites_with_fpfh():
    data = require_data("7scenes-redkitchen")
    from rmbp_rs.fragments import build_fragment, fragment_ground_truth
    from rmbp_rs.pipeline import DescriptorConfig, RegistrationConfig, register
    from rmbp_rs.stress import pose_errors

    source = build_fragment(data, (650, 700))
    target = build_fragment(data, (600, 650))
    truth = fragment_ground_truth(target, source)
    results = {}
    for kind in ("mvdesc", "mvdesc+fpfh"):
        result = register(source, target, config=RegistrationConfig(descriptors=DescriptorConfig(kind=kind)))
        rotation, translation = pose_errors(result.T_target_source, truth)
        assert result.converged and rotation < 5 and translation < 0.1, (kind, rotation, translation)
        views = result.parameters["descriptor_views_source"]
        assert sum(views.values()) == len(result.keypoints_source)
        results[kind] = result
    assert results["mvdesc+fpfh"].num_putative > results["mvdesc"].num_putative


def test_unseen_keypoints_take_part_in_no_mutual_match():
    # A keypoint no frame sees has no MVDesc descriptor; its stand-in must match nothing. Drawn
    # from one seeded stream on both sides, the k-th unseen keypoints of the two clouds once got
    # the same stand-in, a mutual match at distance 0 (152 wrong matches of 1,014 on this pair).
    data = require_data("7scenes-redkitchen")
    from rmbp_rs import InvalidInputError
    from rmbp_rs._engine import putative_matches
    from rmbp_rs.fragments import build_fragment
    from rmbp_rs.pipeline.multiview import describe_fragment

    described = {}
    for side, frames in (("source", (650, 700)), ("target", (600, 650))):
        fragment = build_fragment(data, frames)
        keypoints = fragment.points[:: max(1, len(fragment.points) // 1500)]
        behind = keypoints[:60] + [0.0, 0.0, 30.0]  # 30 m out: inside no image
        descriptors, views = describe_fragment(fragment, np.vstack([keypoints, behind]), weights="mvdesc-32", side=side)
        assert (views[-60:] == 0).all() and np.count_nonzero(views == 0) >= 60
        described[side] = descriptors, views
    (desc_source, views_source), (desc_target, views_target) = described["source"], described["target"]
    matches = putative_matches(desc_source, desc_target, mutual=True)
    assert len(matches) > 100
    assert (views_source[matches.pairs[:, 0]] > 0).all() and (views_target[matches.pairs[:, 1]] > 0).all()
    with pytest.raises(InvalidInputError, match="side: expected 'source' or 'target'"):
        describe_fragment(fragment, keypoints, weights="mvdesc-32", side="cloud")
    with pytest.raises(InvalidInputError, match="none of the 60 keypoints is seen"):
        describe_fragment(fragment, behind, weights="mvdesc-32", side="target")


def test_mvdesc_on_a_bare_cloud_is_a_clear_error():
    from rmbp_rs import InvalidInputError
    from rmbp_rs.pipeline import DescriptorConfig, RegistrationConfig, register

    cloud = np.random.default_rng(0).uniform(size=(2000, 3))
    with pytest.raises(InvalidInputError, match="needs the RGB-D views"):
        register(cloud, cloud, config=RegistrationConfig(descriptors=DescriptorConfig(kind="mvdesc")))
    # Both sides are checked before any work (the source's descriptors take seconds): a source
    # with views and a bare target fail at once, naming the target.
    from types import SimpleNamespace

    with_views = SimpleNamespace(**dict.fromkeys(("sequence_dir", "frame_ids", "intrinsics", "T_first_camera", "depth_scale")))
    with pytest.raises(InvalidInputError, match="target: descriptors.kind='mvdesc' needs the RGB-D views"):
        register(with_views, cloud, config=RegistrationConfig(descriptors=DescriptorConfig(kind="mvdesc+fpfh")))
    with pytest.raises(InvalidInputError, match="kind"):
        DescriptorConfig(kind="mvdesc+sift")


def test_unite_matches_keeps_each_pair_once_with_its_best_rank():
    from rmbp_rs._engine import PutativeMatches
    from rmbp_rs.pipeline import unite_matches

    a = PutativeMatches(pairs=np.array([[0, 1], [2, 3], [4, 5]]), distances=np.array([0.1, 0.5, 0.9], dtype=np.float32))
    b = PutativeMatches(pairs=np.array([[2, 3], [6, 7]]), distances=np.array([100.0, 900.0], dtype=np.float32))
    united = unite_matches([a, b])
    assert united.pairs.tolist() == [[0, 1], [2, 3], [4, 5], [6, 7]]
    assert united.distances.tolist() == [0.0, 0.0, 1.0, 1.0]  # [2, 3] is b's best
    assert unite_matches([a]) is a


def test_cli_mvdesc_errors_are_exit_status_2(tmp_path, capsys):
    from rmbp_rs.cli import main

    cloud = tmp_path / "cloud.xyz"
    np.savetxt(cloud, np.random.default_rng(0).uniform(size=(500, 3)))
    assert main(["register", str(cloud), str(cloud), "--descriptor", "mvdesc"]) == 2
    assert "needs the RGB-D views" in capsys.readouterr().err
    assert main(["train-mvdesc", "--data", str(tmp_path / "missing"), "--frames", "0:10", "--out", str(tmp_path / "w.pt")]) == 2
    assert "--data: no such folder" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["train-mvdesc", "--data", str(tmp_path), "--frames", "10:5", "--out", str(tmp_path / "w.pt")])
    # A wrong --init-tower fails before any frame is read (the folder holds no frames at all).
    empty = tmp_path / "seq"
    empty.mkdir()
    base = ["train-mvdesc", "--data", str(empty), "--frames", "0:10", "--quiet"]
    assert main([*base, "--out", str(tmp_path / "a.pt"), "--tower", "tfeat", "--init-tower", str(tmp_path / "none.params")]) == 2
    assert "init_tower: no such file" in capsys.readouterr().err
    assert main([*base, "--out", str(tmp_path / "b.pt"), "--tower", "light", "--init-tower", str(cloud)]) == 2
    assert "TFeat weights fit only tower='tfeat'" in capsys.readouterr().err
    assert main([*base, "--out", str(tmp_path / "new" / "c.pt"), "--blur", "-1"]) == 2
    assert "blur: expected a sigma" in capsys.readouterr().err
    assert not (tmp_path / "new").exists(), "a refused command creates no folder"
    assert main([*base, "--out", str(tmp_path / "c2.pt"), "--negative-radius", "0.5"]) == 2
    assert "negative_radius: expected metres in (0, 0.3)" in capsys.readouterr().err
    assert main([*base, "--out", str(tmp_path / "c3.pt"), "--pixel-jitter", "-2"]) == 2
    assert "pixel_jitter: expected image pixels" in capsys.readouterr().err
    assert main([*base, "--out", str(tmp_path / "d.pt"), "--whiten-only"]) == 2
    assert "--whiten-only: give the weights to whiten as --init" in capsys.readouterr().err
    assert main([*base, "--out", str(tmp_path / "e.pt"), "--whiten-only", "--init", str(tmp_path / "none.pt")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert main([*base, "--out", str(tmp_path / "f0.pt"), "--seed=-1"]) == 2
    assert "seed: expected an int >= 0, got -1" in capsys.readouterr().err
    assert main([*base, "--out", str(tmp_path / "f.pt"), "--whiten-pairs", "-1"]) == 2
    assert "whiten_pairs: expected an int >= 0" in capsys.readouterr().err
    # Too few pairs for a 32-d whitening fails before any frame is read (tmp_path holds none).
    assert main([*base, "--out", str(tmp_path / "g.pt"), "--whiten-pairs", "20"]) == 2
    assert "whiten_pairs: 20 pairs cannot fit a 32-d whitening" in capsys.readouterr().err
    shipped = str(mvdesc.weights_path("mvdesc-32-raw"))
    assert main([*base, "--out", str(tmp_path / "h.pt"), "--whiten-only", "--init", shipped, "--whiten-pairs", "20"]) == 2
    assert "whiten_pairs: 20 pairs cannot fit" in capsys.readouterr().err
    # The benchmark's held-out frames (600-999 of 7scenes-redkitchen) are refused without the flag
    # (an empty folder of that name: the refusal comes before any frame is read).
    held_out = tmp_path / "7scenes-redkitchen"
    held_out.mkdir()
    assert main(["train-mvdesc", "--data", str(held_out), "--frames", "500:700", "--out", str(tmp_path / "i.pt"), "--quiet"]) == 2
    assert "frames 600-699 of 7scenes-redkitchen are the benchmark's held-out frames" in capsys.readouterr().err
    main(["train-mvdesc", "--data", str(held_out), "--frames", "500:700", "--out", str(tmp_path / "j.pt"), "--quiet", "--allow-evaluation-frames"])
    assert "held-out frames" not in capsys.readouterr().err  # past the guard (then no frames to read)
    assert not list(tmp_path.glob("*.pt*")), "a failed start writes no weights or checkpoint"
    # A folder of another name whose frames link to held-out ones is refused as well.
    kitchen = require_data("7scenes-redkitchen")
    linked = tmp_path / "kitchen"
    linked.mkdir()
    for k in range(3):
        (linked / f"frame-{k:06d}.depth.png").symlink_to(kitchen / f"frame-{650 + k:06d}.depth.png")
    assert main(["train-mvdesc", "--data", str(linked), "--frames", "0:3", "--out", str(tmp_path / "l.pt"), "--quiet"]) == 2
    assert "frames 650-652 of 7scenes-redkitchen are the benchmark's held-out frames" in capsys.readouterr().err
    # Every file the run would write is checked first: the record beside the weights (OUT.json),
    # the curve, the --keep-at copies; the weights' own name must end in .pt.
    assert main([*base, "--out", str(tmp_path / "k.json")]) == 2
    assert "--out: expected a weights file name ending in .pt" in capsys.readouterr().err
    (tmp_path / "m.curve.png").write_bytes(b"the user's picture")
    assert main([*base, "--out", str(tmp_path / "m.pt")]) == 2
    assert "m.curve.png' exists" in capsys.readouterr().err
    (tmp_path / "n@5.json").write_text("{}")
    assert main([*base, "--out", str(tmp_path / "n.pt"), "--steps", "10", "--keep-at", "5"]) == 2
    assert "n@5.json' exists" in capsys.readouterr().err
    assert main([*base, "--out", str(tmp_path / "o.pt"), "--steps", "10", "--keep-at", "0", "11"]) == 2
    assert "--keep-at: expected steps in 1..10 (--steps), got [0, 11]" in capsys.readouterr().err
    assert main([*base, "--out", str(empty / "sub" / "p.pt")]) == 2
    assert "lies inside the --data folder" in capsys.readouterr().err
    assert (tmp_path / "m.curve.png").read_bytes() == b"the user's picture" and (tmp_path / "n@5.json").read_text() == "{}"
    # A corrupt or foreign checkpoint is named before any frame is read (the folder holds none).
    (tmp_path / "q.pt.ckpt").write_bytes(b"garbage")
    assert main([*base, "--out", str(tmp_path / "q.pt"), "--resume"]) == 2
    assert "resume: " in (err := capsys.readouterr().err) and "q.pt.ckpt' is not a readable checkpoint" in err
    torch.save({"spec": {}}, tmp_path / "r.pt.ckpt")
    assert main([*base, "--out", str(tmp_path / "r.pt"), "--resume"]) == 2
    assert "r.pt.ckpt' is not a training checkpoint (it lacks model" in capsys.readouterr().err


def test_average_precision_and_hpatches_maps():
    from rmbp_rs.bench.hpatches import average_precision, hpatches_maps

    # Ranked: hit, miss, hit -> AP = (1/1 + 2/3) / 2.
    assert average_precision(np.array([3.0, 2.0, 1.0]), np.array([True, False, True])) == pytest.approx((1 + 2 / 3) / 2)
    rng = np.random.default_rng(0)
    a = rng.normal(size=(200, 16)).astype(np.float32)
    perfect = hpatches_maps(a, a + 1e-3)
    assert perfect == {"verification_map": 1.0, "matching_map": 1.0, "retrieval_map": 1.0}
    chance = hpatches_maps(a, rng.normal(size=(200, 16)).astype(np.float32))
    assert chance["matching_map"] < 0.1 and chance["retrieval_map"] < 0.1


def test_patch_inputs_are_checked_by_name():
    gray, depth, K, T = _camera_scene()
    with pytest.raises(ValueError, match="points"):
        multiview_patches(np.zeros((4, 2)), gray, depth, K, T, views=3, size=32)
    with pytest.raises(ValueError, match="points"):
        multiview_patches(np.full((1, 3), np.nan), gray, depth, K, T, views=3, size=32)
    with pytest.raises(ValueError, match="gray"):
        multiview_patches(np.zeros((1, 3)), gray.astype(np.float32), depth, K, T, views=3, size=32)
    with pytest.raises(ValueError, match="depth"):
        multiview_patches(np.zeros((1, 3)), gray, depth[:, :10], K, T, views=3, size=32)
    with pytest.raises(ValueError, match="T_ref_camera"):
        multiview_patches(np.zeros((1, 3)), gray, depth, K, T[:2], views=3, size=32)
