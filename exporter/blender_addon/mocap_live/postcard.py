"""Strict decoder of the postcard payloads the add-on receives (layout: docs/wire.md §3).

Pure Python, no Blender needed. Postcard 1.x: unsigned integers are LEB128 varints, f64 is 8 bytes
little-endian, a string is a varint length then UTF-8, a Vec a varint length then its elements, an
Option a 00/01 byte. Decoding is strict: format byte 1, bounded lengths, no trailing bytes, node ids
`[A-Za-z0-9_]{1,32}`, unit quaternions (|‖q‖ − 1| ≤ 1e-3), exactly as `mocap_wire` checks them.
"""
import math
import re
import struct

WIRE_VERSION = 1
MAX_JOINTS = 256
_NODE = re.compile(r"[A-Za-z0-9_]{1,32}\Z")
_F64 = struct.Struct("<d")


class DecodeError(ValueError):
    pass


class _Reader:
    def __init__(self, data):
        self.b = bytes(data)
        self.i = 0

    def byte(self):
        if self.i >= len(self.b):
            raise DecodeError("truncated at byte %d" % self.i)
        v = self.b[self.i]
        self.i += 1
        return v

    def varint(self, bits=64):
        v, shift = 0, 0
        for _ in range((bits + 6) // 7):
            c = self.byte()
            v |= (c & 0x7F) << shift
            if not c & 0x80:
                if v >> bits:
                    raise DecodeError("varint overflows u%d" % bits)
                return v
            shift += 7
        raise DecodeError("varint longer than u%d allows" % bits)

    def f64(self):
        if self.i + 8 > len(self.b):
            raise DecodeError("truncated f64 at byte %d" % self.i)
        v = _F64.unpack_from(self.b, self.i)[0]
        self.i += 8
        return v

    def string(self, limit):
        n = self.varint()
        if n > limit:
            raise DecodeError("string of %d bytes > %d" % (n, limit))
        if self.i + n > len(self.b):
            raise DecodeError("truncated string at byte %d" % self.i)
        s = self.b[self.i:self.i + n]
        self.i += n
        try:
            return s.decode("utf-8")
        except UnicodeDecodeError as e:
            raise DecodeError("string is not UTF-8: %s" % e)

    def option(self):
        t = self.byte()
        if t not in (0, 1):
            raise DecodeError("bad Option tag %d" % t)
        return t == 1

    def start(self):
        if not self.b:
            raise DecodeError("empty payload")
        f = self.byte()
        if f != WIRE_VERSION:
            raise DecodeError("payload format %d, this decoder reads format %d" % (f, WIRE_VERSION))
        return f

    def end(self):
        if self.i != len(self.b):
            raise DecodeError("%d trailing bytes after the payload" % (len(self.b) - self.i))


def _node(what, s):
    if not _NODE.match(s):
        raise DecodeError("%s: node id %r is not 1-32 of [A-Za-z0-9_]" % (what, s))
    return s


def _quat(r, what):
    q = (r.f64(), r.f64(), r.f64(), r.f64())
    n = math.sqrt(sum(c * c for c in q))
    if not math.isfinite(n) or abs(n - 1.0) > 1e-3:
        raise DecodeError("%s: quaternion norm %r is not 1" % (what, n))
    return q


def decode_pose_frame(data):
    """PoseFrame → dict(format, epoch, seq, t_us, joints=[(node, (w, x, y, z)), ...])."""
    r = _Reader(data)
    fmt = r.start()
    epoch, seq, t_us = r.varint(), r.varint(), r.varint()
    n = r.varint()
    if n > MAX_JOINTS:
        raise DecodeError("%d joints > %d" % (n, MAX_JOINTS))
    joints = []
    for i in range(n):
        node = _node("joints[%d]" % i, r.string(32))
        joints.append((node, _quat(r, "joints[%d] (%s)" % (i, node))))
    r.end()
    return {"format": fmt, "epoch": epoch, "seq": seq, "t_us": t_us, "joints": joints}


def decode_joint_sample(data):
    """JointSample → dict(format, epoch, seq, t_us, node, parent, q)."""
    r = _Reader(data)
    fmt = r.start()
    epoch, seq, t_us = r.varint(), r.varint(), r.varint()
    node = _node("node", r.string(32))
    parent = _node("parent", r.string(32)) if r.option() else None
    q = _quat(r, "q")
    r.end()
    return {"format": fmt, "epoch": epoch, "seq": seq, "t_us": t_us, "node": node, "parent": parent, "q": q}


def encode_pose_frame(epoch, seq, t_us, joints):
    """The inverse of decode_pose_frame (for test publishers)."""
    out = bytearray([WIRE_VERSION])

    def varint(v):
        while True:
            c = v & 0x7F
            v >>= 7
            if v:
                out.append(c | 0x80)
            else:
                out.append(c)
                return

    varint(epoch)
    varint(seq)
    varint(t_us)
    varint(len(joints))
    for node, q in joints:
        b = node.encode("utf-8")
        varint(len(b))
        out.extend(b)
        for c in q:
            out.extend(_F64.pack(float(c)))
    return bytes(out)
