"""landmarks Output: save/load round trip (QA sheet included), byte-identical reruns."""

import dataclasses

import numpy as np
import pytest
from render_testlib import rng0

from headprep.errors import ContractError
from headprep.imaging.qa import read_png
from headprep.stages import landmarks


def _save(out, path):
    path.mkdir()
    out.save(path)
    return path


def test_save_load_round_trip(head_landmarks, tmp_path):
    out = head_landmarks
    d = _save(out, tmp_path / "a")
    back = landmarks.Output.load(d)
    for f in dataclasses.fields(landmarks.Output):
        a, b = getattr(out, f.name), getattr(back, f.name)
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), f.name
        else:
            assert a == b, f.name
    sheet = read_png(d / "qa_landmarks.png")
    assert sheet.shape[0] > 300 and sheet.shape[1] > 1000  # 7 tiles of 320 px in rows of 4


def test_same_input_gives_identical_bytes(head, head_render, tmp_path):
    a = landmarks.run(landmarks.Config(), {"render": head_render}, head[0], rng=rng0())
    b = landmarks.run(landmarks.Config(), {"render": head_render}, head[0], rng=np.random.default_rng(7))
    pa, pb = _save(a, tmp_path / "a"), _save(b, tmp_path / "b")
    for name in ("artifact.npz", "output.json", "qa_landmarks.png"):
        assert (pa / name).read_bytes() == (pb / name).read_bytes(), name


def test_contract_violations_are_refused(head_landmarks):
    with pytest.raises(ContractError, match="lmk3d"):
        dataclasses.replace(head_landmarks, lmk3d=head_landmarks.lmk3d[:60])
    bary = head_landmarks.bary.copy()
    bary[20] = [0.5, 0.5, 0.5]
    with pytest.raises(ContractError, match="bary"):
        dataclasses.replace(head_landmarks, bary=bary)
