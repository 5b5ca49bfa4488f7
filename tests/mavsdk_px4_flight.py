"""MAVSDK (4.x, native binding) as a PX4 user scripts it: parameters, takeoff, goto, return, land.

Run by tests/test_sitl_px4.py in a subprocess: ``python mavsdk_px4_flight.py URL JSON``; prints
``RESULT {json}``.
"""
import json, sys, threading, math
from mavsdk import Mavsdk, Configuration, ComponentType
from mavsdk.plugins.action import Action
from mavsdk.plugins.param import Param
from mavsdk.plugins.telemetry import Telemetry

url, spec = sys.argv[1], json.loads(sys.argv[2])
m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
m.add_any_connection(url)
system = m.first_autopilot(15.0)
out = {"connected": system is not None}
state, cond = {"modes": []}, threading.Condition()


def put(key):
    def cb(v, ud):
        with cond:
            state[key] = v
            if key == "mode" and (not state["modes"] or state["modes"][-1] != v.name):
                state["modes"].append(v.name)
            if key == "vel":
                state["max_speed"] = max(state.get("max_speed", 0.0), math.hypot(v.north_m_s, v.east_m_s))
                if math.hypot(v.north_m_s, v.east_m_s) > 0:
                    state["moving_vel"] = [v.north_m_s, v.east_m_s, v.down_m_s]
            cond.notify_all()
    return cb


def wait(pred, what, timeout=30.0):
    with cond:
        ok = cond.wait_for(lambda: pred(state), timeout)
    out.setdefault("waits", []).append([what, bool(ok)])
    return ok


def err(f, *a):
    try:
        r = f(*a)
        return getattr(r, "name", r)
    except Exception as e:  # MAVSDK raises ActionError / ParamError with the result
        return "ERROR " + str(getattr(e, "_result", e))


if system is not None:
    par, act, tel = Param(system), Action(system), Telemetry(system)
    tel.subscribe_flight_mode(put("mode"))
    tel.subscribe_position(put("pos"))
    tel.subscribe_armed(put("armed"))
    tel.subscribe_velocity_ned(put("vel"))
    tel.subscribe_battery(put("bat"))
    tel.subscribe_heading(put("hdg"))
    tel.subscribe_home(put("home"))
    out["MAV_SYS_ID"] = par.get_param_int("MAV_SYS_ID")
    out["MAV_TYPE"] = par.get_param_int("MAV_TYPE")
    out["set_MAV_SYS_ID"] = err(par.set_param_int, "MAV_SYS_ID", 7)
    out["SIM_BAT_ENABLE"] = [err(par.set_param_int, "SIM_BAT_ENABLE", 0), par.get_param_int("SIM_BAT_ENABLE"),
                             err(par.set_param_int, "SIM_BAT_ENABLE", 1), par.get_param_int("SIM_BAT_ENABLE")]
    out["takeoff_alt"] = [err(act.set_takeoff_altitude, 5.0), par.get_param_float("MIS_TAKEOFF_ALT"),
                          act.get_takeoff_altitude()]
    out["rtl_alt"] = [err(act.set_return_to_launch_altitude, 20.0), par.get_param_float("RTL_RETURN_ALT")]
    wait(lambda s: "mode" in s and "pos" in s and "home" in s and "bat" in s, "telemetry")
    out["mode0"] = state["mode"].name
    out["bat0"] = state["bat"].remaining_percent
    out["home"] = [state["home"].latitude_deg, state["home"].longitude_deg, state["home"].absolute_altitude_m]
    out["arm"] = err(act.arm)
    out["takeoff"] = err(act.takeoff)
    wait(lambda s: s["mode"].name == "HOLD" and s["pos"].relative_altitude_m > 4.9, "takeoff done")
    out["after_takeoff"] = [state["mode"].name, state["pos"].relative_altitude_m]
    lat, lon = spec["goal"]
    out["goto"] = err(act.goto_location, lat, lon, out["home"][2] + 8.0, float("nan"))
    wait(lambda s: abs(s["pos"].latitude_deg - lat) < 2e-6 and abs(s["pos"].longitude_deg - lon) < 2e-6
         and s["pos"].relative_altitude_m > 7.9, "goto done")
    out["after_goto"] = [state["mode"].name, state["pos"].latitude_deg, state["pos"].longitude_deg,
                         state["pos"].relative_altitude_m, state.get("max_speed", 0.0), state.get("moving_vel")]
    out["bat1"] = state["bat"].remaining_percent
    out["disarm_in_air"] = err(act.disarm)
    out["rtl"] = err(act.return_to_launch)
    wait(lambda s: not s["armed"], "disarmed after RTL", 60.0)
    out["after_rtl"] = [state["mode"].name, state["pos"].latitude_deg, state["pos"].longitude_deg,
                        state["pos"].relative_altitude_m, state["armed"]]
    out["hold_on_ground"] = err(act.hold)
    out["arm2"] = err(act.arm)
    out["takeoff2"] = err(act.takeoff)
    wait(lambda s: s["mode"].name == "HOLD" and s["pos"].relative_altitude_m > 4.9, "takeoff2 done")
    out["land"] = err(act.land)
    wait(lambda s: not s["armed"], "disarmed after land", 60.0)
    out["after_land"] = [state["mode"].name, state["pos"].relative_altitude_m]
    out["modes"] = state["modes"]
print("RESULT " + json.dumps(out), flush=True)
m.destroy()
