"""The layers' imports point one way (physics -> engagement -> environment -> learners -> experiments
-> cli, evade/files.py beneath them all): scripts/layers.py reads every module's imports."""

import importlib.util
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "layers.py"


def _layers():
    spec = importlib.util.spec_from_file_location("layers", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_no_import_points_up():
    layers = _layers()
    g = layers.graph()
    assert g["upward"] == []
    assert set(g["layers"]) == set(layers.LAYERS)
    assert g["layers"]["physics"]["imports"] == []
    assert g["layers"]["base"]["imports"] == []


def test_the_checker_sees_an_upward_import(tmp_path, monkeypatch):
    layers = _layers()
    pkg = tmp_path / "evade"
    (pkg / "physics").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "physics" / "__init__.py").write_text("")
    (pkg / "physics" / "bad.py").write_text("def f():\n    from evade.learners import ppo\n")
    monkeypatch.setattr(layers, "PACKAGE", pkg)
    assert layers.graph()["upward"] == ["evade.physics.bad imports evade.learners (physics -> learners)"]
