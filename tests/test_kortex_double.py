"""The kortex_api test double refuses what a real Gen3 refuses: one test per rule of
``tests/doubles/kortex_api/_device.py`` (``FakeGen3._trajectory_errors`` names each rule's source)."""

from __future__ import annotations

import sys
import threading
from pathlib import Path

import pytest

DOUBLES = str(Path(__file__).parent / "doubles")
HOME = (0.0, 15.0, 180.0, 230.0, 0.0, 55.0, 90.0)  # the double's starting angles, degrees


@pytest.fixture(scope="module", autouse=True)
def kortex_double():
    sys.path.insert(0, DOUBLES)
    import kortex_api._device as dev_mod

    yield dev_mod
    sys.path.remove(DOUBLES)


@pytest.fixture
def dev(kortex_double):
    d = kortex_double.FakeGen3(playback_speed=10.0)
    yield d
    d.shutdown()


def waypoints(*wps):
    """WaypointList from (angles in degrees, duration in s) pairs."""
    from kortex_api.autogen.messages import Base_pb2

    wl = Base_pb2.WaypointList()
    for i, (angles, duration) in enumerate(wps):
        w = wl.waypoints.add()
        w.name = f"wp{i}"
        w.angular_waypoint.angles.extend(angles)
        w.angular_waypoint.duration = duration
    return wl


def moved(**deg):
    """HOME with some joints moved, e.g. moved(j5=10)."""
    a = list(HOME)
    for k, v in deg.items():
        a[int(k[1:]) - 1] += v
    return tuple(a)


def errors(dev, wl):
    return list(dev.validate_waypoint_list(wl).trajectory_error_report.trajectory_error_elements)


def kinds(errs):
    from kortex_api.autogen.messages import Base_pb2

    return [Base_pb2.TrajectoryErrorType.Name(e.error_type).removeprefix("TRAJECTORY_ERROR_TYPE_") for e in errs]


def test_a_feasible_list_passes(dev):
    wl = waypoints((HOME, 0.5), (moved(j1=1), 0.5), (moved(j1=2, j2=1), 0.5), (moved(j1=2, j2=1), 0.01))
    assert errors(dev, wl) == []


def test_size_rule_1_to_1000_waypoints(dev):
    assert kinds(errors(dev, waypoints())) == ["INVALID_TRAJECTORY_SIZE"]
    slow = [(moved(j1=0.001 * i), 0.05) for i in range(1001)]
    (e,) = errors(dev, waypoints(*slow))
    assert kinds([e]) == ["INVALID_TRAJECTORY_SIZE"] and (e.error_value, e.max_value) == (1001, 1000)
    assert errors(dev, waypoints(*slow[:1000])) == []


def test_actuator_count_rule(dev):
    (e,) = errors(dev, waypoints((HOME, 0.5), (HOME[:6], 0.5)))
    assert kinds([e]) == ["ACTUATOR_COUNT_MISMATCH"] and e.waypoint_index == 1 and e.error_value == 6


@pytest.mark.parametrize("i, d", [(0, 0.0), (0, -0.5), (2, 0.005), (2, 0.0)])
def test_duration_rule_covers_waypoint_0(dev, i, d):
    wps = [(HOME, 0.5), (moved(j1=0.1), 0.5), (moved(j1=0.2), 0.5)]
    wps[i] = (wps[i][0], d)
    (e,) = errors(dev, waypoints(*wps))
    assert kinds([e]) == ["INVALID_DURATION"] and e.waypoint_index == i
    assert (e.error_value, e.min_value) == (pytest.approx(d), 0.01)


def test_duration_rule_accepts_the_minimum(dev):
    assert errors(dev, waypoints((HOME, 0.01), (moved(j1=0.001), 0.01), (moved(j1=0.001), 0.01))) == []


@pytest.mark.parametrize("joint, to, value, limit", [
    (2, 130.0, 130.0, 128.9),   # J2 from 15° to 130°
    (4, 212.0, -148.0, 147.8),  # J4 at 212° is −148°
    (6, 239.0, -121.0, 120.3),  # J6 at 239° is −121°
])
def test_joint_position_rule(dev, joint, to, value, limit):
    target = list(HOME)
    target[joint - 1] = to
    (e,) = errors(dev, waypoints((HOME, 0.5), (tuple(target), 20.0), (tuple(target), 0.5)))[:1]
    assert kinds([e]) == ["INVALID_JOINT_POSITION"] and e.index == joint - 1 and e.waypoint_index == 1
    assert (e.error_value, e.min_value, e.max_value) == (pytest.approx(value), -limit, limit)


def test_joint_position_rule_leaves_continuous_joints_and_the_limit_itself(dev):
    a = (350.0, 128.9, 10.0, 212.2, 200.0, 239.7, 300.0)  # J2 at +128.9, J4 at −147.8, J6 at −120.3
    assert errors(dev, waypoints((HOME, 0.5), (a, 30.0), (a, 0.5))) == []


def test_speed_rule_times_waypoint_0_from_where_the_arm_stands(dev):
    (e,) = errors(dev, waypoints((moved(j5=10), 0.1)))[:1]  # 10° on J5 in 0.1 s: 100 °/s > 70 °/s
    assert kinds([e]) == ["INVALID_JOINT_SPEED"] and (e.index, e.waypoint_index) == (4, 0)
    assert (e.error_value, e.min_value, e.max_value) == (pytest.approx(100.0), -70.0, 70.0)
    assert errors(dev, waypoints((moved(j5=10), 0.2))) == []  # 50 °/s


def test_speed_rule_on_a_later_segment(dev):
    errs = errors(dev, waypoints((HOME, 0.5), (moved(j2=-5), 0.5), (moved(j2=-50), 0.5)))
    assert kinds(errs)[0] == "INVALID_JOINT_SPEED" and (errs[0].index, errs[0].waypoint_index) == (1, 2)
    assert errs[0].error_value == pytest.approx(-90.0) and errs[0].max_value == 80.0


def test_speed_rule_uses_the_angular_trajectory_soft_limits(dev):
    dev.soft_speed_limits_deg_s = [30.0] * 7
    (e,) = errors(dev, waypoints((moved(j5=10), 0.2)))
    assert kinds([e]) == ["INVALID_JOINT_SPEED"] and e.max_value == 30.0


def test_acceleration_rule(dev):
    # 2° on J1 in 0.05 s: 40 °/s is within 80 °/s, but from rest in half a segment it is 1600 °/s²
    errs = errors(dev, waypoints((moved(j1=2), 0.05), (moved(j1=4), 0.05), (moved(j1=4), 0.5)))
    assert kinds(errs)[0] == "INVALID_JOINT_ACCELERATION" and (errs[0].index, errs[0].waypoint_index) == (0, 0)
    assert errs[0].error_value == pytest.approx(1600.0) and errs[0].max_value == 290.0
    ramp = waypoints((moved(j1=0.1), 0.5), (moved(j1=1), 0.5), (moved(j1=2), 0.5), (moved(j1=2.1), 0.5))
    assert errors(dev, ramp) == []


def test_trajectory_error_type_has_current_and_deprecated_names_on_one_number(kortex_double):
    from kortex_api.autogen.messages import Base_pb2

    t = Base_pb2.TrajectoryErrorType
    for current, deprecated, number in [("INVALID_JOINT_SPEED", "INVALID_SPEED", 5),
                                        ("INVALID_JOINT_ACCELERATION", "INVALID_ACCELERATION", 7),
                                        ("INVALID_JOINT_POSITION", "JOINT_POSITION_LIMIT", 11),
                                        ("TRAJECTORY_ALREADY_RUNNING", "ALREADY_RUNNING", 15),
                                        ("INVALID_TRAJECTORY_SIZE", "LARGE_SIZE", 9),
                                        ("JOINT_NO_MOTION", "ZERO_DISTANCE", 4)]:
        assert t.Value("TRAJECTORY_ERROR_TYPE_" + current) == t.Value("TRAJECTORY_ERROR_TYPE_" + deprecated) == number
        assert t.Name(number) == "TRAJECTORY_ERROR_TYPE_" + current
        assert getattr(Base_pb2, "TRAJECTORY_ERROR_TYPE_" + deprecated) == number
    assert t.Name(30) == "TRAJECTORY_ERROR_TYPE_NUMERICAL_ERROR_IMPOSSIBLE_TRAJECTORY"


class _Connection:
    """A real client path to the double: TCP transport, router, session, BaseClient."""

    def __init__(self, kortex_double, ip="10.0.0.9"):
        from kortex_api.autogen.client_stubs.BaseClientRpc import BaseClient
        from kortex_api.autogen.messages import Session_pb2
        from kortex_api.RouterClient import RouterClient
        from kortex_api.SessionManager import SessionManager
        from kortex_api.TCPTransport import TCPTransport

        self.ip, self.dev = ip, kortex_double.install(ip, playback_speed=10.0)
        self.transport = TCPTransport()
        router = RouterClient(self.transport)
        self.transport.connect(ip, 10000)
        info = Session_pb2.CreateSessionInfo()
        info.username, info.password = "admin", "admin"
        SessionManager(router).CreateSession(info)
        self.base = BaseClient(router)
        self.events, self.done = [], threading.Event()

        def on_action(n):
            self.events.append(n.action_event)
            if n.action_event in (1, 2, 6):  # END, ABORT, PREPROCESS_ABORT
                self.done.set()

        from kortex_api.autogen.messages import Base_pb2

        self.base.OnNotificationActionTopic(on_action, Base_pb2.NotificationOptions())

    def names(self):
        from kortex_api.autogen.messages import Base_pb2

        return [Base_pb2.ActionEvent.Name(e) for e in self.events]


@pytest.fixture
def conn(kortex_double):
    c = _Connection(kortex_double)
    yield c
    kortex_double.uninstall(c.ip)


def test_execution_applies_the_same_rules_and_reports_them_after_preprocess_abort(conn):
    wl = waypoints((HOME, 0.0), (moved(j1=1), 0.5))  # waypoint 0 with no duration, as the old bridge sent it
    conn.base.ExecuteWaypointTrajectory(wl)  # the call itself returns; the refusal comes as a notification
    assert conn.done.wait(5.0)
    assert conn.names() == ["ACTION_PREPROCESS_START", "ACTION_PREPROCESS_ABORT"]
    report = conn.base.GetTrajectoryErrorReport()
    assert kinds(report.trajectory_error_elements) == ["INVALID_DURATION"]
    assert report.trajectory_error_elements[0].waypoint_index == 0
    assert conn.dev.executed == [] and tuple(conn.dev.angles) == HOME


def test_execution_reaches_waypoint_0_from_where_the_arm_stands(conn):
    conn.base.ExecuteWaypointTrajectory(waypoints((moved(j1=2), 0.5), (moved(j1=3), 0.5)))
    assert conn.done.wait(5.0)
    assert conn.names() == ["ACTION_PREPROCESS_START", "ACTION_START", "ACTION_PREPROCESS_END", "ACTION_END"]
    assert conn.dev.angles == pytest.approx(moved(j1=3))


@pytest.mark.parametrize("state, sub", [("estop", "ROBOT_IN_EMERGENCY_STOP"), ("fault", "ROBOT_IN_FAULT"),
                                        ("servo", "WRONG_SERVOING_MODE"), ("moving", "ROBOT_MOVEMENT_IN_PROGRESS")])
def test_execution_refusals_raise_the_kortex_sub_error(conn, state, sub):
    from kortex_api.autogen.messages import Base_pb2, Common_pb2, Errors_pb2
    from kortex_api.Exceptions.KServerException import KServerException

    if state == "estop":
        conn.base.ApplyEmergencyStop()
    elif state == "fault":
        conn.dev.arm_state = Common_pb2.ARMSTATE_IN_FAULT
    elif state == "servo":
        conn.dev.servoing_mode = Base_pb2.LOW_LEVEL_SERVOING
    else:
        conn.base.ExecuteWaypointTrajectory(waypoints((HOME, 0.5), (moved(j1=1), 2.0)))
    with pytest.raises(KServerException) as e:
        conn.base.ExecuteWaypointTrajectory(waypoints((HOME, 0.5), (moved(j1=1), 0.5)))
    assert Errors_pb2.SubErrorCodes.Name(e.value.get_error_sub_code()) == sub
    conn.base.Stop()
    conn.dev.wait_idle()
