"""Write GPS tracks into MP4 files the way three kinds of camera embed them, for the readers' tests.

CAMM is written by mapillary_tools (Mapillary's uploader writes CAMM into the videos it sends). BlackVue's
and Novatek's boxes are written here from ExifTool's description of them (QuickTime.pm, QuickTimeStream.pl):
no library writes those, since only the cameras do. A fix is (unix time, lat, lon, altitude m, time within
the video s)."""

import datetime as dt
import shutil
import struct

from mapillary_tools import telemetry
from mapillary_tools.camm import camm_builder, camm_parser
from mapillary_tools.mp4 import simple_mp4_builder


def write_camm(src, dst, fixes):
    """``src`` with a CAMM track of type-6 GPS samples (time_gps_epoch in Unix seconds, as ExifTool and
    mapillary_tools read it)."""
    # mapillary_tools truncates each sample's duration to whole ticks (int()), so 0.1 s can become 99 ms; a
    # tenth of a tick more each sample keeps every duration whole and the samples on their times
    points = [telemetry.CAMMGPSPoint(time=s + 1e-4 * k, lat=lat, lon=lon, alt=h, angle=None, time_gps_epoch=t,
                                     gps_fix_type=3, horizontal_accuracy=1.0, vertical_accuracy=1.0, velocity_east=0.0,
                                     velocity_north=0.0, velocity_up=0.0, speed_accuracy=0.0)
              for k, (t, lat, lon, h, s) in enumerate(fixes)]
    with open(src, "rb") as f, open(dst, "wb") as out:
        shutil.copyfileobj(simple_mp4_builder.transform_mp4(f, camm_builder.camm_sample_generator2(
            camm_parser.CAMMInfo(gps=points))), out)


def _ddmm(v):
    d = int(abs(v))
    return d * 100 + (abs(v) - d) * 60


def _boxes(data):
    i = 0
    while i < len(data):
        size, kind = struct.unpack(">I4s", data[i:i + 8])
        yield i, size, kind
        i += size


def write_blackvue(src, dst, fixes, bad=False):
    """``src`` with BlackVue's top-level ``free`` box holding a ``gps `` box: NMEA RMC lines, each after its
    Unix time in ms in brackets. ``bad``: the latitudes beyond 90 degrees (a corrupt track)."""
    lines = []
    for t, lat, lon, _, _ in fixes:
        when = dt.datetime.fromtimestamp(t, dt.UTC)
        lat = 95.0 if bad else lat
        body = (f"GPRMC,{when:%H%M%S}.{when.microsecond // 10000:02d},A,{_ddmm(lat):010.5f},{'N' if lat >= 0 else 'S'},"
                f"{_ddmm(lon):011.5f},{'E' if lon >= 0 else 'W'},0.0,0.0,{when:%d%m%y},,,A")
        check = 0
        for c in body.encode():
            check ^= c
        lines.append(f"[{round(t * 1000)}]${body}*{check:02X}\r\n")
    nmea = "".join(lines).encode()
    gps = struct.pack(">I4s", 8 + len(nmea), b"gps ") + nmea
    data = open(src, "rb").read()
    open(dst, "wb").write(data + struct.pack(">I4s", 8 + len(gps), b"free") + gps)


def write_novatek(src, dst, fixes, bad=False):
    """``src`` with Novatek's ``freeGPS `` blocks (the binary layout of the Viofo A119S, positions also as
    doubles) after its ``moov``, and a ``gps `` atom in ``moov`` after ``mvhd`` listing their offsets and
    sizes. ``src`` must end with its ``moov`` (OpenCV's writer does so), so that no chunk offset moves."""
    data = open(src, "rb").read()
    at, size, _ = [b for b in _boxes(data) if b[2] == b"moov"][0]
    assert at + size == len(data), "the moov must come last"
    moov = data[at:]
    assert moov[12:16] == b"mvhd"
    mvhd_end = 8 + struct.unpack(">I", moov[8:12])[0]
    base = len(data) + 16 + 8 * len(fixes)   # where the first block lands once moov holds the gps atom
    blocks, entries = b"", []
    for t, lat, lon, h, _ in fixes:
        when = dt.datetime.fromtimestamp(t, dt.UTC)
        lat = 95.0 if bad else lat
        b = bytearray(0x100)
        b[0:16] = struct.pack(">I", len(b)) + b"freeGPS " + struct.pack("<I", 0x4C)
        b[48:72] = struct.pack("<6I", when.hour, when.minute, when.second, when.year - 2000, when.month, when.day)
        b[72:76] = b"A" + (b"N" if lat >= 0 else b"S") + (b"E" if lon >= 0 else b"W") + b"\0"
        b[76:92] = struct.pack("<4f", _ddmm(lat), _ddmm(lon), 0.0, 0.0)
        b[0x70:0x78], b[0x80:0x88] = struct.pack("<d", _ddmm(lat)), struct.pack("<d", _ddmm(lon))
        b[0xA0:0xA8] = struct.pack("<d", h)
        entries.append((base + len(blocks), len(b)))
        blocks += bytes(b)
    atom = struct.pack(">I4sII", 16 + 8 * len(entries), b"gps ", 0x101, len(entries))
    atom += b"".join(struct.pack(">II", o, s) for o, s in entries)
    moov = moov[:mvhd_end] + atom + moov[mvhd_end:]
    moov = struct.pack(">I", len(moov)) + moov[4:]
    open(dst, "wb").write(data[:at] + moov + blocks)


WRITERS = {"camm": write_camm, "blackvue": write_blackvue, "novatek": write_novatek}
