"""Scene -> model inputs: the BEV raster, the text prompt, the tokenizers, the trajectory text codec with token
alignment, the plan grammar used to constrain decoding, and the model example (raster + prompt ids + targets)."""
