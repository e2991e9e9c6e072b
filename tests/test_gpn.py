"""The GPN networks, a training step, checkpoints and their errors."""

import numpy as np
import pytest
import torch

from hmlfd.errors import HmlfdError
from hmlfd.grasping.gpn import PRESETS, Stage1Net, Stage2Net, crop, load_gpn, save_gpn


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_output_shapes(preset):
    cfg = PRESETS[preset]
    assert Stage1Net(cfg)(torch.zeros(2, 1, cfg.image_size, cfg.image_size)).shape == (2, 225)
    logits, height = Stage2Net(cfg)(torch.zeros(3, 1, cfg.crop_size, cfg.crop_size))
    assert logits.shape == (3, 486) and height.shape == (3,)


def test_a_training_step_lowers_the_loss_on_a_fixed_batch():
    cfg = PRESETS["default"]
    torch.manual_seed(0)
    x = torch.rand(4, 1, cfg.image_size, cfg.image_size)
    y = (torch.rand(4, 225) > 0.9).float()
    net = Stage1Net(cfg)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    loss_fn = torch.nn.BCEWithLogitsLoss()
    before = loss_fn(net(x), y).item()
    for _ in range(5):
        opt.zero_grad()
        loss = loss_fn(net(x), y)
        loss.backward()
        opt.step()
    assert loss_fn(net(x), y).item() < before
    from hmlfd.grasping.train import stage2_loss

    net2, xs = Stage2Net(cfg), torch.rand(6, 1, cfg.crop_size, cfg.crop_size)
    classes = torch.nn.functional.one_hot(torch.randint(0, 486, (6,)), 486).float()
    classes[0] = 0.0
    classes[0, [3, 9]] = 0.5  # a cell with two usable grasps
    ys = torch.cat([classes, torch.rand(6, 1) * 0.3], dim=1)  # class distribution, height
    opt = torch.optim.Adam(net2.parameters(), lr=1e-3)
    before = stage2_loss(net2(xs), ys).item()
    for _ in range(5):
        opt.zero_grad()
        stage2_loss(net2(xs), ys).backward()
        opt.step()
    assert stage2_loss(net2(xs), ys).item() < before


def overhead_depth(box_low, box_high, box_top, floor_distance=0.74, size=128, fov_y_deg=40.0):
    """(depth (size, size, 1), X_WC, K) of a camera like the pile scenario's (0.74 m over the
    floor at z = 0, image rows along x) seeing the floor and the top of one box (world xy corners,
    top height): a small ray caster, so that the map's test needs no renderer."""
    from pydrake.math import RigidTransform, RollPitchYaw

    f = size / 2 / np.tan(np.radians(fov_y_deg) / 2)
    K = np.array([[f, 0, size / 2 - 0.5], [0, f, size / 2 - 0.5], [0, 0, 1]])
    X_WC = RigidTransform(RollPitchYaw(np.radians([180, 0, 90])), [0, 0, floor_distance]).GetAsMatrix4()
    v, u = np.mgrid[0:size, 0:size]
    rays = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(K).T  # camera frame, z = 1
    down = rays @ X_WC[:3, :3].T  # world directions; -z component is the depth's rate of descent
    depth = np.full((size, size), floor_distance)
    at_top = (floor_distance - box_top) * down[..., :2] / -down[..., 2:3] + X_WC[:2, 3]
    hit = np.all((at_top >= box_low) & (at_top <= box_high), axis=-1)
    depth[hit] = floor_distance - box_top
    return depth[..., None].astype(np.float32), X_WC, K


def test_bin_height_map_puts_an_object_where_it_stands_and_crops():
    """The orthographic map places a raised box at its own xy wherever it stands in the view
    (the camera's image shows a box's top displaced outward by parallax), and crops pad."""
    from hmlfd.grasping.gpn import bin_height_map, cell_map_pixels, map_shape
    from hmlfd.grasping.labels import cell_centre, cell_of

    cfg, half = PRESETS["default"], np.array([0.20, 0.15])
    for centre in ([0.0, 0.0], [0.16, 0.11], [-0.17, -0.05]):
        low, high = np.array(centre) - 0.02, np.array(centre) + 0.02
        depth, X_WC, K = overhead_depth(low, high, box_top=0.10)
        heights = bin_height_map(depth, X_WC, K, np.eye(4), half, 0.0, cfg)
        assert heights.shape == (1, *map_shape(half, cfg)) == (1, 110, 85)
        rows, cols = np.nonzero(heights[0] > 0.5)
        xy = (np.column_stack([rows, cols]) + 0.5) * cfg.map_resolution - half - cfg.map_margin  # pixel centres
        assert abs(heights.max() - 1.0) < 1e-5 and heights.min() == 0.0  # 10 cm, in units of 0.1 m
        assert np.all(xy >= low - 0.004) and np.all(xy <= high + 0.004)  # within a pixel of the box
        assert len(rows) >= 0.8 * (0.04 / cfg.map_resolution) ** 2
        r, c, _ = cell_of(np.array(centre), half)
        u, v = cell_map_pixels(half, cfg)[r, c]
        expected = cell_centre(r, c, half)
        assert np.allclose((np.array([v, u]) + 0.5) * cfg.map_resolution - half - cfg.map_margin, expected, atol=1e-6)
    c = crop(heights, (u, v), 32)
    assert c.shape == (1, 32, 32)
    assert crop(heights, (0.0, 0.0), 32).shape == (1, 32, 32)  # padded at the border


def test_checkpoint_round_trip_and_errors(tmp_path):
    cfg = PRESETS["default"]
    s1, s2 = Stage1Net(cfg), Stage2Net(cfg)
    save_gpn(tmp_path / "nut", cfg, s1, s2, {"object": "nut"})
    cfg2, t1, t2, meta = load_gpn(tmp_path / "nut", "nut")
    assert cfg2 == cfg and meta["object"] == "nut"
    x = torch.rand(1, 1, 128, 128)
    assert torch.equal(s1(x), t1(x))
    with pytest.raises(HmlfdError, match="grasp skill for 'nut', not 'cup'"):
        load_gpn(tmp_path / "nut", "cup")
    with pytest.raises(HmlfdError, match="no GPN checkpoint"):
        load_gpn(tmp_path / "missing")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "gpn.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(HmlfdError, match="not a readable GPN checkpoint"):
        load_gpn(tmp_path / "bad")
    # weights that do not fit the config: a thesis config with default weights
    blob = torch.load(tmp_path / "nut" / "gpn.pt", weights_only=True)
    from dataclasses import asdict

    blob["config"] = asdict(PRESETS["thesis"])
    (tmp_path / "mismatch").mkdir()
    torch.save(blob, tmp_path / "mismatch" / "gpn.pt")
    with pytest.raises(HmlfdError, match="weights do not match its config"):
        load_gpn(tmp_path / "mismatch")


def test_mirror_augmentation_matches_the_mirrored_geometry():
    """A mirrored bin's labels: stage-2 classes of mirrored grasps, and the grid flips with the
    height map's axes."""
    from hmlfd.grasping.labels import stage2_class
    from hmlfd.grasping.gpn import cell_map_pixels, map_shape
    from hmlfd.grasping.train import MAP_FLIPS, augment_with_mirrors, mirror_class

    rng = np.random.default_rng(0)
    for _ in range(200):
        frac, yaw = rng.uniform(0.01, 0.99, 2), rng.uniform(0.01, np.pi - 0.01)
        if np.any(np.abs(frac * 9 - np.round(frac * 9)) < 1e-3) or abs(yaw / (np.pi / 6) - round(yaw / (np.pi / 6))) < 1e-3:
            continue  # a bin boundary: either side is right
        cls = stage2_class(frac, yaw)
        assert mirror_class(cls, True, False) == stage2_class([1 - frac[0], frac[1]], np.pi - yaw)
        assert mirror_class(cls, False, True) == stage2_class([frac[0], 1 - frac[1]], np.pi - yaw)
        assert mirror_class(cls, True, True) == stage2_class(1 - frac, yaw)

    # the height map's rows are the grid's rows: mirroring a map axis mirrors the cells exactly
    cfg = PRESETS["default"]
    pixels = cell_map_pixels(np.array([0.20, 0.15]), cfg)  # (15, 15, 2): u along cols, v along rows
    rows, cols = map_shape(np.array([0.20, 0.15]), cfg)
    assert MAP_FLIPS == {"rows": 0, "cols": 1}
    np.testing.assert_allclose(pixels[::-1, :, 1], rows - 1 - pixels[:, :, 1], atol=1e-4)
    np.testing.assert_allclose(pixels[:, ::-1, 0], cols - 1 - pixels[:, :, 0], atol=1e-4)

    part = {"x1": torch.arange(2 * 128 * 128, dtype=torch.float32).reshape(2, 1, 128, 128),
            "y1": torch.zeros(2, 225), "x2": torch.rand(3, 1, 32, 32), "y2": torch.nn.functional.one_hot(torch.tensor([0, 100, 485]), 486).float(),
            "h2": torch.tensor([0.1, 0.2, 0.3])}
    part["y1"][0, 0] = 1.0  # cell (0, 0)
    big = augment_with_mirrors(part, {"rows": 0, "cols": 1})
    assert big["x1"].shape == (8, 1, 128, 128) and big["y2"].shape == (12, 486)
    for k, (flip_rows, flip_cols) in enumerate(((True, False), (False, True), (True, True))):  # each mirror's class
        assert torch.equal(big["y2"][3 * (k + 1):3 * (k + 2)].argmax(dim=1),
                           torch.from_numpy(mirror_class(np.array([0, 100, 485]), flip_rows, flip_cols)))
    assert torch.equal(big["h2"], part["h2"].repeat(4))  # heights do not mirror
    grids = big["y1"].reshape(-1, 15, 15)
    assert grids[2, 14, 0] == 1 and grids[4, 0, 14] == 1 and grids[6, 14, 14] == 1  # each mirror moves the cell
    assert torch.equal(big["x1"][2], torch.flip(part["x1"][0], [1]))  # image rows reversed
    assert torch.equal(big["x2"][9], torch.flip(part["x2"][0], [1, 2]))


def test_the_skill_averages_its_mirrors_and_is_scored_on_its_validation_piles(tiny_nut_skill):
    """Stage 2 answers a mirrored crop with the mirrored grasp (the mean over the bin's mirrors),
    a skill trained without mirrors proposes from the image alone, and training scores the whole
    skill on its validation piles."""
    import json

    from hmlfd.grasping.labels import mirror_class
    from hmlfd.grasping.proposal import GraspProposal, load_skill

    library, piles = tiny_nut_skill
    cfg, stage1, stage2, meta = load_skill(library, "nut")
    proposal = GraspProposal(cfg, stage1, stage2, meta)
    assert len(proposal.views) == 4  # the pile camera looks straight down on the bin's centre
    assert len(GraspProposal(cfg, stage1, stage2, meta, mirrors=False).views) == 1
    assert len(GraspProposal(cfg, stage1, stage2, {**meta, "mirror_flips": {}}).views) == 1  # --no-augment
    crops = torch.rand(3, 1, cfg.crop_size, cfg.crop_size)
    p, h = proposal._refine(crops)
    assert np.allclose(p.sum(axis=1), 1.0, atol=1e-5)
    for view in proposal.views:
        p_m, h_m = proposal._refine(torch.flip(crops, proposal._image_axes(view, 2)))
        np.testing.assert_allclose(p_m, p[:, mirror_class(np.arange(486), *view)], atol=1e-6)
        np.testing.assert_allclose(h_m, h, atol=1e-5)

    valid = json.loads((library / "nut" / "metrics.json").read_text())["valid"]
    assert valid["proposal_piles"] == 1 and 0.0 <= valid["proposal_hit_rate"] <= 1.0
    assert valid["proposal_cell_positive_rate"] in (0.0, 1.0) and 0.0 <= valid["stage2_top1_usable"] <= 1.0
