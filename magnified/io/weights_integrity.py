"""Weights integrity, torch-free: safetensors framing, sha256, size and version checks of a weights reply."""
from __future__ import annotations

import hashlib
import hmac
import json
import time

from magnified.io.rollout import messages
from magnified.errors import MagnifiedError


class WeightsRefused(MagnifiedError, ValueError):
    """A weights payload failed an integrity check (format, size, sha256 or version); it must not be loaded."""


_SAFETENSORS_DTYPES = {"BOOL": 1, "U8": 1, "I8": 1, "F8_E5M2": 1, "F8_E4M3": 1, "I16": 2, "U16": 2, "F16": 2,
                       "BF16": 2, "I32": 4, "U32": 4, "F32": 4, "I64": 8, "U64": 8, "F64": 8}
_MAX_HEADER_BYTES = 100 * 2**20


def safetensors_header(data: bytes) -> dict:
    """The parsed header of safetensors bytes (8-byte little-endian length, JSON, tensor data), fully checked.

    Anything else, a pickle or a torch.save zip included, raises WeightsRefused before any of it is used.
    """
    if len(data) < 8:
        raise WeightsRefused(f"{len(data)} bytes is too short for safetensors")
    n = int.from_bytes(data[:8], "little")
    if not 2 <= n <= min(len(data) - 8, _MAX_HEADER_BYTES):
        raise WeightsRefused(f"not safetensors: declared header of {n} bytes in a {len(data)}-byte payload "
                             f"(starts {data[:4]!r})")
    try:
        header = json.loads(data[8:8 + n])
    except (UnicodeDecodeError, ValueError, RecursionError) as e:  # RecursionError: a deeply nested header
        raise WeightsRefused(f"not safetensors: the header is not JSON ({type(e).__name__}: {e})") from None
    if not isinstance(header, dict):
        raise WeightsRefused("not safetensors: the header is not a JSON object")
    body = len(data) - 8 - n
    spans = []
    for name, t in header.items():
        if name == "__metadata__":
            if not (isinstance(t, dict) and all(isinstance(v, str) for v in t.values())):
                raise WeightsRefused("safetensors __metadata__ must map strings to strings")
            continue
        spans.append((_tensor_span(name, t, body), name))
    # As the safetensors library requires: the tensors tile the data exactly, with no gap or overlap.
    covered = 0
    for (start, end), name in sorted(spans):
        if start != covered:
            raise WeightsRefused(f"safetensors tensor {name!r} starts at byte {start}, expected {covered}")
        covered = end
    if covered != body:
        raise WeightsRefused(f"safetensors tensors cover {covered} of the {body} data bytes")
    return header


def _tensor_span(name: str, t, body: int) -> tuple[int, int]:
    """(start, end) data offsets of one header entry, checked against its dtype, shape and the body size."""
    try:
        itemsize = _SAFETENSORS_DTYPES[t["dtype"]]
        start, end = t["data_offsets"]
        count = 1
        for d in t["shape"]:
            if not isinstance(d, int) or isinstance(d, bool) or d < 0:
                raise ValueError(d)
            count *= d
        ok = all(isinstance(v, int) and not isinstance(v, bool) for v in (start, end)) and 0 <= start <= end <= body
        ok = ok and end - start == count * itemsize
    except (KeyError, TypeError, ValueError):
        ok = False
    if not ok:
        raise WeightsRefused(f"safetensors tensor {name!r} has a bad dtype, shape or data_offsets")
    return start, end


def weights_info(state_bytes: bytes, version: int, run: str) -> bytes:
    """The serialised WeightsInfo (version, sha256, size) that travels with a weights blob."""
    return messages()["magnified.WeightsInfo"](
        schema_version=1, version=int(version), sha256=hashlib.sha256(state_bytes).hexdigest(),
        num_bytes=len(state_bytes), format="safetensors", run=run, created_unix_ns=time.time_ns()).SerializeToString()


def verify_weights(payload: bytes, info_bytes: bytes) -> int:
    """The version of a weights reply after checking its WeightsInfo, size, sha256, safetensors framing and the
    policy_version in the safetensors metadata (when present); raises WeightsRefused naming the failed check."""
    try:
        info = messages()["magnified.WeightsInfo"].FromString(info_bytes)
    except Exception:
        raise WeightsRefused("the weights reply carries no valid WeightsInfo attachment") from None
    if info.schema_version != 1 or info.format != "safetensors":
        raise WeightsRefused(f"weights format {info.format!r} (schema {info.schema_version}) is not safetensors")
    if len(payload) != info.num_bytes:
        raise WeightsRefused(f"weights are {len(payload)} bytes, announced {info.num_bytes}")
    if not hmac.compare_digest(hashlib.sha256(payload).hexdigest(), info.sha256):
        raise WeightsRefused(f"weights sha256 mismatch for version {info.version}")
    meta = safetensors_header(payload).get("__metadata__", {})
    if "policy_version" in meta and meta["policy_version"] != str(info.version):
        raise WeightsRefused(f"weights say policy_version {meta['policy_version']}, the reply says {info.version}")
    return int(info.version)
