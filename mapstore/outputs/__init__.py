"""What goes out: plots (PNG), the offline web map (HTML), GeoJSON export, diffs between versions."""
