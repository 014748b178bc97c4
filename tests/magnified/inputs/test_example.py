"""Scene -> Example -> batch: raster, prompt ids, targets with EOS, padding and masks."""
import dataclasses

import numpy as np
import pytest

from magnified.config import Config, load_config
from magnified.inputs.example import collate, fill_invalid, make_example
from magnified.inputs.prompt import build_prompt
from magnified.inputs.raster import render
from magnified.inputs.tokenizer import BuiltinTokenizer, HFTokenizer
from magnified.inputs.codec import decode_plan
from tests.fixtures import AgentSpec, straight_road_scene
from tests.magnified.inputs.test_tokenizer import train_hf_tokenizer


def _scene(**kwargs):
    return straight_road_scene(agents=(AgentSpec(x=15.0, y=0.0, speed=5.0),), yaw=0.4, origin=(5.0, 5.0), **kwargs)


def test_make_example_default_config():
    cfg = load_config("configs/default.toml")
    tok = BuiltinTokenizer()
    scene = _scene()
    ex = make_example(scene, cfg, tok)
    ex.validate()
    np.testing.assert_array_equal(ex.raster, render(scene, cfg.raster))
    assert ex.prompt == build_prompt(scene, cfg.prompt) and tok.decode(ex.prompt_ids) == ex.prompt
    assert ex.prompt_ids.dtype == np.int64 and not ex.prompt_truncated
    assert ex.target_ids[-1] == tok.eos_id and tok.eos_id not in ex.target_ids[:-1].tolist()
    assert tok.decode(ex.target_ids) == ex.target_text
    parsed = decode_plan(ex.target_text, cfg.trajectory.num_waypoints)
    assert parsed.status == "ok" and ex.target_valid.all()
    np.testing.assert_allclose(parsed.xy, ex.target_xy, atol=0.005 + 1e-9)
    np.testing.assert_allclose(ex.target_xy[:, 0], 5.0 * np.arange(1, 17), atol=1e-3)  # 10 m/s at 2 Hz


def test_prompt_truncation_and_hf_tokenizer():
    base = Config()
    cfg = dataclasses.replace(base, model=dataclasses.replace(base.model, max_prompt_tokens=20))
    ex = make_example(_scene(), cfg, BuiltinTokenizer())
    assert len(ex.prompt_ids) == 20 and ex.prompt_truncated
    hf = HFTokenizer(train_hf_tokenizer("bytelevel"))
    ex = make_example(_scene(), cfg, hf)
    assert ex.target_ids[-1] == hf.eos_id and hf.decode(ex.target_ids) == ex.target_text


def test_invalid_future_is_filled_in_the_text_and_masked():
    scene = _scene()
    valid = scene.tracks.valid.copy()
    valid[0, 60:] = False  # the SDC's log stops 5 s after t0
    scene = dataclasses.replace(scene, tracks=dataclasses.replace(scene.tracks, valid=valid))
    ex = make_example(scene, Config(), BuiltinTokenizer())
    assert ex.target_valid.tolist() == [True] * 9 + [False] * 7
    parsed = decode_plan(ex.target_text, 16)
    assert parsed.status == "ok"
    held = np.broadcast_to(parsed.xy[8], (7, 2))  # held at the last valid waypoint
    np.testing.assert_allclose(parsed.xy[9:], held, atol=1e-9)


def test_fill_invalid():
    xy = np.array([[1.0, 0.0], [0.0, 0.0], [3.0, 2.0], [0.0, 0.0]])
    out = fill_invalid(xy, np.array([True, False, True, False]))
    np.testing.assert_allclose(out, [[1, 0], [2, 1], [3, 2], [3, 2]])
    assert not fill_invalid(xy, np.zeros(4, bool)).any()


def test_collate_pads_and_masks():
    tok = BuiltinTokenizer()
    cfg = Config()
    a = make_example(_scene(), cfg, tok)
    b = make_example(_scene(ego_speed=3.0), cfg, tok)  # different numbers: different lengths
    batch = collate([a, b], tok.pad_id)
    assert batch["images"].shape == (2, 128, 128, 3) and batch["images"].dtype == np.uint8
    for key, ex_key in (("prompt", "prompt_ids"), ("target", "target_ids")):
        ids, mask = batch[f"{key}_ids"], batch[f"{key}_mask"]
        assert ids.dtype == np.int64 and mask.dtype == np.bool_
        assert ids.shape[1] == max(len(getattr(a, ex_key)), len(getattr(b, ex_key)))
        for row, ex in enumerate((a, b)):
            seq = getattr(ex, ex_key)
            assert mask[row].sum() == len(seq) and ids[row, :len(seq)].tolist() == seq.tolist()
            assert np.all(ids[row, len(seq):] == tok.pad_id)
    assert batch["target_xy"].shape == (2, 16, 2) and batch["target_valid"].shape == (2, 16)
    live = collate([make_example(_scene(), cfg, tok, with_target=False)] * 2, tok.pad_id)  # planning: no target
    assert live["target_ids"].shape == (2, 0) and live["target_xy"].shape == (2, 0, 2)
    assert live["prompt_ids"][1].tolist() == a.prompt_ids.tolist()
    with pytest.raises(ValueError):
        collate([], tok.pad_id)
