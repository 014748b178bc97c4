"""Gradient-noise diagnostic: the learner's policy gradient on archived chunks, cosines by set size."""
import json
import subprocess
import sys

import pytest

from experiments import gradient_noise
from magnified.io.archive import iter_archive
from tests.fixtures import write_archive
from tests.processes import ROOT

TINY = str(ROOT / "configs" / "tiny.toml")


def run(*args):
    out = subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=300,
                         env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0, out.stderr[-3000:]
    return out


@pytest.fixture(scope="module")
def tiny_rlft(tiny_run, tmp_path_factory):
    """(root, init): a 2-step serial RLFT run in root/rlft from the shared tiny SFT checkpoint."""
    scenes, init = tiny_run
    root = tmp_path_factory.mktemp("noise")
    run("-m", "learner", "--serial", "--config", TINY, "--init", str(init), "--out", str(root / "rlft"),
        "--scenes", str(scenes / "train" / "*"), "--max-steps", "2")
    return root, init


def noise(capsys, archive, init, *extra):
    assert gradient_noise.main([str(archive), "--init", str(init), "--config", TINY, "--json", *extra]) == 0
    return json.loads(capsys.readouterr().out)


def test_a_chunk_against_itself_is_all_signal_and_sizes_double(tiny_rlft, tmp_path, capsys):
    root, init = tiny_rlft
    rollouts = list(iter_archive(root / "rlft" / "rollouts"))
    assert len(rollouts) == 8
    same = write_archive(tmp_path / "twice", rollouts[:4] + rollouts[:4])
    rows = noise(capsys, same, init, "--chunk", "4", "--chunks", "2")
    assert len(rows) == 1 and rows[0]["rollouts"] == 4 and rows[0]["cosines"][0] == pytest.approx(1.0, abs=1e-6), \
        "the same rollouts give the same gradient (each chunk's gradient starts from zero)"
    rows = noise(capsys, root / "rlft", init, "--chunk", "2", "--chunks", "4")
    assert [(r["rollouts"], r["pairs"]) for r in rows] == [(2, 2), (4, 1)]
    assert all(-1 <= c < 0.999 for r in rows for c in r["cosines"]), "different rollouts, different gradients"
