"""The simulated autopilot core (sans-IO): telemetry, commands, parameters, FTP, missions, motion, sensing.

Oracles: ``World.sense`` for the sensor window, ``World.ground_move`` for the
UGV, Chebyshev steps for the UAV; every answer is a real MAVLink 2 frame where
the test goes through :class:`VehicleFramer`.
"""
from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavcommon

from protocol.dialect import flysend
from protocol.geo import CellFrame
from protocol.mission import MissionClient, MissionItem, TransferState
from sim_vehicles.vehicle import SimVehicle, VehicleFramer, step_towards
from sim_vehicles.world import MOVES_4, World

FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
GCS = mavcommon.MAVLink(None, srcSystem=255, srcComponent=190)


def make(kind="uav", occ=None, start=(3, 3), n=3, **kw) -> SimVehicle:
    occ = np.zeros((8, 10), dtype=np.int16) if occ is None else occ
    h, w = occ.shape
    frame = CellFrame(w, h, 2.5, (-1.0, 4.0), home_lat_deg=-33.9, home_lon_deg=151.2, home_alt_m=20.0)
    return SimVehicle(kind, 1 if kind == "uav" else 2, World(occ, phi_obs=50), start, n, frame, **kw)


def gcs_msg(msg):
    """``msg`` as the vehicle receives it: packed by a GCS, parsed back."""
    frame = msg.pack(GCS)
    return flysend.MAVLink(None).parse_buffer(bytes(frame))[0]


def from_vehicle(v, msg):
    """``msg`` as a GCS receives it from vehicle ``v``."""
    frame = VehicleFramer(v).pack(msg)
    return flysend.MAVLink(None).parse_buffer(frame)[0]


def of_type(msgs, kind):
    return [m for m in msgs if m.get_type() == kind]


def command(v, cmd, *params, now=0.0):
    p = list(params) + [0.0] * (7 - len(params))
    return v.handle(gcs_msg(mavcommon.MAVLink_command_long_message(v.sysid, 1, cmd, 0, *p)), now)


def upload(v, items, now=0.0):
    client = MissionClient(flysend, 255, 190, v.sysid, 1)
    pending = client.start_upload(items, now)
    while pending:
        replies = []
        for m in pending:
            replies += v.handle(gcs_msg(m), now)
        pending = [r for m in replies for r in client.handle(from_vehicle(v, m), now)]
    assert client.state is TransferState.DONE, client.detail
    return client


def waypoint(v, cell, frame=6):
    if frame in (0, 3, 5, 6):
        lat, lon = v.frame.cell_to_global_int(*cell)
        return MissionItem.waypoint(0, lat, lon, 10.0, frame=frame)
    north, east, _ = v.frame.cell_to_local_ned(*cell)
    return MissionItem.waypoint(0, round(north * 1e4), round(east * 1e4), -10.0, frame=1)


# -- identity and telemetry --------------------------------------------------------


@pytest.mark.parametrize("kind,mav_type,sysid", [("uav", 2, 1), ("ugv", 10, 2)])
def test_heartbeat_and_telemetry_frames(kind, mav_type, sysid):
    v = make(kind)
    framer = VehicleFramer(v)
    parser = mavcommon.MAVLink(None)
    msgs = [parser.parse_buffer(f)[0] for f in framer.poll(100.0)]
    hb = of_type(msgs, "HEARTBEAT")[0]
    assert (hb.type, hb.autopilot, hb.get_srcSystem(), hb.get_srcComponent()) == (mav_type, 12, sysid, 1)  # PX4
    assert {"SYS_STATUS", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "MISSION_CURRENT"} <= {m.get_type() for m in msgs}
    lp = of_type(msgs, "LOCAL_POSITION_NED")[0]
    assert v.frame.local_ned_to_cell(lp.x, lp.y) == (3, 3)
    gp = of_type(msgs, "GLOBAL_POSITION_INT")[0]
    assert v.frame.global_int_to_cell(gp.lat, gp.lon) == (3, 3)
    # 1 Hz heartbeats, 4 Hz positions over passed-in time (the clock is never read).
    counts = {"HEARTBEAT": 1, "LOCAL_POSITION_NED": 1}
    for i in range(1, 41):
        for m in v.poll(100.0 + i * 0.05):
            if m.get_type() in counts:
                counts[m.get_type()] += 1
    assert counts == {"HEARTBEAT": 3, "LOCAL_POSITION_NED": 9}


@settings(max_examples=150, deadline=None)
@given(cmd=st.integers(0, 65535), p=st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=7,
                                              max_size=7))
def test_every_command_gets_exactly_one_ack(cmd, p):
    v = make()
    out = v.handle(gcs_msg(mavcommon.MAVLink_command_long_message(1, 1, cmd, 0, *p)), 1.0)
    acks = of_type(out, "COMMAND_ACK")
    assert len(acks) == 1
    assert (acks[0].command, acks[0].target_system, acks[0].target_component) == (cmd, 255, 190)
    known = {20, 21, 22, 176, 192, 224, 246, 300, 400, 510, 511, 512, 519, 520}
    assert acks[0].result in ((0, 1, 2, 3, 4) if cmd in known else (3,))


def test_commands_for_another_system_are_ignored():
    v = make()
    assert v.handle(gcs_msg(mavcommon.MAVLink_command_long_message(7, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)), 0.0) == []
    assert not v.armed


def test_request_message_and_message_intervals():
    v = make()
    out = command(v, 512, 148)
    assert of_type(out, "COMMAND_ACK")[0].result == 0 and of_type(out, "AUTOPILOT_VERSION")[0].uid == 1
    home = of_type(command(v, 512, 242), "HOME_POSITION")[0]  # PX4: home is where it stands (is armed)
    assert (home.latitude, home.longitude, home.altitude) == (*v.frame.cell_to_global_int(3, 3), 20000)
    origin = of_type(command(v, 512, 49), "GPS_GLOBAL_ORIGIN")[0]  # the local origin, --home
    assert (origin.latitude, origin.longitude, origin.altitude) == (-339000000, 1512000000, 20000)
    assert of_type(command(v, 512, 4242), "COMMAND_ACK")[0].result == 2
    assert of_type(command(v, 520, 1), "AUTOPILOT_VERSION")
    assert of_type(command(v, 511, 33, 100_000), "COMMAND_ACK")[0].result == 0
    assert of_type(command(v, 511, 32, -1), "COMMAND_ACK")[0].result == 0
    assert of_type(command(v, 510, 33), "MESSAGE_INTERVAL")[0].interval_us == 100_000
    seen = [m.get_type() for i in range(100) for m in v.poll(10 + i * 0.01)]
    assert seen.count("GLOBAL_POSITION_INT") == 10 and seen.count("LOCAL_POSITION_NED") == 0
    command(v, 511, 33, 0)  # back to the default
    assert of_type(command(v, 510, 33), "MESSAGE_INTERVAL")[0].interval_us == 250_000


def test_parameters_and_ftp_nak():
    v = make()
    vals = v.handle(gcs_msg(mavcommon.MAVLink_param_request_list_message(1, 1)), 0.0)
    assert [m.param_index for m in vals] == list(range(vals[0].param_count))
    assert {m.param_id for m in vals} >= {"MAV_SYS_ID", "MAV_TYPE", "FLYSEND_N_SENSE"}
    one = v.handle(gcs_msg(mavcommon.MAVLink_param_request_read_message(1, 1, b"FLYSEND_N_SENSE", -1)), 0.0)
    # PX4's bytewise encoding: an INT32's bytes in the float.
    assert one[0].param_type == 6 and struct.unpack("<i", struct.pack("<f", one[0].param_value))[0] == 3
    for opcode, reply, err in ((4, 129, 10), (3, 129, 10), (99, 129, 7), (1, 128, None)):
        payload = [0x34, 0x12, 5, opcode] + [0] * 247
        out = v.handle(gcs_msg(mavcommon.MAVLink_file_transfer_protocol_message(0, 1, 1, payload)), 0.0)[0]
        pl = out.payload
        assert (pl[0] | pl[1] << 8, pl[2], pl[3], pl[5]) == (0x1235, 5, reply, opcode)
        assert (out.target_system, out.target_component) == (255, 190)
        if err is not None:
            assert (pl[4], pl[12]) == (1, err)


# -- lockstep and sensing -------------------------------------------------------------


def test_lockstep_tick_reports_position_and_true_patch_once_per_step():
    occ = np.random.default_rng(1).integers(0, 101, (8, 10)).astype(np.int16)
    occ[3, 3] = 0
    v = make("ugv", occ, n=5)
    out = v.step(0, 0.0)
    kinds = [m.get_type() for m in out]
    assert kinds[:3] == ["MISSION_CURRENT", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"]
    assert kinds[3:] == ["FLYSEND_SENSOR_PATCH"]
    p = out[3]
    truth = v.world.sense(2 - 1, 0, (3, 3), 5)
    assert (p.agent, p.step, p.x0, p.y0, p.width, p.height) == (1, 0, truth.x0, truth.y0, 5, 5)
    assert list(p.values[:25]) == list(truth.values)
    assert v.step(0, 1.0) == out      # a retry: the same report, no motion
    assert v.step(1, 2.0)[3].step == 1
    assert v.step(0, 2.5) == []        # older than the last step: ignored
    assert v.handle(gcs_msg(mavcommon.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)), 3.0) == []
    tick = flysend.MAVLink_flysend_step_message(2, 0)
    assert v.handle(gcs_msg(tick), 3.0)[3].step == 2  # FLYSEND_STEP on the wire is the same tick


@FAST
@given(data=st.data())
def test_ugv_moves_follow_ground_move(data):
    w, h = data.draw(st.integers(3, 9)), data.draw(st.integers(3, 9))
    occ = np.array(data.draw(st.lists(st.sampled_from([0, 0, 30, 60, 100]), min_size=w * h, max_size=w * h)),
                   dtype=np.int16).reshape(h, w)
    start = (data.draw(st.integers(0, w - 1)), data.draw(st.integers(0, h - 1)))
    occ[start[1], start[0]] = 0
    v = make("ugv", occ, start)
    command(v, 400, 1)  # a disarmed vehicle does not move
    world = World(occ.copy(), phi_obs=50)
    pos = start
    for k in range(1, 12):
        target = (pos[0] + data.draw(st.integers(-2, 2)), pos[1] + data.draw(st.integers(-2, 2)))
        on_map = 0 <= target[0] < w and 0 <= target[1] < h
        if not on_map:
            continue
        north, east, _ = v.frame.cell_to_local_ned(*target)
        out = v.handle(gcs_msg(mavcommon.MAVLink_set_position_target_local_ned_message(
            0, 2, 1, 1, 0b110111111000, north, east, 0, 0, 0, 0, 0, 0, 0, 0, 0)), float(k))
        echo = of_type(out, "POSITION_TARGET_LOCAL_NED")[0]
        new, ok = world.ground_move(pos, target)
        if target == pos:
            ok = True
        assert (v.frame.local_ned_to_cell(echo.x, echo.y) == target) == ok
        warn = of_type(out, "STATUSTEXT")
        assert bool(warn) == (not ok)
        if warn:
            assert warn[0].severity == 4 and f"({target[0] + 1}, {target[1] + 1})" in warn[0].text
        obs = v.step(k, float(k))
        pos = new if ok else pos
        assert v.pos == pos
        patch = [m for m in obs if m.get_type() == "FLYSEND_SENSOR_PATCH"][0]
        truth = world.sense(1, k, pos, 3)
        assert (patch.x0, patch.y0, patch.width, patch.height) == (truth.x0, truth.y0, truth.width, truth.height)


# -- missions ---------------------------------------------------------------------------


def _chebyshev(a, b):
    return max(abs(a[0] - b[0]), abs(a[1] - b[1]))


@FAST
@given(data=st.data())
def test_uav_flies_the_mission_one_cell_per_tick(data):
    v = make("uav", start=(data.draw(st.integers(0, 9)), data.draw(st.integers(0, 7))))
    cells = data.draw(st.lists(st.tuples(st.integers(0, 9), st.integers(0, 7)), min_size=1, max_size=6))
    frames = data.draw(st.lists(st.sampled_from([0, 1, 3, 5, 6]), min_size=len(cells), max_size=len(cells)))
    upload(v, [waypoint(v, c, f) for c, f in zip(cells, frames)])
    assert of_type(command(v, 300, len(cells), len(cells) - 1), "COMMAND_ACK")[0].result == 2  # no such item
    assert not v.armed
    # PX4: MISSION_START switches to Mission and arms (Commander::handle_command).
    assert of_type(command(v, 300, 0, len(cells) - 1), "COMMAND_ACK")[0].result == 0
    assert v.armed and v.mode == "MISSION"
    expected_ticks = sum(max(1, _chebyshev(a, b)) for a, b in zip([v.start] + cells, cells))
    pos, reached, k = v.start, [], 0
    while v.mission_running:
        k += 1
        assert k <= expected_ticks
        out = v.step(k, float(k))
        assert _chebyshev(pos, v.pos) <= 1
        reached += [m.seq for m in of_type(out, "MISSION_ITEM_REACHED")]
        pos = v.pos
    assert k == expected_ticks and reached == list(range(len(cells))) and v.pos == cells[-1]
    mc = v.mission_current()
    assert (mc.seq, mc.total, mc.mission_state) == (len(cells), len(cells), 5)
    v.step(k + 1, k + 1.0)
    assert v.pos == cells[-1]  # holds


def test_items_without_a_position_are_passed_and_off_map_items_clamped():
    v = make("uav", start=(0, 0))
    change_speed = MissionItem(0, 2, 178, 0, 1, 1.0, 5.0, -1.0)
    lat, lon = v.frame.local_ned_to_global(-1000.0, 1000.0)  # far south-east of the map
    far = MissionItem.waypoint(0, round(lat * 1e7), round(lon * 1e7), 10.0)
    upload(v, [change_speed, waypoint(v, (1, 1)), far])
    command(v, 400, 1)
    command(v, 300)
    out = v.step(1, 1.0)
    assert [m.seq for m in of_type(out, "MISSION_ITEM_REACHED")] == [0, 1] and v.pos == (1, 1)
    for k in range(2, 12):
        v.step(k, float(k))
    assert v.pos == (9, 0) and v.mission_finished


def test_same_cell_from_every_accepted_frame_and_legacy_mission_item():
    v = make("uav")
    cell = (7, 2)
    for f in (0, 1, 3, 5, 6):
        assert v.item_cell(waypoint(v, cell, f)) == cell
    lat, lon = v.frame.cell_to_global(*cell)
    legacy = gcs_msg(mavcommon.MAVLink_mission_item_message(1, 1, 0, 3, 16, 0, 1, 0, 0, 0, 0, lat, lon, 10.0))
    assert v.item_cell(MissionItem.from_msg(legacy)) == cell


def test_mission_current_tracks_the_flight_and_set_current():
    v = make("uav", start=(0, 0))
    assert v.mission_current().total == 65535  # no mission
    upload(v, [waypoint(v, (2, 0)), waypoint(v, (2, 2)), waypoint(v, (0, 2))])
    mc = v.mission_current()
    assert (mc.seq, mc.total, mc.mission_state) == (0, 3, 2)
    assert of_type(command(v, 224, 2), "COMMAND_ACK")[0].result == 0
    assert of_type(command(v, 224, 3), "COMMAND_ACK")[0].result == 2
    command(v, 400, 1)
    command(v, 300, 1)
    assert v.mission_current().mission_state == 3
    v.step(1, 1.0)
    v.step(2, 2.0)
    assert v.pos == (2, 2) and v.mission_current().seq == 2


def test_free_running_motion_rate_uses_passed_in_time():
    v = make("uav", start=(0, 0), lockstep=False, rate_hz=2.0, speedup=5.0)
    upload(v, [waypoint(v, (9, 0))])
    command(v, 400, 1)
    command(v, 300)
    v.poll(50.0)
    v.poll(50.35)  # 3.5 steps due
    assert v.pos == (3, 0)
    out = v.poll(51.0)
    assert v.pos == (9, 0) and of_type(out, "MISSION_ITEM_REACHED")[0].seq == 0


def test_uav_position_target_flies_there_and_holds_and_do_set_mode_resumes():
    v = make("uav", start=(0, 0))
    command(v, 400, 1)
    north, east, _ = v.frame.cell_to_local_ned(3, 1)
    out = v.handle(gcs_msg(mavcommon.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, 1, 0b110111111000, north, east, -10, 0, 0, 0, 0, 0, 0, 0, 0)), 0.0)
    assert v.frame.local_ned_to_cell(out[0].x, out[0].y) == (3, 1)
    trail = [v.step(k, k) and v.pos for k in range(1, 5)]
    assert trail == [(1, 1), (2, 1), (3, 1), (3, 1)]
    out = v.handle(gcs_msg(mavcommon.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, 1, 0b110111111000, -500.0, east, -10, 0, 0, 0, 0, 0, 0, 0, 0)), 0.0)
    assert "off the map" in of_type(out, "STATUSTEXT")[0].text
    upload(v, [waypoint(v, (5, 1))])
    command(v, 400, 1)
    assert of_type(command(v, 176, 129, 4, 4), "COMMAND_ACK")[0].result == 0  # PX4 AUTO/MISSION, as MAVSDK
    assert v.mission_running and v.heartbeat().custom_mode == (4 << 16) | (4 << 24)
    command(v, 176, 129, 4, 3)  # AUTO/LOITER: hold
    assert not v.mission_running


def test_reboot_restores_the_power_on_state():
    v = make("uav", start=(1, 1))
    upload(v, [waypoint(v, (4, 4))])
    command(v, 400, 1)
    command(v, 300)
    v.step(5, 5.0)
    assert v.pos == (2, 2)
    assert of_type(command(v, 246, 1), "COMMAND_ACK")[0].result == 0
    assert (v.pos, v.armed, v.mission.items(), v.last_step) == ((1, 1), False, [], None)
    assert v.step(0, 6.0)[1].get_type() == "LOCAL_POSITION_NED"


def test_step_towards_prefers_diagonals_for_the_uav_and_x_first_for_the_ugv():
    assert step_towards((0, 0), (3, 1), True) == (1, 1)
    assert step_towards((0, 0), (3, 1), False) == (1, 0)
    assert step_towards((3, 1), (3, 0), False) == (3, 0)
    assert step_towards((2, 2), (2, 2), True) == (2, 2)
    for d in MOVES_4:
        assert step_towards((5, 5), (5 + 3 * d[0], 5 + 3 * d[1]), False) == (5 + d[0], 5 + d[1])


def test_bad_construction_is_refused():
    occ = np.zeros((4, 4), dtype=np.int16)
    occ[1, 1] = 100
    with pytest.raises(ValueError, match="obstacle"):
        make("ugv", occ, (1, 1))
    with pytest.raises(ValueError, match="off the"):
        make("uav", occ, (4, 0))
    with pytest.raises(ValueError, match="kind"):
        make("boat", occ, (0, 0))
    assert math.isfinite(make("uav", occ, (0, 0)).frame.resolution_m)


# -- PX4 modes, state, links ------------------------------------------------------------------


def mode(v, main, sub, now=0.0):
    """MAV_CMD_DO_SET_MODE(CUSTOM_MODE_ENABLED, main, sub) as pymavlink's set_mode_px4 sends it: the result."""
    return of_type(command(v, 176, 1, main, sub, now=now), "COMMAND_ACK")[0].result


def test_mission_mode_flies_hold_pauses_and_mission_resumes_where_it_was():
    """PX4: Mission flies the mission, Hold stops where the vehicle is, Mission again resumes from the
    current item (https://docs.px4.io/main/en/flight_modes_mc/mission.html); Mission with no mission is
    refused; the mode is accepted disarmed and flown once armed."""
    v = make("uav", start=(0, 0))
    assert mode(v, 4, 4) == 1  # no mission: TEMPORARILY_REJECTED
    upload(v, [waypoint(v, (3, 0)), waypoint(v, (3, 3))])
    assert mode(v, 4, 4) == 0 and v.mode == "MISSION" and not v.mission_running  # disarmed
    v.step(1, 1.0)
    assert v.pos == (0, 0)
    command(v, 400, 1)
    v.step(2, 2.0)
    v.step(3, 3.0)
    assert v.pos == (2, 0) and v.heartbeat().custom_mode == (4 << 16) | (4 << 24)
    assert mode(v, 4, 3) == 0 and v.mode == "LOITER"
    assert v.mission_current().mission_state == 4  # PAUSED
    v.step(4, 4.0)
    assert v.pos == (2, 0)
    assert mode(v, 4, 4) == 0
    for k in range(5, 9):
        v.step(k, float(k))
    assert v.pos == (3, 3) and v.mission_finished


def test_mode_refusals_are_said():
    v = make("uav")
    for main, sub, result in ((1, 0, 1), (3, 0, 1), (2, 0, 1), (5, 0, 1), (9, 0, 2), (4, 9, 2), (6, 0, 1)):
        assert mode(v, main, sub) == result, (main, sub)
    assert v.mode == "LOITER"
    u = make("ugv")
    assert mode(u, 4, 2) == 2 and mode(u, 4, 6) == 2  # a rover has no Takeoff or Land
    assert of_type(command(u, 22), "COMMAND_ACK")[0].result == 3 and of_type(command(u, 21), "COMMAND_ACK")[0].result == 3
    # SET_MODE (id 11) is DO_SET_MODE too, and acknowledged as such.
    out = v.handle(gcs_msg(mavcommon.MAVLink_set_mode_message(1, 1, (4 << 16) | (5 << 24))), 0.0)
    assert of_type(out, "COMMAND_ACK")[0].command == 176 and v.mode == "RTL"


def test_takeoff_land_and_rtl_move_the_uav_vertically_at_px4_speeds():
    v = make("uav", start=(2, 2), rate_hz=2.0)
    command(v, 400, 1)
    assert of_type(command(v, 22, 0, 0, 0, math.nan, math.nan, math.nan, v.frame.alt_amsl(0.0) + 3.0),
                   "COMMAND_ACK")[0].result == 0
    alts = [(v.step(k, float(k)), v.alt)[1] for k in range(1, 6)]
    assert alts == [0.75, 1.5, 2.25, 3.0, 3.0] and v.mode == "LOITER"  # MPC_TKO_SPEED 1.5 m/s, 0.5 s a step
    assert v.extended_sys_state().landed_state == 2
    assert v.vel[2] == 0.0
    assert of_type(command(v, 400, 0), "COMMAND_ACK")[0].result == 1  # not landed
    command(v, 21)
    k, alts = 6, []
    while v.armed:
        v.step(k, float(k))
        alts.append(v.alt)
        k += 1
    # MPC_LAND_SPEED 0.7 m/s below MPC_LAND_ALT2, then disarmed COM_DISARM_LAND (2 s) after touchdown.
    assert alts[:5] == pytest.approx([2.65, 2.3, 1.95, 1.6, 1.25]) and alts[-5:] == [0.0] * 5
    assert v.mode == "LAND" and v.extended_sys_state().landed_state == 1


def test_state_and_restore_keep_everything():
    """SimVehicle.state() / restore(): a vehicle rebuilt from a pickled state is the same vehicle
    (every attribute that changes in flight), and flies on identically."""
    import pickle

    def drive(v):
        upload(v, [waypoint(v, (5, 5)), waypoint(v, (9, 7))])
        command(v, 400, 1)
        command(v, 22)
        for k in range(1, 4):
            v.step(k, float(k))
        mode(v, 4, 4)
        v.step(4, 4.0)
        v.handle(gcs_msg(mavcommon.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", 7.5, 9)), 4.0)

    a = make("uav", start=(1, 1))
    drive(a)
    b = make("uav", start=(1, 1))
    b.restore(pickle.loads(pickle.dumps(a.state())), 4.0)
    assert b.state() == a.state()
    skip = {"mission", "_codec", "streams", "link_streams", "world", "frame", "d", "refusals", "_params",
            "_boot", "_last_obs"}
    for name, value in vars(a).items():
        if name not in skip:
            assert getattr(b, name) == value, name
    assert b.param("MIS_TAKEOFF_ALT") == 7.5 and b.battery_remaining() == a.battery_remaining() < 1.0
    def same(msgs):  # a restarted process boots anew: its time since boot is its own
        return [{f: x for f, x in m.to_dict().items() if f not in ("time_boot_ms", "time_usec")} for m in msgs]

    for k in range(5, 12):
        assert same(a.step(k, float(k))) == same(b.step(k, float(k)))
    assert b.state() == a.state()


def test_a_gcs_link_has_its_own_streams_and_no_dialect_messages():
    v = make("uav", lockstep=True)
    companion, gcs = VehicleFramer(v), VehicleFramer(v, gcs=True)
    ask = mavcommon.MAVLink_command_long_message(1, 1, 511, 0, 24, 50_000, 0, 0, 0, 0, 0)
    assert gcs.feed(ask.pack(GCS), 1.0)
    assert gcs.streams.intervals[24] == 0.05 and 24 not in v.streams.intervals
    tick = flysend.MAVLink_flysend_step_message(0, 0)
    tick_frame = tick.pack(flysend.MAVLink(None, srcSystem=1, srcComponent=191))
    parser = flysend.MAVLink(None)
    ids = [parser.parse_buffer(f)[0].get_msgId() for f, _ in gcs.feed(tick_frame, 2.0)]
    assert ids and not set(ids) & {54000, 54001, 54002, 54003, 54004, 54005}
    ids = [parser.parse_buffer(f)[0].get_msgId() for f, _ in companion.feed(tick_frame, 2.0)]
    assert 54002 in ids
    assert 54002 in [parser.parse_buffer(f)[0].get_msgId()
                     for f, _ in VehicleFramer(v, gcs=True, dialect_out=True).feed(tick_frame, 3.0)]


@FAST
@given(cmd=st.sampled_from([20, 21, 22, 176, 192, 300, 400]), z=st.floats(width=32), kind=st.sampled_from(["uav", "ugv"]),
       p=st.lists(st.floats(width=32), min_size=4, max_size=4), x=st.integers(-2**31, 2**31 - 1))
def test_hostile_commands_then_flight_never_break_the_telemetry(cmd, z, kind, p, x):
    """Whatever a command asks (altitudes of 3e38, NaN, far positions), every message stays packable."""
    v = make(kind, rate_hz=1e-3)  # 1000 s a step: any altitude asked for is reached
    command(v, 400, 1)
    upload(v, [MissionItem.waypoint(0, *v.frame.cell_to_global_int(5, 5), z if math.isfinite(z) else 10.0)])
    v.handle(gcs_msg(mavcommon.MAVLink_command_int_message(v.sysid, 1, 6, cmd, 0, 0, *p, x, x, z)), 0.0)
    v.handle(gcs_msg(mavcommon.MAVLink_command_long_message(v.sysid, 1, cmd, 0, *p, z, z, z)), 0.0)
    v.handle(gcs_msg(mavcommon.MAVLink_set_position_target_local_ned_message(
        0, v.sysid, 1, 1, 0b110111111000, 1.0, 1.0, z, 0, 0, 0, 0, 0, 0, 0, 0)), 0.0)
    framer = VehicleFramer(v, gcs=True)
    for k in range(1, 12):
        v.step(k, float(k))
        for msgid in (0, 1, 24, 30, 32, 33, 42, 49, 74, 141, 147, 148, 242, 245):
            framer.pack(v.message(msgid, float(k)))
