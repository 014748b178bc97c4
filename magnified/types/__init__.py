"""The data types every part consumes: Scene (tracks, roadgraph, frames) and the SDC route built from the log."""
