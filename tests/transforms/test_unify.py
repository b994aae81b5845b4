"""Unification into 10 Hz, 7-D actions: known answers, conservation, every source kind."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from schemas.errors import EpisodeError
from transforms.unify import gripper_to_absolute, resample_grid, unify_actions

NO_ROT = np.zeros((0, 0))


def _zeros_rot(n):
    return np.zeros((n, 3))


def test_10hz_deltas_pass_through_unchanged():
    rng = np.random.default_rng(0)
    t = rng.normal(0, 0.01, (12, 3))
    r = rng.normal(0, 0.05, (12, 3))
    g = np.linspace(1, 0, 12)
    u = unify_actions("eef_delta", t, r, "euler", g, hz=10)
    assert u.actions.shape == (12, 7)
    np.testing.assert_allclose(u.actions[:, :3], t, atol=1e-7)
    np.testing.assert_allclose(u.actions[:, 3:6], r, atol=1e-6)
    np.testing.assert_allclose(u.actions[:, 6], g, atol=1e-7)
    np.testing.assert_allclose(u.times, np.arange(12) / 10)
    np.testing.assert_array_equal(u.frame_index, np.arange(12))


def test_5hz_constant_motion_splits_each_step_in_two():
    t = np.tile([0.02, 0.0, -0.01], (5, 1))
    u = unify_actions("eef_delta", t, _zeros_rot(5), "euler", np.ones(5), hz=5)
    assert len(u.actions) == 10
    np.testing.assert_allclose(u.actions[:, :3], np.tile([0.01, 0.0, -0.005], (10, 1)), atol=1e-7)
    np.testing.assert_array_equal(u.frame_index, [0, 1, 1, 2, 2, 3, 3, 4, 4, 4])  # nearest source frame; ties round up


@pytest.mark.parametrize("hz,n,expected_steps", [(3, 9, 30), (3, 10, 34), (30, 90, 30), (15, 45, 30), (2, 5, 25)])
def test_step_counts_follow_duration(hz, n, expected_steps):
    rng = np.random.default_rng(hz * 100 + n)
    u = unify_actions("eef_delta", rng.normal(0, 0.01, (n, 3)), rng.normal(0, 0.02, (n, 3)), "euler", np.ones(n), hz=hz)
    assert len(u.actions) == expected_steps  # ceil(n * 10 / hz)


@pytest.mark.parametrize("hz", [2, 3, 5, 7, 15, 20, 30])
def test_total_displacement_and_net_rotation_are_conserved(hz):
    rng = np.random.default_rng(hz)
    n = 23
    t = rng.normal(0, 0.02, (n, 3))
    r = rng.normal(0, 0.1, (n, 3))
    u = unify_actions("eef_delta", t, r, "euler", np.ones(n), hz=hz)
    np.testing.assert_allclose(u.actions[:, :3].astype(np.float64).sum(0), t.sum(0), atol=1e-5)
    net_src = Rotation.identity()
    for d in Rotation.from_euler("xyz", r):
        net_src = d * net_src
    net_out = Rotation.identity()
    for d in Rotation.from_euler("xyz", u.actions[:, 3:6].astype(np.float64)):
        net_out = d * net_out
    assert (net_out * net_src.inv()).magnitude() < 1e-4


def test_subsampling_or_resampling_deltas_would_fail_this():
    # 3 Hz -> 10 Hz: each output delta is a fraction of a source delta, not a copy of it
    t = np.tile([0.03, 0.0, 0.0], (3, 1))
    u = unify_actions("eef_delta", t, _zeros_rot(3), "euler", np.ones(3), hz=3)
    assert len(u.actions) == 10
    np.testing.assert_allclose(u.actions[:, 0], 0.009, atol=1e-7)  # 0.09 m over 1 s at 10 Hz


def test_velocity_is_integrated_over_the_source_step():
    v = np.tile([0.1, -0.2, 0.0], (4, 1))  # m/s at 20 Hz: 5 mm / -10 mm per source step
    w = np.tile([0.0, 0.0, 1.0], (4, 1))  # rad/s yaw rate
    u = unify_actions("eef_velocity", v, w, "euler", np.ones(4), hz=20)
    assert len(u.actions) == 2
    np.testing.assert_allclose(u.actions[:, :3], [[0.01, -0.02, 0.0]] * 2, atol=1e-7)
    np.testing.assert_allclose(u.actions[:, 5], [0.1, 0.1], atol=1e-6)


def test_velocity_with_quaternion_is_the_rotation_per_step():
    q = Rotation.from_euler("z", np.full((10, 1), 0.05)).as_quat()
    u = unify_actions("eef_velocity", np.zeros((10, 3)), q, "quat", np.ones(10), hz=10)
    np.testing.assert_allclose(u.actions[:, 5], 0.05, atol=1e-6)


def test_absolute_poses_are_differenced():
    pos = np.array([[0.5, 0.0, 0.2], [0.52, 0.0, 0.2], [0.54, 0.01, 0.2], [0.56, 0.02, 0.19]])
    rot = np.array([[0, 0, 0.0], [0, 0, 0.1], [0, 0, 0.2], [0, 0, 0.3]])
    u = unify_actions("eef_abs", pos, rot, "euler", np.ones(4), hz=2)  # 1.5 s -> 15 steps
    assert len(u.actions) == 15
    np.testing.assert_allclose(u.actions[:, :3].astype(np.float64).sum(0), pos[-1] - pos[0], atol=1e-6)
    np.testing.assert_allclose(u.actions[:, 5].astype(np.float64).sum(), 0.3, atol=1e-5)


def test_absolute_pose_episode_of_one_step_is_an_error():
    with pytest.raises(EpisodeError):
        unify_actions("eef_abs", np.zeros((1, 3)), np.zeros((1, 3)), "euler", np.ones(1), hz=5)


def test_empty_episode_is_an_error():
    with pytest.raises(EpisodeError, match="empty"):
        unify_actions("eef_delta", np.zeros((0, 3)), np.zeros((0, 3)), "euler", np.ones(0), hz=5)


def test_rotation_reprs_agree():
    rng = np.random.default_rng(3)
    rots = Rotation.from_euler("xyz", rng.normal(0, 0.1, (6, 3)))
    t = rng.normal(0, 0.01, (6, 3))
    a = unify_actions("eef_delta", t, rots.as_euler("xyz"), "euler", np.ones(6), hz=5).actions
    b = unify_actions("eef_delta", t, rots.as_quat(), "quat", np.ones(6), hz=5).actions
    c = unify_actions("eef_delta", t, rots.as_rotvec(), "axis_angle", np.ones(6), hz=5).actions
    np.testing.assert_allclose(a, b, atol=1e-6)
    np.testing.assert_allclose(a, c, atol=1e-6)


def test_gripper_is_held_from_the_last_source_step():
    g = np.array([1.0, 1.0, 0.0, 0.0])
    u = unify_actions("eef_delta", np.zeros((4, 3)), _zeros_rot(4), "euler", g, hz=4)  # 1 s -> 10 steps
    # step j at t = j/10 takes source step floor(t * 4): 0,0,0,1,1,2,2,2,3,3
    np.testing.assert_array_equal(u.actions[:, 6], [1, 1, 1, 1, 1, 0, 0, 0, 0, 0])


def test_gripper_conventions():
    np.testing.assert_array_equal(gripper_to_absolute([0, 1, True], "open_is_1"), [0, 1, 1])
    np.testing.assert_array_equal(gripper_to_absolute([-1, 1, 0.5], "open_is_1"), [0, 1, 0.5])
    np.testing.assert_array_equal(gripper_to_absolute([-1, 1, 0.25], "close_is_1"), [1, 0, 0.75])
    np.testing.assert_array_equal(gripper_to_absolute([0, 0, 1, 0, 0, -1, 0], "relative_close_positive"), [1, 1, 0, 0, 0, 1, 1])
    # first command is "open": the gripper started closed
    np.testing.assert_array_equal(gripper_to_absolute([0, -1, 0, 1], "relative_close_positive"), [0, 1, 1, 0])
    np.testing.assert_array_equal(gripper_to_absolute([0, 0], "relative_close_positive"), [1, 1])
    np.testing.assert_array_equal(gripper_to_absolute([5, 5], "none", fill=0.0), [0, 0])


def test_grid_ends_exactly_at_the_path_end():
    g = resample_grid(1.3333333)
    assert len(g) == 15 and g[-1] == pytest.approx(1.3333333) and g[1] == pytest.approx(0.1)
