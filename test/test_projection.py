"""Cylindrical projection and projection mask (spec section 1)."""
import math

import numpy as np
import pytest
import torch

from regformer_ros.model.projection import MASK_NEG, pad_batch, pixel_coords, project
from regformer_ros.protocol import SENSOR_PRESETS, sensor_preset

KITTI = SENSOR_PRESETS["kitti"]


def point_at(row, col, r, sensor=KITTI):
    """A point at range r whose direction is the centre of pixel (row, col)."""
    el = math.radians(sensor.fov_up_deg - row * (sensor.fov_up_deg - sensor.fov_down_deg) / (sensor.height - 1))
    az = math.pi - (col + 0.5) * 2 * math.pi / sensor.width
    return [r * math.cos(el) * math.cos(az), r * math.cos(el) * math.sin(az), r * math.sin(el)]


@pytest.mark.parametrize("row,col", [(0, 0), (10, 100), (32, 896), (63, 1791), (5, 1500)])
def test_point_lands_in_its_pixel(row, col):
    p = torch.tensor([[point_at(row, col, 12.0)]])
    img, mask = project(p, KITTI)
    filled = (mask[0] == 0).nonzero().tolist()
    assert filled == [[row, col]]
    assert torch.allclose(img[0, row, col], p[0, 0])


def test_forward_direction_is_centre_column():
    row, col, ok = pixel_coords(torch.tensor([[10.0, 0.0, 0.0]]), KITTI)
    assert col.item() == KITTI.width // 2 and ok.item()


def test_nearest_point_wins_collision_in_any_order():
    near, far = point_at(20, 300, 5.0), point_at(20, 300, 30.0)
    for pts in ([near, far], [far, near]):
        img, mask = project(torch.tensor([pts]), KITTI)
        assert (mask == 0).sum() == 1
        assert torch.allclose(img[0, 20, 300], torch.tensor(near))


def test_out_of_fov_far_nan_and_zero_points_are_dropped():
    up = [10.0, 0.0, 10.0 * math.tan(math.radians(KITTI.fov_up_deg + 3))]
    down = [10.0, 0.0, 10.0 * math.tan(math.radians(KITTI.fov_down_deg - 3))]
    far = point_at(40, 10, KITTI.max_range + 5.0)
    pts = torch.tensor([[up, down, far, [0.0, 0.0, 0.0], [float("nan"), 1.0, 1.0], point_at(40, 10, 20.0)]])
    img, mask = project(pts, KITTI)
    assert (mask == 0).sum().item() == 1
    assert mask[0, 40, 10] == 0


def test_clamp_fov_option_keeps_out_of_fov_points_at_the_border():
    up = [10.0, 0.0, 10.0 * math.tan(math.radians(KITTI.fov_up_deg + 3))]
    img, mask = project(torch.tensor([[up]]), sensor_preset("kitti", clamp_fov=True))
    assert (mask[0, 0] == 0).sum() == 1


def test_mask_marks_exactly_the_filled_pixels():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-40, 40, (1, 20000, 3)).astype(np.float32)
    pts[..., 2] = rng.uniform(-8, 0.5, (1, 20000))
    img, mask = project(torch.from_numpy(pts), KITTI)
    filled = img.abs().sum(-1) > 0
    assert torch.equal(filled, mask == 0)
    assert set(mask.unique().tolist()) <= {0.0, MASK_NEG}
    row, col, ok = pixel_coords(torch.from_numpy(pts[0]), KITTI)
    horiz = np.linalg.norm(pts[0, :, :2], axis=1)
    keep = ok.numpy() & (horiz <= KITTI.max_range) & (np.linalg.norm(pts[0], axis=1) >= KITTI.min_range)
    n_pix = len(set(zip(row.numpy()[keep].tolist(), col.numpy()[keep].tolist())))
    assert int(filled.sum()) == n_pix


def test_batched_with_different_point_counts_equals_single():
    rng = np.random.default_rng(1)
    clouds = [rng.uniform(-30, 30, (n, 3)).astype(np.float32) for n in (500, 3000, 1)]
    for c in clouds:
        c[:, 2] = rng.uniform(-5, 0.3, len(c))
    pts, valid = pad_batch(clouds)
    img, mask = project(pts, KITTI, valid)
    for b, c in enumerate(clouds):
        i1, m1 = project(torch.from_numpy(c)[None], KITTI)
        assert torch.equal(img[b], i1[0]) and torch.equal(mask[b], m1[0])


def test_other_sensor_presets_shape():
    for name in ("nuscenes", "vlp16"):
        s = SENSOR_PRESETS[name]
        img, mask = project(torch.tensor([[point_at(3, 7, 10.0, s)]]), s)
        assert img.shape == (1, s.height, s.width, 3)
        assert mask[0, 3, 7] == 0


def test_bad_input_shape_raises():
    with pytest.raises(ValueError):
        project(torch.zeros(10, 3), KITTI)
