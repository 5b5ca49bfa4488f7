"""The MAVLink mission microservice (protocol.mission) against scripted peers.

Every message a test hands to a state machine, and every message it inspects,
has been through a real MAVLink 2 frame: packed by the sender's pymavlink
``MAVLink`` object and parsed by the receiver's.
"""
from __future__ import annotations

import math
import random
from collections import deque
from dataclasses import replace

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as M

from protocol.mission import (
    DEFAULT_ACCEPTED_FRAMES, FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_RELATIVE_ALT_INT,
    FRAME_LOCAL_ENU, FRAME_LOCAL_NED, FRAME_MISSION, MAV_CMD_NAV_WAYPOINT, RESULT_TIMEOUT,
    GLOBAL_FRAMES, InvalidItem, MissionClient, MissionItem, MissionServer, TransferState, check_item,
)

VEH, GCS, GCS2 = (1, 1), (255, 190), (254, 190)
MISSION, FENCE, RALLY = M.MAV_MISSION_TYPE_MISSION, M.MAV_MISSION_TYPE_FENCE, M.MAV_MISSION_TYPE_RALLY


class Net:
    """One pymavlink MAVLink object per endpoint; ``carry`` moves a message over a real frame."""

    def __init__(self) -> None:
        self.mavs = {ep: M.MAVLink(None, srcSystem=ep[0], srcComponent=ep[1]) for ep in (VEH, GCS, GCS2)}

    def frame(self, msg, src) -> bytes:
        buf = msg.pack(self.mavs[src])
        assert buf[0] == 0xFD, "not a MAVLink 2 frame"
        return buf

    def parse(self, buf: bytes, dst):
        parsed = self.mavs[dst].parse_buffer(buf)
        assert parsed is not None and len(parsed) == 1
        return parsed[0]

    def carry(self, msg, src, dst):
        return self.parse(self.frame(msg, src), dst)


@pytest.fixture
def net():
    return Net()


def wp(i, lat=473977420, lon=85455940, alt=20.0, **kw):
    return MissionItem(i, FRAME_GLOBAL_RELATIVE_ALT_INT, MAV_CMD_NAV_WAYPOINT, 0, 1, 0.0, 2.0, 0.0,
                       math.nan, lat + 1000 * i, lon - 1000 * i, alt, **kw)


ITEMS = [wp(i) for i in range(3)]
OLD = [wp(i, lat=100, lon=200) for i in range(2)]


class Vehicle:
    """A MissionServer behind the wire; ``send`` is a GCS talking to it."""

    def __init__(self, net, **kw):
        self.net = net
        self.server = MissionServer(M, *VEH, **kw)

    def send(self, msg, now, src=GCS):
        out = self.server.handle(self.net.carry(msg, src, VEH), now)
        return [self.net.carry(m, VEH, src) for m in out]

    def poll(self, now, dst=GCS):
        return [self.net.carry(m, VEH, dst) for m in self.server.poll(now)]


def count(n, mtype=MISSION, tgt=VEH):
    return M.MAVLink_mission_count_message(*tgt, n, mtype)


def ack(result, mtype=MISSION, tgt=VEH):
    return M.MAVLink_mission_ack_message(*tgt, result, mtype)


def req_int(seq, mtype=MISSION, tgt=VEH):
    return M.MAVLink_mission_request_int_message(*tgt, seq, mtype)


def req_list(mtype=MISSION, tgt=VEH):
    return M.MAVLink_mission_request_list_message(*tgt, mtype)


def assert_msg(msg, kind, **fields):
    assert msg.get_type() == kind, f"expected {kind}, got {msg}"
    for k, v in fields.items():
        assert getattr(msg, k) == v, f"{kind}.{k} = {getattr(msg, k)}, expected {v}"


def upload(vehicle, items, now=0.0, mtype=MISSION, src=GCS):
    """Script a correct GCS through an upload; returns the final reply."""
    out = vehicle.send(count(len(items), mtype), now, src)
    for it in items:
        assert_msg(out[0], "MISSION_REQUEST_INT", seq=it.seq, mission_type=mtype)
        out = vehicle.send(replace(it, mission_type=mtype).to_msg(M, *VEH), now, src)
    assert len(out) == 1
    return out[0]


# ---------------------------------------------------------------------------
# MissionItem
# ---------------------------------------------------------------------------

def test_constants_match_common_xml():
    import protocol.mission as pm
    names = [k for k, v in vars(pm).items() if k.isupper() and isinstance(v, int)
             and (k.startswith(("MISSION_", "FRAME_", "MAV_")))]
    assert len(names) > 30
    for k in names:
        assert getattr(pm, k) == getattr(M, k if hasattr(M, k) else "MAV_" + k), k


def test_item_to_msg_from_msg_keeps_nan(net):
    it = MissionItem(4, FRAME_GLOBAL_RELATIVE_ALT_INT, 16, 1, 1, 1.5, 0.0, -2.0, math.nan,
                     -337000000, 1512000000, math.nan, RALLY)
    msg = net.carry(it.to_msg(M, 1, 1), GCS, VEH)
    assert_msg(msg, "MISSION_ITEM_INT", seq=4, x=-337000000, y=1512000000, mission_type=RALLY)
    assert math.isnan(msg.param4) and math.isnan(msg.z)
    back = MissionItem.from_msg(msg)
    assert back == it and math.isnan(back.param4) and math.isnan(back.z)
    assert back != replace(it, param4=0.0)


def test_legacy_mission_item_is_scaled_to_ints(net):
    g = M.MAVLink_mission_item_message(1, 1, 0, FRAME_GLOBAL_RELATIVE_ALT, 16, 0, 1, 0, 0, 0, math.nan,
                                       47.3977420, 8.5455940, 20.0)
    it = MissionItem.from_msg(net.carry(g, GCS, VEH))
    # float32 carries ~7 significant digits: within 1e-5 deg of the sent value.
    assert abs(it.x - 473977420) < 100 and abs(it.y - 85455940) < 100
    assert it.frame == FRAME_GLOBAL_RELATIVE_ALT and math.isnan(it.param4)
    loc = M.MAVLink_mission_item_message(1, 1, 1, FRAME_LOCAL_NED, 16, 0, 1, 0, 0, 0, 0, 5.0, -2.5, -10.0)
    it = MissionItem.from_msg(net.carry(loc, GCS, VEH))
    assert (it.x, it.y, it.z) == (50000, -25000, -10.0)
    raw = M.MAVLink_mission_item_message(1, 1, 2, FRAME_MISSION, 178, 0, 1, 0, 0, 0, 0, 3.0, 4.0, 0.0)
    it = MissionItem.from_msg(net.carry(raw, GCS, VEH))
    assert (it.x, it.y) == (3, 4)
    bad = M.MAVLink_mission_item_message(1, 1, 0, FRAME_GLOBAL_RELATIVE_ALT, 16, 0, 1, 0, 0, 0, 0,
                                         math.nan, 8.5, 20.0)
    with pytest.raises(InvalidItem) as exc:
        MissionItem.from_msg(net.carry(bad, GCS, VEH))
    assert exc.value.result == M.MAV_MISSION_INVALID_PARAM5_X


# ---------------------------------------------------------------------------
# MissionServer against a scripted GCS
# ---------------------------------------------------------------------------

def test_server_normal_upload(net):
    got = []
    v = Vehicle(net, on_new_mission=lambda t, items: got.append((t, items)))
    v.server.load(OLD)
    out = v.send(count(3), 0.0)
    assert_msg(out[0], "MISSION_REQUEST_INT", seq=0, target_system=255, target_component=190,
               mission_type=MISSION)
    assert v.server.busy and v.server.deadline == pytest.approx(0.25)
    out = v.send(ITEMS[0].to_msg(M, *VEH), 0.1)
    assert_msg(out[0], "MISSION_REQUEST_INT", seq=1)
    out = v.send(ITEMS[1].to_msg(M, *VEH), 0.2)
    assert_msg(out[0], "MISSION_REQUEST_INT", seq=2)
    assert v.server.items() == OLD, "the old mission stays until the upload completes"
    out = v.send(ITEMS[2].to_msg(M, *VEH), 0.3)
    assert len(out) == 1
    assert_msg(out[0], "MISSION_ACK", type=M.MAV_MISSION_ACCEPTED, mission_type=MISSION,
               target_system=255, target_component=190)
    assert v.server.items() == ITEMS and not v.server.busy
    assert v.server.new_mission and got == [(MISSION, ITEMS)]
    assert v.poll(10.0) == []


def test_server_normal_download_and_current_flag(net):
    v = Vehicle(net)
    v.server.load(ITEMS)
    assert v.server.set_current(1)
    out = v.send(req_list(), 0.0)
    assert_msg(out[0], "MISSION_COUNT", count=3, mission_type=MISSION, target_system=255)
    for seq in range(3):
        out = v.send(req_int(seq), 0.1 * seq)
        assert_msg(out[0], "MISSION_ITEM_INT", seq=seq, target_system=255, target_component=190,
                   current=int(seq == 1))
        assert MissionItem.from_msg(out[0]) == replace(ITEMS[seq], current=int(seq == 1))
    assert v.server.busy
    assert v.send(ack(M.MAV_MISSION_ACCEPTED), 0.5) == []
    assert not v.server.busy


def test_server_download_gives_up_silently_when_client_goes(net):
    v = Vehicle(net)
    v.server.load(ITEMS)
    v.send(req_list(), 0.0)
    assert v.poll(1.49) == [] and v.server.busy
    assert v.poll(1.5) == [] and not v.server.busy
    # A late request is still answered.
    assert_msg(v.send(req_int(2), 5.0)[0], "MISSION_ITEM_INT", seq=2)


def test_server_retries_lost_request_after_item_timeout(net):
    v = Vehicle(net)
    v.send(count(3), 0.0)                   # its MISSION_REQUEST_INT(0) is "lost"
    assert v.poll(0.249) == []
    out = v.poll(0.25)
    assert len(out) == 1 and out[0].get_type() == "MISSION_REQUEST_INT" and out[0].seq == 0
    out = v.send(ITEMS[0].to_msg(M, *VEH), 0.3)
    assert_msg(out[0], "MISSION_REQUEST_INT", seq=1)
    # Progress resets the retry budget: five more retries for item 1.
    assert [m.seq for t in (0.55, 0.8, 1.05, 1.3, 1.55) for m in v.poll(t)] == [1] * 5


@pytest.mark.parametrize("received", [0, 2])
def test_server_fails_after_five_lost_retries_and_keeps_old_mission(net, received):
    v = Vehicle(net)
    v.server.load(OLD)
    t = 0.0
    v.send(count(3), t)
    for it in ITEMS[:received]:
        t += 0.1
        v.send(it.to_msg(M, *VEH), t)
    retries = []
    for k in range(1, 6):
        retries += v.poll(t + 0.25 * k)
    assert [(m.get_type(), m.seq) for m in retries] == [("MISSION_REQUEST_INT", received)] * 5
    out = v.poll(t + 1.5)
    assert len(out) == 1
    assert_msg(out[0], "MISSION_ACK", type=M.MAV_MISSION_OPERATION_CANCELLED, target_system=255)
    assert not v.server.busy and v.server.items() == OLD and not v.server.new_mission
    assert v.poll(t + 10) == []
    # A late item from the abandoned upload gets an error, not silence.
    assert_msg(v.send(ITEMS[received].to_msg(M, *VEH), t + 11)[0], "MISSION_ACK",
               type=M.MAV_MISSION_ERROR)
    assert v.server.items() == OLD


def test_server_out_of_sequence_items(net):
    v = Vehicle(net)
    v.server.load(OLD)
    v.send(count(3), 0.0)
    assert_msg(v.send(ITEMS[0].to_msg(M, *VEH), 0.1)[0], "MISSION_REQUEST_INT", seq=1)
    # A stale duplicate of item 0 is dropped without a reply.
    assert v.send(ITEMS[0].to_msg(M, *VEH), 0.15) == []
    # An item never requested (2 while 1 is asked for): the spec's MAV_MISSION_INVALID_SEQUENCE,
    # and the upload ends with the old mission kept.
    assert_msg(v.send(ITEMS[2].to_msg(M, *VEH), 0.2)[0], "MISSION_ACK", type=M.MAV_MISSION_INVALID_SEQUENCE)
    assert not v.server.busy and v.server.items() == OLD and not v.server.new_mission
    # The next upload starts afresh.
    assert_msg(upload(v, ITEMS, 1.0), "MISSION_ACK", type=M.MAV_MISSION_ACCEPTED)
    assert v.server.items() == ITEMS


BAD_ITEMS = [
    # (what, item, expected MAV_MISSION_RESULT): issue 14 item 5 and the spec's MISSION_ACK codes.
    ("latitude 214.7 deg", wp(1, lat=2147000000), M.MAV_MISSION_INVALID_PARAM5_X),
    ("latitude -90.1 deg", wp(1, lat=-901000000), M.MAV_MISSION_INVALID_PARAM5_X),
    ("longitude 180.5 deg", wp(1, lon=1805000000), M.MAV_MISSION_INVALID_PARAM6_Y),
    ("NaN altitude", wp(1, alt=math.nan), M.MAV_MISSION_INVALID_PARAM7),
    ("infinite altitude", wp(1, alt=math.inf), M.MAV_MISSION_INVALID_PARAM7),
    ("NaN local z", replace(wp(1), frame=FRAME_LOCAL_NED, x=10000, y=20000, z=math.nan),
     M.MAV_MISSION_INVALID_PARAM7),
    ("takeoff at NaN altitude", replace(wp(1, alt=math.nan), command=22), M.MAV_MISSION_INVALID_PARAM7),
    ("rally point at latitude 91", replace(wp(1, lat=910000000), command=5100), M.MAV_MISSION_INVALID_PARAM5_X),
    ("an undefined frame", replace(wp(1), frame=99), M.MAV_MISSION_UNSUPPORTED_FRAME),
]


@pytest.mark.parametrize("what,bad,result", BAD_ITEMS, ids=[b[0] for b in BAD_ITEMS])
def test_server_refuses_impossible_items_and_keeps_old_mission(net, what, bad, result):
    v = Vehicle(net)
    v.server.load(OLD)
    v.send(count(3), 0.0)
    v.send(ITEMS[0].to_msg(M, *VEH), 0.1)
    out = v.send(bad.to_msg(M, *VEH), 0.2)
    assert len(out) == 1
    assert_msg(out[0], "MISSION_ACK", type=result, target_system=GCS[0])
    assert not v.server.busy and v.server.items() == OLD and not v.server.new_mission


def test_server_refuses_impossible_legacy_items(net):
    v = Vehicle(net)
    v.send(count(1), 0.0)
    legacy = M.MAVLink_mission_item_message(*VEH, 0, FRAME_GLOBAL_RELATIVE_ALT, MAV_CMD_NAV_WAYPOINT, 0, 1,
                                            0, 0, 0, 0, 214.7, 8.5, 20.0)
    assert_msg(v.send(legacy, 0.1)[0], "MISSION_ACK", type=M.MAV_MISSION_INVALID_PARAM5_X)
    assert v.server.items() == []


def test_check_item_leaves_parameters_of_other_commands_alone():
    # DO_CHANGE_SPEED (178) carries no position: NaN and huge x/y/z there are its parameters.
    item = MissionItem(0, FRAME_GLOBAL_RELATIVE_ALT_INT, 178, 0, 1, 1.0, 5.0, -1.0, 0.0, 2**31 - 1, -(2**31), math.nan)
    check_item(item)
    # A geofence vertex leaves z unused.
    check_item(replace(wp(0), command=5001, z=math.nan))
    with pytest.raises(InvalidItem) as exc:
        check_item(replace(wp(0), command=5001, y=-1800000001))
    assert exc.value.result == M.MAV_MISSION_INVALID_PARAM6_Y


@settings(max_examples=200, deadline=None)
@given(st.integers(-(2**31), 2**31 - 1), st.integers(-(2**31), 2**31 - 1),
       st.floats(width=32), st.sampled_from(sorted(GLOBAL_FRAMES)))
def test_no_impossible_waypoint_is_ever_accepted(x, y, z, frame):
    net = Net()
    v = Vehicle(net)
    item = MissionItem(0, frame, MAV_CMD_NAV_WAYPOINT, 0, 1, 0.0, 0.0, 0.0, 0.0, x, y, z)
    v.send(count(1), 0.0)
    (reply,) = v.send(item.to_msg(M, *VEH), 0.1)
    possible = abs(x) <= 900000000 and abs(y) <= 1800000000 and math.isfinite(z)
    if frame not in DEFAULT_ACCEPTED_FRAMES:
        assert reply.type == M.MAV_MISSION_UNSUPPORTED_FRAME
    elif possible:
        assert reply.type == M.MAV_MISSION_ACCEPTED
    else:
        assert reply.type in (M.MAV_MISSION_INVALID_PARAM5_X, M.MAV_MISSION_INVALID_PARAM6_Y,
                              M.MAV_MISSION_INVALID_PARAM7)
        assert v.server.items() == []


def test_server_restarts_on_a_repeated_count(net):
    # The GCS resends MISSION_COUNT when it did not hear our first request.
    v = Vehicle(net)
    v.send(count(3), 0.0)
    v.send(ITEMS[0].to_msg(M, *VEH), 0.1)
    assert_msg(v.send(count(2), 1.6)[0], "MISSION_REQUEST_INT", seq=0)
    v.send(ITEMS[0].to_msg(M, *VEH), 1.7)
    assert_msg(v.send(ITEMS[1].to_msg(M, *VEH), 1.8)[0], "MISSION_ACK", type=M.MAV_MISSION_ACCEPTED)
    assert v.server.items() == ITEMS[:2]


def test_server_reacks_when_final_ack_is_lost(net):
    v = Vehicle(net)
    assert_msg(upload(v, ITEMS), "MISSION_ACK", type=M.MAV_MISSION_ACCEPTED)
    # The GCS did not hear the ACK and resends the last item.
    assert_msg(v.send(ITEMS[2].to_msg(M, *VEH), 2.0)[0], "MISSION_ACK", type=M.MAV_MISSION_ACCEPTED)
    assert v.server.items() == ITEMS


def test_server_cancel_mid_upload(net):
    v = Vehicle(net)
    v.server.load(OLD)
    v.send(count(3), 0.0)
    v.send(ITEMS[0].to_msg(M, *VEH), 0.1)
    assert v.send(ack(M.MAV_MISSION_OPERATION_CANCELLED), 0.2) == []
    assert not v.server.busy and v.server.items() == OLD
    assert v.poll(5.0) == []
    # The vehicle may cancel too.
    v.send(count(3), 6.0)
    out = [net.carry(m, VEH, GCS) for m in v.server.cancel(6.1)]
    assert_msg(out[0], "MISSION_ACK", type=M.MAV_MISSION_OPERATION_CANCELLED, target_system=255)
    assert not v.server.busy and v.server.items() == OLD


def test_server_answers_legacy_request_with_item_int(net):
    v = Vehicle(net)
    v.server.load(ITEMS)
    v.send(req_list(), 0.0)
    out = v.send(M.MAVLink_mission_request_message(*VEH, 1, MISSION), 0.1)
    assert len(out) == 1
    assert_msg(out[0], "MISSION_ITEM_INT", seq=1, x=ITEMS[1].x, y=ITEMS[1].y)


def test_server_accepts_legacy_mission_item_upload(net):
    v = Vehicle(net)
    v.send(count(1), 0.0)
    legacy = M.MAVLink_mission_item_message(*VEH, 0, FRAME_GLOBAL_RELATIVE_ALT, 16, 0, 1, 0, 0, 0, math.nan,
                                            -33.5, 151.25, 30.0)
    assert_msg(v.send(legacy, 0.1)[0], "MISSION_ACK", type=M.MAV_MISSION_ACCEPTED)
    (it,) = v.server.items()
    assert (it.x, it.y, it.z, it.frame) == (-335000000, 1512500000, 30.0, FRAME_GLOBAL_RELATIVE_ALT)


def test_server_zero_item_mission(net):
    v = Vehicle(net)
    v.server.load(OLD)
    out = v.send(count(0), 0.0)
    assert_msg(out[0], "MISSION_ACK", type=M.MAV_MISSION_ACCEPTED)
    assert v.server.items() == [] and v.server.new_mission and not v.server.busy
    out = v.send(req_list(), 1.0)
    assert_msg(out[0], "MISSION_COUNT", count=0)
    assert not v.server.busy
    assert_msg(v.server.mission_current(), "MISSION_CURRENT", total=65535,
               mission_state=M.MISSION_STATE_NO_MISSION)


def test_server_mission_types_are_echoed_and_stored_apart(net):
    v = Vehicle(net)
    v.server.load(ITEMS)
    fence = [MissionItem(i, M.MAV_FRAME_GLOBAL_INT, 5001, 0, 1, 4.0, 0, 0, 0, 10 * i, 20 * i, 0.0)
             for i in range(4)]
    assert_msg(upload(v, fence, mtype=FENCE), "MISSION_ACK", type=M.MAV_MISSION_ACCEPTED, mission_type=FENCE)
    assert v.server.items(FENCE) == [replace(f, mission_type=FENCE) for f in fence]
    assert v.server.items(MISSION) == ITEMS
    assert_msg(v.send(req_list(FENCE), 1.0)[0], "MISSION_COUNT", count=4, mission_type=FENCE)
    out = v.send(req_int(3, FENCE), 1.1)
    assert_msg(out[0], "MISSION_ITEM_INT", seq=3, mission_type=FENCE, command=5001, x=30)
    assert_msg(v.send(req_int(9, FENCE), 1.2)[0], "MISSION_ACK",
               type=M.MAV_MISSION_INVALID_SEQUENCE, mission_type=FENCE)
    # Clearing one type leaves the others; MAV_MISSION_TYPE_ALL clears all.
    assert_msg(v.send(M.MAVLink_mission_clear_all_message(*VEH, FENCE), 2.0)[0], "MISSION_ACK",
               type=M.MAV_MISSION_ACCEPTED, mission_type=FENCE)
    assert v.server.items(FENCE) == [] and v.server.items() == ITEMS
    v2 = Vehicle(net, mission_types=(MISSION,))
    assert_msg(v2.send(count(2, RALLY), 0.0)[0], "MISSION_ACK", type=M.MAV_MISSION_UNSUPPORTED,
               mission_type=RALLY)
    assert_msg(v.send(M.MAVLink_mission_clear_all_message(*VEH, M.MAV_MISSION_TYPE_ALL), 3.0)[0],
               "MISSION_ACK", type=M.MAV_MISSION_ACCEPTED, mission_type=M.MAV_MISSION_TYPE_ALL)
    assert v.server.items() == []


def test_server_denies_a_second_peer(net):
    v = Vehicle(net)
    v.server.load(OLD)
    v.send(count(3), 0.0)
    v.send(ITEMS[0].to_msg(M, *VEH), 0.1)
    for msg in (count(2, RALLY), req_list(), req_int(0), M.MAVLink_mission_clear_all_message(*VEH, MISSION),
                ITEMS[1].to_msg(M, *VEH)):
        out = v.send(msg, 0.15, src=GCS2)
        assert len(out) == 1
        assert_msg(out[0], "MISSION_ACK", type=M.MAV_MISSION_DENIED, target_system=254,
                   mission_type=getattr(msg, "mission_type", MISSION))
    # The first GCS's upload is untouched.
    assert_msg(v.send(ITEMS[1].to_msg(M, *VEH), 0.2)[0], "MISSION_REQUEST_INT", seq=2)
    assert_msg(v.send(ITEMS[2].to_msg(M, *VEH), 0.3)[0], "MISSION_ACK", type=M.MAV_MISSION_ACCEPTED)
    # Once the first transfer is over (here: timed out) the other peer is served.
    v.send(count(3), 1.0)
    out = [m for k in range(1, 7) for m in v.poll(1.0 + 0.25 * k)]
    assert [m.get_type() for m in out] == ["MISSION_REQUEST_INT"] * 5 + ["MISSION_ACK"]
    assert out[-1].type == M.MAV_MISSION_OPERATION_CANCELLED
    assert_msg(v.send(count(0), 2.6, src=GCS2)[0], "MISSION_ACK", type=M.MAV_MISSION_ACCEPTED,
               target_system=254)


def test_server_no_space_and_unsupported_frame_keep_old_mission(net):
    v = Vehicle(net, capacity=2, accepted_frames=DEFAULT_ACCEPTED_FRAMES)
    v.server.load(OLD)
    assert_msg(v.send(count(3), 0.0)[0], "MISSION_ACK", type=M.MAV_MISSION_NO_SPACE)
    assert not v.server.busy and v.server.items() == OLD
    v.send(count(2), 1.0)
    v.send(ITEMS[0].to_msg(M, *VEH), 1.1)
    enu = replace(ITEMS[1], frame=FRAME_LOCAL_ENU)
    assert_msg(v.send(enu.to_msg(M, *VEH), 1.2)[0], "MISSION_ACK", type=M.MAV_MISSION_UNSUPPORTED_FRAME)
    assert not v.server.busy and v.server.items() == OLD and not v.server.new_mission


def test_server_nan_params_survive_upload_and_download(net):
    v = Vehicle(net)
    # z NaN on a command that carries no position (DO_CHANGE_SPEED); a waypoint's altitude must be finite.
    items = [replace(ITEMS[0], param1=math.nan, param4=math.nan, z=math.nan, command=178)]
    upload(v, items)
    (stored,) = v.server.items()
    assert math.isnan(stored.param1) and math.isnan(stored.param4) and math.isnan(stored.z)
    v.send(req_list(), 1.0)
    got = MissionItem.from_msg(v.send(req_int(0), 1.1)[0])
    assert math.isnan(got.param4) and math.isnan(got.z) and got == replace(items[0], current=1)


def test_server_set_current_and_progress_messages(net):
    v = Vehicle(net)
    v.server.load(ITEMS)
    out = v.send(M.MAVLink_mission_set_current_message(*VEH, 2), 0.0)
    assert_msg(out[0], "MISSION_CURRENT", seq=2, total=3)
    assert v.server.current_seq == 2
    out = v.send(M.MAVLink_mission_set_current_message(*VEH, 3), 0.1)
    assert_msg(out[0], "STATUSTEXT", severity=M.MAV_SEVERITY_WARNING)
    assert "3" in out[0].text and v.server.current_seq == 2
    assert_msg(net.carry(v.server.item_reached(1), VEH, GCS), "MISSION_ITEM_REACHED", seq=1)
    assert_msg(net.carry(v.server.mission_current(M.MISSION_STATE_ACTIVE), VEH, GCS), "MISSION_CURRENT",
               seq=2, total=3, mission_state=M.MISSION_STATE_ACTIVE)
    assert_msg(v.server.mission_current(M.MISSION_STATE_COMPLETE, seq=3), "MISSION_CURRENT", seq=3, total=3)
    # An upload makes the item flagged `current` (or item 0) current.
    upload(v, [ITEMS[0], replace(ITEMS[1], current=1)])
    assert v.server.current_seq == 1


def test_server_ignores_messages_for_other_systems(net):
    v = Vehicle(net)
    assert v.send(count(3, tgt=(7, 1)), 0.0) == []
    assert v.send(count(3, tgt=(1, 5)), 0.0) == []
    assert not v.server.busy
    assert_msg(v.send(count(0, tgt=(1, 0)), 0.0)[0], "MISSION_ACK", type=M.MAV_MISSION_ACCEPTED)


# ---------------------------------------------------------------------------
# MissionClient against a scripted vehicle
# ---------------------------------------------------------------------------

class Gcs:
    """A MissionClient behind the wire; ``send`` is the vehicle talking to it."""

    def __init__(self, net, **kw):
        self.net = net
        self.client = MissionClient(M, *GCS, *VEH, **kw)

    def out(self, msgs):
        return [self.net.carry(m, GCS, VEH) for m in msgs]

    def send(self, msg, now, src=VEH):
        return self.out(self.client.handle(self.net.carry(msg, src, GCS), now))

    def poll(self, now):
        return self.out(self.client.poll(now))


def to_gcs(kind, *args):
    return getattr(M, f"MAVLink_{kind}_message")(*GCS, *args)


def test_client_normal_upload(net):
    g = Gcs(net)
    (c,) = g.out(g.client.start_upload(ITEMS, 0.0))
    assert_msg(c, "MISSION_COUNT", count=3, target_system=1, target_component=1, mission_type=MISSION)
    assert g.client.state is TransferState.IN_PROGRESS
    for seq in range(3):
        # The legacy MISSION_REQUEST is answered with MISSION_ITEM_INT as well.
        kind = "mission_request" if seq == 1 else "mission_request_int"
        (it,) = g.send(to_gcs(kind, seq, MISSION), 0.1 * (seq + 1))
        assert_msg(it, "MISSION_ITEM_INT", seq=seq, target_system=1)
        assert MissionItem.from_msg(it) == ITEMS[seq]
    assert g.send(to_gcs("mission_ack", M.MAV_MISSION_ACCEPTED, MISSION), 0.5) == []
    assert g.client.state is TransferState.DONE and g.client.result == M.MAV_MISSION_ACCEPTED
    assert g.client.deadline is None and g.poll(100.0) == []


def test_client_normal_download(net):
    g = Gcs(net)
    (rl,) = g.out(g.client.start_download(0.0))
    assert_msg(rl, "MISSION_REQUEST_LIST", target_system=1, mission_type=MISSION)
    (r,) = g.send(to_gcs("mission_count", 2, MISSION), 0.1)
    assert_msg(r, "MISSION_REQUEST_INT", seq=0)
    (r,) = g.send(ITEMS[0].to_msg(M, *GCS), 0.2)
    assert_msg(r, "MISSION_REQUEST_INT", seq=1)
    # Legacy MISSION_ITEM in a download is converted to the int encoding.
    legacy = M.MAVLink_mission_item_message(*GCS, 1, FRAME_LOCAL_NED, 16, 0, 1, 0, 0, 0, 0, 1.5, 2.0, -3.0)
    (a,) = g.send(legacy, 0.3)
    assert_msg(a, "MISSION_ACK", type=M.MAV_MISSION_ACCEPTED, target_system=1, mission_type=MISSION)
    assert g.client.state is TransferState.DONE
    assert g.client.items[0] == ITEMS[0] and (g.client.items[1].x, g.client.items[1].y) == (15000, 20000)
    # If that ACK is lost the vehicle may resend the last item: ACK again.
    assert_msg(g.send(legacy, 1.0)[0], "MISSION_ACK", type=M.MAV_MISSION_ACCEPTED)


def test_client_zero_item_upload_and_download(net):
    g = Gcs(net)
    assert_msg(g.out(g.client.start_upload([], 0.0))[0], "MISSION_COUNT", count=0)
    g.send(to_gcs("mission_ack", M.MAV_MISSION_ACCEPTED, MISSION), 0.1)
    assert g.client.state is TransferState.DONE
    g.client.start_download(1.0)
    (a,) = g.send(to_gcs("mission_count", 0, MISSION), 1.1)
    assert_msg(a, "MISSION_ACK", type=M.MAV_MISSION_ACCEPTED)
    assert g.client.state is TransferState.DONE and g.client.items == []


def test_client_retries_and_times_out(net):
    g = Gcs(net)
    g.client.start_download(0.0)                       # REQUEST_LIST lost
    assert g.poll(1.49) == []
    assert_msg(g.poll(1.5)[0], "MISSION_REQUEST_LIST")
    (r,) = g.send(to_gcs("mission_count", 2, MISSION), 1.6)
    assert_msg(r, "MISSION_REQUEST_INT", seq=0)
    # Items are waited for with the 250 ms item timeout, then re-requested.
    assert g.poll(1.84) == []
    resent = [m for k in range(1, 6) for m in g.poll(1.6 + 0.25 * k)]
    assert [(m.get_type(), m.seq) for m in resent] == [("MISSION_REQUEST_INT", 0)] * 5
    (a,) = g.poll(1.6 + 1.5)
    assert_msg(a, "MISSION_ACK", type=M.MAV_MISSION_OPERATION_CANCELLED)
    assert g.client.state is TransferState.FAILED and g.client.result == RESULT_TIMEOUT
    assert "timed out" in g.client.detail
    # Upload: the COUNT is resent with the default 1500 ms timeout.
    g.client.start_upload(ITEMS, 10.0)
    assert [m.get_type() for k in range(1, 6) for m in g.poll(10.0 + 1.5 * k)] == ["MISSION_COUNT"] * 5
    assert g.poll(10.0 + 9.0)[0].type == M.MAV_MISSION_OPERATION_CANCELLED
    assert g.client.result == RESULT_TIMEOUT


def test_client_resends_last_item_when_final_ack_is_lost(net):
    g = Gcs(net)
    g.client.start_upload(ITEMS[:1], 0.0)
    g.send(to_gcs("mission_request_int", 0, MISSION), 0.1)
    (it,) = g.poll(1.6)
    assert_msg(it, "MISSION_ITEM_INT", seq=0)
    # An ACCEPTED before every item was requested is stale; it is ignored.
    g2 = Gcs(net)
    g2.client.start_upload(ITEMS, 0.0)
    g2.send(to_gcs("mission_ack", M.MAV_MISSION_ACCEPTED, MISSION), 0.1)
    assert g2.client.state is TransferState.IN_PROGRESS


def test_client_out_of_sequence_download(net):
    g = Gcs(net)
    g.client.start_download(0.0)
    g.send(to_gcs("mission_count", 3, MISSION), 0.1)
    (r,) = g.send(ITEMS[1].to_msg(M, *GCS), 0.2)
    assert_msg(r, "MISSION_REQUEST_INT", seq=0)
    g.send(ITEMS[0].to_msg(M, *GCS), 0.3)
    assert g.send(ITEMS[0].to_msg(M, *GCS), 0.35) == []     # stale duplicate
    g.send(ITEMS[1].to_msg(M, *GCS), 0.4)
    g.send(ITEMS[2].to_msg(M, *GCS), 0.5)
    assert g.client.state is TransferState.DONE and g.client.items == ITEMS


def test_client_cancel_and_refusal(net):
    g = Gcs(net)
    g.client.start_upload(ITEMS, 0.0)
    g.send(to_gcs("mission_request_int", 0, MISSION), 0.1)
    (a,) = g.out(g.client.cancel(0.2))
    assert_msg(a, "MISSION_ACK", type=M.MAV_MISSION_OPERATION_CANCELLED, target_system=1)
    assert g.client.state is TransferState.FAILED
    assert g.client.result == M.MAV_MISSION_OPERATION_CANCELLED
    assert g.send(to_gcs("mission_request_int", 1, MISSION), 0.3) == [] and g.poll(10) == []
    g.client.start_upload(ITEMS, 1.0)
    g.send(to_gcs("mission_ack", M.MAV_MISSION_DENIED, MISSION), 1.1)
    assert g.client.state is TransferState.FAILED and g.client.result == M.MAV_MISSION_DENIED
    g.client.start_download(2.0, mission_type=RALLY)
    # Other mission types and other systems are not ours.
    g.send(to_gcs("mission_ack", M.MAV_MISSION_UNSUPPORTED, MISSION), 2.1)
    g.send(to_gcs("mission_ack", M.MAV_MISSION_UNSUPPORTED, RALLY), 2.1, src=GCS2)
    assert g.client.state is TransferState.IN_PROGRESS
    g.send(to_gcs("mission_ack", M.MAV_MISSION_UNSUPPORTED, RALLY), 2.2)
    assert g.client.result == M.MAV_MISSION_UNSUPPORTED
    g.client.start_upload(ITEMS, 3.0)
    with pytest.raises(RuntimeError, match="in progress"):
        g.client.start_download(3.1)
    assert g.client.state is TransferState.IN_PROGRESS


def test_client_clear(net):
    g = Gcs(net)
    assert_msg(g.out(g.client.start_clear(0.0, FENCE))[0], "MISSION_CLEAR_ALL", mission_type=FENCE)
    assert_msg(g.poll(1.5)[0], "MISSION_CLEAR_ALL")
    g.send(to_gcs("mission_ack", M.MAV_MISSION_ACCEPTED, FENCE), 1.6)
    assert g.client.state is TransferState.DONE


# ---------------------------------------------------------------------------
# client <-> server over real frames, with drops
# ---------------------------------------------------------------------------

def run(net, client, server, first, now, rng=None, p_drop=0.0, bounded=True):
    """Move frames between the two until the client finishes; returns the time.

    Zero latency, FIFO. A frame is dropped with probability ``p_drop``; if
    ``bounded``, never two in a row in the same direction, so that every retry
    budget suffices.
    """
    queue = deque((m, "up") for m in first)
    dropped_last = {"up": False, "down": False}
    stats = {"frames": 0, "dropped": 0}
    for _ in range(20_000):
        if not queue:
            if client.state is not TransferState.IN_PROGRESS:
                return now, stats
            now = min(d for d in (client.deadline, server.deadline) if d is not None)
            queue.extend((m, "down") for m in server.poll(now))
            queue.extend((m, "up") for m in client.poll(now))
            continue
        msg, way = queue.popleft()
        src, dst, sm = (GCS, VEH, server) if way == "up" else (VEH, GCS, client)
        buf = net.frame(msg, src)
        stats["frames"] += 1
        if rng is not None and not (bounded and dropped_last[way]) and rng.random() < p_drop:
            dropped_last[way] = True
            stats["dropped"] += 1
            continue
        dropped_last[way] = False
        replies = sm.handle(net.parse(buf, dst), now)
        queue.extend((m, "down" if way == "up" else "up") for m in replies)
    raise AssertionError("transfer did not terminate")


def _possible(item):
    """Items a vehicle stores (impossible positions are refused: test_server_refuses_impossible_items...)."""
    try:
        check_item(item)
    except InvalidItem:
        return False
    return True


f32 = st.floats(width=32, allow_infinity=False)
int32 = st.integers(-(2**31), 2**31 - 1)
items_st = st.lists(st.builds(
    MissionItem, seq=st.just(0), frame=st.sampled_from(sorted(DEFAULT_ACCEPTED_FRAMES)),
    command=st.integers(0, 65535), current=st.integers(0, 1), autocontinue=st.integers(0, 1),
    param1=f32, param2=f32, param3=f32, param4=f32, x=int32, y=int32, z=f32).filter(_possible), max_size=20)


def expected_download(items, mtype):
    want = [replace(it, seq=i, mission_type=mtype) for i, it in enumerate(items)]
    if mtype == MISSION:
        flagged = [i for i, it in enumerate(items) if it.current]
        cur = flagged[0] if flagged else 0
        want = [replace(it, current=int(i == cur)) for i, it in enumerate(want)]
    return want


def test_round_trip_without_loss(net):
    server = MissionServer(M, *VEH)
    client = MissionClient(M, *GCS, *VEH)
    now, stats = run(net, client, server, client.start_upload(ITEMS, 0.0), 0.0)
    assert client.result == M.MAV_MISSION_ACCEPTED and now == 0.0
    assert stats["frames"] == 2 * len(ITEMS) + 2
    now, _ = run(net, client, server, client.start_download(now), now)
    assert client.state is TransferState.DONE and client.items == expected_download(ITEMS, MISSION)
    assert not server.busy


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(items_st, st.sampled_from([MISSION, FENCE, RALLY]), st.randoms(use_true_random=False),
       st.sampled_from([0.0, 0.1, 0.3, 0.5]))
def test_round_trip_with_drops(items, mtype, rng, p_drop):
    net = Net()
    server = MissionServer(M, *VEH)
    server.load(OLD, mtype)
    client = MissionClient(M, *GCS, *VEH)
    now, _ = run(net, client, server, client.start_upload(items, 0.0, mtype), 0.0, rng, p_drop)
    assert (client.state, client.result) == (TransferState.DONE, M.MAV_MISSION_ACCEPTED), client.detail
    assert not server.busy
    assert server.items(mtype) == [replace(it, seq=i, mission_type=mtype) for i, it in enumerate(items)]
    now, _ = run(net, client, server, client.start_download(now + 1.0, mtype), now + 1.0, rng, p_drop)
    assert (client.state, client.result) == (TransferState.DONE, M.MAV_MISSION_ACCEPTED), client.detail
    assert client.items == expected_download(items, mtype)


def test_round_trip_drops_are_really_recovered():
    net = Net()
    server, client = MissionServer(M, *VEH), MissionClient(M, *GCS, *VEH)
    rng = random.Random(7)
    items = [wp(i) for i in range(20)]
    now, up = run(net, client, server, client.start_upload(items, 0.0), 0.0, rng, 0.5)
    assert client.result == M.MAV_MISSION_ACCEPTED and server.items() == items
    now, down = run(net, client, server, client.start_download(now), now, rng, 0.5)
    assert client.result == M.MAV_MISSION_ACCEPTED and client.items == expected_download(items, MISSION)
    assert up["dropped"] >= 10 and down["dropped"] >= 10
    assert now > 1.0, "recovering from drops takes retries after timeouts"


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(items_st, st.randoms(use_true_random=False), st.floats(0.3, 0.9))
def test_heavy_loss_either_succeeds_or_keeps_the_old_mission(items, rng, p_drop):
    # Unbounded loss may exhaust the retries; it must never corrupt the mission
    # or leave either side stuck.
    net = Net()
    server = MissionServer(M, *VEH)
    server.load(OLD)
    client = MissionClient(M, *GCS, *VEH)
    now, _ = run(net, client, server, client.start_upload(items, 0.0), 0.0, rng, p_drop, bounded=False)
    assert client.state in (TransferState.DONE, TransferState.FAILED)
    while server.deadline is not None:
        now = server.deadline
        server.poll(now)
    assert not server.busy
    new = [replace(it, seq=i) for i, it in enumerate(items)]
    if client.state is TransferState.DONE:
        assert server.items() == new
    else:
        assert server.items() in (OLD, new)   # the vehicle may have accepted just before the link died
