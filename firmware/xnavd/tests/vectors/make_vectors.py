#!/usr/bin/env python3
"""Reference MAVLink byte vectors from pymavlink, for xnavd's encoder/decoder parity tests.

Run once (needs `pip install pymavlink`); the output, pymavlink_vectors.json, is committed
so CI does not need pymavlink:

    python3 firmware/xnavd/tests/vectors/make_vectors.py

Outgoing vectors are what xnavd sends (HEARTBEAT as an onboard controller, the velocity
setpoint, COMMAND_LONG, STATUSTEXT, NAMED_VALUE_FLOAT, DEBUG_FLOAT_ARRAY), each unsigned
and signed. Incoming vectors are what an autopilot sends (PX4/ArduPilot HEARTBEAT,
ATTITUDE, LOCAL_POSITION_NED, EXTENDED_SYS_STATE, COMMAND_ACK, STATUSTEXT), in MAVLink 2
and MAVLink 1, with the field values the decoder must recover.
"""
import json
import os
import struct

import pymavlink
from pymavlink.dialects.v10 import common as v1
from pymavlink.dialects.v20 import common as v2

KEY = bytes(range(1, 33))  # test key: 0x01..0x20
LINK_ID = 7
# Signing timestamp of the first signed frame (10 us units since 2015): 2^47, i.e. 2059, so
# the receiver's "new stream more than a minute in the past" replay check passes until then.
TS0 = 1 << 47


class Sink:
    def write(self, b):
        pass


def mav(dialect, sysid, compid, signed=False, seq=0, ts=TS0):
    m = dialect.MAVLink(Sink(), srcSystem=sysid, srcComponent=compid)
    m.seq = seq
    if signed:
        m.signing.secret_key = KEY
        m.signing.link_id = LINK_ID
        m.signing.timestamp = ts
        m.signing.sign_outgoing = True
    return m


def f32(x):
    """Round to the float32 the wire carries."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


def outgoing():
    out = []
    shap = [f32(0.01 * (i - 20)) for i in range(42)]
    long_text = (
        "turn right, mainly because of the angle to the goal; "
        "keep speed; hold altitude, because the way ahead is clear"
    )
    cases = [
        ("heartbeat", {}, lambda m: m.heartbeat_encode(18, 8, 0, 0, 4, 3)),
        (
            "setpoint_body",
            {"vx_fwd": 1.5, "vy_right": -0.25, "vz_down": -0.5, "yaw_rate": 0.3, "time_boot_ms": 123456},
            lambda m: m.set_position_target_local_ned_encode(
                123456, 1, 1, 8, 0x05C7, 0, 0, 0, 1.5, -0.25, -0.5, 0, 0, 0, 0, 0.3
            ),
        ),
        (
            "setpoint_body",
            {"vx_fwd": 0.0, "vy_right": 0.0, "vz_down": 0.0, "yaw_rate": 0.0, "time_boot_ms": 0},
            lambda m: m.set_position_target_local_ned_encode(
                0, 1, 1, 8, 0x05C7, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0
            ),
        ),
        (
            "command_long",
            {"command": 176, "params": [1, 6, 0, 0, 0, 0, 0], "confirmation": 0},
            lambda m: m.command_long_encode(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0),
        ),
        (
            "command_long",
            {"command": 176, "params": [1, 4, 6, 0, 0, 0, 0], "confirmation": 2},
            lambda m: m.command_long_encode(1, 1, 176, 2, 1, 4, 6, 0, 0, 0, 0),
        ),
        (
            "statustext",
            {"severity": 6, "text": "turn right, mainly because of the angle to goal", "id": 0, "chunk_seq": 0},
            lambda m: m.statustext_encode(6, b"turn right, mainly because of the angle to goal", 0, 0),
        ),
        (
            "statustext",
            {"severity": 6, "text": long_text[50:100], "id": 3, "chunk_seq": 1},
            lambda m: m.statustext_encode(6, long_text[50:100].encode(), 3, 1),
        ),
        (
            "named_value_float",
            {"name": "sy_xi", "value": 0.125, "time_boot_ms": 99},
            lambda m: m.named_value_float_encode(99, b"sy_xi", 0.125),
        ),
        (
            "debug_float_array",
            {"name": "xnav_shap", "array_id": 1, "values": shap, "time_usec": 1234567},
            lambda m: m.debug_float_array_encode(1234567, b"xnav_shap", 1, shap + [0.0] * 16),
        ),
    ]
    for signed in (False, True):
        for seq, (kind, args, enc) in enumerate(cases):
            m = mav(v2, 1, 191, signed=signed, seq=seq, ts=TS0 + seq)
            b = enc(m).pack(m)
            out.append(
                {
                    "kind": kind,
                    "args": args,
                    "seq": seq,
                    "system_id": 1,
                    "component_id": 191,
                    "target": [1, 1],
                    "signed": signed,
                    "timestamp": TS0 + seq if signed else None,
                    "hex": b.hex(),
                }
            )
    return out


def incoming():
    out = []
    px4_offboard = 6 << 16  # PX4 main mode OFFBOARD in byte 2
    msgs = [
        ("HEARTBEAT", {"custom_mode": px4_offboard, "type": 2, "autopilot": 12, "base_mode": 157, "system_status": 4},
         lambda d, m: m.heartbeat_encode(2, 12, 157, px4_offboard, 4, 3)),
        ("HEARTBEAT", {"custom_mode": 4, "type": 2, "autopilot": 3, "base_mode": 217, "system_status": 4},
         lambda d, m: m.heartbeat_encode(2, 3, 217, 4, 4, 3)),
        ("ATTITUDE", {"time_boot_ms": 5000, "roll": f32(0.05), "pitch": f32(-0.1), "yaw": f32(1.2),
                      "rollspeed": f32(0.01), "pitchspeed": f32(0.02), "yawspeed": f32(0.3)},
         lambda d, m: m.attitude_encode(5000, 0.05, -0.1, 1.2, 0.01, 0.02, 0.3)),
        ("LOCAL_POSITION_NED", {"time_boot_ms": 5001, "x": f32(10.5), "y": f32(-3.25), "z": f32(-5.0),
                                "vx": f32(1.0), "vy": f32(0.5), "vz": f32(-0.1)},
         lambda d, m: m.local_position_ned_encode(5001, 10.5, -3.25, -5.0, 1.0, 0.5, -0.1)),
        ("EXTENDED_SYS_STATE", {"vtol_state": 0, "landed_state": 2},
         lambda d, m: m.extended_sys_state_encode(0, 2)),
        ("COMMAND_ACK", {"command": 176, "result": 0, "target_system": 1, "target_component": 191},
         lambda d, m: m.command_ack_encode(176, 0, 0, 0, 1, 191) if d is v2 else m.command_ack_encode(176, 0)),
        ("STATUSTEXT", {"severity": 4, "text": "Offboard mode rejected"},
         lambda d, m: m.statustext_encode(4, b"Offboard mode rejected")),
    ]
    for version, d in ((2, v2), (1, v1)):
        for seq, (name, fields, enc) in enumerate(msgs):
            m = mav(d, 1, 1, seq=seq)
            b = enc(d, m).pack(m)
            out.append({"msg": name, "version": version, "fields": fields, "hex": b.hex()})
    # Signed autopilot frames (MAVLink 2 only).
    for seq, (name, fields, enc) in enumerate(msgs[:4]):
        m = mav(v2, 1, 1, signed=True, seq=seq, ts=TS0 + 100 + seq)
        b = enc(v2, m).pack(m)
        out.append({"msg": name, "version": 2, "signed": True, "fields": fields, "hex": b.hex()})
    return out


def main():
    doc = {
        "generator": f"pymavlink {pymavlink.__version__}" if hasattr(pymavlink, "__version__") else "pymavlink",
        "key_hex": KEY.hex(),
        "link_id": LINK_ID,
        "outgoing": outgoing(),
        "incoming": incoming(),
    }
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "pymavlink_vectors.json")
    with open(path, "w") as f:
        json.dump(doc, f, indent=1)
        f.write("\n")
    print(f"wrote {path}: {len(doc['outgoing'])} outgoing, {len(doc['incoming'])} incoming")


if __name__ == "__main__":
    main()
