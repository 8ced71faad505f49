"""msg_adapters.rotation: quaternion <-> matrix in numpy, against the core's log map."""

import math

import numpy as np
import pytest
import torch

from drisf_ros.core import geometry as g
from msg_adapters.rotation import matrix_to_quaternion, quaternion_to_matrix


def random_rotations(n: int, seed: int) -> np.ndarray:
    gen = torch.Generator().manual_seed(seed)
    phi = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    phi = phi / torch.clamp(phi.norm(dim=-1, keepdim=True) / 3.0, min=1.0)
    return g.so3_exp(phi).numpy()


def test_round_trip_batched_and_qw_non_negative():
    rot = random_rotations(64, 1).reshape(4, 16, 3, 3)
    q = matrix_to_quaternion(rot)
    assert q.shape == (4, 16, 4) and (q[..., 3] >= 0).all()
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(quaternion_to_matrix(q), rot, atol=1e-12)


@pytest.mark.parametrize('angle', [0.0, 1e-9, 0.5, math.pi - 1e-6, math.pi])
def test_agrees_with_the_cores_log_map_quaternion(angle):
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    rot = g.so3_exp(torch.from_numpy(axis * angle)).numpy()
    q = matrix_to_quaternion(rot)
    core = g.matrix_to_quaternion(torch.from_numpy(rot)).numpy()
    np.testing.assert_allclose(q, core, atol=1e-12)
    np.testing.assert_allclose(quaternion_to_matrix(q), rot, atol=1e-12)


def test_layout_is_xyzw_and_input_is_normalised():
    half = math.sqrt(0.5)
    rot_z90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(matrix_to_quaternion(rot_z90), [0.0, 0.0, half, half], atol=1e-12)
    np.testing.assert_allclose(quaternion_to_matrix([0.0, 0.0, 3.0, 3.0]), rot_z90, atol=1e-12)
