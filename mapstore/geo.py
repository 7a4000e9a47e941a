"""Coordinate frames: WGS84 and a local east-north-up frame, both through pyproj."""

from dataclasses import dataclass

import numpy as np
import shapely
from pyproj import Geod, Transformer

GEOD = Geod(ellps="WGS84")


@dataclass(frozen=True)
class LocalFrame:
    """A topocentric east-north-up frame (metres) at an origin given in WGS84 (lon, lat, ellipsoidal h)."""

    lon0: float
    lat0: float
    h0: float = 0.0

    def _pipeline(self):
        return (
            "+proj=pipeline +step +proj=cart +ellps=WGS84 "
            f"+step +proj=topocentric +ellps=WGS84 +lon_0={self.lon0!r} +lat_0={self.lat0!r} +h_0={self.h0!r}"
        )

    @property
    def _fwd(self):
        return Transformer.from_pipeline(self._pipeline())

    def to_local(self, lon, lat, h=0.0):
        """WGS84 lon/lat/height to local (east, north, up) arrays in metres."""
        lon, lat, h = np.broadcast_arrays(np.asarray(lon, float), np.asarray(lat, float), np.asarray(h, float))
        e, n, u = self._fwd.transform(lon, lat, h)
        return np.asarray(e), np.asarray(n), np.asarray(u)

    def to_wgs84(self, e, n, u=0.0):
        """Local (east, north, up) metres to WGS84 lon, lat, ellipsoidal height arrays."""
        e, n, u = np.broadcast_arrays(np.asarray(e, float), np.asarray(n, float), np.asarray(u, float))
        lon, lat, h = self._fwd.transform(e, n, u, direction="INVERSE")
        return np.asarray(lon), np.asarray(lat), np.asarray(h)

    def as_dict(self):
        return {"lon0": self.lon0, "lat0": self.lat0, "h0": self.h0}


def distance_m(lon1, lat1, lon2, lat2):
    """Geodesic distance(s) in metres on the WGS84 ellipsoid."""
    return GEOD.inv(lon1, lat1, lon2, lat2)[2]


def bearing_deg(lon1, lat1, lon2, lat2):
    """Forward azimuth(s) in degrees clockwise from north, in [0, 360)."""
    az = np.asarray(GEOD.inv(lon1, lat1, lon2, lat2)[0])
    return np.mod(az, 360.0)


def lon_lat(points):
    """Arrays of longitude and latitude of a GeoSeries of points, vectorised (NaN for a missing or empty point)."""
    g = np.asarray(points.values if hasattr(points, "values") else points, dtype=object)
    ok = ~(shapely.is_missing(g) | shapely.is_empty(g))
    if ok.all():
        xy = shapely.get_coordinates(g)
        return xy[:, 0], xy[:, 1]
    lon, lat = np.full(len(g), np.nan), np.full(len(g), np.nan)
    xy = shapely.get_coordinates(g[ok])
    lon[ok], lat[ok] = xy[:, 0], xy[:, 1]
    return lon, lat


def lon_lat_h(points):
    """Arrays of longitude, latitude and height of a GeoSeries of points (height 0 where a point has none)."""
    return (points.x.to_numpy(), points.y.to_numpy(),
            np.array([g.z if g.has_z else 0.0 for g in points], dtype=float))
