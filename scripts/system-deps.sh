#!/usr/bin/env bash
# Debian packages the tests use as real clients of the store: GDAL's ogrinfo and
# GeoPackage validator, QGIS (headless) and Chromium (headless, for the HTML map); ExifTool, which reads the GPS
# that dashcams embed in their videos (mapstore uses it too). Installed when missing and
# when we may (root); otherwise the tests that need them say what to install.
set -euo pipefail
pkgs=()
command -v ogrinfo >/dev/null || pkgs+=(gdal-bin)
[ -f /usr/lib/python3/dist-packages/osgeo_utils/samples/validate_gpkg.py ] || pkgs+=(python3-gdal)
/usr/bin/python3 -c "import qgis.core" 2>/dev/null || pkgs+=(python3-qgis qgis-providers)
command -v chromium >/dev/null || pkgs+=(chromium)
command -v exiftool >/dev/null || pkgs+=(libimage-exiftool-perl)
if [ ${#pkgs[@]} -eq 0 ]; then exit 0; fi
if [ "$(id -u)" != 0 ]; then
  echo "system-deps: not root; install these for the full test suite: ${pkgs[*]}" >&2
  exit 0
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update -q
apt-get install -y -q --no-install-recommends "${pkgs[@]}"
