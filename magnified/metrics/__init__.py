"""Planning metrics as pure functions on arrays: box geometry and signed road-edge distance, and the per-waypoint
and per-scene metrics (overlap, off-road, ADE/FDE, route progress, kinematic feasibility)."""
