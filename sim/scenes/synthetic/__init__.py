"""The synthetic WOMD-format generator: roads and intersections, traffic driven by IDM with scripted events,
and the situations the SDC is put in; deterministic per seed."""
