#!/usr/bin/env python3
"""Writes the seed corpora for the fuzz targets into tests/fuzz/corpus/.

Seeds are tiny hand-built inputs, one or a few per format variant, written
from the format descriptions (PLY, PCD, STL, OBJ, MCAP, ROS 2 CDR, the
project's wire layouts in shared/src), not produced by the Rust encoders,
so that they also test the readers against an independent writer.
Each file stays well under 4 KB. Run from anywhere; it rewrites the folder.
"""

import os
import re
import shutil
import struct
import zlib

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "corpus")


def put(target, name, data):
    if isinstance(data, str):
        data = data.encode()
    assert len(data) < 4096, (target, name, len(data))
    d = os.path.join(OUT, target)
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, name), "wb") as f:
        f.write(data)


POINTS = [(0.0, 0.0, 0.0), (1.0, 0.5, -0.25), (0.125, 2.0, 3.5), (100.5, -7.0, 0.001)]

# ---------------------------------------------------------------- PLY


def ply_header(fmt, props, extra=""):
    lines = ["ply", f"format {fmt} 1.0", "comment seed", extra.rstrip("\n")]
    lines += [f"element vertex {len(POINTS)}"]
    lines += [f"property {t} {n}" for t, n in props]
    lines += ["element face 1", "property list uchar int vertex_indices", "end_header"]
    return "\n".join(l for l in lines if l) + "\n"


def ply_seeds():
    props = [("float", "x"), ("float", "y"), ("float", "z")]
    body = "".join(f"{x} {y} {z}\n" for x, y, z in POINTS) + "3 0 1 2\n"
    put("ply", "ascii.ply", ply_header("ascii", props) + body)
    with_n = props + [("float", "nx"), ("float", "ny"), ("float", "nz"), ("uchar", "intensity")]
    body = "".join(f"{x} {y} {z} 0 0 1 {i * 10}\n" for i, (x, y, z) in enumerate(POINTS))
    put("ply", "ascii_normals.ply", ply_header("ascii", with_n) + body + "3 0 1 2\n")
    for fmt, end in (("binary_little_endian", "<"), ("binary_big_endian", ">")):
        b = ply_header(fmt, props).encode()
        for p in POINTS:
            b += struct.pack(end + "3f", *p)
        b += struct.pack(end + "B3i", 3, 0, 1, 2)
        put("ply", f"{fmt}.ply", b)
    dprops = [("double", "x"), ("double", "y"), ("double", "z")]
    b = ply_header("binary_little_endian", dprops, "comment mobiscan_origin 1000 2000 0").encode()
    for p in POINTS:
        b += struct.pack("<3d", *p)
    b += struct.pack("<B3i", 3, 0, 1, 2)
    put("ply", "double_origin.ply", b)
    # Header claiming far more vertices than follow.
    put("ply", "claims_too_many.ply", ply_header("binary_little_endian", props).replace(
        f"element vertex {len(POINTS)}", "element vertex 1099511627776") + "\0" * 24)


# ---------------------------------------------------------------- PCD


def pcd_header(data, fields="x y z", size="4 4 4", type_="F F F", count=None, n=len(POINTS)):
    count = count or " ".join("1" for _ in fields.split())
    return (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {fields}\nSIZE {size}\nTYPE {type_}\nCOUNT {count}\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n"
    )


def lzf_literal(raw):
    """LZF stream of literal runs only (valid, if not compact)."""
    out = b""
    for i in range(0, len(raw), 32):
        run = raw[i:i + 32]
        out += bytes([len(run) - 1]) + run
    return out


def lzf_with_backref(raw):
    """Eight literal bytes, then one back reference that repeats them to
    the end (an overlapping copy, as LZF allows)."""
    assert raw == raw[:8] * (len(raw) // 8)
    n = len(raw) - 8
    # Copy length n = (7 + extra) + 2 with the top 3 bits at 7, offset 8 - 1.
    return lzf_literal(raw[:8]) + bytes([7 << 5, n - 9, 7])


def pcd_seeds():
    put("pcd", "ascii.pcd", pcd_header("ascii") + "".join(f"{x} {y} {z}\n" for x, y, z in POINTS))
    put("pcd", "ascii_rgb_nan.pcd", pcd_header("ascii", "x y z rgb", "4 4 4 4", "F F F U")
        + "1 2 3 4278190080\nnan nan nan 0\n0.5 0.5 0.5 255\n-1 -2 -3 0\n")
    b = pcd_header("binary").encode()
    for p in POINTS:
        b += struct.pack("<3f", *p)
    put("pcd", "binary.pcd", b)
    b = pcd_header("binary", "x y z intensity normal_x normal_y normal_z", "8 8 8 2 4 4 4",
                   "F F F U F F F", "1 1 1 1 1 1 1").encode()
    for i, p in enumerate(POINTS):
        b += struct.pack("<3dH3f", *p, i, 0.0, 0.0, 1.0)
    put("pcd", "binary_double_normals.pcd", b)
    # binary_compressed: column-major, LZF, sizes before the data.
    cols = b"".join(b"".join(struct.pack("<f", p[axis]) for p in POINTS) for axis in range(3))
    for name, packed in (("compressed_literal.pcd", lzf_literal(cols)),):
        b = pcd_header("binary_compressed").encode() + struct.pack("<II", len(packed), len(cols)) + packed
        put("pcd", name, b)
    two = [(1.0, 2.0, 3.0), (1.0, 2.0, 3.0)]
    raw = b"".join(b"".join(struct.pack("<f", p[a]) for p in two) for a in range(3))
    # x column is 1.0 1.0 -> 8 bytes; build the stream by hand: literal of
    # the first 8 bytes, then the remaining 16 as literals.
    packed = lzf_literal(raw)
    b = pcd_header("binary_compressed", n=2).encode() + struct.pack("<II", len(packed), len(raw)) + packed
    put("pcd", "compressed_two.pcd", b)
    rep = struct.pack("<ff", 1.0, 2.0) * 3
    packed = lzf_with_backref(rep)
    b = (pcd_header("binary_compressed", n=2).encode()
         + struct.pack("<II", len(packed), len(rep)) + packed)
    put("pcd", "compressed_backref.pcd", b)
    put("pcd", "claims_too_many.pcd", pcd_header("binary", n=1 << 40) + "\0" * 12)


# ---------------------------------------------------------------- XYZ


def xyz_seeds():
    # The first byte picks .xyz (even) or .xyzn (odd); bit 1 keeps f64.
    put("xyz", "plain.xyz", b"\x00" + "".join(f"{x} {y} {z}\n" for x, y, z in POINTS).encode())
    put("xyz", "csv_comments.xyz", b"\x02# comment\n1,2,3\n4.5, -6, 7e-3\n\n8 9 10 extra\n")
    put("xyz", "normals.xyzn", b"\x01" + "".join(f"{x} {y} {z} 0 0 1\n" for x, y, z in POINTS).encode())
    put("xyz", "big_coords.xyz", b"\x02" + b"6378137.25 -12.5 1e3\r\n6378138.5 -13 1000.5\r\nnan 1 2\n")


# ---------------------------------------------------------------- meshes


def stl_seeds():
    tri = [((0, 0, 1), [(0, 0, 0), (1, 0, 0), (0, 1, 0)]),
           ((0, 0, 1), [(1, 0, 0), (1, 1, 0), (0, 1, 0)])]
    text = "solid seed\n"
    for n, corners in tri:
        text += f"  facet normal {n[0]} {n[1]} {n[2]}\n    outer loop\n"
        for c in corners:
            text += f"      vertex {c[0]} {c[1]} {c[2]}\n"
        text += "    endloop\n  endfacet\n"
    text += "endsolid seed\n"
    put("stl", "ascii.stl", text)
    b = b"binary seed".ljust(80, b" ") + struct.pack("<I", len(tri))
    for n, corners in tri:
        b += struct.pack("<3f", *n)
        for c in corners:
            b += struct.pack("<3f", *c)
        b += b"\0\0"
    put("stl", "binary.stl", b)
    # A binary file whose header starts with "solid" (common in the wild).
    put("stl", "binary_solid_header.stl", b"solid" + b[5:])
    put("stl", "claims_too_many.stl", b[:80] + struct.pack("<I", 0xFFFFFFFF) + b[84:])


def obj_seeds():
    put("obj", "quad.obj", "# quad\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvn 0 0 1\nvt 0 0\n"
        "f 1/1/1 2/1/1 3/1/1 4/1/1\n")
    put("obj", "negative.obj", "o tri\ng part\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\ns off\nusemtl m\n")


# ---------------------------------------------------------------- YAML


def yaml_seeds():
    root = os.path.normpath(os.path.join(HERE, "..", ".."))
    with open(os.path.join(root, "config", "robot.yaml")) as f:
        # Comments dropped to stay under the seed size limit (the file
        # quotes no '#').
        robot = "".join(re.sub(r"\s+#.*$", "", l.rstrip("\n")) + "\n"
                        for l in f if not l.lstrip().startswith("#"))
    put("robot_yaml", "robot.yaml", robot)
    put("robot_yaml", "partial.yaml", "cycle: {period_ms: 2.0}\ncan: {interface: vcan0}\n")
    put("robot_yaml", "anchors.yaml", "a: &a [1, 2]\nb: *a\ncycle: {period_ms: *a}\n")
    with open(os.path.join(root, "config", "missions", "default-blade.yaml"), "rb") as f:
        mission = f.read()
    if len(mission) < 4000:
        put("mission_yaml", "default-blade.yaml", b"\x00" + mission)
    put("mission_yaml", "survey.yaml", b"\x01scans:\n  - base_pose: [0, 0, 0]\n    angle_min: -1.5\n"
        b"    angle_increment: 0.01\n    range_max: 30\n    ranges: [1.0, 2.5, 0, 3]\n")
    # Plan::EXAMPLE_YAML, taken from the source so that it stays current.
    with open(os.path.join(root, "shared", "src", "plan.rs")) as f:
        src = f.read()
    start = src.index('EXAMPLE_YAML: &\'static str = r"') + len('EXAMPLE_YAML: &\'static str = r"')
    plan = src[start:src.index('";', start)]
    put("plan_yaml", "example.yaml", plan)
    put("plan_yaml", "flow.yaml", plan.replace("  - id: 1", "  - {id: 1, pose: [1, 1, 0]}\n  - id: 2"))


# ---------------------------------------------------------------- CDR and MCAP


class Cdr:
    """ROS 2 CDR, little-endian, alignment relative to after the 4-byte header."""

    def __init__(self):
        self.b = bytearray(b"\x00\x01\x00\x00")

    def align(self, n):
        while (len(self.b) - 4) % n:
            self.b.append(0)

    def p(self, fmt, v):
        self.align(struct.calcsize(fmt))
        self.b += struct.pack("<" + fmt, v)
        return self

    def s(self, text):
        data = text.encode() + b"\0"
        self.p("I", len(data))
        self.b += data
        return self

    def header(self, stamp_ns, frame):
        return self.p("i", stamp_ns // 10**9).p("I", stamp_ns % 10**9).s(frame)

    def pose(self, t=(0.0, 0.0, 0.0), q=(0.0, 0.0, 0.0, 1.0)):
        for v in t + q:
            self.p("d", v)
        return self


def frame_header(frame_id=1, points=2):
    c = Cdr()
    c.p("Q", frame_id).p("I", 7).p("I", 1).p("Q", 10).p("Q", 11).p("Q", 12).p("Q", 13)
    c.p("I", 100).p("I", points).pose((1.0, 2.0, 3.0)).pose().p("f", 0.9).p("I", 5).p("I", 2)
    return bytes(c.b)


def point_cloud(points):
    c = Cdr().header(1_500_000_000, "scanner")
    c.p("I", 1).p("I", len(points)).p("I", 5)
    for name, off, dt in (("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 4), ("flags", 14, 4)):
        c.s(name).p("I", off).p("B", dt).p("I", 1)
    c.p("B", 0).p("I", 16).p("I", 16 * len(points)).p("I", 16 * len(points))
    for x, y, z in points:
        c.b += struct.pack("<3fHH", x, y, z, 3, 0)
    c.p("B", 1)
    return bytes(c.b)


def pose_stamped(frame):
    return bytes(Cdr().header(2_000_000_001, frame).pose((0.5, 0.25, 1.0)).b)


def laser_scan(ranges):
    c = Cdr().header(3_000_000_000, "lidar")
    for v in (-1.5, 1.5, 0.5, 0.0, 0.0, 0.0, 30.0):
        c.p("f", v)
    c.p("I", len(ranges))
    for r in ranges:
        c.p("f", r)
    c.p("I", 0)
    return bytes(c.b)


def event():
    return bytes(Cdr().p("Q", 5).p("I", 2).p("I", 0).b)


def robot_state():
    c = Cdr().p("Q", 9).p("Q", 100)
    for v in [0.0] * 7 + [0.1] * 6:
        c.p("d", v)
    return bytes(c.p("I", 3).p("I", 1).b)


def cdr_seeds():
    two = POINTS[:2]
    for i, (name, data) in enumerate((
            ("frame_header", frame_header()), ("points", point_cloud(two)),
            ("pose", pose_stamped("tracker")), ("lidar", laser_scan([1.0, float("inf"), 2.5])),
            ("event", event()), ("robot_state", robot_state()))):
        put("cdr", f"{i}_{name}.bin", bytes([i]) + data)


def rec(op, body):
    return bytes([op]) + struct.pack("<Q", len(body)) + body


def mstr(s):
    b = s.encode()
    return struct.pack("<I", len(b)) + b


def mbytes(b):
    return struct.pack("<I", len(b)) + b


def schema(sid, name):
    return rec(0x03, struct.pack("<H", sid) + mstr(name) + mstr("ros2msg") + mbytes(b"# seed"))


def channel(cid, sid, topic):
    return rec(0x04, struct.pack("<HH", cid, sid) + mstr(topic) + mstr("cdr") + struct.pack("<I", 0))


def message(cid, seq, t, data):
    return rec(0x05, struct.pack("<HIQQ", cid, seq, t, t) + data)


def chunk(records, t0=0, t1=10):
    return rec(0x06, struct.pack("<QQQI", t0, t1, len(records), zlib.crc32(records))
               + mstr("") + struct.pack("<Q", len(records)) + records)


MAGIC = b"\x89MCAP0\r\n"
TOPICS = [(1, "/mobiscan/frame_header"), (2, "/scanner/points"), (3, "/scanner/pose"),
          (4, "/tracker/pose"), (5, "/lidar/scan"), (6, "/mobiscan/events"),
          (7, "/mobiscan/robot_state")]


def mcap_seeds():
    head = MAGIC + rec(0x01, mstr("ros2") + mstr("seed"))
    defs = b"".join(schema(cid, "s") + channel(cid, cid, topic) for cid, topic in TOPICS)
    frame = (message(1, 1, 10, frame_header(1, 2)) + message(2, 1, 10, point_cloud(POINTS[:2]))
             + message(3, 1, 10, pose_stamped("world")))
    others = (message(4, 0, 11, pose_stamped("tracker")) + message(5, 0, 12, laser_scan([1.0, 2.0]))
              + message(6, 0, 13, event()) + message(7, 0, 14, robot_state()))
    tail = rec(0x0F, struct.pack("<I", 0)) + rec(0x02, struct.pack("<QQI", 0, 0, 0)) + MAGIC
    put("mcap", "chunked.mcap", head + defs + chunk(frame) + chunk(others) + tail)
    put("mcap", "unchunked.mcap", head + defs + frame + others + tail)
    put("mcap", "cut_off.mcap", (head + defs + chunk(frame + others))[:-7])
    bad = bytearray(head + defs + chunk(frame) + chunk(others) + tail)
    bad[len(head + defs) + 60] ^= 0xFF  # inside the first chunk: its CRC fails
    put("mcap", "bad_crc.mcap", bytes(bad))


# ---------------------------------------------------------------- serial and CAN


def crc16_ccitt_false(data):
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def cobs(data):
    out, block = bytearray(), bytearray()
    for byte in data:
        if byte == 0:
            out += bytes([len(block) + 1]) + block
            block = bytearray()
        else:
            block.append(byte)
            if len(block) == 254:
                out += bytes([255]) + block
                block = bytearray()
    out += bytes([len(block) + 1]) + block
    return bytes(out)


def arm_frame(code, seq, ack, body=b""):
    packet = bytes([code, seq, ack]) + body
    packet += struct.pack(">H", crc16_ccitt_false(packet))
    return cobs(packet) + b"\0"


def arm_seeds():
    target = struct.pack("<6i", 100, -200, 300, 0, 0, 1) + struct.pack("<6i", 5, 5, 5, 5, 5, 5)
    state = bytes([1, 0]) + struct.pack("<HI", 0, 123456) + struct.pack("<12i", *range(12))
    put("arm_serial", "hello_enable.bin", arm_frame(0x01, 1, 0) + arm_frame(0x02, 2, 1))
    put("arm_serial", "target_state.bin", arm_frame(0x10, 3, 2, target) + arm_frame(0x80, 4, 3, state))
    put("arm_serial", "nak_garbage.bin", b"\x17\x42garbage" + arm_frame(0x81, 5, 4, b"\x01") + b"\0\0")
    put("arm_serial", "raw_packet.bin", bytes([0x03, 9, 8]) + struct.pack(">H", crc16_ccitt_false(bytes([0x03, 9, 8]))))


def can_frame(cid, data, flags=0):
    return struct.pack("<IB3x", cid | flags, len(data)) + data.ljust(8, b"\0")


def can_seeds():
    frames = [
        can_frame(0x000, b"\x01\x05"),                     # NMT start node 5
        can_frame(0x080, b""),                             # SYNC
        can_frame(0x085, b"\x10\x81\x01\x00\x00\x00\x00\x00"),  # EMCY
        can_frame(0x705, b"\x05"),                         # heartbeat
        can_frame(0x605, b"\x2b\x40\x60\x00\x06\x00\x00\x00"),  # SDO download expedited
        can_frame(0x585, b"\x60\x40\x60\x00\x00\x00\x00\x00"),  # SDO download ack
        can_frame(0x585, b"\x43\x41\x60\x00\x37\x02\x00\x00"),  # SDO upload expedited
        can_frame(0x585, b"\x80\x40\x60\x00\x00\x00\x02\x06"),  # SDO abort
        can_frame(0x185, b"\x37\x02\x10\x27\x00\x00"),     # TPDO
        can_frame(0x12345678, b"\x01", 0x80000000),        # extended id
        can_frame(0x705, b"", 0x40000000),                 # RTR
        can_frame(0x004, b"\x00\x00\x00\x00\x00\x00\x00\x00", 0x20000000),  # error frame
    ]
    put("can_frames", "socket.bin", b"".join(frames))
    put("can_frames", "candump.log",
        "(1700000000.000001) can0 605#2B40600006000000\n"
        "(1700000000.000100) can0 585#60406000\n"
        "(1700000000.001000) can0 12345678#0102\n"
        "(1700000000.002000) can0 705#R\n"
        "(1700000000.003000) can0 080#\n")


def sdo_seeds():
    # Head: job kind, index, sub, data; then 9-byte events (bit 7 of the
    # first byte set: time passes; else an 8-byte server response).
    def resp(b):
        return b"\x00" + b
    write = bytes([0, 0x40, 0x60, 0, 6, 0, 0, 0])
    put("sdo_client", "write_ack.bin", write + resp(b"\x60\x40\x60\x00\x00\x00\x00\x00"))
    read = bytes([2, 0x41, 0x60, 0, 0, 0, 0, 0])
    put("sdo_client", "read_expedited.bin", read + resp(b"\x4b\x41\x60\x00\x37\x02\x00\x00"))
    put("sdo_client", "read_segmented.bin", read + resp(b"\x41\x41\x60\x00\x0a\x00\x00\x00")
        + resp(b"\x00abcdefg") + resp(b"\x1b" + b"hij" + b"\0" * 4))
    seg = bytes([1, 0x00, 0x20, 1, 0, 20, 0x55, 0])
    put("sdo_client", "write_segmented.bin", seg + resp(b"\x60\x00\x20\x01\x00\x00\x00\x00")
        + resp(b"\x20" + b"\0" * 7) + resp(b"\x30" + b"\0" * 7) + resp(b"\x20" + b"\0" * 7))
    put("sdo_client", "timeouts.bin", read + b"\xff" * 9 * 4)
    put("sdo_client", "abort.bin", write + resp(b"\x80\x40\x60\x00\x00\x00\x02\x06"))


# ---------------------------------------------------------------- UDP


def tracker_seeds():
    def pkt(seq, status, quality, t, q):
        return (b"MST1" + struct.pack("<IQ", seq, 1_000_000 + seq) + bytes([status, 0, 0, 0])
                + struct.pack("<f", quality) + struct.pack("<3d", *t) + struct.pack("<4d", *q))
    put("tracker_udp", "visible.bin", pkt(1, 0, 0.95, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0)))
    put("tracker_udp", "occluded.bin", pkt(2, 1, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0)))


def profile_seeds():
    def pkt(points):
        b = b"MSP1" + struct.pack("<IQIH2x", 7, 123456789, 100000, len(points))
        for x, z, i, f in points:
            b += struct.pack("<iiBB", x, z, i, f)
        return b
    put("profile_udp", "three.bin", pkt([(-1000, 300000, 200, 0), (0, 300100, 255, 2), (1000, 299900, 10, 1)]))
    put("profile_udp", "empty.bin", pkt([]))


def lidar_seeds():
    def pkt(ranges):
        b = b"MSL1" + struct.pack("<IQfffH2x", 3, 42, -1.5, 0.01, 30.0, len(ranges))
        return b + b"".join(struct.pack("<H", r) for r in ranges)
    put("lidar_udp", "five.bin", pkt([0, 1000, 2000, 65535, 12]))
    put("lidar_udp", "empty.bin", pkt([]))


def main():
    if os.path.isdir(OUT):
        shutil.rmtree(OUT)
    ply_seeds()
    pcd_seeds()
    xyz_seeds()
    stl_seeds()
    obj_seeds()
    yaml_seeds()
    cdr_seeds()
    mcap_seeds()
    arm_seeds()
    can_seeds()
    sdo_seeds()
    tracker_seeds()
    profile_seeds()
    lidar_seeds()
    for target in sorted(os.listdir(OUT)):
        files = os.listdir(os.path.join(OUT, target))
        print(f"{target}: {len(files)} seeds")


if __name__ == "__main__":
    main()
