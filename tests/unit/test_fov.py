"""swarm.fov: MATH.md §1–2 vectors, the subset property s̃ ⊆ s, margins, assignment, IoU."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm import fov
from swarm.fov import SectorGeom, VirtualPoints

DEG = math.pi / 180.0


# ----------------------------------------------------------------------------- MATH.md vectors


def test_chord_beta90_kappa1_worked_example() -> None:
    vp = fov.virtual_points(90 * DEG, 1.0)
    np.testing.assert_allclose(vp.offsets_m[0], [0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(vp.offsets_m[1], [-0.2588, 0.9659], atol=5e-5)
    np.testing.assert_allclose(vp.offsets_m[3], [-0.2588, -0.9659], atol=5e-5)
    np.testing.assert_allclose(vp.offsets_m[2], [-0.5182, 0.0], atol=5e-5)
    np.testing.assert_allclose(vp.radii_m, [1.0, 1.0, 0.5182, 1.0], atol=5e-5)
    assert vp.construction == "chord" and vp.kappa == 1.0
    assert fov.iou_closed_form(90 * DEG, 1.0) == pytest.approx(0.769, abs=5e-4)


def test_chord_scales_with_radius_and_defaults() -> None:
    a = fov.virtual_points(90 * DEG, 1.0)
    b = fov.virtual_points(90 * DEG, 8.0)
    np.testing.assert_allclose(b.offsets_m, 8.0 * a.offsets_m, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(b.radii_m, 8.0 * a.radii_m, rtol=1e-14)
    assert b.radius_m == 8.0 and b.beta_rad == pytest.approx(math.pi / 2)


@pytest.mark.parametrize("beta_deg", [20, 45, 90, 135, 180])
@pytest.mark.parametrize("kappa", [0.75, 1.0, 2.0])
def test_side_disks_pass_through_apex_and_rim_corner(beta_deg: float, kappa: float) -> None:
    rho = 3.0
    vp = fov.virtual_points(beta_deg * DEG, rho, kappa=kappa)
    g = beta_deg * DEG / 2
    corner_left = rho * np.array([math.cos(g), math.sin(g)])
    corner_right = corner_left * [1, -1]
    assert np.linalg.norm(vp.offsets_m[1]) == pytest.approx(vp.radii_m[1], rel=1e-12)
    assert np.linalg.norm(vp.offsets_m[1] - corner_left) == pytest.approx(vp.radii_m[1], rel=1e-12)
    assert np.linalg.norm(vp.offsets_m[3] - corner_right) == pytest.approx(vp.radii_m[3], rel=1e-12)
    assert vp.radii_m[1] == pytest.approx(kappa * rho)
    # Rear disk touches the apex and lies behind it.
    assert vp.offsets_m[2, 0] == pytest.approx(-vp.radii_m[2]) and vp.offsets_m[2, 1] == 0.0


def test_lens_construction_is_the_authors_offsets() -> None:
    vp = fov.virtual_points(90 * DEG, 8.0, construction="lens")
    np.testing.assert_array_equal(vp.offsets_m, [[0, 0], [0, 8], [-8, 0], [0, -8]])
    np.testing.assert_array_equal(vp.radii_m, [8, 8, 8, 8])
    # A 60° lens whatever β: at range r the side disks leave |angle| <= arcsin(r / 2ρ),
    # which is 30° on the rim.
    ang = np.linspace(-math.pi, math.pi, 3601)
    for r in (2.0, 4.0, 8.0):
        pts = r * np.stack([np.cos(ang), np.sin(ang)], axis=-1)
        inside = fov.in_approx(pts, (0, 0), 0.0, vp)
        half = math.asin(r / 16.0)
        assert np.all(np.abs(ang[inside]) <= half + 1e-9)
        assert inside[np.abs(ang) < half - 1e-3].all()
    # Same lens for β = 180°.
    vp180 = fov.virtual_points(180 * DEG, 8.0, construction="lens")
    np.testing.assert_array_equal(vp180.offsets_m, vp.offsets_m)
    with pytest.raises(ValueError, match="lens"):
        fov.virtual_points(50 * DEG, 8.0, construction="lens")


# ----------------------------------------------------------------------------- subset property


def _probe_points(beta: float, rho: float, rng: np.random.Generator) -> np.ndarray:
    """Dense probes in the sector frame near both boundary rays, the rim and the apex."""
    gamma = beta / 2
    # Angular offsets beyond/inside each ray, log-spaced down to 1e-9 rad.
    eps = np.concatenate([-np.logspace(-9, -1, 40), [0.0], np.logspace(-9, -1, 40)])
    radii = np.concatenate(
        [np.linspace(1e-6, 1.0, 400) * rho, rho * (1 - np.logspace(-9, -2, 30)), [rho]]
    )
    pts = []
    for sign in (1.0, -1.0):
        ang = sign * (gamma + eps)
        a, r = np.meshgrid(ang, radii)
        pts.append(np.stack([r * np.cos(a), r * np.sin(a)], axis=-1).reshape(-1, 2))
    # Just beyond the rim, all angles.
    a = np.linspace(-math.pi, math.pi, 2001)
    for f in (1 + 1e-9, 1 + 1e-6, 1 + 1e-3):
        pts.append(f * rho * np.stack([np.cos(a), np.sin(a)], axis=-1))
    # Everything else: random over a disk slightly larger than the rim.
    r = 1.05 * rho * np.sqrt(rng.random(20000))
    a = rng.uniform(-math.pi, math.pi, 20000)
    pts.append(np.stack([r * np.cos(a), r * np.sin(a)], axis=-1))
    return np.concatenate(pts)


def _outside_by_m(pts: np.ndarray, beta: float, rho: float) -> np.ndarray:
    """How far (m) a sector-frame point is outside the true sector (0 when inside)."""
    r = np.hypot(pts[:, 0], pts[:, 1])
    ang = np.abs(np.arctan2(pts[:, 1], pts[:, 0]))
    excess = np.maximum(ang - beta / 2, 0.0)
    # Distance beyond the ray line (≤ true distance to the sector; conservative enough).
    lateral = np.where(excess >= math.pi / 2, r, r * np.sin(np.minimum(excess, math.pi / 2)))
    return np.maximum(lateral, r - rho)


@pytest.mark.parametrize("kappa", [0.75, 1.0, 2.0])
@pytest.mark.parametrize("beta_deg", [20, 30, 45, 60, 75, 90, 110, 135, 150, 170, 180])
def test_approx_is_subset_of_sector_dense(beta_deg: float, kappa: float) -> None:
    beta, rho = beta_deg * DEG, 5.0
    vp = fov.virtual_points(beta, rho, kappa=kappa)
    rng = np.random.default_rng(beta_deg * 10 + int(kappa * 4))
    local = _probe_points(beta, rho, rng)
    # Evaluate in a rotated, translated world frame so that the frame change is covered too.
    theta, apex = 0.7, np.array([3.0, -2.0])
    world = local @ fov.rotation(theta).T + apex
    in_a = fov.in_approx(world, apex, theta, vp)
    assert in_a.any(), "probe set must hit s̃"
    out = _outside_by_m(local, beta, rho)
    # Only rounding-level violations (≤ 1e-9 m on a 5 m sector) may appear.
    assert float(np.max(out[in_a], initial=0.0)) <= 1e-9
    in_s = fov.in_sector(world, apex, theta, beta, rho)
    clearly_out = out > 1e-9
    assert not np.any(in_a & clearly_out)
    assert not np.any(in_s & clearly_out)


@settings(max_examples=60, deadline=None)
@given(
    beta_deg=st.floats(20, 180),
    kappa=st.floats(0.75, 3.0),
    r_frac=st.floats(0.0, 1.0),
    ang_frac=st.floats(-1.0, 1.0),
)
def test_approx_subset_property_hypothesis(
    beta_deg: float, kappa: float, r_frac: float, ang_frac: float
) -> None:
    beta, rho = beta_deg * DEG, 2.0
    vp = fov.virtual_points(beta, rho, kappa=kappa)
    # Probe angles from the axis out to 1.5× the half-angle (up to π), at one radius.
    ang = np.clip(ang_frac * 1.5 * beta / 2 + np.linspace(-0.05, 0.05, 101), -math.pi, math.pi)
    pts = rho * r_frac * np.stack([np.cos(ang), np.sin(ang)], axis=-1)
    in_a = fov.in_approx(pts, (0, 0), 0.0, vp)
    assert float(np.max(_outside_by_m(pts, beta, rho)[in_a], initial=0.0)) <= 1e-9


def test_tangent_side_disks_are_not_a_subset() -> None:
    """Negative control: side disks tangent to the boundary rays (at the apex) leak s̃ outside
    the sector near the rim corners, which the chord construction exists to prevent."""
    beta, rho = 90 * DEG, 5.0
    gamma = beta / 2
    r = rho
    left = r * np.array([math.cos(gamma + math.pi / 2), math.sin(gamma + math.pi / 2)])
    tangent = VirtualPoints(
        offsets_m=np.array([[0, 0], left, [-rho / 2, 0], left * [1, -1]]),
        radii_m=np.array([rho, r, rho / 2, r]),
        beta_rad=beta,
        radius_m=rho,
        kappa=1.0,
        construction="custom",
    )
    rng = np.random.default_rng(1)
    local = _probe_points(beta, rho, rng)
    in_a = fov.in_approx(local, (0, 0), 0.0, tangent)
    leak = _outside_by_m(local, beta, rho)[in_a]
    assert float(leak.max()) > 1e-2  # centimetres outside on a 5 m sector
    # The chord construction on the same probes does not leak.
    chord = fov.virtual_points(beta, rho)
    in_c = fov.in_approx(local, (0, 0), 0.0, chord)
    assert float(np.max(_outside_by_m(local, beta, rho)[in_c], initial=0.0)) <= 1e-9


def test_kappa_too_small_is_refused_with_reason() -> None:
    assert fov.kappa_min(20 * DEG) == pytest.approx(0.5 / math.sin(math.pi / 4 + 5 * DEG))
    with pytest.raises(ValueError, match=r"kappa=0\.6 is too small for beta_rad"):
        fov.virtual_points(20 * DEG, 1.0, kappa=0.6)
    fov.virtual_points(20 * DEG, 1.0, kappa=0.66)  # just above κ_min(20°) ≈ 0.6527


# ----------------------------------------------------------------------------- margins


def test_margins_sign_conventions_and_values() -> None:
    vp = fov.virtual_points(90 * DEG, 8.0)
    apex = np.array([1.0, 2.0])
    theta = 90 * DEG  # axis +y in the world
    on_axis = apex + np.array([0.0, 4.0])
    m = fov.margins_m(on_axis, apex, theta, vp)
    assert m.shape == (4,)
    assert m[0] == pytest.approx(8.0 - 4.0)
    # q2 (left disk) in the world: R(θ) o_2 from the apex.
    xq = apex + fov.world_offsets(vp, theta)
    d = np.linalg.norm(xq - on_axis, axis=1)
    np.testing.assert_allclose(m[1:], d[1:] - vp.radii_m[1:], rtol=1e-12)
    assert np.all(m > 0) and fov.in_approx(on_axis, apex, theta, vp)
    # Beyond the rim: q1 margin negative by the overshoot.
    far = apex + np.array([0.0, 9.0])
    assert fov.margins_m(far, apex, theta, vp)[0] == pytest.approx(-1.0)
    # Behind the apex: the rear disk margin is negative.
    behind = apex + np.array([0.0, -1.0])
    mb = fov.margins_m(behind, apex, theta, vp)
    assert mb[2] < 0 and not fov.in_approx(behind, apex, theta, vp)
    # Just outside the left ray (left of +y is -x): the left disk (q2) margin is negative.
    left_out = apex + 4.0 * np.array([math.cos(theta + 50 * DEG), math.sin(theta + 50 * DEG)])
    ml = fov.margins_m(left_out, apex, theta, vp)
    assert ml[1] < 0 and ml[3] > 0
    right_out = apex + 4.0 * np.array([math.cos(theta - 50 * DEG), math.sin(theta - 50 * DEG)])
    mr = fov.margins_m(right_out, apex, theta, vp)
    assert mr[3] < 0 and mr[1] > 0


def test_world_offsets_rotate_sector_frame() -> None:
    vp = fov.virtual_points(90 * DEG, 1.0)
    w = fov.world_offsets(vp, math.pi / 2)
    np.testing.assert_allclose(w, vp.offsets_m @ np.array([[0, 1], [-1, 0]]), atol=1e-15)
    np.testing.assert_allclose(fov.rotation(0.3) @ fov.rotation(-0.3), np.eye(2), atol=1e-15)


def test_vectorised_shapes_and_broadcasting() -> None:
    vp = fov.virtual_points(90 * DEG, 8.0)
    rng = np.random.default_rng(3)
    pts = rng.uniform(-10, 10, (7, 5, 2))
    m = fov.margins_m(pts, (0, 0), 0.2, vp)
    assert m.shape == (7, 5, 4)
    assert fov.in_approx(pts, (0, 0), 0.2, vp).shape == (7, 5)
    assert fov.in_sector(pts, (0, 0), 0.2, 90 * DEG, 8.0).shape == (7, 5)
    # Per-point apex and orientation broadcast equals the loop.
    apex = rng.uniform(-1, 1, (7, 5, 2))
    theta = rng.uniform(-3, 3, (7, 5))
    mb = fov.margins_m(pts, apex, theta, vp)
    for idx in np.ndindex(7, 5):
        np.testing.assert_allclose(mb[idx], fov.margins_m(pts[idx], apex[idx], theta[idx], vp))


def test_large_batch_is_consistent() -> None:
    vp = fov.virtual_points(90 * DEG, 8.0)
    pts = np.random.default_rng(4).uniform(-10, 10, (100_000, 2))
    m = fov.margins_m(pts, (0, 0), 0.3, vp)
    a = fov.in_approx(pts, (0, 0), 0.3, vp)
    np.testing.assert_array_equal(a, np.all(m >= 0, axis=1))
    s = fov.in_sector(pts, (0, 0), 0.3, 90 * DEG, 8.0)
    assert not np.any(a & ~s)
    assert 0.7 < a.sum() / s.sum() < 0.84  # ≈ IoU 0.769 of samples


# ----------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"beta_rad": 0.0, "radius_m": 1.0}, "beta_rad"),
        ({"beta_rad": 3.5, "radius_m": 1.0}, "beta_rad"),
        ({"beta_rad": float("nan"), "radius_m": 1.0}, "beta_rad"),
        ({"beta_rad": 1.0, "radius_m": 0.0}, "radius_m"),
        ({"beta_rad": 1.0, "radius_m": -2.0}, "radius_m"),
        ({"beta_rad": 1.0, "radius_m": 1.0, "kappa": 0.4}, "kappa"),
        ({"beta_rad": 1.0, "radius_m": 1.0, "construction": "tangent"}, "construction"),
    ],
)
def test_virtual_points_validation(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        fov.virtual_points(**kwargs)


def test_3d_is_refused_clearly() -> None:
    vp = fov.virtual_points(90 * DEG, 8.0)
    with pytest.raises(ValueError, match="3-D FOV is not supported"):
        fov.in_approx(np.zeros((5, 3)), (0, 0), 0.0, vp)
    with pytest.raises(ValueError, match="3-D FOV is not supported"):
        fov.margins_m(np.zeros(2), (0, 0, 0), 0.0, vp)
    with pytest.raises(ValueError, match="3-D FOV is not supported"):
        fov.in_sector(np.zeros((1, 3)), (0, 0), 0.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="3-D FOV is not supported"):
        fov.assign_sectors(np.zeros((2, 3)), [0, 0], [[], []], [[0, 1]])
    with pytest.raises(ValueError, match=r"points_m must have shape \(\.\.\., 2\)"):
        fov.in_approx(np.zeros((5, 4)), (0, 0), 0.0, vp)


def test_virtualpoints_validates_and_is_read_only() -> None:
    with pytest.raises(ValueError, match="offsets_m"):
        VirtualPoints(np.zeros((3, 2)), np.ones(4), 1.0, 1.0, 1.0, "chord")
    with pytest.raises(ValueError, match="radii"):
        VirtualPoints(np.zeros((4, 2)), -np.ones(4), 1.0, 1.0, 1.0, "chord")
    vp = fov.virtual_points(1.0, 1.0)
    with pytest.raises(ValueError):
        vp.offsets_m[0, 0] = 1.0


# ----------------------------------------------------------------------------- assignment


def _four_cameras(beta: float = 90 * DEG, rho: float = 8.0) -> list[SectorGeom]:
    vp = fov.virtual_points(beta, rho)
    return [SectorGeom(k * math.pi / 2, vp) for k in range(4)]


def test_assign_sectors_picks_the_camera_that_sees_the_target() -> None:
    pos = np.array([[0.0, 0.0], [4.5, 1.0], [0.0, 5.0], [-3.0, -0.5], [0.5, -6.0]])
    yaw = np.zeros(5)
    secs = [_four_cameras() for _ in range(5)]
    edges = np.array([[0, 1], [0, 2], [0, 3], [0, 4], [1, 0]])
    np.testing.assert_array_equal(fov.assign_sectors(pos, yaw, secs, edges), [0, 1, 2, 3, 2])
    # Yaw turns the cameras: with yaw 90°, the +x target sits in the 270° camera (index 3).
    yaw2 = np.array([math.pi / 2, 0, 0, 0, 0])
    assert fov.assign_sectors(pos, yaw2, secs, [[0, 1]]).tolist() == [3]


def test_assign_sectors_nearest_axis_wins_among_overlapping() -> None:
    wide = fov.virtual_points(180 * DEG, 10.0)
    secs = [[SectorGeom(0.0, wide), SectorGeom(60 * DEG, wide)], []]
    yaw = np.zeros(2)
    # Target at 20°: inside both s̃; axis errors 20° vs 40° -> sector 0.
    pos = np.array([[0.0, 0.0], [5 * math.cos(20 * DEG), 5 * math.sin(20 * DEG)]])
    assert fov.in_approx(pos[1], pos[0], 0.0, wide)
    assert fov.in_approx(pos[1], pos[0], 60 * DEG, wide)
    assert fov.assign_sectors(pos, yaw, secs, [[0, 1]]).tolist() == [0]
    pos[1] = [5 * math.cos(40 * DEG), 5 * math.sin(40 * DEG)]
    assert fov.assign_sectors(pos, yaw, secs, [[0, 1]]).tolist() == [1]


def test_assign_sectors_error_names_the_edge() -> None:
    pos = np.array([[0.0, 0.0], [20.0, 0.0], [1.0, 0.0]])
    secs = [_four_cameras() for _ in range(3)]
    with pytest.raises(fov.SectorAssignmentError, match=r"edge 1 \(0, 1\)") as ei:
        fov.assign_sectors(pos, np.zeros(3), secs, [[0, 2], [0, 1]])
    assert ei.value.edge == (0, 1) and ei.value.index == 1
    assert isinstance(ei.value, ValueError)
    with pytest.raises(ValueError, match="self-loop"):
        fov.assign_sectors(pos, np.zeros(3), secs, [[1, 1]])
    with pytest.raises(ValueError, match=r"outside 0\.\.2"):
        fov.assign_sectors(pos, np.zeros(3), secs, [[0, 3]])
    with pytest.raises(ValueError, match="yaw_rad"):
        fov.assign_sectors(pos, np.zeros(2), secs, [[0, 1]])
    with pytest.raises(ValueError, match="sectors"):
        fov.assign_sectors(pos, np.zeros(3), secs[:2], [[0, 1]])


def test_sector_table_matches_per_point_functions() -> None:
    rng = np.random.default_rng(5)
    n = 12
    pos = rng.uniform(-6, 6, (n, 2))
    yaw = rng.uniform(-math.pi, math.pi, n)
    secs = [_four_cameras(rho=6.0)[: 1 + i % 4] for i in range(n)]
    pairs = np.array([(i, j) for i in range(n) for j in range(n) if i != j])
    table = fov.sector_table(pos, yaw, secs, pairs)
    for p, (i, j) in enumerate(pairs):
        for k in range(4):
            if k < len(secs[i]):
                th = yaw[i] + secs[i][k].mount_rad
                np.testing.assert_allclose(
                    table.margins_m[p, k],
                    fov.margins_m(pos[j], pos[i], th, secs[i][k].vp),
                    rtol=1e-12,
                    atol=1e-12,
                )
                assert table.inside[p, k] == fov.in_approx(pos[j], pos[i], th, secs[i][k].vp)
            else:
                assert not table.present[p, k] and not table.inside[p, k]


# ----------------------------------------------------------------------------- IoU


@pytest.mark.parametrize("kappa", [0.75, 1.0, 2.0])
@pytest.mark.parametrize("beta_deg", [30, 60, 90, 120, 150, 180])
def test_iou_closed_form_matches_monte_carlo(beta_deg: float, kappa: float) -> None:
    beta = beta_deg * DEG
    delta = math.asin(1 / (2 * kappa))
    if delta > beta / 2 + 1e-12:  # δ = γ (β = 60°, κ = 1) is still valid
        with pytest.raises(ValueError, match="closed-form IoU"):
            fov.iou_closed_form(beta, kappa)
        return
    vp = fov.virtual_points(beta, 3.0, kappa=kappa)
    mc = fov.iou_monte_carlo(vp, 200_000, np.random.default_rng(beta_deg))
    assert fov.iou_closed_form(beta, kappa) == pytest.approx(mc, abs=0.01)


def test_iou_monte_carlo_of_lens_and_validation() -> None:
    # The lens (60° wide) in a 60° sector: s̃ ⊆ s, IoU is area(lens) / area(sector).
    vp = fov.virtual_points(60 * DEG, 1.0, construction="lens")
    iou = fov.iou_monte_carlo(vp, 200_000, np.random.default_rng(0))
    assert 0.3 < iou < 1.0
    with pytest.raises(ValueError, match="n must be"):
        fov.iou_monte_carlo(vp, 0, np.random.default_rng(0))


def test_in_sector_xy_is_in_sector_per_point() -> None:
    """The scalar membership (the agent's per-step path) answers as the vectorised one."""
    rng = np.random.default_rng(5)
    pts = rng.uniform(-10.0, 10.0, (2000, 2))
    for beta, rho, theta in ((math.pi / 2, 8.0, 0.3), (math.radians(40), 5.0, -2.0),
                             (math.pi, 6.0, 3.0)):
        want = fov.in_sector(pts, (0.5, -0.5), theta, beta, rho)
        got = [fov.in_sector_xy(x - 0.5, y + 0.5, math.cos(theta), math.sin(theta),
                                math.cos(beta / 2.0), rho) for x, y in pts.tolist()]
        assert got == want.tolist()
        assert 0 < sum(got) < len(got)
