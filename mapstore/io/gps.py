"""GPS tracks as users have them: GPX, NMEA 0183, CSV, EXIF GPS of images, GoPro GPMF in video.

Each reader uses a maintained parser (gpxpy, pynmeagps, Pillow, py-gpmf-parser)
and returns a :class:`Track` of fixes in UTC. Anything a reader cannot use
becomes a :class:`~mapstore.errors.BadInput` that says what was wrong.
"""

import csv
import datetime as dt
import io
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mapstore.errors import BadInput
from mapstore.geo import LocalFrame, bearing_deg

UTC = dt.UTC


MAX_GAP_S = 5.0  # frames in a longer gap between fixes (fix lost) get no position


@dataclass
class Track:
    """GPS fixes sorted by time: ``t`` in seconds since the Unix epoch (UTC)."""

    t: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    h: np.ndarray
    source: str
    speed: np.ndarray | None = None  # m/s
    heading: np.ndarray | None = None  # degrees from north
    warnings: list = field(default_factory=list)

    def __len__(self):
        return len(self.t)

    @classmethod
    def from_fixes(cls, fixes, source, warnings=()):
        """Build from (datetime, lat, lon, h, speed, heading) tuples; sorts and drops duplicate times."""
        if not fixes:
            raise BadInput(f"{source}: no usable GPS fix with a time")
        fixes = sorted(fixes, key=lambda f: f[0])
        t = np.array([f[0].timestamp() for f in fixes])
        keep = np.r_[True, np.diff(t) > 0]
        arr = np.array([[f[1], f[2], np.nan if f[3] is None else f[3],
                         np.nan if f[4] is None else f[4], np.nan if f[5] is None else f[5]]
                        for f in fixes], dtype=float)[keep]
        tr = cls(t[keep], arr[:, 0], arr[:, 1], arr[:, 2], source, arr[:, 3], arr[:, 4], list(warnings))
        bad = ~((np.abs(tr.lat) <= 90) & (np.abs(tr.lon) <= 180))
        if bad.any():
            raise BadInput(f"{source}: {bad.sum()} fixes have impossible coordinates (latitude beyond 90 or longitude "
                           "beyond 180)")
        return tr

    def shifted(self, seconds):
        """The same track with its clock shifted by ``seconds`` (``--gps-offset``)."""
        return Track(self.t + seconds, self.lat, self.lon, self.h, self.source, self.speed, self.heading,
                     list(self.warnings))

    @property
    def start(self):
        return dt.datetime.fromtimestamp(self.t[0], UTC)

    @property
    def end(self):
        return dt.datetime.fromtimestamp(self.t[-1], UTC)

    def interpolate(self, times):
        """Positions at ``times`` (epoch seconds): dict of lat, lon, h, speed, heading and ``valid``.

        Interpolates linearly in a local metric frame; a time outside the
        track, or inside a gap of more than MAX_GAP_S between fixes, is not valid.
        """
        times = np.asarray(times, float)
        frame = LocalFrame(float(self.lon[0]), float(self.lat[0]), 0.0)
        h = np.where(np.isnan(self.h), 0.0, self.h)
        e, n, u = frame.to_local(self.lon, self.lat, h)
        idx = np.searchsorted(self.t, times)
        inside = (times >= self.t[0]) & (times <= self.t[-1])
        lo = np.clip(idx - 1, 0, len(self.t) - 1)
        hi = np.clip(idx, 0, len(self.t) - 1)
        gap = self.t[hi] - self.t[lo]
        at_fix = np.abs(self.t[hi] - times) < 1e-6  # a fix at exactly this time (images with their own GPS)
        valid = inside & ((gap <= MAX_GAP_S) | at_fix)
        ei, ni, ui = (np.interp(times, self.t, v) for v in (e, n, u))
        lon, lat, hh = frame.to_wgs84(ei, ni, ui)
        if np.isnan(self.h).all():
            hh = np.full_like(hh, np.nan)
        # speed and heading from the interpolated motion over +-0.5 s
        e1, n1 = np.interp(times - 0.5, self.t, e), np.interp(times - 0.5, self.t, n)
        e2, n2 = np.interp(times + 0.5, self.t, e), np.interp(times + 0.5, self.t, n)
        speed = np.hypot(e2 - e1, n2 - n1)
        lon1, lat1, _ = frame.to_wgs84(e1, n1, 0)
        lon2, lat2, _ = frame.to_wgs84(e2, n2, 0)
        heading = np.where(speed > 0.3, bearing_deg(lon1, lat1, lon2, lat2), np.nan)
        return dict(lat=lat, lon=lon, h=hh, speed=speed, heading=heading, valid=valid)


def read_gpx(path):
    """Read a GPX 1.0/1.1 file: track points, else route points, else waypoints, with times."""
    import gpxpy
    import gpxpy.gpx

    path = Path(path)
    text = path.read_bytes().decode("utf-8-sig", errors="replace")
    try:
        gpx = gpxpy.parse(text)
    except (gpxpy.gpx.GPXException, ValueError) as e:
        raise BadInput(f"{path.name}: not a readable GPX file ({str(e).splitlines()[0][:200]})") from None
    pts = [p for trk in gpx.tracks for seg in trk.segments for p in seg.points]
    kind = "track"
    if not pts:
        pts, kind = [p for r in gpx.routes for p in r.points], "route"
    if not pts:
        pts, kind = list(gpx.waypoints), "waypoint"
    if not pts:
        raise BadInput(f"{path.name}: the GPX file has no track, route or waypoint")
    fixes = []
    untimed = 0
    for p in pts:
        if p.time is None:
            untimed += 1
            continue
        t = p.time if p.time.tzinfo else p.time.replace(tzinfo=UTC)
        speed = getattr(p, "speed", None)
        course = getattr(p, "course", None)
        fixes.append((t.astimezone(UTC), p.latitude, p.longitude, p.elevation, speed, course))
    if not fixes:
        raise BadInput(
            f"{path.name}: its {len(pts)} {kind} points have no timestamps, so they cannot be matched to "
            f"video frames; use a track recorded with times"
        )
    warnings = [f"{untimed} GPX points without a time were skipped"] if untimed else []
    return Track.from_fixes(fixes, f"gpx:{path.name}", warnings)


_BLACKVUE = re.compile(rb"^\[(\d{10,13})\]")


def read_nmea(path):
    """Read an NMEA 0183 log (RMC and GGA of any talker; BlackVue ``[unix_ms]$GPRMC`` lines too).

    Sentences with a bad checksum or garbled fields are skipped and counted;
    fixes marked invalid (RMC status V, GGA quality 0) are left out, so lost
    and regained fixes leave a gap. GGA times take their date from RMC, or from
    the BlackVue line's Unix time.
    """
    from pynmeagps import VALCKSUM, NMEAReader
    from pynmeagps.exceptions import NMEAMessageError, NMEAParseError, NMEATypeError

    path = Path(path)
    data = path.read_bytes()
    by_time = {}
    corrupt = []
    invalid = 0
    last_date = None
    last_time = None
    n_sentences = 0
    undated = 0
    other = set()
    for lineno, raw in enumerate(data.splitlines(), 1):
        raw, unix_ms = _nmea_sentence(raw)
        if raw is None:
            continue
        if raw[3:6] not in (b"RMC", b"GGA"):  # also Unicore's RMCH/GGAH
            other.add(raw[1:raw.find(b",")].decode("ascii", "replace") if b"," in raw else "?")
            continue
        n_sentences += 1
        try:
            msg = NMEAReader.parse(raw + b"\r\n", validate=VALCKSUM)
        except (NMEAParseError, NMEAMessageError, NMEATypeError, ValueError, IndexError) as e:
            corrupt.append((lineno, str(e)[:80]))
            continue
        if msg is None:
            continue
        ident = msg.msgID[:3]
        tm = getattr(msg, "time", None)
        if not isinstance(tm, dt.time):
            corrupt.append((lineno, "no time"))
            continue
        lat, lon = getattr(msg, "lat", ""), getattr(msg, "lon", "")
        if ident == "RMC":
            d = getattr(msg, "date", None)
            if isinstance(d, dt.date):
                last_date = d
            if getattr(msg, "status", "V") != "A" or lat == "" or lon == "":
                invalid += 1
                continue
        elif ident == "GGA":
            if not getattr(msg, "quality", 0) or lat == "" or lon == "":
                invalid += 1
                continue
        date = last_date
        if unix_ms is not None:
            date = dt.datetime.fromtimestamp(unix_ms / 1000, UTC).date()
        if date is None:
            undated += 1  # a GGA before any date is known; an RMC usually follows within the second
            continue
        when = dt.datetime.combine(date, tm.replace(tzinfo=None), UTC)
        if last_time is not None and when < last_time - dt.timedelta(hours=12):
            when += dt.timedelta(days=1)  # GGA past midnight before the next RMC
        last_time = when
        fix = by_time.setdefault(when, dict(lat=float(lat), lon=float(lon), h=None, speed=None, heading=None))
        if ident == "RMC":
            spd = getattr(msg, "spd", "")
            cog = getattr(msg, "cog", "")
            fix["speed"] = float(spd) * 0.514444 if spd != "" else None
            fix["heading"] = float(cog) if cog != "" else None
        else:
            alt, sep = getattr(msg, "alt", ""), getattr(msg, "sep", "")
            if alt != "":
                fix["h"] = float(alt) + (float(sep) if sep != "" else 0.0)  # ellipsoidal = MSL + geoid separation
            fix["lat"], fix["lon"] = float(lat), float(lon)
    warnings = _nmea_checked(path, by_time, corrupt, invalid, n_sentences, undated, other)
    fixes = [(k, v["lat"], v["lon"], v["h"], v["speed"], v["heading"]) for k, v in by_time.items()]
    return Track.from_fixes(fixes, f"nmea:{path.name}", warnings)


def _nmea_sentence(raw):
    """A log line's NMEA sentence (from its ``$``) and the BlackVue prefix's Unix time in ms, if any;
    (None, None) for a line without a sentence."""
    raw = raw.strip()
    unix_ms = None
    m = _BLACKVUE.match(raw)
    if m:
        unix_ms = int(m.group(1))
        if len(m.group(1)) <= 10:
            unix_ms *= 1000
        raw = raw[m.end():]
    start = raw.find(b"$")
    if start < 0:
        return None, None
    return raw[start:], unix_ms


def _nmea_checked(path, by_time, corrupt, invalid, n_sentences, undated, other):
    """The warnings of an NMEA read, or the reason (BadInput) why it gave no fix."""
    warnings = []
    if corrupt:
        where = ", ".join(str(l) for l, _ in corrupt[:5]) + (" ..." if len(corrupt) > 5 else "")
        warnings.append(f"skipped {len(corrupt)} corrupt NMEA sentences (bad checksum or fields) at lines {where}")
    if invalid:
        warnings.append(f"{invalid} NMEA fixes were marked invalid (no fix) and left out")
    if not by_time:
        if n_sentences == 0:
            found = f" (it has only {', '.join(sorted(other)[:6])})" if other else ""
            raise BadInput(f"{path.name}: no NMEA RMC or GGA sentence, so no position fix{found}; "
                           f"configure the receiver to log RMC and GGA")
        if undated:
            raise BadInput(
                f"{path.name}: {undated} GGA fixes but no date (no valid RMC sentence), so their UTC day is "
                f"unknown; log RMC sentences too, or convert the track to GPX or CSV with full times"
            )
        if corrupt and len(corrupt) == n_sentences:
            raise BadInput(f"{path.name}: every NMEA sentence is corrupt (bad checksums); nothing to use")
        raise BadInput(f"{path.name}: no valid NMEA fix with a date (RMC) and time; the receiver had no fix")
    return warnings


_CSV_COLUMNS = {
    "time": ("time", "timestamp", "datetime", "date_time", "utc", "gps_time", "time_utc"),
    "lat": ("lat", "latitude"),
    "lon": ("lon", "lng", "long", "longitude"),
    "h": ("alt", "altitude", "ele", "elevation", "height", "h"),
    "heading": ("heading", "course", "bearing", "track", "cog"),
    "speed": ("speed", "speed_mps", "velocity"),
}


def parse_time(value, what="time"):
    """An ISO 8601 time (naive means UTC) or Unix seconds/milliseconds, as an aware UTC datetime."""
    v = str(value).strip()
    try:
        x = float(v)
    except ValueError:
        try:
            t = dt.datetime.fromisoformat(v.replace("Z", "+00:00"))
        except ValueError:
            raise BadInput(f"{what} {value!r} is not an ISO 8601 time or Unix time") from None
        return t.replace(tzinfo=UTC) if t.tzinfo is None else t.astimezone(UTC)
    if x > 1e11:  # milliseconds
        x /= 1000.0
    try:
        return dt.datetime.fromtimestamp(x, UTC)
    except (OverflowError, OSError, ValueError):
        raise BadInput(f"{what} {value!r} is out of range") from None


def read_csv(path):
    """Read a CSV track with a header: time, lat, lon[, alt][, heading][, speed]."""
    path = Path(path)
    text = path.read_bytes().decode("utf-8-sig", errors="replace")
    try:
        dialect = csv.Sniffer().sniff(text[:4096], delimiters=",;\t")
    except csv.Error:
        dialect = csv.excel
    reader = csv.DictReader(io.StringIO(text, newline=""), dialect=dialect)
    try:
        return _csv_rows(path, reader)
    except csv.Error as e:
        raise BadInput(f"{path.name}: not a readable CSV file ({e})") from None


def _csv_rows(path, reader):
    header = {(h or "").strip().lower(): h for h in (reader.fieldnames or [])}
    cols = {}
    for key, names in _CSV_COLUMNS.items():
        for n in names:
            if n in header:
                cols[key] = header[n]
                break
    missing = [k for k in ("time", "lat", "lon") if k not in cols]
    if missing:
        raise BadInput(f"{path.name}: the CSV header needs columns time, lat, lon (found: "
                       f"{', '.join(header) or 'none'})")
    fixes = []
    bad = 0
    for row in reader:
        try:
            t = parse_time(row[cols["time"]])
            lat, lon = float(row[cols["lat"]]), float(row[cols["lon"]])
        except (BadInput, ValueError, TypeError, KeyError):
            bad += 1
            continue

        def opt(k):
            try:
                return float(row[cols[k]]) if k in cols and row[cols[k]] not in ("", None) else None
            except ValueError:
                return None

        fixes.append((t, lat, lon, opt("h"), opt("speed"), opt("heading")))
    if not fixes:
        raise BadInput(f"{path.name}: no CSV row has a readable time, lat and lon")
    return Track.from_fixes(fixes, f"csv:{path.name}", [f"skipped {bad} unreadable CSV rows"] if bad else [])


def _ratio(v):
    try:
        return float(v)
    except (TypeError, ValueError, ZeroDivisionError):
        return float(v[0]) / float(v[1])


def _dms(values, ref):
    d, m, s = (_ratio(x) for x in values)
    deg = d + m / 60 + s / 3600
    return -deg if str(ref).upper().startswith(("S", "W")) else deg


def read_exif(path):
    """EXIF GPS and capture time of one image: dict(time, lat, lon, h, heading, ...), each None where absent.

    ``heading`` (degrees from true north) is EXIF's GPSImgDirection, else the compass heading Mapillary's
    apps write into the image description (``MAPCompassHeading.TrueHeading``).
    """
    from PIL import ExifTags, Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            exif = im.getexif()
            size = im.size
    except (UnidentifiedImageError, OSError) as e:
        raise BadInput(f"{Path(path).name}: not a readable image ({e})") from None
    gps = exif.get_ifd(ExifTags.IFD.GPSInfo)
    sub = exif.get_ifd(ExifTags.IFD.Exif)
    out = dict(time=None, lat=None, lon=None, h=None, heading=None, width=size[0], height=size[1],
               orientation=exif.get(ExifTags.Base.Orientation),
               focal_35mm=sub.get(ExifTags.Base.FocalLengthIn35mmFilm), make=exif.get(ExifTags.Base.Make),
               model=exif.get(ExifTags.Base.Model))
    G = ExifTags.GPS
    try:
        if G.GPSLatitude in gps and G.GPSLongitude in gps:
            out["lat"] = _dms(gps[G.GPSLatitude], gps.get(G.GPSLatitudeRef, "N"))
            out["lon"] = _dms(gps[G.GPSLongitude], gps.get(G.GPSLongitudeRef, "E"))
            if G.GPSAltitude in gps:
                alt = _ratio(gps[G.GPSAltitude])
                ref = gps.get(G.GPSAltitudeRef, 0)
                out["h"] = -alt if ref in (1, b"\x01") else alt
    except (TypeError, ValueError, ZeroDivisionError, IndexError):
        out["lat"] = out["lon"] = None
    out["heading"] = _exif_heading(gps, exif.get(ExifTags.Base.ImageDescription))
    # capture time: GPS time is UTC; DateTimeOriginal is local unless an offset is given
    try:
        if G.GPSDateStamp in gps and G.GPSTimeStamp in gps:
            d = dt.datetime.strptime(str(gps[G.GPSDateStamp]).strip(), "%Y:%m:%d")
            hms = [_ratio(x) for x in gps[G.GPSTimeStamp]]
            out["time"] = d.replace(tzinfo=UTC) + dt.timedelta(hours=hms[0], minutes=hms[1], seconds=hms[2])
        elif ExifTags.Base.DateTimeOriginal in sub:
            t = dt.datetime.strptime(str(sub[ExifTags.Base.DateTimeOriginal]).strip(), "%Y:%m:%d %H:%M:%S")
            offset = sub.get(ExifTags.Base.OffsetTimeOriginal)
            sub_s = sub.get(ExifTags.Base.SubsecTimeOriginal)
            if sub_s:
                t += dt.timedelta(seconds=float("0." + str(sub_s).strip()))
            if offset:
                sign = -1 if str(offset).startswith("-") else 1
                hh, mm = str(offset).strip("+-").split(":")
                t = (t - sign * dt.timedelta(hours=int(hh), minutes=int(mm))).replace(tzinfo=UTC)
                out["time"] = t
            else:
                out["time_local"] = t
    except (ValueError, TypeError, IndexError, ZeroDivisionError):
        pass
    return out


def _exif_heading(gps, description):
    from PIL import ExifTags

    try:
        if ExifTags.GPS.GPSImgDirection in gps:
            return float(_ratio(gps[ExifTags.GPS.GPSImgDirection])) % 360.0
    except (TypeError, ValueError, ZeroDivisionError):
        pass
    if isinstance(description, (str, bytes)) and "MAPCompassHeading" in str(description):
        try:   # Mapillary's image description: a JSON object of MAP* keys
            h = json.loads(description)["MAPCompassHeading"]["TrueHeading"]
            return float(h) % 360.0
        except (ValueError, KeyError, TypeError):
            pass
    return None


def read_gpmf(path):
    """GPS embedded in a GoPro video (GPMF GPS5 samples, timed by GPSU), or None if it has none."""
    from py_gpmf_parser import gopro_telemetry_extractor as gte

    pg = gte.pgfp
    try:
        handle = pg.OpenMP4Source(str(path), pg.MOV_GPMF_TRAK_TYPE, pg.MOV_GPMF_TRAK_SUBTYPE, 0)
    except Exception:  # the C parser raises on files without a GPMF track
        return None
    if not handle:
        return None
    try:
        ex = gte.GoProTelemetryExtractor(str(path))
        ex.handle = handle
        data, rel_t = ex.extract_data("GPS5")
        if len(data) == 0:
            return None
        start = None
        for i in range(pg.GetNumberPayloads(handle)):
            size = pg.GetPayloadSize(handle, i)
            res = pg.GetPayloadResource(handle, 0, size)
            payload = pg.GetPayload(handle, res, i, size)
            ret, t_in, _ = pg.GetPayloadTime(handle, i)
            ret, stream = pg.GPMF_Init(payload, size)
            if ret != pg.GPMF_ERROR.GPMF_OK:
                continue
            if pg.GPMF_FindNext(stream, pg.Str2FourCC("GPSU"),
                                pg.GPMF_RECURSE_LEVELS_AND_TOLERANT) == pg.GPMF_ERROR.GPMF_OK:
                raw = bytes(pg.GPMF_RawData(stream)[:16]).decode("ascii", "replace")
                try:
                    gpsu = dt.datetime.strptime(raw[:16], "%y%m%d%H%M%S.%f").replace(tzinfo=UTC)
                except ValueError:
                    continue
                start = gpsu - dt.timedelta(seconds=float(t_in))
                break
    finally:
        pg.CloseSource(handle)
    if start is None:
        raise BadInput(f"{Path(path).name}: its GoPro GPS has no UTC time (GPSU); pass --gps with a track instead")
    fixes = [(start + dt.timedelta(seconds=float(t)), float(d[0]), float(d[1]), float(d[2]), float(d[3]), None)
             for d, t in zip(data, rel_t)]
    track = Track.from_fixes(fixes, f"gpmf:{Path(path).name}")
    track.video_start = start
    return track


def read_track(path):
    """Read a GPS track file, choosing the parser by extension, else by content."""
    path = Path(path)
    if not path.exists():
        raise BadInput(f"GPS track {path} does not exist")
    if path.is_dir():
        raise BadInput(f"GPS track {path} is a folder; give a GPX, NMEA or CSV file")
    ext = path.suffix.lower()
    if ext == ".gpx":
        return read_gpx(path)
    if ext in (".nmea", ".nma", ".nmea0183"):
        return read_nmea(path)
    if ext == ".csv":
        return read_csv(path)
    head = path.read_bytes()[:4096]
    text = head.decode("utf-8-sig", errors="replace").lstrip()
    if text.startswith("<?xml") or "<gpx" in text[:500]:
        return read_gpx(path)
    if re.search(r"\$[A-Z]{4,6},", text):
        return read_nmea(path)
    first = text.splitlines()[0].lower() if text else ""
    if "lat" in first and ("lon" in first or "lng" in first):
        return read_csv(path)
    raise BadInput(f"{path.name}: unknown GPS track format; mapstore reads GPX, NMEA 0183 and CSV (time, lat, lon)")
