#!/usr/bin/env python3
"""Seed corpora for the fuzz targets, from real inputs (run by fuzz/make-seeds.sh).

  seeds.py capture OUT SECONDS   record the harness's MAVLink (127.0.0.1:14650) and camera
                                 (127.0.0.1:14850) datagrams into OUT/{mav,cam}.bin
  seeds.py write WORK ROOT       cut the captures and logs in WORK into ROOT/fuzz/corpus/

Datagram files are `[u16 LE length][bytes]` records, the input format of the targets.
"""
import glob
import json
import os
import select
import shutil
import socket
import struct
import sys
import time


def capture(out, seconds):
    m = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    m.bind(("127.0.0.1", 14650))
    c = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    c.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    c.bind(("127.0.0.1", 14850))
    os.makedirs(out, exist_ok=True)
    mav, cam = [], []
    t0 = time.time()
    while time.time() - t0 < seconds:
        ready, _, _ = select.select([m, c], [], [], 0.1)
        for s in ready:
            d = s.recv(65536)
            (mav if s is m else cam).append(d)
    for name, ds in (("mav.bin", mav), ("cam.bin", cam[:200])):
        with open(os.path.join(out, name), "wb") as f:
            f.write(records(ds))


def records(ds):
    return b"".join(struct.pack("<H", len(d)) + d for d in ds)


def read_records(path):
    b = open(path, "rb").read()
    out, i = [], 0
    while i + 2 <= len(b):
        (n,) = struct.unpack_from("<H", b, i)
        out.append(b[i + 2 : i + 2 + n])
        i += 2 + n
    return out


def log_frames(path):
    b = open(path, "rb").read()
    off, frames = 16, []
    while off + 8 <= len(b):
        (n,) = struct.unpack_from("<I", b, off)
        frames.append(b[off : off + 8 + n])
        off += 8 + n
    return b[:16], frames


def camera_frames(datagrams):
    """Complete frames (frame id -> chunks in index order) of a camera capture."""
    frames = {}
    for d in datagrams:
        idx, count = struct.unpack_from("<HH", d, 6)
        (fid,) = struct.unpack_from("<I", d, 12)
        frames.setdefault(fid, {})[idx] = (count, d)
    done = []
    for fid, chunks in sorted(frames.items()):
        count = next(iter(chunks.values()))[0]
        if len(chunks) == count:
            done.append([chunks[i][1] for i in range(count)])
    return done


def camera_chunks(fid, stamp_us, w, h, px):
    per = (8192 - 40) // 2
    count = max(1, -(-len(px) // per))
    out = []
    for i in range(count):
        part = px[i * per : (i + 1) * per]
        hdr = b"XNDF" + struct.pack(
            "<HHHHIQHHIII", 1, i, count, 0, fid, stamp_us, w, h, 1000, i * per, len(part)
        )
        out.append(hdr + struct.pack(f"<{len(part)}H", *part))
    return out


def write(work, root):
    corpus = os.path.join(root, "fuzz", "corpus")

    def put(target, name, data):
        d = os.path.join(corpus, target)
        os.makedirs(d, exist_ok=True)
        with open(os.path.join(d, name), "wb") as f:
            f.write(data)

    for t in ("mavlink_rx", "camera_datagram", "flight_log", "onnx_loader", "config"):
        shutil.rmtree(os.path.join(corpus, t), ignore_errors=True)

    # --- mavlink_rx: mode byte (bit 0 signing, bit 1 repair, bits 2-3 how bytes arrive)
    plain = read_records(os.path.join(work, "plain", "mav.bin"))[:40]
    signed = read_records(os.path.join(work, "signed", "mav.bin"))[:40]
    put("mavlink_rx", "harness-px4-serial", bytes([0]) + b"".join(plain))
    put("mavlink_rx", "harness-px4-udp", bytes([3 << 2]) + records(plain))
    put("mavlink_rx", "harness-px4-bytewise", bytes([1 << 2]) + b"".join(plain[:8]))
    put("mavlink_rx", "harness-px4-7byte-reads", bytes([2 << 2]) + b"".join(plain[:8]))
    put("mavlink_rx", "harness-signed-udp-repaired", bytes([3 << 2 | 3]) + records(signed))
    put("mavlink_rx", "harness-signed-serial-repaired", bytes([3]) + b"".join(signed))
    put("mavlink_rx", "harness-signed-as-captured", bytes([1]) + b"".join(signed[:10]))
    vec = json.load(open(os.path.join(root, "firmware/xnavd/tests/vectors/pymavlink_vectors.json")))
    inc = vec["incoming"]
    put("mavlink_rx", "pymavlink-v1-v2", bytes([0]) + b"".join(
        bytes.fromhex(v["hex"]) for v in inc if not v.get("signed")))
    put("mavlink_rx", "pymavlink-signed-repaired", bytes([3]) + b"".join(
        bytes.fromhex(v["hex"]) for v in inc if v.get("signed")))

    # --- camera_datagram: [u16 length][datagram] records
    cam = read_records(os.path.join(work, "plain", "cam.bin"))
    frames = camera_frames(cam)
    a, b = frames[0], frames[1]
    put("camera_datagram", "harness-212x120-frame", records(a))
    # chunk loss and reordering: A abandoned after 3 chunks, then B backwards
    put("camera_datagram", "harness-lost-and-reordered", records(a[:3] + b[::-1]))
    ex = json.load(open(os.path.join(root, "models/examples/input.json")))["depth"]
    h, w = ex["shape"]
    # network units (near = 1, far = 0) back to z16 millimetres over 10 m; 0 = no return
    px = [0 if v <= 0.0 else int(round((1.0 - v) * 10000)) or 1 for v in ex["data"]]
    put("camera_datagram", "models-example-100x80", records(camera_chunks(7, 123456, w, h, px)))

    # --- flight_log: mode byte (bit 0 repair CRCs, bit 1 as two rotated files)
    daemon = glob.glob(os.path.join(work, "hil", "episode-0.recorder", "*.xnlog"))[0]
    head, fr = log_frames(daemon)
    kinds = [f[8] for f in fr]
    events = [f for f in fr if f[8] == 3]
    ticks = [f for f in fr if f[8] == 2]
    put("flight_log", "xnavd-meta-events-tick", bytes([0]) + head + fr[0] + b"".join(events[:6]) + ticks[0])
    put("flight_log", "xnavd-events-only", bytes([1]) + head + b"".join(events))
    put("flight_log", "xnavd-torn-tick", bytes([0]) + head + events[0] + ticks[1][: len(ticks[1]) // 2])
    head2, fr2 = log_frames(glob.glob(os.path.join(work, "eval", "*.xnlog"))[0])
    episode = [f for f in fr2 if f[8] == 4]
    put("flight_log", "eval-meta-episode-rotated", bytes([2]) + head2 + fr2[0] + episode[0])
    put("flight_log", "eval-episode", bytes([1]) + head2 + episode[0])
    assert kinds[0] == 1

    # --- onnx_loader and config: the shipped files as they are
    for p in sorted(glob.glob(os.path.join(root, "models", "*.onnx"))):
        put("onnx_loader", os.path.basename(p), open(p, "rb").read())
    for p in sorted(glob.glob(os.path.join(root, "deploy", "*.toml"))):
        put("config", os.path.basename(p), open(p, "rb").read())


if __name__ == "__main__":
    if sys.argv[1] == "capture":
        capture(sys.argv[2], float(sys.argv[3]))
    else:
        write(sys.argv[2], sys.argv[3])
