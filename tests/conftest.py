import os
import warnings

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
warnings.filterwarnings("ignore", message="Attaching a spec with an empty prefix")


@pytest.fixture(scope="session")
def model():
    from muscleik.model import Model

    return Model()


@pytest.fixture(scope="session")
def stand(model):
    return model.standing_posture()


@pytest.fixture(scope="session")
def squat(model):
    return model.squat_posture(0.15)


@pytest.fixture()
def cache(tmp_path, monkeypatch):
    """A fresh, empty path-fit cache directory for one test."""
    from muscleik import paths

    d = tmp_path / "cache"
    monkeypatch.setenv(paths.CACHE_ENV, str(d))
    return d


def pytest_collection_modifyitems(config, items):
    if os.environ.get("MUSCLEIK_HARDWARE") == "1":
        return
    skip = pytest.mark.skip(reason="needs real hardware: set MUSCLEIK_HARDWARE=1 and the port variables")
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip)
