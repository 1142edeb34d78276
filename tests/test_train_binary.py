"""Which trainer binary the evaluation flies: the one VISDYN_TRAIN_BIN names
(the test suite and `make evaluate` name the binary they built from this
checkout, since the cargo target folder is shared between checkouts)."""

import pytest

from visdyn_bridge import evaluation


def test_the_named_binary_is_used_and_a_missing_one_is_refused(tmp_path, monkeypatch):
    exe = tmp_path / "train"
    exe.write_text("#!/bin/sh\n")
    monkeypatch.setenv("VISDYN_TRAIN_BIN", str(exe))
    assert evaluation.train_binary() == exe
    monkeypatch.setenv("VISDYN_TRAIN_BIN", str(tmp_path / "nowhere"))
    with pytest.raises(evaluation.EvaluationError, match="VISDYN_TRAIN_BIN=.*nowhere"):
        evaluation.train_binary()
