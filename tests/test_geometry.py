"""Geometry: pose matrices, back-projection/projection and view synthesis."""
from __future__ import annotations

import math

import pytest
import torch
from kornia.geometry.depth import warp_frame_depth

from physdepth.errors import UserError
from physdepth.geometry import backproject, pixel_grid, pose_vec_to_matrix, project, warp


def _intrinsics(batch: int, height: int, width: int, f: float = 40.0) -> torch.Tensor:
    K = torch.tensor([[f, 0.0, (width - 1) / 2], [0.0, f * 1.1, (height - 1) / 2], [0.0, 0.0, 1.0]])
    return K.expand(batch, 3, 3).clone()


def test_pose_matrix_rotation_and_translation():
    # A quarter turn about z maps x to y; the translation is the last column.
    T = pose_vec_to_matrix(torch.tensor([[0.0, 0.0, math.pi / 2]]), torch.tensor([[1.0, 2.0, 3.0]]))
    assert torch.allclose(T[0, :3, :3] @ torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 1.0, 0.0]), atol=1e-6)
    assert torch.allclose(T[0, :3, 3], torch.tensor([1.0, 2.0, 3.0]))
    assert torch.equal(T[0, 3], torch.tensor([0.0, 0.0, 0.0, 1.0]))


def test_pose_matrix_invert_is_inverse_for_any_leading_shape():
    torch.manual_seed(0)
    aa, t = torch.randn(2, 3, 3) * 0.5, torch.randn(2, 3, 3)
    T = pose_vec_to_matrix(aa, t)
    T_inv = pose_vec_to_matrix(aa, t, invert=True)
    assert T.shape == (2, 3, 4, 4)
    eye = torch.eye(4).expand(2, 3, 4, 4)
    assert torch.allclose(T @ T_inv, eye, atol=1e-5)
    assert torch.allclose(T_inv, torch.linalg.inv(T), atol=1e-5)


def test_pose_matrix_rejects_bad_shapes():
    with pytest.raises(UserError):
        pose_vec_to_matrix(torch.zeros(2, 4), torch.zeros(2, 3))


def test_backproject_then_project_with_identity_returns_pixel_grid():
    torch.manual_seed(1)
    height, width = 7, 9
    for batch in (1, 3):  # the cached grid must not depend on the batch size
        K = _intrinsics(batch, height, width)
        depth = torch.rand(batch, 1, height, width) * 20 + 0.5
        points = backproject(depth, torch.linalg.inv(K))
        assert points.shape == (batch, 3, height * width)
        assert torch.allclose(points[:, 2], depth.reshape(batch, -1), atol=1e-5)  # z is the depth
        pix = project(points, K, torch.eye(4).expand(batch, 4, 4))
        grid = pixel_grid(height, width)[:2].T
        assert torch.allclose(pix, grid.expand(batch, -1, -1), atol=1e-3)


def test_warp_identity_pose_returns_source():
    torch.manual_seed(2)
    source = torch.rand(2, 3, 10, 12)
    depth = torch.rand(2, 1, 10, 12) * 10 + 1
    warped, valid = warp(source, depth, torch.eye(4).expand(2, 4, 4), _intrinsics(2, 10, 12))
    assert torch.allclose(warped, source, atol=1e-5)
    assert valid.dtype == torch.bool and valid.all()


def test_warp_sideways_translation_shifts_by_disparity():
    # Fronto-parallel plane at Z, camera moved by t_x: target pixel u sees source pixel u + f·t_x/Z.
    source = torch.rand(1, 1, 6, 16)
    K = _intrinsics(1, 6, 16, f=20.0)
    depth = torch.full((1, 1, 6, 16), 10.0)
    T = pose_vec_to_matrix(torch.zeros(1, 3), torch.tensor([[1.0, 0.0, 0.0]]))  # shift 2 px
    warped, valid = warp(source, depth, T, K)
    assert torch.allclose(warped[..., :-2], source[..., 2:], atol=1e-5)
    assert valid[..., :-2].all() and not valid[..., -2:].any()  # these project outside


def test_warp_flags_points_behind_camera():
    source = torch.rand(1, 1, 5, 5)
    depth = torch.full((1, 1, 5, 5), 2.0)
    T = pose_vec_to_matrix(torch.zeros(1, 3), torch.tensor([[0.0, 0.0, -3.0]]))  # z' = -1
    warped, valid = warp(source, depth, T, _intrinsics(1, 5, 5))
    assert not valid.any() and torch.isfinite(warped).all()


def test_warp_matches_kornia_inside_image():
    torch.manual_seed(3)
    batch, height, width = 2, 24, 32
    source = torch.rand(batch, 3, height, width)
    depth = torch.rand(batch, 1, height, width) * 10 + 2
    T = pose_vec_to_matrix(torch.randn(batch, 3) * 0.02, torch.randn(batch, 3) * 0.2)
    K = _intrinsics(batch, height, width)
    ours, valid = warp(source, depth, T, K)
    theirs = warp_frame_depth(source, depth, T, K)
    # kornia pads with zeros, so compare where the sample point is at least a pixel inside.
    uv = project(backproject(depth, torch.linalg.inv(K)), K, T).reshape(batch, height, width, 2)
    inner = ((uv[..., 0] > 1) & (uv[..., 0] < width - 2) & (uv[..., 1] > 1)
             & (uv[..., 1] < height - 2)).unsqueeze(1)
    assert inner.float().mean() > 0.5
    assert (valid | ~inner).all()
    diff = (ours - theirs).abs().masked_select(inner.expand_as(ours))
    assert diff.max() < 1e-4


def test_warp_rejects_mismatched_sizes():
    with pytest.raises(UserError):
        warp(torch.rand(1, 3, 8, 8), torch.rand(1, 1, 8, 9), torch.eye(4)[None], _intrinsics(1, 8, 8))


def test_warp_keeps_full_precision_coordinates_under_bf16():
    # At 320 px width bf16 coordinates would be off by ~2 px; the warp must not be.
    torch.manual_seed(4)
    source = torch.rand(1, 1, 4, 320)
    K = _intrinsics(1, 4, 320, f=20.0)
    depth = torch.full((1, 1, 4, 320), 10.0)
    T = pose_vec_to_matrix(torch.zeros(1, 3), torch.tensor([[1.0, 0.0, 0.0]]))  # shift 2 px
    with torch.autocast("cpu", dtype=torch.bfloat16):
        warped, _ = warp(source.bfloat16(), depth.bfloat16(), T, K)
    assert warped.dtype == torch.bfloat16
    assert torch.allclose(warped[..., :-2].float(), source.bfloat16().float()[..., 2:], atol=1e-2)
