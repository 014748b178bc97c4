"""Scene sources: the WOMD Scenario TFRecord reader/writer, the synthetic WOMD-format generator and the
highway-env adapter. `python -m sim.scenes info|render|prompt GLOB` inspects scene files."""
