"""Where texture files go: the folder VISDYN_TEXTURE_DIR names (the trainer's
env pool gives each worker one inside its own folder, removed with it even
when the worker is killed), else a temp folder of the process."""

import numpy as np

from visdyn_bridge.sim import textures


def test_textures_go_to_the_named_folder(tmp_path, monkeypatch):
    monkeypatch.setattr(textures, "_CACHE_DIR", None)
    monkeypatch.setenv(textures.TEXTURE_DIR_ENV, str(tmp_path / "tex"))
    path = textures.texture_file(np.zeros((4, 4, 3), dtype=np.uint8))
    assert path.startswith(str(tmp_path / "tex"))
    assert (tmp_path / "tex").is_dir()
