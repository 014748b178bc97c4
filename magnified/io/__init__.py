"""File and wire formats: the Rollout protobuf schema, the MCAP archive, checkpoints (safetensors + JSON, never
pickle) and self-describing weight blobs with their integrity checks."""
