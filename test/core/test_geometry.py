"""SE(3) identities and the stereo camera, in float64 unless a test says otherwise."""

import math

import numpy as np
import pytest
import torch

from drisf_ros.core import geometry as g



@pytest.fixture(autouse=True)
def float64_by_default():
    # Per test, restored after: a module-level switch leaked into every test collected later.
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)


def random_tangents(n: int, seed: int, rot_scale: float = 1.0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    xi = torch.randn(n, 6, generator=gen, dtype=torch.float64)
    xi[:, 3:] *= rot_scale
    # Keep rotation angles below pi, where log is the inverse of exp.
    norm = xi[:, 3:].norm(dim=-1, keepdim=True)
    xi[:, 3:] = xi[:, 3:] / torch.clamp(norm / 3.0, min=1.0)
    return xi


@pytest.mark.parametrize('rot_scale', [1e-9, 1e-6, 1e-3, 0.3, 1.0])
def test_exp_log_round_trip(rot_scale):
    xi = random_tangents(64, 1, rot_scale)
    back = g.se3_log(g.se3_exp(xi))
    assert torch.allclose(back, xi, atol=1e-10, rtol=1e-9)


def test_log_near_pi():
    axis = torch.nn.functional.normalize(torch.randn(32, 3, generator=torch.Generator().manual_seed(2)), dim=-1)
    for angle in (math.pi - 1e-3, math.pi - 1e-7, math.pi):
        phi = axis * angle
        rot = g.so3_exp(phi)
        back = g.so3_log(rot)
        # At exactly pi, phi and -phi are the same rotation.
        same = torch.minimum((back - phi).norm(dim=-1), (back + phi).norm(dim=-1))
        assert same.max() < 1e-6
        assert torch.allclose(g.so3_exp(back), rot, atol=1e-9)
        t = torch.randn(32, 3, generator=torch.Generator().manual_seed(3))
        transform = g.from_rotation_translation(rot, t)
        assert torch.allclose(g.se3_exp(g.se3_log(transform)), transform, atol=1e-7)


def test_inverse_compose_and_point_action():
    t1 = g.se3_exp(random_tangents(16, 4))
    t2 = g.se3_exp(random_tangents(16, 5))
    eye = torch.eye(4).expand(16, 4, 4)
    assert torch.allclose(t1 @ g.se3_inverse(t1), eye, atol=1e-12)
    pts = torch.randn(16, 10, 3, generator=torch.Generator().manual_seed(6))
    homog = torch.cat([pts, torch.ones(16, 10, 1)], dim=-1)
    expected = (t1 @ homog.transpose(1, 2)).transpose(1, 2)[..., :3]
    assert torch.allclose(g.transform_points(t1, pts), expected, atol=1e-12)
    composed = g.transform_points(t1 @ t2, pts)
    assert torch.allclose(composed, g.transform_points(t1, g.transform_points(t2, pts)), atol=1e-12)


def test_batch_shapes_and_float32():
    xi = random_tangents(24, 7).reshape(2, 3, 4, 6).float()
    transform = g.se3_exp(xi)
    assert transform.shape == (2, 3, 4, 4, 4) and transform.dtype == torch.float32
    assert torch.allclose(g.se3_log(transform), xi, atol=1e-4)
    assert g.matrix_to_quaternion(transform[..., :3, :3]).shape == (2, 3, 4, 4)


def test_quaternion_layout_is_xyzw():
    rot = g.so3_exp(torch.tensor([0.0, 0.0, math.pi / 2]))
    half = math.sqrt(0.5)
    assert torch.allclose(g.matrix_to_quaternion(rot), torch.tensor([0.0, 0.0, half, half]), atol=1e-12)


def test_left_perturbation_and_adjoint():
    t = g.se3_exp(random_tangents(8, 8))
    xi = random_tangents(8, 9) * 0.1
    lhs = g.se3_exp(xi) @ t
    # exp(xi) T = T exp(Ad_{T^-1} xi)
    rhs = t @ g.se3_exp((g.adjoint(g.se3_inverse(t)) @ xi[..., None])[..., 0])
    assert torch.allclose(lhs, rhs, atol=1e-10)


def test_exp_jacobian_matches_finite_differences():
    """d(exp(delta) X)/d delta at 0 is [I, -hat(X)] (the Jacobian the energies use)."""
    x = torch.tensor([1.5, -0.3, 12.0])
    jac = torch.autograd.functional.jacobian(lambda d: g.transform_points(g.se3_exp(d), x[None])[0], torch.zeros(6))
    expected = torch.cat([torch.eye(3), -g.hat(x)], dim=1)
    assert torch.allclose(jac, expected, atol=1e-10)


def test_exp_is_differentiable_at_zero():
    xi = torch.zeros(6, requires_grad=True)
    g.se3_exp(xi).sum().backward()
    assert torch.isfinite(xi.grad).all()


def test_camera_round_trip_and_validity():
    cam = g.StereoCamera(fx=721.5, fy=721.5, cx=609.6, cy=172.9, baseline=0.54, width=1242, height=375)
    u, v = g.pixel_grid(375, 1242, torch.float64)
    d = torch.full_like(u, 20.0)
    pts, valid = g.backproject(cam, u, v, d)
    assert valid.all()
    assert torch.allclose(pts[..., 2], torch.full_like(u, cam.fxb / 20.0))
    uv, disp, ok = g.project(cam, pts)
    assert ok.all()
    assert torch.allclose(uv[..., 0], u, atol=1e-9) and torch.allclose(uv[..., 1], v, atol=1e-9)
    assert torch.allclose(disp, d)
    behind = g.project(cam, torch.tensor([[0.0, 0.0, -5.0], [100.0, 0.0, 5.0]]))[2]
    assert not behind.any()
    _, bad = g.backproject(cam, torch.tensor([1.0, 2.0]), torch.tensor([1.0, 2.0]), torch.tensor([0.0, float('nan')]))
    assert not bad.any()


def test_camera_rejects_bad_parameters_and_scales():
    with pytest.raises(ValueError, match='baseline must be positive'):
        g.StereoCamera(fx=700, fy=700, cx=1, cy=1, baseline=-0.5, width=10, height=10)
    with pytest.raises(ValueError, match='focal lengths'):
        g.StereoCamera(fx=0, fy=700, cx=1, cy=1, baseline=0.5, width=10, height=10)
    cam = g.StereoCamera(fx=700, fy=700, cx=619.5, cy=187.5, baseline=0.5, width=1240, height=376)
    half = cam.scaled(0.5)
    assert (half.width, half.height) == (620, 188)
    assert half.fx == pytest.approx(350) and half.cx == pytest.approx(309.5)


def twist_matrix(xi: torch.Tensor) -> torch.Tensor:
    """(..., 6) [tau, phi] -> (..., 4, 4) [[hat(phi), tau], [0, 0]], built entry by entry (no geometry.hat)."""
    tau, (wx, wy, wz) = xi[..., :3], xi[..., 3:].unbind(-1)
    out = torch.zeros(*xi.shape[:-1], 4, 4, dtype=xi.dtype)
    out[..., 0, 1], out[..., 0, 2] = -wz, wy
    out[..., 1, 0], out[..., 1, 2] = wz, -wx
    out[..., 2, 0], out[..., 2, 1] = -wy, wx
    out[..., :3, 3] = tau
    return out


@pytest.mark.parametrize('angle', [0.0, 1e-12, 1e-8, 1e-5, 9e-5, 1.1e-4, 1e-3, 0.5, 2.0, math.pi - 1e-3, math.pi - 1e-7, math.pi])
def test_se3_exp_matches_the_matrix_exponential_of_the_twist(angle):
    """An oracle independent of the closed forms: exp of the 4x4 twist matrix, at angles from 0 to pi,
    either side of SMALL_ANGLE (where the Taylor series takes over).

    The rotation agrees to 1e-12; the translation to 1e-10 m for |tau| ~ 5 m: just above
    SMALL_ANGLE the closed form (1 - cos t) / t^2 keeps only ~8 digits (2.6e-12 m here, at 1.1e-4 rad).
    """
    gen = torch.Generator().manual_seed(11)
    axis = torch.nn.functional.normalize(torch.randn(16, 3, generator=gen), dim=-1)
    tau = torch.randn(16, 3, generator=gen) * 3.0
    xi = torch.cat([tau, axis * angle], dim=-1)
    expected = torch.linalg.matrix_exp(twist_matrix(xi))
    got = g.se3_exp(xi)
    assert torch.allclose(got[:, :3, :3], expected[:, :3, :3], atol=1e-12, rtol=0.0)
    assert torch.allclose(got, expected, atol=1e-10, rtol=0.0), (got - expected).abs().max()
    assert torch.allclose(g.so3_exp(xi[:, 3:]), expected[:, :3, :3], atol=1e-12, rtol=0.0)


def test_se3_exp_matches_the_matrix_exponential_in_float32():
    xi = random_tangents(64, 12).float()
    expected = torch.linalg.matrix_exp(twist_matrix(xi.double())).float()
    assert torch.allclose(g.se3_exp(xi), expected, atol=2e-5)


def test_ground_pixels_are_the_road_and_nothing_well_above_it():
    """The synthetic road is the plane y = 1.65 m below the camera: the RANSAC plane finds its
    pixels, and no pixel within 30 m that is half a metre or more above it (the cars' bodies, the
    facades) is ground (the fitted plane's small tilt is worth tenths of a metre far out)."""
    import numpy as np

    from drisf_ros.synthetic import make_pair
    from drisf_ros.synthetic.sequence import CAMERA_HEIGHT

    pair = make_pair(width=416, height=128, seed=2, n_cars=4, car_distance=(10.0, 22.0))
    u, v = g.pixel_grid(128, 416, torch.float32)
    points, ok = g.backproject(pair.camera, u, v, torch.as_tensor(pair.disparity0, dtype=torch.float32))
    ground = g.ground_pixels(points, ok, tolerance_m=0.25).numpy()
    height = CAMERA_HEIGHT - points[..., 1].numpy()
    on_road = ok.numpy() & (np.abs(height) < 0.2)
    above = ok.numpy() & (height > 0.5) & (points[..., 2].numpy() < 30.0)
    assert on_road.sum() > 10_000 and above.sum() > 10_000
    assert (ground & on_road).sum() / on_road.sum() > 0.98
    assert not (ground & above).any()
    # Too few points in the lower half: no plane, no ground.
    assert not g.ground_pixels(points, torch.zeros_like(ok), tolerance_m=0.25).any()


def test_flat_nonzero_is_torch_nonzero_of_the_flattened_mask() -> None:
    gen = torch.Generator().manual_seed(5)
    mask = torch.rand(37, 53, generator=gen) < 0.3
    for m in (mask, mask.T, mask[::2, 1::3], torch.zeros(4, 5, dtype=torch.bool), mask.to(torch.uint8)):
        got = g.flat_nonzero(m)
        assert got.dtype == torch.int64
        assert torch.equal(got, torch.nonzero(m.reshape(-1), as_tuple=False)[:, 0])


def test_lower_median_is_torch_median() -> None:
    gen = torch.Generator().manual_seed(2)
    for n in (1, 2, 3, 10, 11, 1000):
        values = torch.randn(n, generator=gen)
        assert g.lower_median(values.numpy()) == float(values.median())
    with_nan = np.array([1.0, np.nan, 0.5], np.float32)
    assert np.isnan(g.lower_median(with_nan)) and np.isnan(float(torch.from_numpy(with_nan).median()))
    assert g.lower_median(np.array([3.0, 1.0, 2.0, 4.0])) == 2.0  # the lower middle, not 2.5
