"""Checkpoint directories (safetensors + JSON + TOML, never pickle), written atomically."""
from __future__ import annotations

import errno
import hashlib
import json
import os
import random
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from magnified.config import to_toml
from magnified.io.run_dir import MANIFEST, checkpoint_dir, latest_checkpoint  # noqa: F401  (the run layout, re-exported)
from magnified.errors import MagnifiedError

OPTIMIZER_META = "magnified_optimizer"
TRAIN_WEIGHTS = "train_weights.safetensors"  # raw weights behind a weight-averaged model.safetensors


class CheckpointError(MagnifiedError, RuntimeError):
    """A checkpoint cannot be written or read; the message names the path."""


_NO_SPACE = {errno.ENOSPC: "no space left on the device (the disk is full)",
             errno.EDQUOT: "the disk quota is used up",
             errno.EFBIG: "file too large (past the file size limit, ulimit -f)"}


def no_space_reason(e: BaseException) -> str | None:
    """A sentence when a write failed for lack of room, else None. safetensors reports the OS error only as
    "(os error N)" in its message, so that is read too."""
    code = getattr(e, "errno", None)
    if code is None and (m := re.search(r"\(os error (\d+)\)", str(e))):
        code = int(m.group(1))
    return _NO_SPACE.get(code)


def _write_failed(final: Path, e: BaseException) -> CheckpointError:
    reason = no_space_reason(e)
    if reason is None:
        return CheckpointError(f"cannot write checkpoint {final}: {e}")
    return CheckpointError(f"cannot write checkpoint {final}: {reason}; the checkpoints already there are "
                           f"untouched ({type(e).__name__}: {e})")


# ----------------------------------------------------------------------------- checksums


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_manifest(directory: Path) -> None:
    """sha256 of every file in `directory`, written (atomically, fsynced) to MANIFEST."""
    sums = {p.name: _sha256(p) for p in sorted(directory.iterdir()) if p.is_file() and p.name != MANIFEST}
    tmp = directory / f"{MANIFEST}.tmp"
    with open(tmp, "w") as f:
        json.dump({"sha256": sums}, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, directory / MANIFEST)


def verify_checkpoint(directory: str | Path) -> None:
    """CheckpointError naming the first file whose sha256 differs from the manifest's, or that is missing."""
    d = Path(directory)
    path = d / MANIFEST
    if not path.is_file():
        raise CheckpointError(f"checkpoint {d} is unfinished: no {MANIFEST} (its writer stopped before the end, or "
                              f"it predates checksummed checkpoints)")
    try:
        sums = json.loads(path.read_text())["sha256"]
        if not isinstance(sums, dict) or not all(isinstance(v, str) for v in sums.values()):
            raise TypeError("sha256 is not a table of strings")
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as e:
        raise CheckpointError(f"{path}: cannot read the checksum manifest ({type(e).__name__}: {e})") from None
    for name, want in sums.items():
        f = d / name
        if Path(name).name != name or not f.is_file():
            raise CheckpointError(f"{f}: listed in {MANIFEST} but missing (damaged checkpoint)")
        if _sha256(f) != want:
            raise CheckpointError(f"{f}: sha256 differs from {MANIFEST} (the file is damaged)")


# ----------------------------------------------------------------------------- tensors


def state_tensors(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    """The state dict on CPU with tied (storage-sharing) entries kept once, as safetensors requires."""
    out: dict[str, torch.Tensor] = {}
    seen: set[tuple[int, int, tuple]] = set()
    for name, t in module.state_dict().items():
        key = (t.untyped_storage().data_ptr(), t.storage_offset(), tuple(t.shape)) if t.numel() else None
        if key is not None and key in seen:
            continue
        if key is not None:
            seen.add(key)
        out[name] = t.detach().to("cpu").contiguous()
    return out


def load_state_tensors(module: torch.nn.Module, tensors: dict[str, torch.Tensor], where: str = "weights") -> None:
    """Load tensors saved by `state_tensors`; a missing key is only allowed if it is tied to a loaded one."""
    try:
        missing, unexpected = module.load_state_dict(tensors, strict=False)
    except RuntimeError as e:  # a tensor of the wrong shape
        raise CheckpointError(f"{where}: tensors do not fit the model (model/config mismatch?): {e}") from None
    if unexpected:
        raise CheckpointError(f"{where}: unexpected tensors {unexpected[:5]} (model/config mismatch?)")
    if missing:
        current = module.state_dict()
        loaded = {current[k].untyped_storage().data_ptr() for k in tensors if k in current}
        untied = [k for k in missing if current[k].untyped_storage().data_ptr() not in loaded]
        if untied:
            raise CheckpointError(f"{where}: missing tensors {untied[:5]} (model/config mismatch?)")


# ----------------------------------------------------------------------------- RNG


def capture_rng() -> dict[str, Any]:
    """Python, NumPy and torch RNG states as JSON-able lists."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state = {
        "python": [random.getstate()[0], list(random.getstate()[1]), random.getstate()[2]],
        "numpy": [kind, keys.tolist(), int(pos), int(has_gauss), float(cached)],
        "torch": torch.get_rng_state().tolist(),
    }
    if torch.cuda.is_available():
        state["cuda"] = [s.tolist() for s in torch.cuda.get_rng_state_all()]
    return state


def restore_rng(state: dict[str, Any]) -> None:
    """Inverse of `capture_rng`."""
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(torch.tensor(state["torch"], dtype=torch.uint8))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([torch.tensor(s, dtype=torch.uint8) for s in state["cuda"]])


# ----------------------------------------------------------------------------- optimizer


def _optimizer_flat(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Optimizer state -> (tensors "state.<param>.<name>", JSON of scalars and param groups)."""
    sd = optimizer.state_dict()
    tensors, scalars = {}, {}
    for idx, entry in sd["state"].items():
        for name, value in entry.items():
            if isinstance(value, torch.Tensor):
                tensors[f"state.{idx}.{name}"] = value.detach().to("cpu").contiguous()
            else:
                scalars[f"{idx}.{name}"] = value
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars, "type": type(optimizer).__name__}


def load_optimizer_state(directory: str | Path, optimizer: torch.optim.Optimizer) -> None:
    """Restore an optimizer saved by `save_checkpoint(..., optimizer=...)`."""
    path = Path(directory) / "optimizer.safetensors"
    if not path.is_file():
        raise CheckpointError(f"{path}: no optimizer state in this checkpoint (not resumable)")
    try:
        from safetensors import safe_open
        with safe_open(str(path), framework="pt") as f:
            meta = json.loads((f.metadata() or {})[OPTIMIZER_META])
        tensors = load_file(str(path))
    except Exception as e:  # SafetensorError, a missing or non-JSON metadata entry
        raise CheckpointError(f"{path}: cannot read optimizer state: {e}") from None
    try:
        state, groups = _optimizer_unflat(tensors, meta, type(optimizer).__name__)
    except (KeyError, TypeError, ValueError, AttributeError) as e:  # damaged names or metadata
        raise CheckpointError(f"{path}: malformed optimizer state ({type(e).__name__}: {e})") from None
    try:
        optimizer.load_state_dict({"state": state, "param_groups": groups})
    except (ValueError, KeyError, TypeError, RuntimeError) as e:
        raise CheckpointError(f"{path}: optimizer state does not fit this model: {e}") from None


def _optimizer_unflat(tensors: dict[str, torch.Tensor], meta: dict[str, Any],
                      expected_type: str) -> tuple[dict[int, dict[str, Any]], list]:
    """Inverse of _optimizer_flat: (state, param_groups); KeyError/TypeError/ValueError when malformed."""
    if meta["type"] != expected_type:
        raise ValueError(f"holds {meta['type']} state, not {expected_type}")
    state: dict[int, dict[str, Any]] = {}
    for key, value in tensors.items():
        _, idx, name = key.split(".", 2)
        state.setdefault(int(idx), {})[name] = value
    for key, value in meta["scalars"].items():
        idx, name = key.split(".", 1)
        state.setdefault(int(idx), {})[name] = value
    groups = meta["param_groups"]
    for g in groups:
        if isinstance(g.get("betas"), list):
            g["betas"] = tuple(g["betas"])
    return state, groups


# ----------------------------------------------------------------------------- save / load


def save_checkpoint(directory: str | Path, policy: torch.nn.Module, tokenizer: Any, cfg: Any,
                    state: dict[str, Any], optimizer: torch.optim.Optimizer | None = None,
                    train_weights: torch.nn.Module | None = None) -> Path:
    """Write a checkpoint directory atomically: a temp dir beside it, then os.replace.

    state must hold "step"; "policy_version" defaults to the step, "rng" to the current RNG state.
    `policy` is the model to deploy (model.safetensors). When it is a weight average, the raw
    weights the optimizer steps are `train_weights` (train_weights.safetensors), for resuming.
    """
    final = Path(directory)
    state = dict(state)
    if "step" not in state:
        raise ValueError("checkpoint state needs a 'step'")
    state.setdefault("policy_version", int(state["step"]))
    state.setdefault("rng", capture_rng())
    state["backend"] = getattr(policy, "backend", "")
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f"{final.name}.tmp-", dir=final.parent))
    except OSError as e:
        raise _write_failed(final, e) from e
    try:
        save_file(state_tensors(policy), str(tmp / "model.safetensors"), metadata={"format": "pt"})
        if train_weights is not None:
            save_file(state_tensors(train_weights), str(tmp / TRAIN_WEIGHTS), metadata={"format": "pt"})
        if optimizer is not None:
            tensors, meta = _optimizer_flat(optimizer)
            save_file(tensors, str(tmp / "optimizer.safetensors"), metadata={OPTIMIZER_META: json.dumps(meta)})
        tokenizer.save(str(tmp))
        if not (tmp / "tokenizer.json").is_file():
            raise CheckpointError(f"{tmp}: tokenizer.save wrote no tokenizer.json")
        for name, data in (policy.extra_files() if hasattr(policy, "extra_files") else {}).items():
            (tmp / name).write_bytes(data)
        (tmp / "config.toml").write_text(to_toml(cfg))
        (tmp / "state.json").write_text(json.dumps(state))
        for p in tmp.iterdir():
            with open(p, "rb") as f:
                os.fsync(f.fileno())
        write_manifest(tmp)
        if final.exists():  # re-saving a step: move the old one aside first, os.replace needs an empty target
            old = final.with_name(f"{final.name}.old-{os.getpid()}")
            os.replace(final, old)
            os.replace(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, final)
    except BaseException as e:  # no half-written directory stays behind, whatever stopped the write
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(e, Exception) and not isinstance(e, CheckpointError):  # OSError, SafetensorError, ...
            raise _write_failed(final, e) from e
        raise
    return final


def read_state(directory: str | Path) -> dict[str, Any]:
    path = Path(directory) / "state.json"
    try:
        state = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{path}: cannot read checkpoint state: {e}") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: checkpoint state is not a JSON object")
    return state


def load_train_weights(directory: str | Path, module: torch.nn.Module) -> bool:
    """Load train_weights.safetensors into `module` if the checkpoint has it; returns whether it did."""
    path = Path(directory) / TRAIN_WEIGHTS
    if not path.is_file():
        return False
    try:
        tensors = load_file(str(path))
    except Exception as e:  # SafetensorError
        raise CheckpointError(f"{path}: cannot read training weights: {e}") from None
    load_state_tensors(module, tensors, where=str(path))
    return True
