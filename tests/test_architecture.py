"""The shape of the code: no import cycle, layers that point one way, every module importable in a
fresh interpreter without the deprecated names, every documented command answering --help, and
the old module names still importing as the same modules."""
from __future__ import annotations

import importlib
import re
import subprocess
import sys
import warnings
from concurrent.futures import ThreadPoolExecutor

import pytest

from conftest import REPO
from import_graph import cycles, import_graph, module_files

# Lower layers never import higher ones (docs/architecture.md). A module's layer is that of the
# longest prefix listed; modules of one layer may import each other (the cycle test keeps them a DAG).
LAYERS = [
    ("dltpose", 0), ("dltpose.errors", 0), ("dltpose.moved", 0), ("dltpose.assets", 0), ("dltpose.cli", 0),
    ("dltpose.bop", 1), ("dltpose.runs", 1),
    ("dltpose.geometry", 2),
    ("dltpose.datasets", 3), ("dltpose.eval", 3),
    ("dltpose.pose", 4),
    ("dltpose.learn", 5),
    ("dltpose.train", 6), ("dltpose.detector", 6),
    ("dltpose.infer", 7), ("dltpose.analysis", 7),
    ("datagen", 8),
    ("pipelines", 9),
    ("bench", 10),
]

COMMANDS = [
    "datagen.render", "datagen.regt", "datagen.preview", "datagen.annotate", "datagen.convex_parts",
    "dltpose.datasets.models_eval",
    "pipelines.train_from_synthetic", "pipelines.evaluate_bop", "pipelines.report", "pipelines.demo",
    "dltpose.train", "dltpose.infer", "dltpose.eval", "dltpose.detector.train", "dltpose.models_info",
    "dltpose.keypoints", "dltpose.dataset_info", "dltpose.builtin_models", "dltpose.analysis",
    "dltpose.analysis.curve",
    "bench.dlt", "bench.pose", "bench.render", "bench.eval", "bench.train", "bench.infer", "bench.pipeline",
    "bench.annotate", "bench.cycles", "bench.physics", "bench.mutations",
]


def layer(module: str) -> int:
    best = max((p for p, _ in LAYERS if module == p or module.startswith(p + ".")), key=len)
    return dict(LAYERS)[best]


def test_no_import_cycle():
    found = cycles(import_graph())
    assert not found, "import cycles: " + "; ".join(" -> ".join(c) for c in found)


def test_layers_point_one_way():
    wrong = [f"{m} (layer {layer(m)}) imports {t} (layer {layer(t)})"
             for m, targets in import_graph().items() for t in sorted(targets) if layer(t) > layer(m)]
    assert not wrong, "\n".join(wrong)


def test_training_and_inference_read_only_the_data_contract():
    """The learned half reads the BOP layout and the per-frame EXR, never datagen's internals;
    the pipeline engine knows nothing of the method."""
    g = import_graph()
    learned = [m for m in g if m.split(".")[:2] in (["dltpose", "learn"], ["dltpose", "train"],
                                                    ["dltpose", "infer"], ["dltpose", "detector"])]
    assert learned
    assert not [(m, t) for m in learned for t in g[m] if t.startswith("datagen")]
    engine = [m for m in g if m.startswith("pipelines.engine")]
    assert engine
    allowed = ("pipelines.engine", "dltpose.errors", "dltpose.bop.fileio")
    assert not [(m, t) for m in engine for t in g[m] if not t.startswith(allowed)]


def test_every_module_imports_in_a_fresh_interpreter_without_deprecated_names():
    mods = sorted(m for m in module_files() if not m.endswith("__main__"))
    code = ("import importlib, sys, warnings\n"
            "import bpy\n"                                 # before pymeshlab (see conftest)
            "warnings.simplefilter('error', DeprecationWarning)\n"
            "warnings.filterwarnings('ignore', category=DeprecationWarning, module='(?!dltpose|datagen|pipelines|bench)')\n"
            f"for m in {mods!r}:\n"
            "    importlib.import_module(m)\n"
            "print(len(sys.modules))\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]


def _help(module: str) -> tuple[str, subprocess.CompletedProcess]:
    return module, subprocess.run([sys.executable, "-m", module, "--help"], cwd=REPO, capture_output=True,
                                  text=True, timeout=300)


def test_every_documented_command_answers_help():
    with ThreadPoolExecutor(2) as pool:
        results = list(pool.map(_help, COMMANDS))
    bad = [f"{m}: exit {r.returncode}: {r.stderr[-500:]}" for m, r in results if r.returncode != 0]
    assert not bad, "\n".join(bad)
    for m, r in results:
        assert r.stdout.lstrip().startswith("usage:"), (m, r.stdout[:200])
        assert "DeprecationWarning" not in r.stderr, (m, r.stderr[-500:])


def test_the_readme_is_a_manual_not_a_diary():
    """The README says what to run and what it gives today: no dates, no reruns (history goes to
    docs/), and every ``python -m`` command it names is one whose ``--help`` is tested above."""
    text = (REPO / "README.md").read_text(encoding="utf-8")
    assert not re.findall(r"\b20\d\d-\d\d-\d\d\b", text)
    assert not re.findall(r"\brerun", text, flags=re.I)
    named = set(re.findall(r"python -m ([A-Za-z_][\w.]*)", text))
    assert named and named <= set(COMMANDS), sorted(named - set(COMMANDS))


def test_moved_modules_import_under_their_old_names():
    import datagen  # noqa: F401  (registers datagen's old names)
    import pipelines  # noqa: F401
    from dltpose.moved import moved_modules
    moves = moved_modules()
    assert {"dltpose.symmetry", "dltpose.dataset", "datagen.render_pyrender", "pipelines.graph"} <= set(moves)
    for old, new in sorted(moves.items()):
        sys.modules.pop(old, None)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            mod = importlib.import_module(old)
        assert mod is importlib.import_module(new), old
        assert any(issubclass(w.category, DeprecationWarning) and new in str(w.message) for w in caught), old


def test_an_unregistered_old_name_is_not_invented():
    with pytest.raises(ModuleNotFoundError):
        importlib.import_module("dltpose.no_such_module")
