"""Waypoint decimation of planner trajectories."""

import numpy as np
import pytest

from perception.errors import InputError
from perception.types import Trajectory
from planner.dynamics import propagate, sample_zoh
from planner.waypoints import point_segment_distance, rdp_indices, settle_index, trajectory_waypoints


def test_rdp_straight_line_keeps_ends_and_l_keeps_corner():
    line = np.c_[np.linspace(0, 10, 11), np.zeros(11), np.zeros(11)]
    np.testing.assert_array_equal(rdp_indices(line, 0.01), [0, 10])
    ell = np.r_[line, np.c_[np.full(5, 10.0), np.arange(1, 6), np.zeros(5)]]
    np.testing.assert_array_equal(rdp_indices(ell, 0.01), [0, 10, 15])


def _curved_traj():
    dt, n = 1.0, 20
    u = np.zeros((n, 3))
    u[:10, 0], u[10:, 0] = 0.4, -0.4
    u[:5, 1], u[5:15, 1], u[15:, 1] = 0.5, -0.5, 0.5
    x = propagate(np.array([0.0, 0.0, 20.0, 0.0, 0.0, 0.0]), u, dt)
    return Trajectory(t=np.arange(n + 1) * dt, pos=x[:, :3], vel=x[:, 3:], acc=np.vstack([u, np.zeros((1, 3))]))


@pytest.mark.parametrize("tol", [0.05, 0.5, 2.0])
def test_waypoint_path_stays_within_tolerance(tol):
    traj = _curved_traj()
    wps = trajectory_waypoints(traj, tol, hold_s=4.0)
    poly = np.vstack([traj.pos[:1]] + [w.pos_enu_m[None] for w in wps])
    _, dense, vel = sample_zoh(traj.t, traj.pos, traj.vel, traj.acc, 40)
    dist = np.min(np.stack([point_segment_distance(dense, a, b) for a, b in zip(poly[:-1], poly[1:], strict=True)]),
                  axis=0)
    assert dist.max() <= tol + 0.02                       # sampling at 10 vs 40 per interval
    np.testing.assert_allclose(wps[-1].pos_enu_m, traj.pos[-1])
    assert wps[-1].hold_s == 4.0 and all(w.hold_s == 0.0 for w in wps[:-1])
    assert max(w.speed_m_s for w in wps) <= np.linalg.norm(vel, axis=1).max() + 1e-9
    if tol == 2.0:
        assert len(wps) < 8


def test_final_descent_waypoint():
    traj = _curved_traj()
    ground = traj.pos[-1] - np.array([0.0, 0.0, 5.0])
    wps = trajectory_waypoints(traj, 0.5, hold_s=1.0, descend_to_m=ground, descent_speed_m_s=1.5)
    np.testing.assert_allclose(wps[-1].pos_enu_m, ground)
    assert wps[-1].speed_m_s == 1.5 and wps[-2].hold_s == 1.0
    with pytest.raises(InputError, match="descent"):
        trajectory_waypoints(traj, 0.5, descend_to_m=traj.pos[-1] + np.array([5.0, 0.0, -5.0]))


def test_hold_after_arrival_is_cut_so_the_last_leg_keeps_its_speed():
    # 10 s at 2 m/s east, then 20 s of hover at the end point: the last waypoint is reached at
    # the approach speed, not at the 30 s-average speed of approach plus wait.
    u = np.zeros((30, 3))
    x = propagate(np.r_[0.0, 0.0, 10.0, 2.0, 0.0, 0.0], u, 1.0)
    x[11:, :3] = x[10, :3]
    x[10:, 3:] = 0.0
    x[:10, :3] = np.array([0.0, 0.0, 10.0]) + np.outer(np.arange(10), [2.0, 0.0, 0.0])
    tr = Trajectory(t=np.arange(31.0), pos=x[:, :3], vel=x[:, 3:], acc=np.zeros((31, 3)))
    wps = trajectory_waypoints(tr, 0.5, hold_s=3.0, substeps=1)
    assert np.allclose(wps[-1].pos_enu_m, [20.0, 0.0, 10.0]) and wps[-1].hold_s == 3.0
    assert wps[-1].speed_m_s == pytest.approx(2.0, rel=0.1)
    assert settle_index(tr.pos, 0.5) == 10
