"""GPS track readers on hand-written fixtures, real device logs, and fuzzed input."""

import datetime as dt
from pathlib import Path

import numpy as np
import pytest
from conftest import REALDATA, need_realdata
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mapstore.errors import BadInput
from mapstore.io import gps as gps_io

DATA = Path(__file__).parent / "data"
UTC = dt.UTC


def test_garmin_gpx_11_with_extensions_and_empty_segment():
    t = gps_io.read_track(DATA / "garmin_edge.gpx")
    assert len(t) == 5
    assert t.start == dt.datetime(2024, 5, 1, 8, 30, tzinfo=UTC)
    assert np.allclose(t.lon, [13.4, 13.40008, 13.40016, 13.40024, 13.40032])
    assert np.isnan(t.h[-1]) and t.h[0] == pytest.approx(34.6)


def test_gpx_10_with_offsets_speed_and_course():
    t = gps_io.read_track(DATA / "gpx10_with_speed.gpx")
    assert t.start == dt.datetime(2024, 5, 1, 6, 30, tzinfo=UTC)  # +02:00 to UTC
    assert t.speed[0] == pytest.approx(2.7) and t.heading[0] == pytest.approx(270.0)


def test_blackvue_nmea_lost_fix_and_bad_checksum():
    t = gps_io.read_track(DATA / "blackvue_20240501_083000.nmea")
    secs = [round(x - t.t[0]) for x in t.t]
    assert secs == [0, 1, 3, 4]  # second 2 had no fix (RMC V, GGA quality 0)
    assert t.start == dt.datetime(2024, 5, 1, 8, 30, tzinfo=UTC)
    assert t.h[0] == pytest.approx(34.5 + 40.1)  # MSL + geoid separation
    assert t.speed[0] == pytest.approx(10.8 * 0.514444)
    assert any("corrupt NMEA sentences" in w and "8" in w for w in t.warnings)
    assert any("marked invalid" in w for w in t.warnings)
    # the gap left by the lost fix gives no position to frames inside it... only when longer than MAX_GAP_S
    pos = t.interpolate([t.t[0] + 0.5, t.t[0] + 2.0, t.t[0] + 10.0])
    assert list(pos["valid"]) == [True, True, False]


def test_ublox_nmea_across_midnight():
    t = gps_io.read_track(DATA / "ublox_midnight.nmea")
    assert len(t) == 4
    assert [x.isoformat() for x in (t.start, t.end)] == ["2024-12-31T23:59:58+00:00", "2025-01-01T00:00:01+00:00"]
    assert t.lat[0] == pytest.approx(48 + 7.038 / 60)
    assert t.lon[0] < 0


def test_csv_with_mixed_time_formats():
    t = gps_io.read_track(DATA / "phone_export.csv")
    assert len(t) == 3 and t.warnings == ["skipped 1 unreadable CSV rows"]
    assert np.allclose(np.diff(t.t), 1.0)


def test_interpolation_in_metres():
    t = gps_io.read_track(DATA / "garmin_edge.gpx")
    pos = t.interpolate([t.t[0] + 0.5])
    assert pos["lon"][0] == pytest.approx(13.40004, abs=1e-9)
    assert pos["speed"][0] == pytest.approx(5.43, abs=0.05)  # 0.00008 deg lon at 52.5 N per second
    assert pos["heading"][0] == pytest.approx(90.0, abs=0.1)


def test_clear_errors(tmp_path):
    with pytest.raises(BadInput, match="unknown GPS track format"):
        (tmp_path / "x.txt").write_text("hello\nworld\n")
        gps_io.read_track(tmp_path / "x.txt")
    with pytest.raises(BadInput, match="no timestamps"):
        (tmp_path / "r.gpx").write_text('<gpx version="1.1"><rte><rtept lat="1" lon="2"/></rte></gpx>')
        gps_io.read_track(tmp_path / "r.gpx")
    with pytest.raises(BadInput, match="not a readable GPX"):
        (tmp_path / "b.gpx").write_text("<gpx><trk>")
        gps_io.read_track(tmp_path / "b.gpx")
    with pytest.raises(BadInput, match="does not exist"):
        gps_io.read_track(tmp_path / "missing.gpx")
    with pytest.raises(BadInput, match="needs columns time, lat, lon"):
        (tmp_path / "c.csv").write_text("a,b\n1,2\n")
        gps_io.read_track(tmp_path / "c.csv")


def test_every_real_log_parses_or_says_why():
    need_realdata()
    results = {}
    for p in sorted((REALDATA / "gps_logs").rglob("*")):
        if p.is_dir() or p.name.startswith("LICENSE"):
            continue
        try:
            results[p.name] = len(gps_io.read_track(p))
        except BadInput as e:
            results[p.name] = str(e)
            assert p.name in str(e)  # the message names the file
    assert results["around-visnjan-with-car.gpx"] == 104
    assert results["pygpsdata-nmeabadck.log"] == 1
    assert results["unicore_nmea.log"] == 1  # Unicore's RMCH/GGAH sentences
    assert "no timestamps" in results["route.gpx"]
    assert "no date" in results["data.log"]
    assert "only PSSN" in results["septentriox5_nmea.log"]


def test_gopro_gpmf_track():
    need_realdata()
    t = gps_io.read_gpmf(REALDATA / "gopro_gpmf" / "max-heromode.mp4")
    assert len(t) == 191
    assert t.video_start == dt.datetime(2019, 11, 18, 23, 45, 14, tzinfo=UTC)
    assert t.lat[0] == pytest.approx(33.12677, abs=1e-4) and t.lon[0] == pytest.approx(-117.32734, abs=1e-4)
    assert gps_io.read_gpmf(REALDATA / "gopro_gpmf" / "karma.mp4") is None  # GPMF without GPS


def test_exif_gps_of_action_camera():
    need_realdata()
    e = gps_io.read_exif(REALDATA / "mapillary_tools_samples" / "DSC00001.JPG")
    assert e["time"] == dt.datetime(2018, 6, 8, 20, 24, 11, tzinfo=UTC)
    assert e["lat"] == pytest.approx(45.5169, abs=1e-4) and e["lon"] == pytest.approx(-122.5728, abs=1e-4)


# derandomized: the same 150 examples every run, so a failure is a bug, not a draw
FUZZ = settings(max_examples=150, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture])
nmea_line = st.one_of(
    st.binary(max_size=90),
    st.builds(lambda a, b: f"$GPRMC,{a},A,{b},N,01324.0,E,1.0,2.0,010524,,,A*00".encode(), st.text(max_size=12),
              st.text(max_size=12)),
    st.sampled_from([l.encode() for l in (DATA / "ublox_midnight.nmea").read_text().splitlines()]),
)


def _assert_a_track(track):
    """What every reader promises of a track it returns, however odd the file was."""
    n = len(track)
    assert n >= 1 and all(len(a) == n for a in (track.lat, track.lon, track.h))
    assert np.all(np.diff(track.t) > 0), "fixes sorted by time, without duplicates"
    assert np.all(np.isfinite(track.t)) and np.all(np.isfinite(track.lat)) and np.all(np.isfinite(track.lon))
    assert np.all(np.abs(track.lat) <= 90) and np.all(np.abs(track.lon) <= 180)
    for extra in (track.speed, track.heading):
        assert extra is None or len(extra) == n


@FUZZ
@given(st.lists(nmea_line, max_size=20))
def test_fuzz_nmea(tmp_path, lines):
    p = tmp_path / "f.nmea"
    p.write_bytes(b"\n".join(lines))
    try:
        track = gps_io.read_nmea(p)
    except BadInput as e:   # refused with a message that names the file, never a crash
        assert p.name in str(e)
    else:
        _assert_a_track(track)


@FUZZ
@given(st.text(max_size=400), st.sampled_from(["", '<gpx version="1.1"><trk><trkseg>', '<gpx><wpt lat="1" lon="x">']))
def test_fuzz_gpx(tmp_path, body, prefix):
    p = tmp_path / "f.gpx"
    p.write_text(prefix + body, encoding="utf-8", errors="replace")
    try:
        track = gps_io.read_gpx(p)
    except BadInput as e:   # refused with a message that names the file, never a crash
        assert p.name in str(e)
    else:
        _assert_a_track(track)


@FUZZ
@given(st.lists(st.lists(st.text(max_size=12), min_size=1, max_size=5), max_size=8))
def test_fuzz_csv(tmp_path, rows):
    p = tmp_path / "f.csv"
    p.write_text("time,lat,lon,alt\n" + "\n".join(",".join(r) for r in rows), encoding="utf-8", errors="replace")
    try:
        track = gps_io.read_csv(p)
    except BadInput as e:   # refused with a message that names the file, never a crash
        assert p.name in str(e)
    else:
        _assert_a_track(track)
