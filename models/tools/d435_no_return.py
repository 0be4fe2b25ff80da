#!/usr/bin/env python3
"""No-return fractions of real RealSense depth frames, as the daemon's blank-frame rule
measures them (`xnav_logic::camera::NoReturn`: raw value 0 = no return, over the whole
frame and over its central third, columns w/3..w-w/3 and rows h/3..h-h/3).

Reads uint16 depth frames saved with numpy (`.npy`, C order, 2-D) without numpy itself,
and prints one JSON line per frame. Used for `models/eval/d435-no-return.json`:

    python3 models/tools/d435_no_return.py FRAME.npy... > models/eval/d435-no-return.json
"""
import ast
import json
import struct
import sys


def read_npy_u16(path):
    with open(path, "rb") as f:
        data = f.read()
    if data[:6] != b"\x93NUMPY":
        raise SystemExit(f"{path}: not a .npy file")
    major = data[6]
    if major == 1:
        (hlen,) = struct.unpack("<H", data[8:10])
        start = 10
    else:
        (hlen,) = struct.unpack("<I", data[8:12])
        start = 12
    header = ast.literal_eval(data[start : start + hlen].decode("latin1"))
    if header["descr"] not in ("<u2", "|u2", "=u2") or header["fortran_order"]:
        raise SystemExit(f"{path}: want C-order uint16, got {header}")
    h, w = header["shape"]
    body = data[start + hlen :]
    if len(body) != 2 * w * h:
        raise SystemExit(f"{path}: {len(body)} bytes for {w}x{h}")
    return w, h, struct.unpack(f"<{w * h}H", body)


def fractions(w, h, px):
    zero = sum(1 for v in px if v == 0)
    x0, x1, y0, y1 = w // 3, w - w // 3, h // 3, h - h // 3
    mid = sum(1 for y in range(y0, y1) for v in px[y * w + x0 : y * w + x1] if v == 0)
    return zero / (w * h), mid / ((x1 - x0) * (y1 - y0))


def main():
    for path in sys.argv[1:]:
        w, h, px = read_npy_u16(path)
        whole, centre = fractions(w, h, px)
        print(json.dumps({"frame": path.rsplit("/", 1)[-1], "width": w, "height": h,
                          "no_return_whole": round(whole, 4),
                          "no_return_centre": round(centre, 4)}))


if __name__ == "__main__":
    main()
